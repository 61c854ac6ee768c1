"""The container heightmap's two readings side by side: centre rays and the cover.

    python benchmarks/heightmap_read.py --dataset abc -n 4 --method blbf-candidates

Plays the first ``-n`` test sequences (seed 0) of a prepared dataset with one method in full
physics, once with ``env.sim.heightmap=rays`` and once with ``cover`` (every other setting as the
dataset's recipe gives it), one after the other in this process, and prints per reading: mean
utility, unstable ends, CPU seconds per episode, and for the cover how many objects were
rasterised per placement and what share of the CPU time that took. The outcome tables in
``benchmarks/results/kitchen-abc.md`` come from ``packbench eval`` run folders paired with
``benchmarks/paired_runs.py``; this script measures the cost.
"""

from __future__ import annotations

import argparse
import time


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

    hm.surface_top = timed
    core = PackingCore(dataset, env_config_for(dataset, {"sim": {"mode": "full", "heightmap": read}}))
    try:
        method = make_method(method_id, core.dataset, core.cfg)
        gen, _ = make_generator(dataset)
        t0 = time.process_time()
        res = [run_episode(core, method, method_id, s, episode_seed(0, s.sequence_id))
               for s in generate_sequences(gen, n, 0, "test")]
        cpu = time.process_time() - t0
    finally:
        hm.surface_top = original
        core.close()
    placed = sum(r.n_packed for r in res) or 1
    return {"read": read, "utility": 100.0 * sum(r.utility for r in res) / n,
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
    print("| reading | utility | unstable | CPU s / episode | objects rasterised / placement | raster share of CPU |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['read']} | {r['utility']:.2f}% | {r['unstable']} | {r['cpu_per_episode']:.2f} | "
              f"{r['rasters_per_placement']:.1f} | {100 * r['raster_share']:.0f}% |")


if __name__ == "__main__":
    main()
