"""Settle-time benchmark of :class:`packbench.env.sim.PackingSim` (issue 4, "Speed").

Drops objects one by one into the default 0.32 x 0.32 x 0.30 m bin and times each ``settle()``
(wall clock and CPU time of this process; PyBullet runs on one core). Placements are chosen like
a greedy policy would: on a 2 cm grid of front-left-bottom corners and both axis-aligned yaws,
the landing height is the maximum of the ray-cast container heightmap (1 cm cells) over the
rotated AABB footprint; one of the 6 lowest feasible spots is picked at random and the object is
released ``release_clearance_m`` above it. Rows report placements made while the bin is "half
full" (25-60 % of its volume packed: ~15 mixed boxes), with 12-18 objects already in the bin,
and over all placements of the episodes.

Item sets: ``cubes`` (6 cm, BlockOut's cell), ``mixed`` (10 boxes with 4-15 cm sides),
``blockout`` (docs/method/datasets.md's 8 flat polycubes, one convex part per cube: compound shapes) and
``rocks`` (10 irregular convex polytopes on a flat base: they slide and tip). Wall-clock times
on a shared machine are noisy; the CPU column is the better estimate of an idle core.

Usage::

    python benchmarks/sim.py                                   # every item set and mode
    python benchmarks/sim.py --items cubes,mixed --placements 40
    python benchmarks/sim.py --modes full --set solver_iterations=30   # any SimConfig field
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

HALF_FULL = (0.25, 0.60)  # fraction of the bin volume already packed
FIFTEEN = (12, 18)  # objects already in the bin: the "half-full bin (~15 objects)"


def box_parts(size, centre=(0.0, 0.0, 0.0)) -> list[tuple[np.ndarray, np.ndarray]]:
    """One convex part: an axis-aligned box of ``size`` (metres) around ``centre``."""
    from scipy.spatial import ConvexHull

    v = np.array(list(itertools.product(*[(-h / 2, h / 2) for h in size])), dtype=np.float64) + centre
    return [(v, ConvexHull(v).simplices)]


POLYCUBES = {  # docs/method/datasets.md BlockOut cells (x, y) of 6 cm cubes, one convex part per cube
    "mono": [(0, 0)], "domino": [(0, 0), (1, 0)], "i3": [(0, 0), (1, 0), (2, 0)],
    "square": [(0, 0), (1, 0), (0, 1), (1, 1)], "v3": [(0, 0), (1, 0), (0, 1)],
    "l4": [(0, 0), (1, 0), (2, 0), (0, 1)], "t4": [(0, 0), (1, 0), (2, 0), (1, 1)],
    "z4": [(0, 0), (1, 0), (1, 1), (2, 1)],
}


def _item(name, parts):
    """Shift parts so the centre of mass (uniform density) is at the origin; add volume, AABB."""
    from packbench.env.sim import mass_properties

    vol, com, _ = mass_properties(parts)
    parts = [(v - com, f) for v, f in parts]
    pts = np.concatenate([v for v, _ in parts])
    return dict(name=name, parts=parts, volume=vol, lo=pts.min(0), hi=pts.max(0))


def item_catalog(kind: str, rng: np.random.Generator) -> list[dict]:
    """Objects of one item set (a handful of shapes, so collision shapes get reused)."""
    if kind == "cubes":
        return [_item("cube", box_parts((0.06, 0.06, 0.06)))]
    if kind == "mixed":
        sizes = [tuple(float(v) for v in np.round(rng.uniform(0.04, 0.15, 3), 3)) for _ in range(10)]
        return [_item(f"box{k}", box_parts(sz)) for k, sz in enumerate(sizes)]
    if kind == "blockout":
        c = 0.06
        return [_item(n, [box_parts((c, c, c), ((i + 0.5) * c, (j + 0.5) * c, c / 2))[0] for i, j in cells])
                for n, cells in POLYCUBES.items()]
    if kind == "rocks":  # irregular convex polytopes on a flat base (a stable resting face)
        from scipy.spatial import ConvexHull

        out = []
        for k in range(10):
            size = rng.uniform(0.05, 0.13, 3)
            half = np.array([size[0] / 2, size[1] / 2, 0.0])
            corners = np.array([[x, y, 0.0] for x in (-1, 1) for y in (-1, 1)]) * half
            base = corners * rng.uniform(0.6, 1.0) + half  # a flat face: the resting pose
            top = rng.uniform(0, 1, (14, 3)) * size + [0, 0, 0.2 * size[2]]
            v = np.concatenate([base, np.minimum(top, size)])
            v = v[ConvexHull(v).vertices]
            out.append(_item(f"rock{k}", [(v, ConvexHull(v).simplices)]))
        return out
    raise ValueError(f"unknown item set {kind!r}; known: cubes, mixed, blockout, rocks")


def choose_placement(hmap, item, container, dh, rng, keep=6):
    """Pick (T (4, 4), footprint) near the lowest landing heights, or None if nothing fits.

    The landing height is the heightmap maximum over the rotated AABB footprint (exact for
    boxes, conservative for other shapes, which then drop a little further).
    """
    options = []
    for yaw in (0.0, math.pi / 2):
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        corners = np.array(list(itertools.product(*zip(item["lo"], item["hi"])))) @ R.T
        lo, hi = corners.min(0), corners.max(0)
        nx, ny = (int(math.ceil(v / dh - 1e-9)) for v in (hi - lo)[:2])
        for i in range(0, hmap.shape[0] - nx + 1, 2):
            for j in range(0, hmap.shape[1] - ny + 1, 2):
                lz = float(hmap[i:i + nx, j:j + ny].max())
                if lz + hi[2] - lo[2] <= container.sz:
                    options.append((lz, i * dh, j * dh, R, lo))
    if not options:
        return None
    options.sort(key=lambda o: o[0])
    lz, x, y, R, lo = options[int(rng.integers(min(keep, len(options))))]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([x, y, lz]) - lo
    return T


def run_episode(sim, catalog, rng, dh=0.01):
    """Fill the bin; return one record per placement (timings in seconds)."""
    sim.reset()
    records, packed = [], 0.0
    hmap = sim.heightmap(dh)
    while True:
        item = catalog[int(rng.integers(len(catalog)))]
        T = choose_placement(hmap, item, sim.container, dh, rng)
        if T is None:
            break
        n_before = len(sim.bodies)
        body = sim.add_object(item["parts"], item["volume"], T, item["name"])
        t0, c0 = time.perf_counter(), time.process_time()
        res = sim.settle(body)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        t1 = time.perf_counter()
        if sim.cfg.mode == "partial":
            hmap = sim.heightmap(dh, sim.cell_rect(body, dh), hmap)
        else:
            hmap = sim.heightmap(dh)
        t_map = time.perf_counter() - t1
        records.append(dict(t=dt, steps=res.steps, settled=res.settled, unstable=res.unstable,
                            n=n_before, fill=packed / sim.container.volume, t_map=t_map, cpu=cpu,
                            pen=sim.max_penetration() if sim.cfg.mode == "full" else math.nan))
        packed += item["volume"]
        if res.unstable or sim.out_of_bounds():
            break
    return records


def summarise(records, label):
    """One table row: median/p90 settle ms, steps, settled and unstable fractions."""
    if not records:
        return f"| {label} | 0 | - | - | - | - | - | - | - | - |"
    t = np.array([r["t"] for r in records]) * 1e3
    steps = np.array([r["steps"] for r in records])
    settled = np.mean([r["settled"] for r in records]) * 100
    unstable = np.mean([r["unstable"] for r in records]) * 100
    n = np.mean([r["n"] for r in records])
    tm = np.median([r["t_map"] for r in records]) * 1e3
    cpu = np.median([r["cpu"] for r in records]) * 1e3
    pen = np.max([r["pen"] for r in records]) * 1e3  # nan outside full mode: frozen bodies have no contacts
    return (f"| {label} | {len(records)} | {n:.1f} | {np.median(t):.1f} | {np.percentile(t, 90):.1f} | "
            f"{cpu:.1f} | {np.median(steps):.0f} | {settled:.0f}% / {unstable:.0f}% | "
            f"{'-' if math.isnan(pen) else f'{pen:.2f}'} | {tm:.2f} |")


def main(argv=None) -> int:
    """Run every requested (item set, mode) and print one markdown table; returns 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--placements", type=int, default=40, help="half-full placements per row")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", default="full,partial,kinematic")
    ap.add_argument("--items", default="cubes,mixed,blockout,rocks")
    ap.add_argument("--set", action="append", default=[], help="SimConfig override key=value")
    args = ap.parse_args(argv)
    from packbench.env.sim import PackingSim

    overrides = dict(kv.split("=", 1) for kv in args.set)
    base = to_dict(SimConfig())
    for k, v in overrides.items():
        base[k] = type(base[k])(v) if not isinstance(base[k], bool) else v.lower() in ("1", "true")
    cfg0 = from_dict(SimConfig, base)
    print(f"SimConfig: {to_dict(cfg0)}")
    print("| items / mode | placements | bodies in bin | median ms | p90 ms | CPU median ms | median steps "
          "| settled / unstable | max penetration mm | heightmap ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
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
            fifteen = [r for r in everything if FIFTEEN[0] <= r["n"] <= FIFTEEN[1]]
            print(summarise(fifteen, f"{items} / {mode} (12-18 in bin)"))
            print(summarise(everything, f"{items} / {mode} (all)"))
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
