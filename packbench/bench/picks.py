"""What a buffer ordering picks: the volume rank of the packed object, over the episode.

The method's analysis of its ordering policy π_s asks which of the K buffered objects a policy
packs first and how that changes while the bin fills. Every episode record keeps, per decision,
how many of the buffered objects that had a valid candidate were larger than the one packed and
how many as large (:attr:`packbench.types.EpisodeResult.picks`). Its volume rank is the
mid-rank ``larger + (equal - 1) / 2`` (0 = the largest; equal volumes share a rank), normalised
to ``rank / (buffered - 1)``: 0 = largest first, 1 = smallest first, 0.5 = what a uniformly
random pick gives on average. "Largest first" counts the picks with no larger object buffered.
Both are tabled and plotted per method, over the whole episode and per tenth of its decisions.
Decisions with a single choosable object carry no ordering information and are left out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import pandas as pd

from packbench._io import atomic_write_text
from packbench.types import EpisodeResult

__all__ = ["PICK_COLUMNS", "picks_frame", "pick_summary", "plot_pick_ranks", "write_pick_report"]

#: one row per decision with at least two choosable objects
PICK_COLUMNS = ("method", "sequence_id", "decision", "n_decisions", "progress", "larger", "rank", "buffered",
                "rank_norm")

#: the parts of an episode the summary reports separately (fractions of its decisions)
PHASES = (("early", 0.0, 1 / 3), ("middle", 1 / 3, 2 / 3), ("late", 2 / 3, 1.0 + 1e-9))


def picks_frame(results: Iterable[EpisodeResult]) -> pd.DataFrame:
    """Flatten the episodes' picks: one row per decision that had a choice (:data:`PICK_COLUMNS`).

    ``progress`` is the decision's place in its episode, ``decision / n_decisions`` in [0, 1);
    ``rank`` the mid-rank and ``rank_norm`` ``rank / (buffered - 1)``.
    """
    rows = []
    for r in results:
        n = len(r.picks)
        for i, (larger, equal, buffered) in enumerate(r.picks):
            if buffered > 1:
                rank = larger + (equal - 1) / 2.0
                rows.append((str(r.method), int(r.sequence_id), i, n, i / n, int(larger), rank, int(buffered),
                             rank / (buffered - 1)))
    return pd.DataFrame(rows, columns=list(PICK_COLUMNS))


def pick_summary(frame: pd.DataFrame) -> pd.DataFrame:
    """The ordering table: one row per method, largest-first orderings at the top.

    Columns: ``decisions`` with a choice, ``buffered_mean`` objects to choose from, the mean
    normalised rank overall (``rank_norm_mean``) and per third of the episode
    (``rank_norm_early`` / ``_middle`` / ``_late``), and the share of ``largest_first`` picks.
    """
    out = []
    for method, g in frame.groupby("method", sort=False):
        row = {"method": method, "decisions": len(g), "buffered_mean": g["buffered"].mean(),
               "rank_norm_mean": g["rank_norm"].mean(), "largest_first": (g["larger"] == 0).mean()}
        for name, lo, hi in PHASES:
            part = g.loc[(g["progress"] >= lo) & (g["progress"] < hi), "rank_norm"]
            row[f"rank_norm_{name}"] = part.mean() if len(part) else float("nan")
        out.append(row)
    table = pd.DataFrame(out)
    return table.sort_values("rank_norm_mean", kind="stable").reset_index(drop=True) if len(table) else table


def plot_pick_ranks(frame: pd.DataFrame, path: str | Path, title_suffix: str = "") -> Path:
    """Mean normalised volume rank of the packed object per tenth of the episode, one line per method."""
    from packbench.bench.report import _colors, _new_figure, _save

    methods = list(pick_summary(frame)["method"])
    fig = _new_figure(4)
    ax = fig.add_subplot()
    tenth = np.minimum((frame["progress"].to_numpy() * 10).astype(int), 9)
    for m, color in zip(methods, _colors(len(methods))):
        sel = (frame["method"] == m).to_numpy()
        means = pd.Series(frame["rank_norm"].to_numpy()[sel]).groupby(tenth[sel]).mean()
        ax.plot((means.index + 0.5) * 10, means.to_numpy(), marker="o", color=color, label=m)
    ax.axhline(0.5, color="grey", linestyle="--", linewidth=1, label="random pick")
    ax.set_xlim(0, 100)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("episode progress (% of its decisions)")
    ax.set_ylabel("volume rank of the packed object (0 = largest, 1 = smallest)")
    ax.set_title(f"Which buffered object is packed{title_suffix}")
    ax.grid(alpha=0.3)
    ax.legend(title="method", loc="best", fontsize="small")
    return _save(fig, Path(path))


def _markdown(table: pd.DataFrame) -> str:
    cols = ["method", "decisions", "buffered_mean", "rank_norm_mean", "rank_norm_early", "rank_norm_middle",
            "rank_norm_late", "largest_first"]
    head = ["method", "decisions", "buffered", "rank", "rank early", "rank middle", "rank late", "largest first"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in table[cols].iterrows():
        lines.append(f"| {r['method']} | {int(r['decisions'])} | {r['buffered_mean']:.2f} | "
                     + " | ".join(f"{r[c]:.3f}" for c in cols[3:7]) + f" | {100 * r['largest_first']:.1f}% |")
    return "\n".join(lines) + "\n"


def write_pick_report(results: Iterable[EpisodeResult], out_dir: str | Path,
                      title_suffix: str = "") -> dict[str, Path]:
    """Write ``ordering.csv``, ``ordering.md`` and ``pick_rank.png`` into ``out_dir``.

    Returns:
        The paths keyed ``ordering_csv``, ``ordering_md``, ``pick_rank``; empty when no decision
        had a choice (a strictly online run, or records written before picks were kept).
    """
    frame = picks_frame(results)
    if frame.empty:
        return {}
    out = Path(out_dir)
    table = pick_summary(frame)
    csv_path = atomic_write_text(out / "ordering.csv", table.to_csv(index=False, float_format="%.6g"))
    md_path = atomic_write_text(out / "ordering.md", _markdown(table))
    return {"ordering_csv": csv_path, "ordering_md": md_path,
            "pick_rank": plot_pick_ranks(frame, out / "pick_rank.png", title_suffix)}
