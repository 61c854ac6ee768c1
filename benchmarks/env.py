"""Environment speed on a real prepared dataset (issue: candidates ≤ 3 ms, full settle ≤ 50 ms,
partial settle ≤ 15 ms median on one core, on half-full bins).

Plays BLBF (on the SPEC §3 candidates) episodes in each simulation mode and times every
decision made while the bin is "half full" (utility between --lo and --hi):

* candidates: landing heights + regions + convex vertices + top-N, including the cached
  object-map lookup (the map cache is warmed by a first episode);
* settle: release, simulate to rest, bounds test and heightmap rescan (the ``commit`` call);
* env steps/s: decisions per wall second over whole episodes (candidates + BLBF + physics).

Usage::

    python benchmarks/env.py --dataset general --episodes 20
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def run_mode(ds, mode: str, episodes: int, lo: float, hi: float, seed: int) -> dict:
    from packbench.baselines.heuristics import BLBF
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.core import PackingCore
    from packbench.env.factory import env_config_for, make_generator

    core = PackingCore(ds, env_config_for(ds, {"sim": {"mode": mode}}))
    method = BLBF(action_set="candidates")
    gen, _ = make_generator(ds)
    seqs = generate_sequences(gen, episodes + 1, seed, "validation")
    cand_t, settle_t, counts = [], [], []
    decisions, wall = 0, 0.0
    for k, seq in enumerate(seqs):
        core.reset(seq, seed=k)
        method.reset(k)
        t_ep = time.perf_counter()
        n_ep = 0
        while not core.state.done:
            u = core.utility
            t0 = time.perf_counter()
            obs = core.observe("candidates", with_points=False)
            t1 = time.perf_counter()
            if not obs.candidates.mask.any():
                break
            slot, row = method.select(obs)
            t2 = time.perf_counter()
            core.commit(slot, row, obs)
            t3 = time.perf_counter()
            n_ep += 1
            if k > 0 and lo <= u <= hi:  # episode 0 only warms the object-map cache
                cand_t.append(t1 - t0)
                settle_t.append(t3 - t2)
                counts.append(int(obs.candidates.n_valid))
        if k > 0:
            decisions += n_ep
            wall += time.perf_counter() - t_ep
    core.close()
    ms = lambda a, q: 1e3 * float(np.percentile(a, q)) if a else float("nan")  # noqa: E731
    return {"mode": mode, "n": len(cand_t), "cand_med": ms(cand_t, 50), "cand_p90": ms(cand_t, 90),
            "settle_med": ms(settle_t, 50), "settle_p90": ms(settle_t, 90),
            "cands_mean": float(np.mean(counts)) if counts else float("nan"),
            "steps_per_s": decisions / wall if wall else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="general")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--modes", default="full,partial,kinematic")
    ap.add_argument("--lo", type=float, default=0.2, help="half-full window: lowest utility")
    ap.add_argument("--hi", type=float, default=0.5, help="half-full window: highest utility")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from packbench.datasets.store import load_dataset

    ds = load_dataset(args.dataset)
    print(f"dataset {ds.name} ({len(ds.objects)} objects, {ds.n_poses} poses), {args.episodes} episodes per mode, "
          f"decisions timed at utility in [{args.lo}, {args.hi}], one process")
    print(f"{'mode':10s} {'n':>5s} {'cand med ms':>11s} {'cand p90':>9s} {'settle med ms':>13s} {'settle p90':>10s} "
          f"{'#cands':>7s} {'steps/s':>8s}")
    for mode in args.modes.split(","):
        r = run_mode(ds, mode, args.episodes, args.lo, args.hi, args.seed)
        print(f"{r['mode']:10s} {r['n']:5d} {r['cand_med']:11.2f} {r['cand_p90']:9.2f} {r['settle_med']:13.2f} "
              f"{r['settle_p90']:10.2f} {r['cands_mean']:7.1f} {r['steps_per_s']:8.1f}")


if __name__ == "__main__":
    main()
