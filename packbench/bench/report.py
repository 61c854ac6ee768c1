"""Result tables (CSV, Markdown, LaTeX, terminal) and plots of a benchmark run.

Tables take the per-method summary of :func:`packbench.bench.metrics.summarize`; plots take
the per-episode table. Every file is written atomically, so a reader never sees half a table.
matplotlib is imported inside the plotting functions only, and drawn through an explicit Agg
canvas (no pyplot, no global backend switch), so plotting is headless and leaves the caller's
matplotlib state alone.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from packbench._io import atomic_write_bytes, atomic_write_text
from packbench.bench.metrics import SUMMARY_COLUMNS, MetricsError, method_order, paired_against, summarize

__all__ = ["format_table", "write_tables", "read_summary", "plot_report", "write_report", "write_paired"]


# --------------------------------------------------------------------------- number formats
def _pct(x: float) -> str:
    return f"{100.0 * x:.2f}"


def _var(x: float) -> str:
    # 3 decimals while the value is small (paper-scale variances are 1-10 x 1e-3), else 2.
    return f"{x:.3f}" if abs(x) < 10 else f"{x:.2f}"


def _num(x: float) -> str:
    return f"{x:.2f}"


def _sig3(x: float) -> str:
    """Three significant digits in positional notation (0.0123, 1.00, 123), never 1e-05."""
    return np.format_float_positional(x, precision=3, fractional=False, unique=False, trim="k").rstrip(".")


def _int(x: float) -> str:
    return str(int(x))


@dataclass(frozen=True)
class _Col:
    """One displayed column: summary key, headers per target, formatter; ``tex=None`` hides it."""

    key: str
    text: str
    md: str
    tex: str | None
    fmt: Callable[[float], str] | None


_COLUMNS: tuple[_Col, ...] = (
    _Col("method", "method", "Method", "Method", None),
    _Col("utility_mean", "util%", "Utility (%)", r"Uti.\ (\%)", _pct),
    _Col("utility_ci95", "CI95%", "95% CI (%)", r"95\% CI (\%)", _pct),
    _Col("gap", "gap%", "Gap (%)", r"Gap (\%)", _pct),
    _Col("utility_var_1e3", "var(1e-3)", "Var (×10⁻³)", r"Var.\ ($\times 10^{-3}$)", _var),
    _Col("n_packed_mean", "num", "Num", "Num.", _num),
    _Col("decision_time_s", "time/obj(s)", "Time/object (s)", r"Time (s)", _sig3),
    _Col("candidates_mean", "cand", "Candidates (mean)", None, _num),
    _Col("candidates_generated_max", "cand-max", "Candidates before truncation (max)", None, _int),
    _Col("product_utility_mean", "prod%", "Product utility (%)", r"Prod.\ uti.\ (\%)", _pct),
    _Col("n_episodes", "n", "n", r"$n$", _int),
    _Col("n_failed", "failed", "Failed", None, _int),
    _Col("terminations", "terminations", "Terminations", None, None),
)

#: shown after "method" and "util%" when the summary has them (known-optimum instances)
_OPTIMUM: tuple[_Col, ...] = (
    _Col("u_star_mean", "u*%", "Known optimum u* (%)", r"$u^*$ (\%)", _pct),
    _Col("opt_gap_mean", "opt-gap%", "Optimality gap (%)", r"Opt.\ gap (\%)", _pct),
    _Col("opt_gap_max", "opt-gap-max%", "Largest optimality gap (%)", None, _pct),
    _Col("n_optimal", "n-opt", "Instances at u*", None, _int),
)


def _columns(summary: pd.DataFrame) -> tuple[_Col, ...]:
    """:data:`_COLUMNS`, with the optimality columns after the utility when the summary has them."""
    extra = tuple(c for c in _OPTIMUM if c.key in summary.columns)
    return _COLUMNS[:2] + extra + _COLUMNS[2:]

_TEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "<": r"\textless{}",
    ">": r"\textgreater{}",
    # "-{}" keeps a hyphen a hyphen: "--" would otherwise typeset as an en dash.
    "-": "-{}",
}


def _tex_escape(text: str) -> str:
    """Escape LaTeX special characters in plain text (method names, termination reasons)."""
    return "".join(_TEX_SPECIAL.get(ch, ch) for ch in str(text))


def _check_summary(summary: pd.DataFrame) -> None:
    if not isinstance(summary, pd.DataFrame):
        raise MetricsError(f"summary table: expected a pandas DataFrame, got {type(summary).__name__}")
    missing = [c.key for c in _COLUMNS if c.key not in summary.columns]
    if missing:
        raise MetricsError(
            f"summary table: missing column(s) {', '.join(missing)}; build it with metrics.summarize()"
        )
    if summary.empty:
        raise MetricsError("summary table: no methods")


def _cells(summary: pd.DataFrame, col: _Col, missing: str, ci_prefix: str) -> list[str]:
    """Formatted cells of one column; NaN becomes ``missing``, the CI gets a ``±`` prefix."""
    out = []
    for value in summary[col.key]:
        if col.fmt is None:
            out.append(str(value))
        elif value is None or (isinstance(value, float) and math.isnan(value)):
            out.append(missing)
        else:
            out.append((ci_prefix if col.key == "utility_ci95" else "") + col.fmt(float(value)))
    return out


def _best_rows(summary: pd.DataFrame) -> np.ndarray:
    """(m,) bool: rows holding the best mean utility, i.e. zero gap (all of them on a tie)."""
    return summary["gap"].to_numpy(dtype=np.float64) == 0.0


# --------------------------------------------------------------------------- tables
def format_table(summary: pd.DataFrame) -> str:
    """Plain, aligned ASCII table of a summary for the terminal.

    Args:
        summary: output of :func:`~packbench.bench.metrics.summarize`.

    Returns:
        Multi-line string: header, dashed rule, one line per method. Percentages are of the
        container volume; ``var(1e-3)`` is the population variance in units of 10^-3;
        ``time/obj(s)`` is seconds per decision. ASCII only, so any console shows it.
    """
    _check_summary(summary)
    cols = [(c.text, _cells(summary, c, "-", "+-"), c.fmt is not None) for c in _columns(summary)]
    widths = [max(len(h), *(len(v) for v in vals)) for h, vals, _ in cols]

    def line(values: list[str]) -> str:
        parts = [v.rjust(w) if num else v.ljust(w) for v, w, (_, _, num) in zip(values, widths, cols)]
        return "  ".join(parts).rstrip()

    lines = [line([h for h, _, _ in cols]), "  ".join("-" * w for w in widths)]
    lines += [line([vals[i] for _, vals, _ in cols]) for i in range(len(summary))]
    return "\n".join(lines)


def _markdown(summary: pd.DataFrame) -> str:
    best = _best_rows(summary)
    header = [c.md for c in _columns(summary)]
    cells = [_cells(summary, c, "—", "±") for c in _columns(summary)]
    rows = []
    for i in range(len(summary)):
        row = [col[i].replace("|", r"\|") for col in cells]
        if best[i]:
            row[1] = f"**{row[1]}**"
        rows.append(row)
    align = [":---" if c.fmt is None else "---:" for c in _columns(summary)]
    return "\n".join("| " + " | ".join(r) + " |" for r in [header, align, *rows]) + "\n"


def _latex(summary: pd.DataFrame) -> str:
    best = _best_rows(summary)
    cols = [c for c in _columns(summary) if c.tex is not None]
    cells = [_cells(summary, c, "--", r"$\pm$") for c in cols]
    lines = [
        "% Generated by packbench.bench.report; needs \\usepackage{booktabs}.",
        "% Utility as % of the container volume; variance in units of 1e-3; time in s per object.",
        r"\begin{tabular}{l" + "r" * (len(cols) - 1) + "}",
        r"\toprule",
        " & ".join(c.tex for c in cols) + r" \\",
        r"\midrule",
    ]
    for i in range(len(summary)):
        row = [_tex_escape(cells[0][i])] + [col[i] for col in cells[1:]]
        if best[i]:
            row[1] = rf"\textbf{{{row[1]}}}"
        lines.append(" & ".join(row) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def write_tables(summary: pd.DataFrame, out_dir: str | Path) -> dict[str, Path]:
    """Write ``summary.csv``, ``summary.md`` and ``summary.tex`` into ``out_dir``.

    Args:
        summary: output of :func:`~packbench.bench.metrics.summarize`.
        out_dir: folder (created if needed).

    Returns:
        ``{"csv": path, "md": path, "tex": path}``. The CSV holds the raw fractions at full
        precision (read it back with :func:`read_summary`); the Markdown (GitHub table) and
        LaTeX (booktabs ``tabular``, best utility in bold, method names escaped) show
        utilities and gaps in %, variance in units of 10^-3 and seconds per object.
    """
    _check_summary(summary)
    out = Path(out_dir)
    return {
        "csv": atomic_write_text(out / "summary.csv", summary.to_csv(index=False)),
        "md": atomic_write_text(out / "summary.md", _markdown(summary)),
        "tex": atomic_write_text(out / "summary.tex", _latex(summary)),
    }


def write_paired(df: pd.DataFrame, out_dir: str | Path, references: list[str]) -> tuple[str, dict[str, Path]]:
    """Paired utility differences of every method against each reference: ``paired.csv`` / ``paired.md``.

    Args:
        df: per-episode table, one row per (method, sequence) (the tabled, complete sequences).
        out_dir: folder.
        references: methods to pair against (:func:`~packbench.bench.metrics.paired_against`).

    Returns:
        ``(markdown, {"paired_csv": path, "paired_md": path})``; differences are in percentage
        points of utility, with their 95% half-width and the better / equal / worse counts.

    Raises:
        MetricsError: a reference is not in ``df``.
    """
    tables, lines = [], []
    for ref in dict.fromkeys(references):
        t = paired_against(df, ref)
        t.insert(1, "reference", ref)
        tables.append(t)
        lines += [f"Paired against {ref} (utility, percentage points, 95% half-width):", "",
                  "| method | n | method − reference | 95% | better / equal / worse |", "|---|---|---|---|---|"]
        lines += [f"| {r.method} | {r.n} | {100 * r.diff:+.2f} | ±{100 * r.ci95:.2f} | "
                  f"{r.better} / {r.equal} / {r.worse} |" for r in t.itertuples()]
        lines.append("")
    both = pd.concat(tables, ignore_index=True)
    md = "\n".join(lines)
    out = Path(out_dir)
    return md, {"paired_csv": atomic_write_text(out / "paired.csv", both.to_csv(index=False)),
                "paired_md": atomic_write_text(out / "paired.md", md)}


def read_summary(path: str | Path) -> pd.DataFrame:
    """Read a ``summary.csv`` written by :func:`write_tables` back into a summary table.

    Args:
        path: the ``summary.csv`` file.

    Returns:
        The summary table, equal to the one written (floats round-trip exactly). Text columns
        keep their literal values (a method called ``NA`` stays ``"NA"``); empty numeric cells
        (an undefined CI) become NaN.

    Raises:
        MetricsError: the file cannot be read or parsed (the message names it).
    """
    path = Path(path)
    text_cols = ("method", "terminations", "sim_mode")
    numeric_na = {c: [""] for c in SUMMARY_COLUMNS if c not in text_cols}
    try:
        df = pd.read_csv(path, dtype={c: str for c in text_cols}, keep_default_na=False, na_values=numeric_na)
    except (OSError, pd.errors.ParserError) as exc:
        raise MetricsError(f"{path}: cannot read summary table: {exc}") from exc
    if "n_failed" not in df.columns:  # tables written before failures were counted had none
        df.insert(list(SUMMARY_COLUMNS).index("n_failed"), "n_failed", 0)
    for c in ("candidates_mean", "candidates_max", "candidates_generated_mean", "candidates_generated_max"):
        if c not in df.columns:  # tables written before candidate counts were kept: unknown
            df.insert(list(SUMMARY_COLUMNS).index(c), c, float("nan"))
    return df


# --------------------------------------------------------------------------- plots
def _colors(n: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _new_figure(n_methods: int, height: float = 4.5):
    """A figure on an explicit Agg canvas (headless; no pyplot global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(max(6.4, 1.1 * n_methods + 2.5), height), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())


def _method_axis(ax, methods: list[str]) -> None:
    ax.set_xticks(range(1, len(methods) + 1))
    long = len(methods) > 4 or max(len(m) for m in methods) > 10
    ax.set_xticklabels(methods, rotation=30 if long else 0, ha="right" if long else "center")
    ax.set_xlabel("method")


def _plot_utility(df: pd.DataFrame, methods: list[str], path: Path) -> Path:
    fig = _new_figure(len(methods))
    ax = fig.add_subplot()
    data = [100.0 * df.loc[df["method"] == m, "utility"].to_numpy(dtype=float) for m in methods]
    data = [v[np.isfinite(v)] for v in data]
    ax.boxplot(data, showfliers=False, widths=0.6)
    # Individual episodes behind the boxes, spread sideways; a fixed seed keeps plots identical.
    rng = np.random.default_rng(0)
    for k, (vals, color) in enumerate(zip(data, _colors(len(methods))), start=1):
        ax.scatter(k + rng.uniform(-0.2, 0.2, vals.size), vals, s=6, alpha=0.35, color=color, zorder=1)
    ax.scatter(range(1, len(methods) + 1), [v.mean() for v in data], marker="D", color="white",
               edgecolor="black", zorder=3, label="mean")
    _method_axis(ax, methods)
    ax.set_ylabel("utility (% of container volume)")
    sizes = {v.size for v in data}
    each = f" ({sizes.pop()} episodes each)" if len(sizes) == 1 else ""
    ax.set_title(f"Utility per method{each}")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, path)


def _plot_utility_vs_packed(df: pd.DataFrame, methods: list[str], path: Path) -> Path:
    fig = _new_figure(len(methods))
    ax = fig.add_subplot()
    # Methods are dodged sideways around each integer count so their points do not hide each other.
    width = 0.6 / max(len(methods), 1)
    for k, (m, color) in enumerate(zip(methods, _colors(len(methods)))):
        g = df[df["method"] == m]
        x = g["n_packed"].to_numpy(dtype=float) + (k - (len(methods) - 1) / 2) * width
        ax.scatter(x, 100.0 * g["utility"].to_numpy(dtype=float), s=10, alpha=0.5, color=color, label=m)
    ax.set_xlabel("objects packed per episode")
    ax.set_ylabel("utility (% of container volume)")
    ax.set_title("Utility against number of packed objects")
    ax.grid(alpha=0.3)
    ax.legend(title="method", loc="best", fontsize="small")
    return _save(fig, path)


def _plot_decision_time(df: pd.DataFrame, methods: list[str], path: Path) -> Path | None:
    t = df["decision_time_mean_s"].to_numpy(dtype=float)
    keep = np.isfinite(t) & (t > 0)
    have = [m for m in methods if (keep & (df["method"] == m).to_numpy()).any()]
    if not have:
        warnings.warn(f"{path.name}: no episode has a positive decision time; plot skipped", stacklevel=3)
        return None
    data = [t[keep & (df["method"] == m).to_numpy()] for m in have]
    fig = _new_figure(len(have))
    ax = fig.add_subplot()
    ax.boxplot(data, widths=0.6)
    lo, hi = min(d.min() for d in data), max(d.max() for d in data)
    # Heuristics and learned policies differ by orders of magnitude; a linear axis would flatten them.
    if hi / lo > 20:
        ax.set_yscale("log")
    _method_axis(ax, have)
    ax.set_ylabel("mean decision time per object in an episode (s)")
    ax.set_title("Decision time per method")
    ax.grid(axis="y", alpha=0.3, which="both")
    return _save(fig, path)


def plot_report(df: pd.DataFrame, out_dir: str | Path) -> list[Path]:
    """Draw the report's PNG plots from a per-episode table.

    Plots: ``utility_distribution.png`` (box plot per method over every episode, with the
    episodes as points and the mean as a diamond), ``utility_vs_packed.png`` (utility against
    objects packed, one colour per method) and ``decision_time.png`` (box plot of each
    episode's mean seconds per decision, log axis when the range spans more than 20x; skipped
    with a warning when no episode has a positive decision time). Methods appear in summary
    order (best mean utility first).

    Args:
        df: per-episode table (:data:`~packbench.bench.metrics.EPISODE_COLUMNS`).
        out_dir: folder (created if needed).

    Returns:
        Paths of the PNG files written.
    """
    for col in ("method", "utility", "n_packed", "decision_time_mean_s"):
        if col not in getattr(df, "columns", ()):
            raise MetricsError(f"episode table: missing column {col!r} needed for plots")
    if df.empty:
        raise MetricsError("episode table: no episodes to plot")
    df = df.assign(method=df["method"].astype(str))
    methods = method_order(df)
    out = Path(out_dir)
    paths = [
        _plot_utility(df, methods, out / "utility_distribution.png"),
        _plot_utility_vs_packed(df, methods, out / "utility_vs_packed.png"),
        _plot_decision_time(df, methods, out / "decision_time.png"),
    ]
    return [p for p in paths if p is not None]


def write_report(
    df: pd.DataFrame, out_dir: str | Path, *, same_sequences: bool = True, plots: bool = True,
    failed: dict[str, int] | None = None,
) -> tuple[pd.DataFrame, dict[str, Path]]:
    """Summarise an episode table and write its tables (and plots) into ``out_dir``.

    Args:
        df: per-episode table.
        out_dir: folder (created if needed).
        same_sequences: forwarded to :func:`~packbench.bench.metrics.summarize`.
        plots: also draw :func:`plot_report`'s PNGs.
        failed: ``{method: episodes without a result}``, shown in the ``n_failed`` column.

    Returns:
        ``(summary, paths)`` with ``paths`` keyed ``csv``, ``md``, ``tex`` and each plot's
        file stem.
    """
    summary = summarize(df, same_sequences=same_sequences, failed=failed)
    paths = write_tables(summary, out_dir)
    if plots:
        paths.update({p.stem: p for p in plot_report(df, out_dir)})
    return summary, paths
