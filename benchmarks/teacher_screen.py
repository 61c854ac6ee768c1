"""Screen candidate teachers: MTPE on candidates against MTPE/HM/BLBF hybrids, paired.

A demonstrator stronger than the best heuristic would give the learned policy a better start
(issue 6, General). This benchmark scores a few hybrids of MTPE with the other docs/method/heuristics.md rules on
the same validation sequences and prints each one's utility and its paired difference from
MTPE on candidates (95%):

* ``band-hm``: centre-of-mass height in 1 cm bands, then the least heightmap increase (HM);
* ``band-blbf``: centre-of-mass height in 1 cm bands, then BLBF's left / back / lz order;
* ``sum:L``: centre-of-mass height + L x the mean heightmap increase over the bin (metres).

They are not registered methods: none beat MTPE (see ``benchmarks/results/general.md``).

Usage (a prepared dataset and a validation set from ``packbench sequences``)::

    packbench sequences general --split validation --seed 3 --n 200 --out val200.jsonl
    python benchmarks/teacher_screen.py --sequences val200.jsonl --sim-mode partial \\
        mtpe-c band-hm band-blbf sum:1 sum:3
"""

from __future__ import annotations

import argparse
import multiprocessing as mp

import numpy as np

from packbench.baselines.base import ScoredMethod
from packbench.baselines.heuristics import BLBF, MTPE, heightmap_increase
from packbench.datasets.sequences import read_sequences_for
from packbench.datasets.store import load_dataset
from packbench.types import ItemSequence


class Hybrid(ScoredMethod):
    """MTPE's centre-of-mass height combined with HM or BLBF (see the module docstring)."""

    action_set = "candidates"

    def __init__(self, kind: str, lam: float = 1.0, band: float = 0.01):
        super().__init__()
        self.kind, self.lam, self.band = kind, lam, band

    _com = staticmethod(MTPE().score)  # lz + centre-of-mass height, MTPE's own score

    def score(self, obs, slot, cands):
        com = self._com(obs, slot, cands)
        if self.kind == "sum":
            return com + self.lam * heightmap_increase(obs.heightmap, obs.items[slot].maps, cands) / obs.heightmap.size
        return np.floor((com + 1e-6) / self.band)

    def tie_keys(self, obs, slot, cands):
        if self.kind == "band-hm":
            hm = heightmap_increase(obs.heightmap, obs.items[slot].maps, cands)
            return [hm, self._com(obs, slot, cands), cands.rot_index, cands.cell[:, 0], cands.cell[:, 1]]
        if self.kind == "band-blbf":
            return BLBF.tie_keys(self, obs, slot, cands)
        return [self._com(obs, slot, cands), cands.rot_index, cands.cell[:, 0], cands.cell[:, 1]]


def make(name: str):
    if name == "mtpe-c":
        return MTPE(action_set="candidates")
    kind, _, param = name.partition(":")
    if kind == "sum":
        return Hybrid("sum", lam=float(param or 1.0))
    if kind in ("band-hm", "band-blbf"):
        return Hybrid(kind, band=float(param or 0.01))
    raise SystemExit(f"unknown method {name!r}: use mtpe-c, band-hm[:BAND], band-blbf[:BAND] or sum:L")


_CORE: list = []


def _init(dataset: str, mode: str) -> None:
    from packbench.env.factory import make_core

    _CORE[:] = [make_core(dataset, {"sim": {"mode": mode}})]  # the benchmark runner's worker set-up


def _episode(job: tuple[str, ItemSequence]) -> tuple[str, int, float]:
    from packbench.bench.runner import episode_seed, run_episode

    name, seq = job
    res = run_episode(_CORE[0], make(name), name, seq, episode_seed(0, seq.sequence_id))
    return name, seq.sequence_id, res.utility


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("methods", nargs="+", help="mtpe-c (the reference, always run), band-hm, band-blbf, sum:L")
    ap.add_argument("--dataset", default="general")
    ap.add_argument("--sequences", required=True, help="JSON-lines file from `packbench sequences`")
    ap.add_argument("--sim-mode", default="partial", choices=["full", "partial"])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    names = list(dict.fromkeys(["mtpe-c", *args.methods]))
    for n in names:
        make(n)  # fail on a bad name before starting workers
    # the runner's reader: checks the file's hash and that it was made from this build
    seqs, _, _ = read_sequences_for(args.sequences, load_dataset(args.dataset))
    jobs = [(n, s) for n in names for s in seqs]
    util: dict[str, dict[int, float]] = {n: {} for n in names}
    with mp.get_context("spawn").Pool(args.workers, _init, (args.dataset, args.sim_mode)) as pool:
        for name, sid, u in pool.imap_unordered(_episode, jobs, chunksize=2):
            util[name][sid] = 100.0 * u
    ids = sorted(util["mtpe-c"])
    ref = np.array([util["mtpe-c"][i] for i in ids])
    print(f"{len(ids)} sequences, {args.sim_mode} physics\n")
    print("| teacher | utility | paired − mtpe-c (95%) |\n|---|---|---|")
    for n in names:
        u = np.array([util[n][i] for i in ids])
        d = u - ref
        print(f"| {n} | {u.mean():.2f}% | {d.mean():+.2f} ± {1.96 * d.std(ddof=1) / np.sqrt(len(d)):.2f} |")


if __name__ == "__main__":
    main()
