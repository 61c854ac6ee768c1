"""Environment speed on a real prepared dataset (issue: candidates ≤ 3 ms, full settle ≤ 50 ms,
partial settle ≤ 15 ms median on one core, on half-full bins).

Plays BLBF (on the candidates) episodes in each simulation mode and times every
decision made while the bin is "half full" (the middle half of each episode's placements):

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
    # Object maps of every (object, pose) in the timed sequences are loaded or computed first:
    # the target is for cached lookups (the maps persist on disk, see PackingCore.object_maps).
    # "map warm s" in the table is that time (mostly the collision shapes: ~10 ms per object).
    t0 = time.perf_counter()
    for seq in seqs:
        for it in seq.items:
            core.object_maps(it)
            obj = ds.object(it.object)  # and PyBullet's collision shape, built once per object
            core.sim.preload(it.object, ds.path(obj.parts_file), obj.volume)
    warm_s = time.perf_counter() - t0
    cand_t, settle_t, counts = [], [], []
    decisions, wall = 0, 0.0
    for k, seq in enumerate(seqs):
        core.reset(seq, seed=k)
        method.reset(k)
        t_ep = time.perf_counter()
        n_ep = 0
        ep = []
        while not core.state.done:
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
            ep.append((t1 - t0, t3 - t2, int(obs.candidates.n_valid)))
        if k > 0:  # episode 0 warms PyBullet's collision-shape cache
            # "half full": the middle half of the episode's placements (from 1/4 to 3/4)
            for c, st, n in ep[int(lo * len(ep)):int(np.ceil(hi * len(ep)))]:
                cand_t.append(c)
                settle_t.append(st)
                counts.append(n)
            decisions += n_ep
            wall += time.perf_counter() - t_ep
    core.close()
    ms = lambda a, q: 1e3 * float(np.percentile(a, q)) if a else float("nan")  # noqa: E731
    return {"mode": mode, "n": len(cand_t), "cand_med": ms(cand_t, 50), "cand_p90": ms(cand_t, 90),
            "settle_med": ms(settle_t, 50), "settle_p90": ms(settle_t, 90),
            "cands_mean": float(np.mean(counts)) if counts else float("nan"),
            "steps_per_s": decisions / wall if wall else float("nan"), "warm_s": warm_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="general")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--modes", default="full,partial,kinematic")
    ap.add_argument("--lo", type=float, default=0.25, help="half-full window: from this fraction of an episode")
    ap.add_argument("--hi", type=float, default=0.75, help="half-full window: to this fraction")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from packbench.datasets.store import load_dataset

    ds = load_dataset(args.dataset)
    print(f"dataset {ds.name} ({len(ds.objects)} objects, {ds.n_poses} poses), {args.episodes} episodes per mode, "
          f"decisions timed from {args.lo:.0%} to {args.hi:.0%} of each episode, one process")
    print(f"{'mode':10s} {'n':>5s} {'cand med ms':>11s} {'cand p90':>9s} {'settle med ms':>13s} {'settle p90':>10s} "
          f"{'#cands':>7s} {'steps/s':>8s} {'map warm s':>10s}")
    for mode in args.modes.split(","):
        r = run_mode(ds, mode, args.episodes, args.lo, args.hi, args.seed)
        print(f"{r['mode']:10s} {r['n']:5d} {r['cand_med']:11.2f} {r['cand_p90']:9.2f} {r['settle_med']:13.2f} "
              f"{r['settle_p90']:10.2f} {r['cands_mean']:7.1f} {r['steps_per_s']:8.1f} {r['warm_s']:10.1f}")


if __name__ == "__main__":
    main()
