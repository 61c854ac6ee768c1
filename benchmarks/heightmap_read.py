"""The container heightmap's two readings side by side: centre rays and the cover.

    python benchmarks/heightmap_read.py --dataset abc -n 4 --method blbf-candidates

Plays the first ``-n`` test sequences (seed 0) of a prepared dataset with one method in full
physics, once with ``env.sim.heightmap=rays`` and once with ``cover`` (every other setting as the
dataset's recipe gives it), one after the other in this process, and prints per reading: mean
utility, unstable ends, CPU seconds per episode, and for the cover how many objects were
rasterised per placement and what share of the CPU time that took.

It also prints what each reading misses: after every scan, the highest collision surface over
each cell (the objects' hull triangles at their current poses, rasterised exactly over the cell
shrunk by 2.5 mm on every side: the cover's 2 mm edge plus the 0.5 mm an object may move before
the cover re-rasterises it) minus the height the reading gives, as the largest such miss over all
scans and the mean number of cells per scan missed by more than 1 mm. The centre rays miss walls
thinner than a cell that stand between centres, and on a curved surface read a cell's centre,
below its highest point; the cover can lag by at most 1.5 mm (its 1 mm
rise threshold plus that 0.5 mm), which this column checks.
That measurement's CPU time is left out of the timings.
The outcome tables in
``benchmarks/results/kitchen-abc.md`` come from ``packbench eval`` run folders paired with
``benchmarks/paired_runs.py``; this script measures the cost.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def surface_miss(sim, read: np.ndarray, dh: float, surface_top) -> np.ndarray:
    """(nx, ny) metres by which the heightmap ``read`` lies below the highest collision surface.

    The surface over a cell is rasterised exactly from every object's hull triangles at its
    current pose over the cell shrunk by the cover's edge plus its re-rasterising distance
    (:data:`packbench.env.sim._COVER_EDGE_M` + ``_COVER_MOVE_M``); cells no object reaches into
    count 0. ``surface_top`` is
    :func:`packbench.env.heightmap.surface_top` (passed in, so its timing wrapper is bypassed).
    """
    from packbench.env.sim import _COVER_EDGE_M, _COVER_MOVE_M

    true = np.zeros(read.shape, np.float32)
    for b, (_, pts) in sim._poses().items():
        i0, j0, top = surface_top(pts[sim._bodies[b].shape.faces], dh, read.shape, _COVER_EDGE_M + _COVER_MOVE_M)
        if top.size:
            block = true[i0:i0 + top.shape[0], j0:j0 + top.shape[1]]
            np.maximum(block, top, out=block)
    return np.maximum(true - read, 0.0)


def play(dataset, method_id: str, n: int, read: str) -> dict:
    """Play ``method_id`` on ``n`` test sequences with one heightmap reading; totals and timings."""
    import packbench.env.heightmap as hm
    from packbench.bench.runner import episode_seed, make_method, run_episode
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.core import PackingCore
    from packbench.env.factory import env_config_for, make_generator

    raster = {"n": 0, "cpu": 0.0}
    original = hm.surface_top

    def timed(*args, **kw):
        t = time.process_time()
        try:
            return original(*args, **kw)
        finally:
            raster["n"] += 1
            raster["cpu"] += time.process_time() - t

    core = PackingCore(dataset, env_config_for(dataset, {"sim": {"mode": "full", "heightmap": read}}))
    sim, dh = core.sim, core.cfg.dh
    miss = {"max": 0.0, "cells": 0, "scans": 0, "cpu": 0.0, "depth": 0}

    def measured(scan):
        def wrapper(*args, **kw):
            miss["depth"] += 1
            try:
                out = scan(*args, **kw)
            finally:
                miss["depth"] -= 1
            if miss["depth"]:  # a rescan that fell back to a full scan: measured once, by the rescan
                return out
            hmap = out[0] if isinstance(out, tuple) else out
            t = time.process_time()
            d = surface_miss(sim, hmap, dh, original)
            miss["max"] = max(miss["max"], float(d.max()))
            miss["cells"] += int((d > 1e-3).sum())
            miss["scans"] += 1
            miss["cpu"] += time.process_time() - t
            return out
        return wrapper

    sim.heightmap, sim.rescan = measured(sim.heightmap), measured(sim.rescan)
    hm.surface_top = timed
    try:
        method = make_method(method_id, core.dataset, core.cfg)
        gen, _ = make_generator(dataset)
        t0 = time.process_time()
        res = [run_episode(core, method, method_id, s, episode_seed(0, s.sequence_id))
               for s in generate_sequences(gen, n, 0, "test")]
        cpu = time.process_time() - t0 - miss["cpu"]
    finally:
        hm.surface_top = original
        core.close()
    placed = sum(r.n_packed for r in res) or 1
    return {"miss_max_mm": 1e3 * miss["max"], "miss_cells": miss["cells"] / max(miss["scans"], 1),
            "read": read, "utility": 100.0 * sum(r.utility for r in res) / n,
            "unstable": sum(r.termination == "unstable" for r in res), "cpu_per_episode": cpu / n,
            "rasters_per_placement": raster["n"] / placed, "raster_share": raster["cpu"] / cpu if cpu else 0.0}


def main(argv=None) -> None:
    from packbench.datasets.store import load_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="abc", help="prepared dataset name or folder")
    ap.add_argument("-n", type=int, default=4, help="test sequences")
    ap.add_argument("--method", default="blbf-candidates", help="method id")
    args = ap.parse_args(argv)
    if args.n < 1:
        ap.error(f"-n must be >= 1, got {args.n}")
    ds = load_dataset(args.dataset)
    rows = [play(ds, args.method, args.n, read) for read in ("rays", "cover")]
    print(f"\n{args.method} on {ds.name}, {args.n} test sequences, full physics\n")
    print("| reading | utility | unstable | CPU s / episode | objects rasterised / placement | raster share of CPU "
          "| largest miss | cells missed > 1 mm / scan |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['read']} | {r['utility']:.2f}% | {r['unstable']} | {r['cpu_per_episode']:.2f} | "
              f"{r['rasters_per_placement']:.1f} | {100 * r['raster_share']:.0f}% | {r['miss_max_mm']:.1f} mm "
              f"| {r['miss_cells']:.1f} |")


if __name__ == "__main__":
    main()
