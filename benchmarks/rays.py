"""Exact rays against PyBullet's rays: the heightmap each reads, and what each costs, side by side.

Plays test sequences under full physics with ``env.sim.rays = "exact"``. At every heightmap
update the same cells are also cast by PyBullet's ``rayTestBatch`` (``rays = "bullet"``) in the
same world, and the whole map is read both ways, so the two are compared on identical scenes:

* per update, the CPU time of casting the due cells each way (the exact rays reuse each
  object's hits while its pose is unchanged, as in an episode);
* over every cell of every full map, how the two heights differ: the share within 20 µm, and
  the cells where Bullet reads more than 1 mm higher (its GJK cast reports a hit when a ray
  passes within 0.1 mm of a steep face) or lower (a ray grazing an edge, where the exact
  planes' sharp edge and Bullet's rounded margin part).

Usage::

    python benchmarks/rays.py --dataset general --method hm -n 10
    python benchmarks/rays.py --dataset blockout --method hm -n 20
    python benchmarks/rays.py --dataset general --method hm -n 10 --radius 1e-4   # rays of 0.1 mm radius
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="general")
    ap.add_argument("--method", default="hm")
    ap.add_argument("-n", type=int, default=10, help="test sequences")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--radius", type=float, default=0.0, help="env.sim.ray_radius_m of the exact rays, metres")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from packbench.bench.runner import make_method
    from packbench.datasets.sequences import generate_sequences
    from packbench.datasets.store import load_dataset
    from packbench.env.core import PackingCore
    from packbench.env.episode import episode_seed, run_episode
    from packbench.env.factory import env_config_for, make_generator

    ds = load_dataset(args.dataset)
    gen, _ = make_generator(ds)
    seqs = generate_sequences(gen, args.n, args.seed, "test")
    cfg = env_config_for(ds, {"sim": {"mode": "full", "rays": "exact", "ray_radius_m": args.radius}})
    core = PackingCore(ds, cfg)
    method = make_method(args.method, ds, cfg)
    sim = core.sim
    exact_cfg, bullet_cfg = sim.cfg, dataclasses.replace(sim.cfg, rays="bullet", ray_radius_m=0.0)
    cast = sim._cast
    times = {"exact": [], "bullet": []}
    diffs, cells = [], []

    def both(mask, out, dh, now=None):
        """The due cells cast both ways (timed); the exact answer goes on."""
        base = out.copy()
        sim.cfg = bullet_cfg
        t = time.process_time()
        cast(mask, base, dh, now)
        times["bullet"].append(time.process_time() - t)
        sim.cfg = exact_cfg
        t = time.process_time()
        res = cast(mask, out, dh, now)
        times["exact"].append(time.process_time() - t)
        whole = np.ones_like(mask)
        sim.cfg = bullet_cfg
        bullet = cast(whole, np.zeros(mask.shape, np.float32), dh).astype(np.float64)
        sim.cfg = exact_cfg
        exact = cast(whole, np.zeros(mask.shape, np.float32), dh).astype(np.float64)
        diffs.append((exact - bullet).ravel())
        cells.append(int(mask.sum()))
        return res

    sim._cast = both
    for i in range(args.n):
        run_episode(core, method, args.method, seqs[i], episode_seed(args.seed, i))
    core.close()
    d = np.concatenate(diffs)
    tb, te = np.array(times["bullet"]), np.array(times["exact"])
    print(f"{args.dataset}, {args.method}, {args.n} test sequences (seed {args.seed}), full physics with exact rays "
          f"(radius {args.radius:g} m); "
          f"{len(tb)} heightmap updates, {np.mean(cells):.0f} due cells per update; CPU time of one process")
    print(f"{'rays':7s} {'ms/update med':>13s} {'mean':>7s} {'µs/due cell':>11s}")
    for name, t in (("bullet", tb), ("exact", te)):
        print(f"{name:7s} {1e3 * np.median(t):13.2f} {1e3 * t.mean():7.2f} {1e6 * t.sum() / max(1, sum(cells)):11.2f}")
    print(f"exact / bullet: median {np.median(te) / np.median(tb):.2f}x, total {te.sum() / tb.sum():.2f}x")
    lower, higher = d < -1e-3, d > 1e-3
    print(f"cells compared {d.size}: |exact - bullet| <= 20 µm {np.mean(np.abs(d) <= 2e-5):.2%}; "
          f"bullet > 1 mm higher {lower.mean():.2%} (max {-d.min() * 1e3:.1f} mm); "
          f"bullet > 1 mm lower {higher.mean():.2%} (max {d.max() * 1e3:.1f} mm)")


if __name__ == "__main__":
    main()
