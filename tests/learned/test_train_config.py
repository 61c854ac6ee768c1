"""TrainCounters: the typed run counters a checkpoint saves and a resume restores."""

import json

import pytest

from packbench.config import ConfigError
from packbench.learned.config import TrainCounters


def test_train_counters__json_round_trip_is_exact():
    c = TrainCounters(env_steps=12, episodes=3, next_index=5, next_stream=4, wall_s=1.25, best_val=0.7,
                      val_utility=0.6, val_teacher=0.65, margin_updates=9, last_eval_updates=40)
    assert TrainCounters.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_train_counters__reads_older_checkpoints_and_refuses_unknown_keys():
    older = {"env_steps": 3004, "episodes": 94, "next_index": 96, "next_stream": 2, "wall_s": 211.2,
             "best_val": 0.63, "val_utility": 0.63, "val_teacher": 0.66, "margin_updates": 307}
    c = TrainCounters.from_dict(older)
    assert c.env_steps == 3004 and c.last_eval_updates is None
    with pytest.raises(ConfigError, match="unknown key"):
        TrainCounters.from_dict({**older, "_last_eval_updates": 3})


def test_train_config__takes_a_buffer_for_joint_training_and_refuses_a_bad_size():
    from packbench.learned.config import TrainConfig

    assert TrainConfig(env={"buffer_size": 3}, order_net={"heads": 2}).env["buffer_size"] == 3
    for bad, why in ((0, "EnvConfig.buffer_size: 0 must be >= 1"), (2.5, "env.buffer_size: expected int"),
                     (True, "env.buffer_size: expected an integer")):
        with pytest.raises(ConfigError, match=why):
            TrainConfig(env={"buffer_size": bad})


def test_train_config__teacher_order_needs_a_teacher_a_buffer_and_a_known_order():
    from packbench.learned.config import TrainConfig

    assert TrainConfig(env={"buffer_size": 3}, teacher_order="lfss").teacher_order == "lfss"
    with pytest.raises(ConfigError, match="teacher_order: 'lfss' orders a teacher's buffer; this run has no buffer"):
        TrainConfig(teacher_order="lfss")
    with pytest.raises(ConfigError, match="this run has no teacher"):
        TrainConfig(env={"buffer_size": 3}, teacher=None, teacher_order="lfss")
    with pytest.raises(ConfigError, match="unknown order 'biggest'; known: joint, lfss, random"):
        TrainConfig(env={"buffer_size": 3}, teacher_order="biggest")


def test_make_teacher__gives_the_heuristic_its_ordering_and_refuses_what_it_cannot_take(blockout_dataset):
    from packbench.baselines.ordering import LFSS
    from packbench.learned.demos import make_teacher

    ds = blockout_dataset
    assert isinstance(make_teacher("blbf-candidates", ds, "lfss").order, LFSS)
    assert make_teacher("blbf-candidates", ds).order is None
    with pytest.raises(ValueError, match="must score the candidates"):
        make_teacher("blbf", ds)
    with pytest.raises(ValueError, match="teacher 'ours' takes no buffer ordering"):
        make_teacher("ours", ds, "lfss")
