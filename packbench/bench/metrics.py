"""Benchmark metrics over tables of episode results (docs/method/protocol.md).

The input of every function here is a per-episode table (one row per ``(method, sequence)``)
with the columns of :data:`EPISODE_COLUMNS`, as produced by :func:`episodes_to_frame` from
:class:`~packbench.types.EpisodeResult` objects or read back from a run's episode file.
:func:`summarize` reduces it to one row per method with the paper's columns (mean utility,
gap to the best, variance in units of 10^-3, mean number packed, decision time per object)
plus product utility, a 95% confidence interval of the mean utility and termination counts.

pandas is imported at module level: this module is only imported by the benchmark commands,
never from ``packbench/__init__.py``.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import pandas as pd

from packbench.types import EpisodeResult

__all__ = [
    "EPISODE_COLUMNS",
    "SUMMARY_COLUMNS",
    "OPTIMUM_COLUMNS",
    "MetricsError",
    "paired_difference",
    "paired_against",
    "paired_summary",
    "with_optimality_gaps",
    "episodes_to_frame",
    "check_same_sequences",
    "complete_sequences",
    "summarize",
    "method_order",
]

#: Per-episode columns (and their dtypes) that :func:`summarize` reads.
EPISODE_COLUMNS: dict[str, str] = {
    "method": "object",
    "sequence_id": "int64",
    "utility": "float64",
    "n_packed": "int64",
    "product_utility": "float64",
    "decision_time_mean_s": "float64",
    "n_decisions": "int64",
    "termination": "object",
    "seed": "int64",
    "sim_mode": "object",
    "fallout": "object",
    "n_discarded": "int64",
    "n_counted": "int64",
    "candidates_mean": "float64",
    "candidates_max": "int64",
    "candidates_generated_mean": "float64",
    "candidates_generated_max": "int64",
}

#: Episode columns that tables written before they existed lack (:func:`summarize` does without).
_OPTIONAL = ("seed", "sim_mode", "fallout", "n_discarded", "n_counted", "candidates_mean", "candidates_max",
             "candidates_generated_mean", "candidates_generated_max")

#: Columns of the table returned by :func:`summarize`, in order.
SUMMARY_COLUMNS: tuple[str, ...] = (
    "method",
    "utility_mean",
    "gap",
    "utility_var_1e3",
    "n_packed_mean",
    "decision_time_s",
    "candidates_mean",
    "candidates_max",
    "candidates_generated_mean",
    "candidates_generated_max",
    "product_utility_mean",
    "utility_std",
    "utility_ci95",
    "utility_ci95_low",
    "utility_ci95_high",
    "n_episodes",
    "n_failed",
    "n_decisions",
    "terminations",
    "sim_mode",
)

#: summary columns :func:`summarize` adds when the episode table has ``u_star`` (known-optimum instances)
OPTIMUM_COLUMNS: tuple[str, ...] = ("u_star_mean", "opt_gap_mean", "opt_gap_max", "n_optimal")

# Two-sided 95% quantile of the standard normal: the CI is a normal approximation of the mean.
_Z95 = 1.96
# Mean utilities closer than this (a fraction of the container volume) are ties when ranking:
# far below any meaningful difference, it only absorbs floating-point summation order.
_TIE_DECIMALS = 12
_TIE_TOL = 10.0 ** -_TIE_DECIMALS


class MetricsError(ValueError):
    """An episode table that cannot be summarised (missing columns, mismatched sequences...)."""


def episodes_to_frame(results: Iterable[EpisodeResult]) -> pd.DataFrame:
    """Flatten episode results into the per-episode table.

    Args:
        results: episode outcomes, any order.

    Returns:
        DataFrame with the columns of :data:`EPISODE_COLUMNS`, one row per result, in input
        order. ``decision_time_mean_s`` is the mean of ``decision_times`` in seconds (NaN for
        an episode without decisions) and ``n_decisions`` their count, so that
        ``decision_time_mean_s * n_decisions`` recovers the episode's total decision seconds.
        ``n_counted`` is the number of decisions with candidate counts, ``candidates_mean`` /
        ``_max`` the valid candidates offered per decision after truncation and
        ``candidates_generated_mean`` / ``_max`` before it (NaN / -1 without counts).
    """
    rows = []
    for r in results:
        times = np.asarray(r.decision_times, dtype=np.float64)
        counts = np.asarray(r.candidate_counts, dtype=np.int64).reshape(-1, 2)
        has = bool(len(counts))
        rows.append(
            {
                "method": str(r.method),
                "sequence_id": int(r.sequence_id),
                "utility": float(r.utility),
                "n_packed": int(r.n_packed),
                "product_utility": float(r.product_utility),
                "decision_time_mean_s": float(times.mean()) if times.size else float("nan"),
                "n_decisions": int(times.size),
                "termination": str(r.termination),
                "seed": int(r.seed),
                "sim_mode": str(r.sim_mode),
                "fallout": str(r.fallout),
                "n_discarded": int(r.n_discarded),
                "n_counted": len(counts),
                "candidates_mean": float(counts[:, 0].mean()) if has else float("nan"),
                "candidates_max": int(counts[:, 0].max()) if has else -1,
                "candidates_generated_mean": float(counts[:, 1].mean()) if has else float("nan"),
                "candidates_generated_max": int(counts[:, 1].max()) if has else -1,
            }
        )
    frame = pd.DataFrame(rows, columns=list(EPISODE_COLUMNS))
    return frame.astype(EPISODE_COLUMNS)


def _validate(df: pd.DataFrame) -> None:
    """Raise :class:`MetricsError` unless ``df`` is a non-empty, well-formed episode table."""
    if not isinstance(df, pd.DataFrame):
        raise MetricsError(f"episode table: expected a pandas DataFrame, got {type(df).__name__}")
    needed = [c for c in EPISODE_COLUMNS if c not in _OPTIONAL]
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise MetricsError(
            f"episode table: missing column(s) {', '.join(missing)}; has {', '.join(map(str, df.columns))}"
        )
    if df.empty:
        raise MetricsError("episode table: no episodes to summarise")
    bad = df.index[~np.isfinite(df["utility"].to_numpy(dtype=np.float64))]
    if len(bad):
        raise MetricsError(f"episode table: non-finite utility in row(s) {list(bad[:10])}")


def check_same_sequences(df: pd.DataFrame) -> None:
    """Check that every method was run exactly once on the same set of sequences.

    Comparing means over different sequence sets (a crashed worker, a partial resume) would
    silently bias the gap column, so this is checked before any summary.

    Args:
        df: per-episode table with ``method`` and ``sequence_id`` columns.

    Raises:
        MetricsError: a ``(method, sequence_id)`` pair occurs twice, or two methods' sets of
            sequence ids differ (the message names the methods and example missing ids).
    """
    dup = df.duplicated(subset=["method", "sequence_id"], keep=False)
    if dup.any():
        pairs = df.loc[dup, ["method", "sequence_id"]].drop_duplicates().head(5)
        shown = ", ".join(f"{m}#{s}" for m, s in pairs.itertuples(index=False))
        raise MetricsError(f"episode table: duplicate episodes for (method, sequence_id): {shown}")
    sets = {m: frozenset(g["sequence_id"].tolist()) for m, g in df.groupby("method", sort=True)}
    union = frozenset().union(*sets.values())
    short = {m: sorted(union - s) for m, s in sets.items() if s != union}
    if short:
        detail = "; ".join(
            f"{m} lacks {len(ids)} (e.g. {', '.join(map(str, ids[:5]))})" for m, ids in short.items()
        )
        raise MetricsError(
            f"methods were not run on the same sequences ({len(union)} sequence ids in all): {detail}. "
            "Pass same_sequences=False to summarise anyway."
        )


def complete_sequences(df: pd.DataFrame, methods: Iterable[str] | None = None) -> tuple[pd.DataFrame, dict[str, int]]:
    """Keep only the sequences that every method finished, and count what each method lacks.

    A failed episode (a crashed worker, a time-out) has no result: averaging it in as 0, or
    comparing methods over different sequence sets, would both publish a number that is not
    true. The summary is therefore taken over the sequences on which every method has a
    result, and each method's missing episodes are reported beside it.

    Args:
        df: per-episode table with ``method`` and ``sequence_id`` columns.
        methods: the methods that should be present (default: those in ``df``); a method with
            no episode at all lacks every sequence.

    Returns:
        ``(table restricted to the complete sequences, {method: number of sequences of the
        union it lacks})``.
    """
    methods = list(dict.fromkeys(methods if methods is not None else df["method"].astype(str)))
    sets = {m: frozenset(df.loc[df["method"].astype(str) == m, "sequence_id"].tolist()) for m in methods}
    union = frozenset().union(*sets.values()) if sets else frozenset()
    common = frozenset.intersection(*sets.values()) if sets else frozenset()
    missing = {m: len(union - s) for m, s in sets.items()}
    keep = df["sequence_id"].isin(common) & df["method"].astype(str).isin(methods)
    return df.loc[keep].reset_index(drop=True), missing


def _terminations(reasons: pd.Series) -> str:
    """Compact ``"reason=count"`` string, most frequent first, ties by name.

    ``"error: <message>"`` reasons are counted together as ``error``: the message stays in
    the episode table, and free text would make the summary unreadable.
    """
    norm = reasons.astype(str).map(lambda r: "error" if r.startswith("error") else r)
    counts = norm.value_counts()
    ordered = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{k}={int(v)}" for k, v in ordered)


def paired_difference(a: pd.Series, b: pd.Series) -> tuple[float, float, int]:
    """Mean of ``a - b`` over the index both hold (e.g. ``sequence_id``), its 95% half-width and n.

    The half-width is the normal approximation ``1.96 · sd(a_i − b_i) / √n`` (NaN for n < 2);
    the mean is NaN when the two share no index.
    """
    d = (a - b).dropna().to_numpy(dtype=np.float64)
    n = int(d.size)
    mean = float(d.mean()) if n else float("nan")
    ci = float(_Z95 * d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return mean, ci, n


def paired_summary(a: pd.Series, b: pd.Series, tol: float = 1e-9) -> dict:
    """Paired ``a − b`` over the index both hold, with its counts.

    Returns:
        ``n``, ``diff`` and ``ci95`` (:func:`paired_difference`), and how many pairs are
        ``better`` (a above b by more than ``tol``), ``equal`` and ``worse``.
    """
    both = a.index.intersection(b.index)
    mean, ci, n = paired_difference(a[both], b[both])
    d = (a[both] - b[both]).to_numpy(dtype=np.float64)
    return {"n": n, "diff": mean, "ci95": ci, "better": int((d > tol).sum()),
            "equal": int((np.abs(d) <= tol).sum()), "worse": int((d < -tol).sum())}


def paired_against(df: pd.DataFrame, reference: str, column: str = "utility") -> pd.DataFrame:
    """Every other method of an episode table minus ``reference``, paired by ``sequence_id``.

    Args:
        df: per-episode table (``method``, ``sequence_id`` and ``column``).
        reference: a method of ``df``.
        column: the episode column to pair.

    Returns:
        One row per other method, largest difference first: ``method``, ``n``
        (sequences both finished), ``diff`` (mean of method − reference), ``ci95`` (its 95%
        half-width, :func:`paired_difference`), ``better``, ``equal``, ``worse`` (sequences
        where the method's value is above, within 1e-9 of, below the reference's).

    Raises:
        MetricsError: ``reference`` or ``column`` is not in the table.
    """
    if column not in df.columns:
        raise MetricsError(f"paired_against: no column {column!r} in the episode table")
    methods = list(dict.fromkeys(df["method"].astype(str)))
    if reference not in methods:
        raise MetricsError(f"paired_against: no method {reference!r}; the table has {', '.join(methods)}")
    by = {m: g.drop_duplicates("sequence_id", keep="last").set_index("sequence_id")[column].astype(float)
          for m, g in df.groupby(df["method"].astype(str), sort=False)}
    rows = [{"method": m, **paired_summary(by[m], by[reference])} for m in methods if m != reference]
    out = pd.DataFrame(rows, columns=["method", "n", "diff", "ci95", "better", "equal", "worse"])
    return out.sort_values("diff", ascending=False, kind="stable", ignore_index=True)


def _method_row(method: str, g: pd.DataFrame) -> dict:
    """Per-method statistics except the gap (which needs every method)."""
    u = g["utility"].to_numpy(dtype=np.float64)
    n = u.size
    mean = float(u.mean())
    # Sample std (n - 1) for the CI of the mean; undefined with a single episode.
    std = float(u.std(ddof=1)) if n > 1 else float("nan")
    ci = _Z95 * std / np.sqrt(n) if n > 1 else float("nan")
    n_dec = g["n_decisions"].to_numpy(dtype=np.int64)
    t_mean = g["decision_time_mean_s"].to_numpy(dtype=np.float64)
    # Total decision seconds over total decisions ("per object"): long episodes weigh more,
    # exactly as if every decision's time had been pooled. Episodes without decisions add 0.
    total_s = float(np.where(n_dec > 0, t_mean * n_dec, 0.0).sum())
    total_n = int(n_dec.sum())
    modes = sorted(set(g["sim_mode"].astype(str))) if "sim_mode" in g else []
    cand = _candidate_stats(g)
    return {
        "method": method,
        "utility_mean": mean,
        # Population variance, as the paper defines it: sum (u_i - u_bar)^2 / n.
        "utility_var_1e3": float(np.mean((u - mean) ** 2)) * 1e3,
        "n_packed_mean": float(g["n_packed"].to_numpy(dtype=np.float64).mean()),
        "decision_time_s": total_s / total_n if total_n else float("nan"),
        **cand,
        "product_utility_mean": float(g["product_utility"].to_numpy(dtype=np.float64).mean()),
        "utility_std": std,
        "utility_ci95": ci,
        "utility_ci95_low": mean - ci,
        "utility_ci95_high": mean + ci,
        "n_episodes": int(n),
        "n_failed": 0,
        "n_decisions": total_n,
        "terminations": _terminations(g["termination"]),
        "sim_mode": "+".join(modes),
        **_optimum_stats(g),
    }


def _optimum_stats(g: pd.DataFrame) -> dict:
    """:data:`OPTIMUM_COLUMNS` of one method's episodes; none without ``u_star``."""
    if "u_star" not in g:
        return {}
    gap = g["opt_gap"].to_numpy(dtype=np.float64)
    return {"u_star_mean": float(g["u_star"].mean()), "opt_gap_mean": float(gap.mean()),
            "opt_gap_max": float(gap.max()), "n_optimal": int((gap <= _GAP_TOL).sum())}


#: an episode within this optimality gap (fraction) packed all of its instance
_GAP_TOL = 1e-9


def with_optimality_gaps(df: pd.DataFrame, u_star: dict[int, float]) -> pd.DataFrame:
    """The episode table with ``u_star`` and ``opt_gap = (u* - u) / u*`` per episode.

    Args:
        df: per-episode table (:data:`EPISODE_COLUMNS`).
        u_star: ``{sequence_id: u*}``, the known optimum of each instance (fraction of the bin).

    Raises:
        MetricsError: a sequence without a known optimum, or a u* that is not in (0, 1].
    """
    missing = sorted(set(df["sequence_id"].astype(int)) - set(u_star))
    if missing:
        raise MetricsError(f"episode table: sequence(s) {missing[:10]} have no known optimum")
    bad = [k for k, v in u_star.items() if not (0.0 < v <= 1.0)]
    if bad:
        raise MetricsError(f"known optimum of sequence(s) {bad[:10]} is not in (0, 1]")
    u = df["sequence_id"].astype(int).map(u_star).astype(np.float64)
    return df.assign(u_star=u, opt_gap=(u - df["utility"].astype(np.float64)) / u)


def _candidate_stats(g: pd.DataFrame) -> dict:
    """Candidates per decision pooled over one method's episodes (NaN where none were counted)."""
    keys = ("candidates_mean", "candidates_max", "candidates_generated_mean", "candidates_generated_max")
    out = dict.fromkeys(keys, float("nan"))
    if "n_counted" not in g or not all(k in g for k in keys):
        return out  # an episode table written before counts were kept
    n = g["n_counted"].to_numpy(dtype=np.int64)
    if n.sum() == 0:
        return out
    on = n > 0
    for kind in ("candidates", "candidates_generated"):
        # Per-decision mean: episodes weigh by their decision count, as for the decision time.
        out[f"{kind}_mean"] = float((g[f"{kind}_mean"].to_numpy(dtype=np.float64)[on] * n[on]).sum() / n.sum())
        out[f"{kind}_max"] = float(g[f"{kind}_max"].to_numpy(dtype=np.float64)[on].max())
    return out


def summarize(df: pd.DataFrame, *, same_sequences: bool = True, failed: dict[str, int] | None = None) -> pd.DataFrame:
    """Summarise a per-episode table into one row per method (docs/method/protocol.md).

    Args:
        df: per-episode table (:data:`EPISODE_COLUMNS`; ``seed`` and ``sim_mode`` optional).
        same_sequences: when True (default), require every method to have been run once on
            the same set of sequence ids (see :func:`check_same_sequences`).
        failed: ``{method: episodes without a result}`` (see :func:`complete_sequences`),
            reported in ``n_failed``; they are never part of any mean.

    Returns:
        DataFrame with :data:`SUMMARY_COLUMNS`, sorted by mean utility descending (means within
        1e-12 tie), ties by method name, index ``0..m-1``:

        * ``utility_mean``: mean utility ū (fraction of the container volume);
        * ``gap``: (ū* − ū) / ū* with ū* the best method's mean, as a fraction (exactly 0
          for the best and for means within 1e-12 of it; 0 for all when ū* = 0);
        * ``utility_var_1e3``: population variance Σ(u_i − ū)²/n multiplied by 10³, i.e.
          expressed in units of 10⁻³;
        * ``n_packed_mean``: mean number of packed objects per episode;
        * ``decision_time_s``: seconds per decision = total decision seconds / total decisions
          over the method's episodes (one decision per object offered), NaN without decisions;
        * ``candidates_mean`` / ``candidates_max``: valid candidates offered per decision after
          truncation to ``n_candidates`` (mean over all decisions, max), and
          ``candidates_generated_mean`` / ``_max`` the same before truncation, summed over the
          buffered objects; NaN for episode tables without counts;
        * ``product_utility_mean``: mean product utility (fraction);
        * ``utility_std``: sample standard deviation (n − 1) of the utility;
        * ``utility_ci95``: half-width 1.96·s/√n of the normal-approximation 95% confidence
          interval of ū, with ``utility_ci95_low`` / ``_high`` its ends (NaN when n = 1);
        * ``n_episodes``, ``n_decisions``: counts;
        * ``n_failed``: episodes of the method that have no result (from ``failed``; 0 by default);
        * ``terminations``: ``"reason=count, ..."``, most frequent first;
        * ``sim_mode``: the simulation mode(s) seen, joined by ``+``;
        * with a ``u_star`` column (:func:`with_optimality_gaps`), also :data:`OPTIMUM_COLUMNS`:
          the mean known optimum, the mean and largest per-episode optimality gap
          ``(u* - u) / u*`` and the number of episodes that reached it.

    Raises:
        MetricsError: malformed table, or mismatched sequence sets with ``same_sequences``.
    """
    _validate(df)
    if same_sequences:
        check_same_sequences(df)
    rows = [_method_row(str(m), g) for m, g in df.groupby(df["method"].astype(str), sort=True)]
    out = pd.DataFrame(rows)
    out["n_failed"] = [int((failed or {}).get(m, 0)) for m in out["method"]]
    best = float(out["utility_mean"].max())
    # Means that differ only by float summation order (0.4 + 0.2 vs 0.3 + 0.3) are ties.
    tied = (best - out["utility_mean"]) <= _TIE_TOL
    gap = (best - out["utility_mean"]) / best if best > 0 else 0.0
    out["gap"] = np.where(tied, 0.0, gap)
    key = out["utility_mean"].round(_TIE_DECIMALS)
    out = out.assign(_key=key).sort_values(["_key", "method"], ascending=[False, True], kind="mergesort")
    extra = [c for c in OPTIMUM_COLUMNS if c in out.columns]
    return out.reset_index(drop=True)[list(SUMMARY_COLUMNS) + extra]


def method_order(df: pd.DataFrame) -> list[str]:
    """Methods of an episode table ordered as in :func:`summarize` (best mean utility first).

    Args:
        df: per-episode table with ``method`` and ``utility`` columns.

    Returns:
        Method names; plots use this so colours and positions match the summary tables.
    """
    means = df.groupby(df["method"].astype(str))["utility"].mean()
    return sorted(means.index, key=lambda m: (-round(float(means[m]), _TIE_DECIMALS), m))

