"""One table from eval run folders that cover disjoint ranges of one test stream, each on its own build.

    python benchmarks/pooled_runs.py RUN [RUN ...] [--against METHOD]

A dataset prepared on another machine can differ in the last digits of its geometry (another
content hash), and a run folder refuses episodes of another build. A long table played over
several machines is therefore kept as one folder per build, each over its own sequence ids
of the same test stream (``packbench sequences NAME -n N --seed S`` sliced into files, played
with ``eval --sequences``). This script checks that the folders share the environment, seed
and methods and that the sequences each folder finished for every method are disjoint, then
prints the summary table over the union of those sequences, and every method minus
``--against`` (default: the best), paired by sequence: each pair is played on one build, so
the pairing holds. The builds and sequence ranges each folder covers are printed with it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd


def _folder(path: Path) -> tuple[pd.DataFrame, dict]:
    """A folder's finished episodes as the per-episode frame, and its ``setup.json`` record."""
    from packbench.bench.metrics import episodes_to_frame
    from packbench.bench.runner import load_episode_records
    from packbench.types import EpisodeResult

    records, setup = path / "episodes.jsonl", path / "setup.json"
    if not records.is_file() or not setup.is_file():
        raise SystemExit(f"{path}: not an eval run folder (episodes.jsonl and setup.json needed)")
    results = [EpisodeResult.from_json(r) for r in load_episode_records(records) if "error" not in r]
    if not results:
        raise SystemExit(f"{records}: no finished episode")
    return episodes_to_frame(results), json.loads(setup.read_text())["setup"]


def _check_compatible(setups: dict[Path, dict]) -> None:
    """Refuse folders that differ in anything but their build and test-set slice."""
    ref_path, ref = next(iter(setups.items()))
    for key in ("env_config_hash", "seed", "buffer", "order"):
        for path, s in setups.items():
            if s.get(key) != ref.get(key):
                raise SystemExit(f"{path}: {key} {s.get(key)!r} differs from {ref_path}'s {ref.get(key)!r}; "
                                 f"only the build and the sequence range may differ")


def pool(paths: list[Path]) -> tuple[pd.DataFrame, list[dict]]:
    """The union of the folders' episodes and one line per folder (build, sequence range, episodes)."""
    frames, setups, lines = [], {}, []
    seen: dict[int, Path] = {}
    from packbench.bench.metrics import complete_sequences

    for path in paths:
        df, setup = _folder(path)
        df = complete_sequences(df)[0]  # a sequence one method has not finished here is not this folder's
        setups[path] = setup
        ids = set(df["sequence_id"].astype(int))
        clash = sorted(i for i in ids if i in seen)
        if clash:
            raise SystemExit(f"{path}: sequence {clash[0]} is also in {seen[clash[0]]}; the folders must cover "
                             f"disjoint sequences")
        seen.update(dict.fromkeys(ids, path))
        frames.append(df)
        lines.append({"folder": str(path), "build": setup["dataset_content_hash"], "sequences": len(ids),
                      "ids": f"{min(ids)}-{max(ids)}", "episodes": len(df)})
    _check_compatible(setups)
    methods = [set(f["method"]) for f in frames]
    if any(m != methods[0] for m in methods):
        raise SystemExit(f"the folders hold different methods: {[sorted(m) for m in methods]}")
    return pd.concat(frames, ignore_index=True), lines


def main() -> None:
    from packbench.bench.metrics import complete_sequences, paired_against, summarize
    from packbench.bench.report import format_table

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--against", default=None, help="reference method of the paired table (default: the best)")
    args = ap.parse_args()
    df, lines = pool(args.runs)
    complete, missing = complete_sequences(df)
    summary = summarize(complete, failed={m: 0 for m in missing})
    for ln in lines:
        print(f"{ln['folder']}: build {ln['build']}, sequences {ln['ids']} ({ln['sequences']}), "
              f"{ln['episodes']} episodes")
    print(f"\n{complete['sequence_id'].nunique()} sequences every method finished\n")
    print(format_table(summary))
    ref = args.against or str(summary["method"].iloc[0])
    paired = paired_against(complete, ref)
    print(f"\nminus {ref}, paired by sequence (points, 95%):")
    for _, r in paired.iterrows():
        print(f"  {r['method']}: {100 * r['diff']:+.2f} ± {100 * r['ci95']:.2f} over {r['n']} "
              f"({r['better']} better / {r['equal']} equal / {r['worse']} worse)")


if __name__ == "__main__":
    main()
