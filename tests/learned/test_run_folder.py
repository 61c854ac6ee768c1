"""The run folder: metrics.csv and the TensorBoard note, progress rows, replay files on resume."""

import sys
import time

import numpy as np
import pytest

from packbench.learned.config import TrainConfig, TrainCounters
from packbench.learned.run_folder import MetricsLog, Progress, RunFolder
from packbench.learned.schedule import Schedule


def test_metrics_log__says_once_when_tensorboard_is_missing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # makes the import fail
    lines = []
    log = MetricsLog(tmp_path, lines.append)
    log.write({"wall_s": 1.0, "env_steps": 3, "loss": 0.5, "not_a_column": 1})
    log.write({"wall_s": 2.0, "env_steps": 4})
    log.close()
    assert len(lines) == 1 and "TensorBoard is not installed" in lines[0] and "packbench[learned]" in lines[0]
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    assert rows[0] == ",".join(MetricsLog.COLUMNS) and len(rows) == 3 and rows[1].startswith("1.0,3,,")


def test_progress__rows_have_the_metrics_columns_and_wall_time_adds_up_over_resumes():
    counters = TrainCounters(env_steps=10, wall_s=100.0)
    progress = Progress(counters, 5, Schedule(TrainConfig(teacher=None)))
    time.sleep(0.05)
    counters.env_steps = 30
    progress.note_update({"loss": 1.5, "q_taken": 2.0, "loss_unweighted": 9.0})
    row = progress.row(counters, 7, replay_size=25)
    assert set(row) | {"val_utility"} == set(MetricsLog.COLUMNS)
    assert 100.05 <= counters.wall_s < 101.0 and row["wall_s"] == round(counters.wall_s, 1)
    assert 0 < row["env_steps_per_s"] <= 20 / 0.05 and row["loss"] == 1.5 and row["margin_loss"] is None
    assert row["teacher_prob"] == 0.0 and row["replay_size"] == 25


def test_progress__order_metrics_fill_their_own_columns():
    progress = Progress(TrainCounters(), 0, Schedule(TrainConfig(teacher=None)))
    progress.note_update({"loss": 1.5, "q_taken": 2.0}, {"loss": 0.25, "q_taken": 0.5, "margin_loss": 0.125})
    row = progress.row(TrainCounters(), 1, replay_size=0)
    assert (row["loss"], row["order_loss"], row["order_q_taken"], row["order_margin_loss"]) == (1.5, 0.25, 0.5, 0.125)
    progress.note_update({"loss": 1.0, "q_taken": 2.0})  # an update without π_s keeps its last figures
    assert progress.row(TrainCounters(), 2, replay_size=0)["order_loss"] == 0.25


def test_progress__margin_columns_end_with_the_demo_anneal_ramp():
    progress = Progress(TrainCounters(), 0, Schedule(TrainConfig(pretrain_updates=10, demo_anneal=5)))
    progress.note_update({"loss": 1.5, "q_taken": 2.0, "margin_loss": 0.01}, {"loss": 0.2, "margin_loss": 0.02})
    early = progress.row(TrainCounters(), 14, 0)  # update 15 still has the term (weight 1/5)
    assert (early["margin_loss"], early["order_margin_loss"]) == (0.01, 0.02)
    late = progress.row(TrainCounters(), 15, 0)
    assert late["margin_loss"] is None and late["order_margin_loss"] is None and late["loss"] == 1.5


def test_metrics_log__a_resumed_file_keeps_its_own_header(tmp_path):
    (tmp_path / "metrics.csv").write_text("wall_s,env_steps,loss\n1.0,3,0.5\n")
    log = MetricsLog(tmp_path, lambda line: None)
    log.write({"wall_s": 2.0, "env_steps": 4, "loss": 0.25, "order_loss": 9.0})
    log.close()
    assert (tmp_path / "metrics.csv").read_text().splitlines() == ["wall_s,env_steps,loss", "1.0,3,0.5", "2.0,4,0.25"]


def _memory(seed=0):
    from packbench.config import EnvConfig
    from packbench.learned.rainbow import RainbowConfig
    from packbench.learned.replay import placement_memory

    cfg = TrainConfig(replay_capacity=20, demo_capacity=10, learner_points=4, seed=seed)
    return placement_memory(cfg, RainbowConfig(n_step=1), EnvConfig(dh=0.1, n_candidates=6),
                            lambda k: np.zeros((len(k), 4, 3), np.float32))


def _fill(memory, steps):
    grid = memory.replay.map_shape
    for t in range(steps):
        mask = np.array([True, True, False, False, False, False])
        cand = np.zeros((6, 4), np.float32)
        for buf in memory.buffers().values():
            buf.add(0, np.zeros(grid), np.array([0, 0, 0]), cand, mask, 1, 1.0, t % 3 == 2)


@pytest.mark.parametrize("stale", [False, True])
def test_run_folder__loads_replay_files_only_when_all_match_the_checkpoint(tmp_path, stale):
    from packbench.learned.config import PLACEMENT

    cfg = TrainConfig(dataset="boxes")
    run = RunFolder(tmp_path / "run", cfg, dataset=None)
    saved = _memory()
    _fill(saved, 5)
    extra = {}
    for kind, buf in saved.buffers().items():
        buf.save(run.path / f"{kind}.npz")
        extra[kind] = {"saved": True, "steps_added": buf.steps_added}
    if stale:  # demo.npz written, the checkpoint from an earlier moment
        extra["demo"]["steps_added"] = 4
    fresh, lines = {PLACEMENT: _memory()}, []
    run.load_memories(fresh, extra, lines.append)
    loaded = fresh[PLACEMENT]
    if stale:
        assert len(loaded.replay) == 0 and len(loaded.demo) == 0 and "demo.npz is from another moment" in lines[0]
    else:
        assert loaded.replay.steps_added == 5 and loaded.demo.steps_added == 5 and not lines
