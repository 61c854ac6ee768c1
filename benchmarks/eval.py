"""Benchmark-runner throughput: placements per second with N workers (issue target: 2000
BlockOut sequences with one heuristic in under 20 minutes on the 2-core machine).

Usage::

    python benchmarks/eval.py --dataset blockout --method blbf -n 100 --workers 2

Runs ``packbench eval`` in a fresh run folder and prints episodes/s, placements/s and the
projected wall time of 2000 sequences.
"""

from __future__ import annotations

import argparse
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="blockout")
    ap.add_argument("--method", default="blbf")
    ap.add_argument("-n", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sim-mode", default="full")
    args = ap.parse_args()
    from packbench.bench.runner import EvalConfig, evaluate

    cfg = EvalConfig(dataset=args.dataset, methods=(args.method,), n=args.n, workers=args.workers,
                     env={"sim": {"mode": args.sim_mode}})
    t0 = time.perf_counter()
    df, summary = evaluate(cfg, tempfile.mkdtemp(prefix="pb-eval-bench-"), progress=False)
    wall = time.perf_counter() - t0
    placements = int(df["n_packed"].sum())
    print(f"{'dataset':10s} {'method':10s} {'workers':>7s} {'episodes':>8s} {'wall s':>7s} {'ep/s':>6s} "
          f"{'place/s':>8s} {'2000 seq (min)':>14s} {'utility':>8s}")
    print(f"{args.dataset:10s} {args.method:10s} {args.workers:7d} {len(df):8d} {wall:7.1f} {len(df) / wall:6.2f} "
          f"{placements / wall:8.1f} {2000 / (len(df) / wall) / 60:14.1f} {df['utility'].mean():8.4f}")


if __name__ == "__main__":
    main()
