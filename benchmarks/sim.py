"""Settle-time benchmark of :class:`packbench.env.sim.PackingSim` (issue 4, "Speed").

Drops boxes one by one into the default 0.32 x 0.32 x 0.30 m bin and times each ``settle()``
(wall clock, one core). Placements are chosen like a greedy policy would: on a 2 cm grid of
front-left-bottom corners and both axis-aligned yaws, compute the landing height from the
ray-cast container heightmap (1 cm cells), keep the 6 lowest feasible spots and pick one at random,
then release it ``release_clearance_m`` above the landing height. Rows report placements made
while the bin is "half full" (25-60 % of its volume packed, ~15 mixed boxes) and over all
placements. Item sets: 6 cm cubes (BlockOut's cell) and mixed boxes of 4-15 cm sides.

Usage::

    python benchmarks/sim.py                      # the table recorded in benchmarks/RESULTS.md
    python benchmarks/sim.py --placements 20 --set check_every=4 --set time_step_s=0.005
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from dataclasses import replace

import numpy as np

from packbench.config import SimConfig, from_dict, to_dict
from packbench.types import Container

HALF_FULL = (0.25, 0.60)


def box_parts(size: tuple[float, float, float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """One convex part: an axis-aligned box centred at the origin, (8, 3) vertices in metres."""
    from scipy.spatial import ConvexHull

    v = np.array(list(itertools.product(*[(-h / 2, h / 2) for h in size])), dtype=np.float64)
    return [(v, ConvexHull(v).simplices)]


def item_catalog(kind: str, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    """Box sizes (metres) of one item set; a handful of shapes so collision shapes get reused."""
    if kind == "cubes":
        return [(0.06, 0.06, 0.06)]
    return [tuple(float(v) for v in np.round(rng.uniform(0.04, 0.15, 3), 3)) for _ in range(10)]


def choose_placement(hmap, size, container, dh, rng, keep=6):
    """Pick (x, y, z, yaw, (fx, fy, fz)) near the lowest landing heights, or None if none fits."""
    options = []
    for yaw in (0.0, math.pi / 2):
        fx, fy = (size[0], size[1]) if yaw == 0.0 else (size[1], size[0])
        nx, ny = int(math.ceil(fx / dh - 1e-9)), int(math.ceil(fy / dh - 1e-9))
        for i in range(0, hmap.shape[0] - nx + 1, 2):
            for j in range(0, hmap.shape[1] - ny + 1, 2):
                lz = float(hmap[i:i + nx, j:j + ny].max())
                if lz + size[2] <= container.sz:
                    options.append((lz, i * dh, j * dh, yaw, (fx, fy, size[2])))
    if not options:
        return None
    options.sort(key=lambda o: o[0])
    return options[int(rng.integers(min(keep, len(options))))]


def run_episode(sim, catalog, rng, dh=0.01):
    """Fill the bin; return one record per placement (timings in seconds)."""
    from packbench.env.sim import PackingSim  # noqa: F401  (documented dependency)

    sim.reset()
    records, packed = [], 0.0
    hmap = sim.heightmap(dh)
    while True:
        k = int(rng.integers(len(catalog)))
        size = catalog[k]
        choice = choose_placement(hmap, size, sim.container, dh, rng)
        if choice is None:
            break
        lz, x, y, yaw, (fx, fy, fz) = choice
        T = np.eye(4)
        c, s = math.cos(yaw), math.sin(yaw)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = [x + fx / 2, y + fy / 2, lz + fz / 2]
        vol = size[0] * size[1] * size[2]
        n_before = len(sim.bodies)
        body = sim.add_object(box_parts(size), vol, T, f"box{k}")
        t0 = time.perf_counter()
        res = sim.settle(body)
        dt = time.perf_counter() - t0
        t1 = time.perf_counter()
        if sim.cfg.mode == "partial":
            hmap = sim.heightmap(dh, sim.cell_rect(body, dh), hmap)
        else:
            hmap = sim.heightmap(dh)
        t_map = time.perf_counter() - t1
        fill = packed / sim.container.volume
        records.append(dict(t=dt, steps=res.steps, settled=res.settled, unstable=res.unstable,
                            n=n_before, fill=fill, t_map=t_map))
        packed += vol
        if res.unstable or sim.out_of_bounds():
            break
    return records


def summarise(records, label):
    """One table row: median/p90 settle ms, steps, settled and unstable fractions."""
    if not records:
        return f"| {label} | 0 | - | - | - | - | - | - |"
    t = np.array([r["t"] for r in records]) * 1e3
    steps = np.array([r["steps"] for r in records])
    settled = np.mean([r["settled"] for r in records]) * 100
    unstable = np.mean([r["unstable"] for r in records]) * 100
    n = np.mean([r["n"] for r in records])
    tm = np.median([r["t_map"] for r in records]) * 1e3
    return (f"| {label} | {len(records)} | {n:.1f} | {np.median(t):.1f} | {np.percentile(t, 90):.1f} | "
            f"{np.median(steps):.0f} | {settled:.0f}% / {unstable:.0f}% | {tm:.2f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--placements", type=int, default=40, help="half-full placements per row")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", default="full,partial,kinematic")
    ap.add_argument("--items", default="cubes,mixed")
    ap.add_argument("--set", action="append", default=[], help="SimConfig override key=value")
    args = ap.parse_args(argv)
    from packbench.env.sim import PackingSim

    overrides = dict(kv.split("=", 1) for kv in args.set)
    base = to_dict(SimConfig())
    for k, v in overrides.items():
        base[k] = type(base[k])(v) if not isinstance(base[k], bool) else v.lower() in ("1", "true")
    cfg0 = from_dict(SimConfig, base)
    print(f"SimConfig: {to_dict(cfg0)}")
    print("| items / mode | placements | bodies in bin | median ms | p90 ms | median steps | settled / unstable | heightmap ms |")
    print("|---|---|---|---|---|---|---|---|")
    for items in args.items.split(","):
        for mode in args.modes.split(","):
            rng = np.random.default_rng(args.seed)
            catalog = item_catalog(items, np.random.default_rng(args.seed + 1))
            half, everything = [], []
            with PackingSim(Container(), replace(cfg0, mode=mode)) as sim:
                while len(half) < args.placements and len(everything) < 20 * args.placements:
                    recs = run_episode(sim, catalog, rng)
                    everything += recs
                    half += [r for r in recs if HALF_FULL[0] <= r["fill"] <= HALF_FULL[1]]
            print(summarise(half[: args.placements], f"{items} / {mode} (half full)"))
            print(summarise(everything, f"{items} / {mode} (all)"))
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
