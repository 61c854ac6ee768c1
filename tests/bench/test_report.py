"""Result tables parse back and plots are readable, non-blank PNGs."""

import subprocess
import sys
import warnings

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from packbench.bench.metrics import MetricsError, episodes_to_frame, summarize
from packbench.bench.report import format_table, plot_report, read_summary, write_report, write_tables
from packbench.types import EpisodeResult


def _frame() -> pd.DataFrame:
    """The 2 x 3 episode set of test_metrics: random-candidate (u = .5 .6 .7) beats blbf_k3 (.3 .3 .6)."""
    rows = [
        ("random-candidate", [0.5, 0.6, 0.7], [10, 12, 14], [0.01, 0.02, 0.03]),
        ("blbf_k3", [0.3, 0.3, 0.6], [5, 6, 7], [0.5, 1.0, 2.0]),
    ]
    results = [
        EpisodeResult(m, sid, u, n, u + 0.05, (t,) * n, "sequence_end", seed=sid)
        for m, us, ns, ts in rows
        for sid, (u, n, t) in enumerate(zip(us, ns, ts))
    ]
    return episodes_to_frame(results)


def _big_frame(n: int = 40) -> pd.DataFrame:
    """3 methods x n episodes with spread-out utilities and decision times over 3 decades."""
    rng = np.random.default_rng(7)
    results = []
    for k, (m, scale) in enumerate((("hm", 1e-3), ("blbf", 1e-2), ("random", 1.0))):
        for sid in range(n):
            n_packed = int(rng.integers(5, 30))
            u = float(np.clip(0.02 * n_packed + rng.normal(0, 0.03) - 0.05 * k, 0, 0.88))
            times = tuple(scale * rng.uniform(0.5, 2.0, n_packed))
            results.append(EpisodeResult(m, sid, u, n_packed, u * 1.1, times, "sequence_end"))
    return episodes_to_frame(results)


def test_write_tables__csv_round_trips(tmp_path):
    summary = summarize(_frame())
    paths = write_tables(summary, tmp_path / "run")
    assert set(paths) == {"csv", "md", "tex"} and all(p.is_file() for p in paths.values())
    pd.testing.assert_frame_equal(read_summary(paths["csv"]), summary, check_exact=True)
    assert not list((tmp_path / "run").glob(".*.tmp"))  # atomic writes leave no temporaries


def test_read_summary__keeps_literal_method_names_and_nan_ci(tmp_path):
    df = _frame()
    df["method"] = df["method"].map({"random-candidate": "NA", "blbf_k3": "null"})
    summary = summarize(df.groupby("method").head(1))  # one episode each: CI undefined
    back = read_summary(write_tables(summary, tmp_path)["csv"])
    assert back.method.tolist() == summary.method.tolist() == ["NA", "null"]
    assert back.utility_ci95.isna().all()


def test_write_tables__markdown_has_header_and_one_row_per_method(tmp_path):
    md = write_tables(summarize(_frame()), tmp_path)["md"].read_text(encoding="utf-8")
    lines = md.strip().splitlines()
    assert lines[0].startswith("| Method | Utility (%) |") and "Gap (%)" in lines[0]
    assert set(lines[1].replace("|", "").split()) <= {":---", "---:"}
    assert len(lines) == 2 + 2
    n_cols = lines[0].count("|")
    assert all(line.count("|") == n_cols for line in lines)
    best, other = lines[2].split(" | "), lines[3].split(" | ")
    assert best[0] == "| random-candidate" and best[1] == "**60.00**" and best[2] == "±11.32"
    assert other[1] == "40.00" and other[3] == "33.33"  # utility %, gap %
    assert other[4] == "20.00" and best[4] == "6.667"  # variance in units of 1e-3


def test_write_tables__latex_booktabs_bold_best_and_escaped(tmp_path):
    tex = write_tables(summarize(_frame()), tmp_path)["tex"].read_text(encoding="utf-8")
    for rule in (r"\toprule", r"\midrule", r"\bottomrule", r"\begin{tabular}{lrrrrrrrr}", r"\end{tabular}"):
        assert rule in tex
    rows = [line for line in tex.splitlines() if line.endswith(r"\\")]
    assert len(rows) == 3  # header + 2 methods
    assert all(r.count(" & ") == 8 for r in rows)
    assert rows[1].startswith(r"random-{}candidate & \textbf{60.00} & $\pm$11.32 & 0.00")
    assert rows[2].startswith(r"blbf\_k3 & 40.00 &")
    assert tex.count(r"\textbf") == 1
    body = tex.split(r"\midrule")[1]
    assert "%" not in body.replace(r"\%", "")  # an unescaped % would comment out the row


def test_write_tables__tied_best_methods_are_both_bold(tmp_path):
    df = _frame()
    df.loc[df.method == "blbf_k3", "utility"] = [0.7, 0.5, 0.6]
    tex = write_tables(summarize(df), tmp_path)["tex"].read_text()
    assert tex.count(r"\textbf{60.00}") == 2


def test_format_table__aligned_plain_text():
    text = format_table(summarize(_frame()))
    lines = text.splitlines()
    assert len(lines) == 4 and set(lines[1]) <= {"-", " "}
    assert lines[0].split()[:3] == ["method", "util%", "CI95%"]
    assert lines[2].startswith("random-candidate") and lines[3].startswith("blbf_k3")
    # Numeric columns are right-aligned: the utility values end where the header does.
    end = lines[0].index("util%") + len("util%")
    assert lines[2][:end].endswith("60.00") and lines[3][:end].endswith("40.00")
    assert "0.0211" in lines[2] and "+-11.32" in lines[2]  # (0.1 + 0.24 + 0.42) s / 36 decisions
    text.encode("ascii")  # any console can print it


def test_write_tables__rejects_non_summary(tmp_path):
    with pytest.raises(MetricsError, match="missing column"):
        write_tables(_frame(), tmp_path)


def _check_png(path, min_bytes=8000):
    assert path.is_file() and path.stat().st_size > min_bytes, path
    with Image.open(path) as img:
        img.load()
        w, h = img.size
        pixels = np.asarray(img.convert("L"), dtype=np.float64)
    assert 500 <= w <= 3000 and 300 <= h <= 2000, (path, w, h)
    assert pixels.std() > 5.0, path  # not blank


def test_plot_report__three_readable_pngs(tmp_path):
    paths = plot_report(_big_frame(), tmp_path / "figs")
    names = ["utility_distribution.png", "utility_vs_packed.png", "decision_time.png"]
    assert [p.name for p in paths] == names
    for p in paths:
        _check_png(p)


def test_plot_report__is_deterministic_and_headless(tmp_path):
    df = _frame()
    first = [p.read_bytes() for p in plot_report(df, tmp_path / "a")]
    second = [p.read_bytes() for p in plot_report(df, tmp_path / "b")]
    assert first == second


def test_plot_report__skips_decision_time_without_times(tmp_path):
    df = _frame()
    df["decision_time_mean_s"] = np.nan
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        paths = plot_report(df, tmp_path)
    assert [p.name for p in paths] == ["utility_distribution.png", "utility_vs_packed.png"]
    assert any("decision_time.png" in str(w.message) for w in caught)


def test_write_report__tables_and_plots_together(tmp_path):
    summary, paths = write_report(_frame(), tmp_path)
    assert summary.method.tolist() == ["random-candidate", "blbf_k3"]
    assert {"csv", "md", "tex", "utility_distribution", "utility_vs_packed", "decision_time"} == set(paths)


def test_report__import_does_not_load_matplotlib():
    code = "import sys, packbench.bench.report; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_format_table__shows_mean_and_max_candidate_counts():
    rs = [EpisodeResult("a", 0, 0.5, 2, 0.5, (0.1, 0.1), "sequence_end", candidate_counts=((10, 40), (20, 321)))]
    text = format_table(summarize(episodes_to_frame(rs)))
    head, _, row = text.splitlines()[:3]
    assert "cand" in head and "cand-max" in head and "15.00" in row and "321" in row
