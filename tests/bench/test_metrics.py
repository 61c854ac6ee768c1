"""Summary metrics checked against numbers computed by hand (docs/method/protocol.md)."""

import math

import numpy as np
import pandas as pd
import pytest

from packbench.bench.metrics import (
    EPISODE_COLUMNS,
    SUMMARY_COLUMNS,
    MetricsError,
    check_same_sequences,
    episodes_to_frame,
    method_order,
    summarize,
)
from packbench.types import EpisodeResult


def _episodes() -> list[EpisodeResult]:
    """2 methods x 3 sequences with round numbers (hand-computed values in the tests below)."""
    a = [  # utility, n_packed, product utility, decision times, termination
        (0.5, 10, 0.55, (0.01,) * 10, "sequence_end"),
        (0.6, 12, 0.65, (0.02,) * 20, "out_of_bounds"),
        (0.7, 14, 0.75, (0.03,) * 30, "sequence_end"),
    ]
    b = [
        (0.3, 5, 0.40, (0.5,), "timeout"),
        (0.3, 6, 0.35, (1.0, 1.0), "error: boom"),
        (0.6, 7, 0.70, (), "error: bang"),
    ]
    out = []
    for name, rows in (("blbf_k3", b), ("random-candidate", a)):
        for sid, (u, n, pu, times, term) in enumerate(rows):
            out.append(EpisodeResult(name, sid, u, n, pu, times, term, seed=100 + sid, sim_mode="full"))
    return out


def test_episodes_to_frame__columns_and_decision_time_reduction():
    df = episodes_to_frame(_episodes())
    assert list(df.columns) == list(EPISODE_COLUMNS)
    assert len(df) == 6
    row = df[(df.method == "blbf_k3") & (df.sequence_id == 1)].iloc[0]
    assert row.n_decisions == 2 and row.decision_time_mean_s == pytest.approx(1.0)
    empty = df[(df.method == "blbf_k3") & (df.sequence_id == 2)].iloc[0]
    assert empty.n_decisions == 0 and math.isnan(empty.decision_time_mean_s)
    assert df.sequence_id.dtype == np.int64 and df.seed.tolist()[:3] == [100, 101, 102]


def test_episodes_to_frame__empty_list_gives_typed_empty_frame():
    df = episodes_to_frame([])
    assert df.empty and list(df.columns) == list(EPISODE_COLUMNS)


def test_summarize__matches_hand_computed_values():
    s = summarize(episodes_to_frame(_episodes()))
    assert list(s.columns) == list(SUMMARY_COLUMNS)
    assert s.method.tolist() == ["random-candidate", "blbf_k3"]  # best mean utility first
    a, b = s.iloc[0], s.iloc[1]
    # Method A: u = 0.5, 0.6, 0.7.
    assert a.utility_mean == pytest.approx(0.6)
    assert a.gap == 0.0
    assert a.utility_var_1e3 == pytest.approx((0.01 + 0 + 0.01) / 3 * 1e3)  # 6.667
    assert a.n_packed_mean == pytest.approx(12.0)
    assert a.decision_time_s == pytest.approx((0.1 + 0.4 + 0.9) / 60)  # total s / total decisions
    assert a.product_utility_mean == pytest.approx(0.65)
    assert a.utility_std == pytest.approx(0.1)
    assert a.utility_ci95 == pytest.approx(1.96 * 0.1 / math.sqrt(3))
    ci = (a.utility_ci95_low, a.utility_ci95_high)
    assert ci == pytest.approx((0.6 - a.utility_ci95, 0.6 + a.utility_ci95))
    assert (a.n_episodes, a.n_decisions) == (3, 60)
    assert a.terminations == "sequence_end=2, out_of_bounds=1"
    assert a.sim_mode == "full"
    # Method B: u = 0.3, 0.3, 0.6; the episode without decisions adds nothing to the time.
    assert b.utility_mean == pytest.approx(0.4)
    assert b.gap == pytest.approx((0.6 - 0.4) / 0.6)
    assert b.utility_var_1e3 == pytest.approx(20.0)
    assert b.n_packed_mean == pytest.approx(6.0)
    assert b.decision_time_s == pytest.approx(2.5 / 3)
    assert b.product_utility_mean == pytest.approx(1.45 / 3)
    assert b.utility_ci95 == pytest.approx(0.196)  # 1.96 * sqrt(0.03) / sqrt(3)
    assert b.terminations == "error=2, timeout=1"


def test_summarize__input_row_order_does_not_matter():
    df = episodes_to_frame(_episodes())
    shuffled = df.sample(frac=1.0, random_state=np.random.default_rng(3).integers(1 << 31))
    pd.testing.assert_frame_equal(summarize(df), summarize(shuffled))


def test_summarize__ties_sorted_by_method_name():
    df = pd.DataFrame(
        {
            "method": ["zeta", "alpha", "zeta", "alpha"],
            "sequence_id": [0, 0, 1, 1],
            "utility": [0.4, 0.3, 0.2, 0.3],
            "n_packed": [1, 1, 1, 1],
            "product_utility": [0.5] * 4,
            "decision_time_mean_s": [0.1] * 4,
            "n_decisions": [1] * 4,
            "termination": ["sequence_end"] * 4,
        }
    )
    s = summarize(df)
    assert s.method.tolist() == ["alpha", "zeta"]
    assert s.gap.tolist() == [0.0, 0.0]
    assert s.sim_mode.tolist() == ["", ""]  # optional column absent


def test_summarize__single_episode_has_undefined_ci_and_zero_variance():
    df = episodes_to_frame(_episodes()[:1])
    s = summarize(df)
    assert s.utility_var_1e3.iloc[0] == 0.0
    assert math.isnan(s.utility_ci95.iloc[0]) and math.isnan(s.utility_std.iloc[0])


def test_summarize__all_zero_utility_has_zero_gap():
    df = episodes_to_frame(_episodes())
    df["utility"] = 0.0
    assert summarize(df).gap.tolist() == [0.0, 0.0]


def test_summarize__mismatched_sequence_sets_raise_unless_allowed():
    df = episodes_to_frame(_episodes())
    df = df.drop(df[(df.method == "blbf_k3") & (df.sequence_id == 2)].index)
    with pytest.raises(MetricsError, match=r"blbf_k3 lacks 1 \(e\.g\. 2\)"):
        summarize(df)
    s = summarize(df, same_sequences=False)
    assert s.set_index("method").n_episodes.to_dict() == {"random-candidate": 3, "blbf_k3": 2}


def test_check_same_sequences__duplicate_episode_raises():
    df = episodes_to_frame(_episodes())
    with pytest.raises(MetricsError, match="duplicate episodes.*random-candidate#0"):
        check_same_sequences(pd.concat([df, df.iloc[[3]]]))


def test_summarize__missing_column_and_bad_values_are_named():
    df = episodes_to_frame(_episodes())
    with pytest.raises(MetricsError, match="missing column.*n_decisions"):
        summarize(df.drop(columns=["n_decisions"]))
    with pytest.raises(MetricsError, match="no episodes"):
        summarize(df.iloc[:0])
    bad = df.copy()
    bad.loc[4, "utility"] = float("nan")
    with pytest.raises(MetricsError, match=r"non-finite utility in row\(s\) \[4\]"):
        summarize(bad)


def test_method_order__matches_summary_order():
    df = episodes_to_frame(_episodes())
    assert method_order(df) == summarize(df).method.tolist()


def test_summarize__candidate_counts_pool_over_decisions_and_old_tables_give_nan():
    rs = [EpisodeResult("a", 0, 0.5, 1, 0.5, (0.1,), "sequence_end", candidate_counts=((10, 40),)),
          EpisodeResult("a", 1, 0.5, 3, 0.5, (0.1,) * 3, "sequence_end",
                        candidate_counts=((2, 2), (4, 4), (6, 100)))]
    s = summarize(episodes_to_frame(rs)).iloc[0]
    assert s["candidates_mean"] == pytest.approx(22 / 4) and s["candidates_max"] == 10
    assert s["candidates_generated_mean"] == pytest.approx(146 / 4) and s["candidates_generated_max"] == 100
    old = episodes_to_frame(rs).drop(columns=["n_counted", "candidates_mean", "candidates_max",
                                              "candidates_generated_mean", "candidates_generated_max"])
    assert math.isnan(summarize(old).iloc[0]["candidates_mean"])


def test_with_optimality_gaps__per_episode_and_in_the_summary():
    from packbench.bench.metrics import with_optimality_gaps

    df = episodes_to_frame([EpisodeResult(m, sid, u, 1, u, (0.01,), "sequence_end")
                            for m, sid, u in (("a", 0, 0.4), ("a", 1, 0.5), ("b", 0, 0.5), ("b", 1, 0.25))])
    g = with_optimality_gaps(df, {0: 0.5, 1: 0.5})
    assert g["opt_gap"].tolist() == pytest.approx([0.2, 0.0, 0.0, 0.5])
    s = summarize(g).set_index("method")
    assert s.loc["a", "opt_gap_mean"] == pytest.approx(0.1) and s.loc["a", "opt_gap_max"] == pytest.approx(0.2)
    assert s.loc["b", "n_optimal"] == 1 and s.loc["a", "u_star_mean"] == pytest.approx(0.5)
    assert "opt_gap_mean" not in summarize(df).columns
    with pytest.raises(MetricsError, match=r"sequence\(s\) \[1\] have no known optimum"):
        with_optimality_gaps(df, {0: 0.5})


def test_paired_difference__pairs_on_the_shared_index_with_a_normal_95_interval():
    from packbench.bench.metrics import paired_difference

    a = pd.Series([0.5, 0.6, 0.7, 0.9], index=[0, 1, 2, 3])
    b = pd.Series([0.4, 0.6, 0.5], index=[0, 1, 2])  # sequence 3 only in a: not paired
    mean, ci, n = paired_difference(a, b)
    d = np.array([0.1, 0.0, 0.2])
    assert n == 3 and mean == pytest.approx(d.mean()) and ci == pytest.approx(1.96 * d.std(ddof=1) / np.sqrt(3))
    mean, ci, n = paired_difference(a.iloc[:1], b.iloc[:1])
    assert n == 1 and mean == pytest.approx(0.1) and np.isnan(ci)
    mean, ci, n = paired_difference(a.iloc[3:], b)
    assert n == 0 and np.isnan(mean) and np.isnan(ci)


def test_paired_against__differences_counts_and_order_by_hand():
    from packbench.bench.metrics import paired_against

    df = pd.DataFrame({"method": ["a"] * 3 + ["b"] * 3 + ["c"] * 2,
                       "sequence_id": [0, 1, 2, 0, 1, 2, 0, 1],
                       "utility": [0.5, 0.6, 0.7, 0.4, 0.6, 0.9, 0.7, 0.8]})
    t = paired_against(df, "a")
    assert list(t["method"]) == ["c", "b"]  # largest difference first
    b = t[t["method"] == "b"].iloc[0]
    d = np.array([-0.1, 0.0, 0.2])
    assert (b.n, b.better, b.equal, b.worse) == (3, 1, 1, 1)
    assert b["diff"] == pytest.approx(d.mean()) and b.ci95 == pytest.approx(1.96 * d.std(ddof=1) / np.sqrt(3))
    c = t[t["method"] == "c"].iloc[0]
    assert c.n == 2 and c["diff"] == pytest.approx(0.2)  # only the sequences both finished
    with pytest.raises(MetricsError, match="no method 'z'; the table has a, b, c"):
        paired_against(df, "z")
    with pytest.raises(MetricsError, match="no column 'gap'"):
        paired_against(df, "a", "gap")
