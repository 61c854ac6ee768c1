"""Training environments draw from the shapes env.shapes names (the unseen-shape split)."""

from packbench.config import ShapeSplitConfig
from packbench.datasets.sequences import select_shapes


def test_env_worker__trains_on_the_seen_shapes_only(blockout_dataset):
    from packbench.learned.envs import EnvWorker

    seen = {o.name for o in select_shapes(blockout_dataset, ShapeSplitConfig("seen"))}
    worker = EnvWorker(str(blockout_dataset.root), {"shapes": {"subset": "seen"}, "sim": {"mode": "kinematic"}},
                       seed=0, stream=0)
    assert {o.name for o in worker.gen.objects} == seen
    everything = EnvWorker(str(blockout_dataset.root), {"sim": {"mode": "kinematic"}}, seed=0, stream=0)
    assert len(everything.gen.objects) == len(blockout_dataset.objects) > len(seen)


def test_validator__validates_on_the_training_shapes(blockout_dataset):
    from packbench.learned.config import TrainConfig
    from packbench.learned.validation import Validator

    seen = {o.name for o in select_shapes(blockout_dataset, ShapeSplitConfig("seen"))}
    cfg = TrainConfig(eval_episodes=3, eval_sim_mode="kinematic")
    v = Validator(blockout_dataset, {"shapes": {"subset": "seen"}}, cfg)
    v._setup()
    assert {it.object for s in v._sequences for it in s.items} <= seen


def test_run_folder__checkpoints_record_the_training_shapes(blockout_dataset, tmp_path):
    from packbench.learned.config import TrainConfig, TrainCounters
    from packbench.learned.run_folder import RunFolder

    cfg = TrainConfig(dataset=str(blockout_dataset.root), env={"shapes": {"subset": "seen", "seed": 4}})
    facts = RunFolder(tmp_path / "run", cfg, blockout_dataset).facts(TrainCounters(), 0)
    assert facts["shapes"]["subset"] == "seen" and facts["shapes"]["seed"] == 4
    assert facts["shapes"]["held_out"] and set(facts["shapes"]["held_out"]).isdisjoint(
        o.name for o in select_shapes(blockout_dataset, ShapeSplitConfig("seen", seed=4)))


def test_train_start_line__names_the_held_out_shapes(blockout_dataset, tmp_path):
    from packbench.learned.config import TrainConfig, TrainCounters
    from packbench.learned.run_folder import RunFolder
    from packbench.learned.train import _shapes_line

    n = len(blockout_dataset.objects)
    cfg = TrainConfig(dataset=str(blockout_dataset.root), env={"shapes": {"subset": "seen"}})
    shapes = RunFolder(tmp_path / "run", cfg, blockout_dataset).facts(TrainCounters(), 0)["shapes"]
    line = _shapes_line(shapes, n)
    assert line.startswith(f"{shapes['n_shapes']} of {n} objects: the seen shapes, held out ")
    assert all(name in line for name in shapes["held_out"])
    assert _shapes_line({"subset": "all", "n_shapes": n}, n) == f"{n} objects"


def test_process_env__a_raising_request_is_raised_in_the_actor_not_stored_as_an_episode(blockout_dataset):
    # a step that raises in an env worker process comes back as EnvWorkerError (as it would
    # raise with the worker in the actor's own process), never as an ended, zero-reward episode
    import pytest

    from packbench.learned.envs import EnvWorkerError, ProcessEnv

    env = ProcessEnv((str(blockout_dataset.root), {"sim": {"mode": "kinematic"}}, 0, 3))
    try:
        env.submit(("step", 0))  # no open decision: the worker raises
        with pytest.raises(EnvWorkerError, match="env worker of stream 3: RuntimeError: EnvWorker.step: no open"):
            env.take()
        env.submit(("reset", 1, False))  # the worker survives for the next request
        assert env.take().obs is not None
    finally:
        env.close()
