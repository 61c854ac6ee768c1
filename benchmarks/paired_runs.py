"""Paired differences of two eval run folders played on the same sequences, per method.

    python benchmarks/paired_runs.py RUN_B RUN_A [--column utility]

For every method present in both folders, the sequences both finished are paired by
``sequence_id`` and the table prints the mean of ``B - A`` (percentage points for utilities and
gaps), its 95% half-width (normal, 1.96 standard errors), and how many sequences went up, stayed
and went down. Use it where two runs differ in something eval's own table cannot pair: two
builds of one dataset (e.g. the ``cut`` levels with ``cut.arrival: stable`` and ``cut``, whose
instances keep the pieces' order and yaws), or two physics settings.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd


def _episodes(folder: Path) -> pd.DataFrame:
    """The finished episodes of a run folder (a running one too: a torn last line is skipped)."""
    from packbench.bench.runner import load_episode_records

    path = folder / "episodes.jsonl"
    if not path.is_file():
        raise SystemExit(f"{path}: missing; pass an eval run folder")
    return pd.DataFrame([r for r in load_episode_records(path) if "error" not in r])


#: columns that are fractions, printed in percent (points for their differences)
_PERCENT = ("utility", "product_utility", "opt_gap", "u_star")


def paired_table(b: pd.DataFrame, a: pd.DataFrame, column: str) -> pd.DataFrame:
    """One row per method in both frames: n, mean A, mean B, mean(B - A) and its 95% half-width."""
    from packbench.bench.metrics import paired_summary

    k = 100.0 if column in _PERCENT else 1.0
    rows = []
    for method in sorted(set(a["method"]) & set(b["method"])):
        x = a[a["method"] == method].drop_duplicates("sequence_id", keep="last").set_index("sequence_id")[column]
        y = b[b["method"] == method].drop_duplicates("sequence_id", keep="last").set_index("sequence_id")[column]
        both = x.index.intersection(y.index)
        p = paired_summary(k * y, k * x)
        if p["n"] == 0:
            continue
        rows.append({"method": method, "n": p["n"], "A": k * float(x[both].mean()), "B": k * float(y[both].mean()),
                     "B - A": p["diff"], "95%": p["ci95"],
                     "up / same / down": f"{p['better']} / {p['equal']} / {p['worse']}"})
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_b", type=Path)
    ap.add_argument("run_a", type=Path)
    ap.add_argument("--column", default="utility", help="episode column to pair (utility, opt_gap, n_packed)")
    args = ap.parse_args()
    a, b = _episodes(args.run_a), _episodes(args.run_b)
    if args.column not in a or args.column not in b:
        raise SystemExit(f"column {args.column!r} is not in both runs' episodes")
    table = paired_table(b, a, args.column)
    if table.empty:
        raise SystemExit("no method has sequences in both runs")
    unit = " (%, differences in points)" if args.column in _PERCENT else ""
    print(f"B = {args.run_b}\nA = {args.run_a}\ncolumn: {args.column}{unit}\n")
    cols = list(table.columns)
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for _, r in table.iterrows():
        print("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v) for v in r) + " |")


if __name__ == "__main__":
    main()
