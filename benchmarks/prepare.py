"""Per-stage times of ``packbench prepare`` (cold and cached re-run).

Usage::

    python benchmarks/prepare.py blockout [--workers 1] [--limit N]

Builds the recipe into a fresh temporary data root (cold: no stage cache), then re-runs it
into the same folder (cached: every object reused), and prints a table of the summed per-stage
seconds and the wall time of both runs.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recipe", nargs="?", default="blockout")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--home", default=None, help="data root to use (default: a fresh temporary folder)")
    args = ap.parse_args()
    home = Path(args.home or tempfile.mkdtemp(prefix="pb-prepare-bench-"))
    os.environ["PACKBENCH_HOME"] = str(home)
    from packbench.build.catalog import get_recipe
    from packbench.build.prepare import prepare_dataset

    recipe = get_recipe(args.recipe)
    cfg = recipe.prepare_config()
    out = home / "datasets" / recipe.id
    rows = []
    for label in ("cold", "cached"):
        t0 = time.perf_counter()
        shapes, sources = recipe.shapes([], args.limit, cfg.seed)
        t_src = time.perf_counter() - t0
        rep = prepare_dataset(shapes, out, cfg, name=recipe.name, sources=sources, env_hints=recipe.env_hints,
                              workers=args.workers, progress=False, log=lambda m: None)
        rows.append((label, time.perf_counter() - t0, t_src, rep))
    stages = sorted({k for _, _, _, r in rows for k in r.stage_seconds})
    print(f"recipe {recipe.id}, workers {args.workers}, data root {home}")
    print(f"{'run':7s} {'wall s':>8s} {'sources s':>9s} {'shapes':>6s} {'reused':>6s} {'rejected':>8s} {'raw':>5s} "
          f"{'verified':>8s} {'kept':>5s}")
    for label, wall, t_src, r in rows:
        print(f"{label:7s} {wall:8.1f} {t_src:9.1f} {r.n_shapes:6d} {r.n_reused:6d} {len(r.rejected):8d} "
              f"{r.n_raw_poses:5d} {r.n_verified_poses:8d} {r.n_poses:5d}")
    cold = rows[0][3]
    print("\nper-stage seconds of the cold run (summed over objects, in worker processes):")
    for k in stages:
        print(f"  {k:12s} {cold.stage_seconds.get(k, 0.0):8.1f}")


if __name__ == "__main__":
    main()
