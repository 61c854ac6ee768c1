"""The learned policy in the ablations' action spaces: the space is part of the checkpoint check,
the ``ours-<space>`` methods and their weights names, and training + export in a space."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from packbench.learned.checkpoint import CheckpointError, CheckpointMismatchError  # noqa: E402
from packbench.learned.policy import LearnedPolicy, weights_name  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_policy import env_for, make_box_dataset, save_policy  # noqa: E402
from test_train import quick  # noqa: E402


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    return make_box_dataset(tmp_path_factory.mktemp("ds"))


def test_learned_policy__refuses_a_checkpoint_of_another_action_space(boxes, tmp_path):
    inline = env_for(boxes, action_space="inline")
    ckpt = save_policy(tmp_path / "inline", inline)
    assert LearnedPolicy(ckpt, inline).env_config.action_space == "inline"
    with pytest.raises(CheckpointMismatchError, match=r"env\.action_space: saved 'inline', expected 'candidates'"):
        LearnedPolicy(ckpt, env_for(boxes))
    with pytest.raises(CheckpointMismatchError, match=r"env\.action_space: saved 'candidates', expected 'orientation'"):
        LearnedPolicy(save_policy(tmp_path / "main", env_for(boxes)), env_for(boxes, action_space="orientation"))


def test_learned_policy__reads_a_checkpoint_without_an_action_space_as_trained_on_the_candidates(boxes, tmp_path):
    ckpt = save_policy(tmp_path / "old", env_for(boxes))
    meta_path = tmp_path / "old.json"
    meta = json.loads(meta_path.read_text())
    del meta["config"]["env"]["action_space"]  # as written before the field existed
    meta_path.write_text(json.dumps(meta))
    assert LearnedPolicy(ckpt, env_for(boxes)).net is not None
    with pytest.raises(CheckpointMismatchError, match=r"env\.action_space: saved 'candidates', expected 'inline'"):
        LearnedPolicy(ckpt, env_for(boxes, action_space="inline"))


def test_ours_space__is_refused_in_an_environment_of_another_space(boxes, tmp_path):
    from packbench.registry import methods

    ckpt = str(save_policy(tmp_path / "p", env_for(boxes, action_space="inline")))
    with pytest.raises(ValueError, match=r"ours-inline acts in action space 'inline'.*--set env\.action_space=inline"):
        methods.make("ours-inline", dataset=boxes, checkpoint=ckpt, env_config=env_for(boxes))
    made = methods.make("ours-inline", dataset=boxes, checkpoint=ckpt, env_config=env_for(boxes, action_space="inline"))
    assert made.name == "ours-inline" and made.action_set == "candidates"


def test_ours_space__loads_its_own_shipped_weights_and_never_the_main_ones(boxes, tmp_path):
    from packbench.registry import methods

    weights = tmp_path / "weights"
    save_policy(weights / "boxes", env_for(boxes), boxes)  # the main weights only
    env = env_for(boxes, action_space="heuristics")
    with pytest.raises(CheckpointError, match=r"no shipped weights for dataset 'boxes' in action space 'heuristics' "
                                              r"\('boxes-heuristics'\) \(have: boxes\).*env\.action_space=heuristics"):
        methods.make("ours-heuristics", dataset=boxes, env_config=env, weights_dir=weights)
    save_policy(weights / weights_name("boxes", "heuristics"), env, boxes)
    made = methods.make("ours-heuristics", dataset=boxes, env_config=env, weights_dir=weights)
    assert made.source.name == "boxes-heuristics"
    # plain `ours` in that space is the same policy
    assert methods.make("ours", dataset=boxes, env_config=env, weights_dir=weights).source.name == "boxes-heuristics"


def test_make_method__refuses_a_resolution_complete_heuristic_in_another_space(boxes):
    from packbench.bench.runner import make_method

    env = env_for(boxes, action_space="orientation")
    with pytest.raises(ValueError, match="'hm-v0' scans the resolution-complete set itself"):
        make_method("hm", boxes, env)
    assert make_method("hm-candidates", boxes, env).action_set == "candidates"


def test_env_worker__offers_the_spaces_rows_and_the_teacher_picks_one_of_them(boxes):
    from packbench.env.action_spaces import action_rows
    from packbench.learned.envs import EnvWorker

    worker = EnvWorker(str(boxes.root), {"action_space": "orientation", "sim": {"mode": "kinematic"}}, 0, 0,
                       "hm-candidates")
    try:
        obs = worker.reset(0, use_teacher=True).obs
        o = worker._obs
        item = o.buffer[0]
        want = action_rows("orientation", o.heightmap, worker.core.object_maps(item), worker.core.thetas,
                           worker.cfg, worker.core.com_height(item))
        assert np.array_equal(obs["candidates"], want.actions) and 1 <= want.n_valid <= len(worker.core.thetas)
        assert obs["mask"][obs["teacher_row"]]
    finally:
        worker.close()


def test_train__in_an_action_space_trains_there_and_exports_under_its_name(boxes, tmp_path):
    from packbench.learned.checkpoint import read_checkpoint_meta
    from packbench.learned.train import export_policy, train
    from packbench.registry import methods

    summary = train(quick(boxes, steps=200, demo_steps=100, pretrain_updates=5, env={"action_space": "inline"}),
                    tmp_path / "run", log=lambda m: None)
    assert summary["updates"] > 0
    assert read_checkpoint_meta(tmp_path / "run" / "checkpoints" / "last")["config"]["env"]["action_space"] == "inline"
    pt, js = export_policy(tmp_path / "run", tmp_path / "weights")
    assert pt.name == "boxes-inline.pt" and js.name == "boxes-inline.json"
    env = env_for(boxes, action_space="inline")
    assert methods.make("ours-inline", dataset=boxes, env_config=env, weights_dir=tmp_path / "weights").source == \
        tmp_path / "weights" / "boxes-inline"
    with pytest.raises(CheckpointMismatchError, match="action_space"):
        methods.make("ours", dataset=boxes, checkpoint=str(tmp_path / "weights" / "boxes-inline"),
                     env_config=env_for(boxes))


def test_shipped_weights__tells_ablation_weights_by_their_saved_space_not_their_name(boxes, tmp_path):
    from packbench.learned.policy import shipped_weights

    weights = tmp_path / "weights"
    save_policy(weights / "boxes", env_for(boxes), boxes)
    save_policy(weights / "boxes-inline", env_for(boxes, action_space="inline"), boxes)
    save_policy(weights / "shelf-inline", env_for(boxes), boxes)  # a dataset named *-inline, candidates space
    assert sorted(shipped_weights(weights)) == ["boxes", "boxes-inline", "shelf-inline"]
    assert sorted(shipped_weights(weights, ablations=False)) == ["boxes", "shelf-inline"]
