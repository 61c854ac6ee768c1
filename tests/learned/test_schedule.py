"""The training schedule: learning start, replay-ratio throttle, phases, validation and budgets."""

import pytest

from packbench.config import ConfigError
from packbench.learned.config import TrainConfig
from packbench.learned.schedule import Schedule


def sched(**over) -> Schedule:
    base = dict(teacher="hm-candidates", demo_steps=300, pretrain_updates=50, warmup_steps=100, batch_size=16,
                replay_ratio=4.0, workers=0, sync_envs=2, n_step=3, eval_every=20, eval_episodes=4)
    return Schedule(TrainConfig(**{**base, **over}))


def test_schedule__learning_starts_after_the_demonstrations_or_the_warm_up():
    assert sched().learning_start == 300 and sched().pretrain == 50
    assert sched(teacher=None).learning_start == 100 and sched(teacher=None).pretrain == 0
    assert sched(teacher=None, warmup_steps=10).learning_start == 64  # at least 4 batches


def test_schedule__updates_follow_the_replay_ratio_in_closed_form():
    s = sched()
    assert s.updates_allowed(299) == 0
    assert s.updates_allowed(300) == 50  # the pretraining updates are due at once
    assert s.updates_allowed(340) == pytest.approx(50 + 40 * 4.0 / 16)
    assert s.update_due(340, 59, sampleable=300) and not s.update_due(340, 60, sampleable=300)
    assert not s.update_due(340, 0, sampleable=15)  # a batch needs batch_size sampleable transitions
    assert sched(workers=2).update_due(340, 65, sampleable=300)  # asynchronous: twice the slack
    # the throttle: pretraining earns no steps, each learned update batch / ratio steps, + n + 1 per env
    assert s.steps_allowed(50) == 300 + 2 * 4 and s.steps_allowed(58) == 300 + 8 * 4 + 2 * 4


def test_schedule__phases_teacher_share_and_margin():
    s = sched(teacher_mix=0.25, margin_every=3)
    assert s.phase(120, 0) == "demonstrations 120/300 env steps"
    assert s.phase(300, 10) == "pretraining 10/50 updates" and s.phase(320, 50) == "learning"
    assert sched(teacher=None).phase(5, 0) == "warm-up 5/100 env steps"
    assert s.teacher_prob(299) == 1.0 and s.teacher_prob(300) == 0.25
    assert [s.margin_due(u) for u in range(6)] == [False, False, True, False, False, True]  # update u + 1
    assert not sched(teacher=None).margin_due(2) and not sched(demo_weight=0.0).margin_due(0)


def test_schedule__demo_anneal_ramps_the_margin_weight_to_zero_after_pretraining():
    assert [sched().margin_scale(u) for u in (0, 50, 10_000)] == [1.0, 1.0, 1.0]  # 0: constant
    s = sched(demo_anneal=20)  # pretraining ends at update 50
    ramp = [s.margin_scale(u) for u in (0, 49, 50, 55, 60, 69, 70, 500)]
    assert ramp == pytest.approx([1, 1, 1, 0.75, 0.5, 0.05, 0, 0])
    assert s.margin_due(69) and not s.margin_due(70) and not s.margin_due(500)
    assert "margin weight falls to 0 over 20 updates" in s.describe() and "falls" not in sched().describe()
    with pytest.raises(ConfigError, match="demo_anneal"):
        TrainConfig(demo_anneal=-1)


def test_schedule__validation_cadence_and_budgets():
    s = sched()
    assert s.eval_due(20, None) and s.eval_due(50, 40)  # every eval_every, and when pretraining ends
    assert not s.eval_due(20, 20) and not s.eval_due(0, None) and not s.eval_due(21, None)
    assert not sched(eval_episodes=0).eval_due(20, None)
    assert sched(steps=100).budget_left(99, 1e9) and not sched(steps=100).budget_left(100, 0.0)
    assert not sched(hours=0.5).budget_left(0, 1800.0) and sched().budget_left(10**9, 1e12)


def test_schedule__describe_says_when_the_budget_ends_before_the_first_update():
    assert "ends before the first update" in sched(steps=200).describe()
    plan = sched(steps=5000, hours=1.0).describe()
    assert "5000 env steps and 1 h" in plan and "hm-candidates demonstrates the first 300" in plan
    assert "ends before" not in plan
    assert "no update ran" in sched().no_update_note(0) and sched().no_update_note(3) == ""
