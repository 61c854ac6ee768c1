"""Which buffered object a method packs: the per-decision record and the ordering analysis of `packbench report`."""

from types import SimpleNamespace

import pandas as pd
import pytest

from packbench.bench.picks import pick_summary, picks_frame, write_pick_report
from packbench.env.episode import volume_rank
from packbench.types import EpisodeResult


def _obs(volumes, valid):
    return SimpleNamespace(candidates=None, items=[SimpleNamespace(volume=v) for v in volumes],
                           candidates_per_item=[SimpleNamespace(n_valid=n) for n in valid])


def test_volume_rank__counts_larger_and_equal_among_the_objects_that_can_be_packed():
    obs = _obs([2.0, 5.0, 2.0, 9.0, 1.0], valid=[4, 7, 1, 0, 3])  # the 9.0 object has no candidate
    assert volume_rank(obs, 1) == (0, 1, 4)  # the largest packable
    assert volume_rank(obs, 0) == (1, 2, 4) and volume_rank(obs, 2) == (1, 2, 4)
    assert volume_rank(obs, 4) == (3, 1, 4)


def _episode(method, seq, picks):
    return EpisodeResult(method, seq, 0.5, len(picks), 0.5, (0.01,) * len(picks), "sequence_end", picks=picks)


def test_pick_summary__normalised_mid_ranks_by_phase_and_largest_first_by_hand():
    results = [
        # four decisions at progress 0, 1/4 (early), 1/2 (middle), 3/4 (late, no choice: left out)
        _episode("lfss", 0, ((0, 1, 3), (0, 2, 3), (0, 1, 2), (0, 1, 1))),
        _episode("small", 0, ((2, 1, 3), (1, 1, 2), (2, 1, 3), (0, 1, 1))),
    ]
    frame = picks_frame(results)
    assert len(frame) == 6 and set(frame["buffered"]) == {2, 3}
    table = pick_summary(frame).set_index("method")
    # lfss: ranks 0, (0 + 1/2) / 2 = 0.25, 0 -> mean 1/12; small: 1, 1, 1
    assert table.loc["lfss", "rank_norm_mean"] == pytest.approx(0.25 / 3)
    assert table.loc["lfss", "rank_norm_early"] == pytest.approx(0.125) and table.loc["lfss", "rank_norm_middle"] == 0
    assert table.loc["lfss", "largest_first"] == 1.0 and table.loc["small", "largest_first"] == 0.0
    assert table.loc["small", "rank_norm_early"] == table.loc["small", "rank_norm_middle"] == 1.0
    assert pd.isna(table.loc["small", "rank_norm_late"])
    assert list(pick_summary(frame)["method"]) == ["lfss", "small"]  # largest-first ordering on top


def test_write_pick_report__writes_table_and_plot_with_a_buffer_and_nothing_online(tmp_path):
    buffered = [_episode("lfss", s, ((0, 1, 3), (1, 1, 3), (0, 1, 2))) for s in range(3)]
    paths = write_pick_report(buffered, tmp_path, " (buffer K = 3)")
    assert set(paths) == {"ordering_csv", "ordering_md", "pick_rank"}
    assert pd.read_csv(paths["ordering_csv"])["decisions"].tolist() == [9]
    assert "| lfss | 9 |" in paths["ordering_md"].read_text() and paths["pick_rank"].stat().st_size > 1000
    online = [_episode("hm", s, ((0, 1, 1), (0, 1, 1))) for s in range(3)]
    assert write_pick_report(online, tmp_path / "online") == {}
    assert not (tmp_path / "online").exists()


@pytest.mark.slow  # a buffered evaluation: ~20 s
def test_cli_report__tables_what_a_buffered_run_packs(blockout_dataset, tmp_path):
    from click.testing import CliRunner

    from packbench.cli import main

    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["eval", "--dataset", str(blockout_dataset.root), "--method", "blbf-candidates",
                                  "--order", "lfss", "--buffer", "3", "-n", "2", "--workers", "0",
                                  "--sim-mode", "kinematic", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["report", str(out)])
    assert r.exit_code == 0, r.output
    assert "ordering.md" in r.output
    table = pd.read_csv(out / "ordering.csv")
    assert table["largest_first"].tolist() == [1.0]  # LFSS always packs a largest object
    assert (out / "pick_rank.png").exists()
