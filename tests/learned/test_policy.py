"""The learned method ``ours``: loading (explicit, or the shipped weights of the dataset it acts
on), refusal of mismatched checkpoints, valid and deterministic actions (buffered: test_ordering.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from packbench.config import PrepareConfig, with_overrides  # noqa: E402
from packbench.learned.checkpoint import CheckpointMismatchError, save_checkpoint  # noqa: E402
from packbench.learned.networks import CandidateQNet, NetConfig  # noqa: E402
from packbench.learned.policy import LearnedPolicy, policy_config  # noqa: E402

BOXES = ((0.06, 0.06, 0.06), (0.12, 0.06, 0.06), (0.10, 0.08, 0.04))


def make_box_dataset(root, name: str = "boxes", extents=BOXES):
    """A prepared dataset of a few boxes (closed-form shapes; the simulator check is skipped)."""
    import trimesh

    from packbench.build.prepare import prepare_dataset
    from packbench.datasets.store import load_dataset
    from packbench.types import Shape

    shapes = []
    for i, ext in enumerate(extents):
        b = trimesh.creation.box(extents=ext)
        shapes.append(Shape(f"{name}{i}", np.asarray(b.vertices), np.asarray(b.faces),
                            provenance={"kind": "procedural", "generator": "box", "extents": list(ext)}))
    cfg = with_overrides(PrepareConfig(), {"verify": {"enabled": False}})
    prepare_dataset(shapes, root / name, cfg, name=name, env_hints={"dtheta": math.pi / 2}, workers=0,
                    progress=False)
    return load_dataset(root / name)


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    return make_box_dataset(tmp_path_factory.mktemp("ds"))


def env_for(ds, **over):
    from packbench.env.factory import env_config_for

    return env_config_for(ds, {"sim": {"mode": "kinematic"}, **over})


def save_policy(path, env_cfg, ds=None, seed: int = 0):
    net_cfg = NetConfig(container=env_cfg.container, dh=env_cfg.dh, n_points=env_cfg.n_points,
                        n_candidates=env_cfg.n_candidates, seed=seed)
    extra = {"dataset_objects": [o.name for o in ds.objects]} if ds is not None else {}
    save_checkpoint(path, CandidateQNet(net_cfg), policy_config(env_cfg, net_cfg), extra)
    return path


def first_observation(ds, env_cfg, seed: int = 0):
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.core import PackingCore
    from packbench.env.factory import make_generator

    core = PackingCore(ds, env_cfg)
    seq = generate_sequences(make_generator(ds)[0], 1, seed, "test")[0]
    core.reset(seq, seed=seed)
    return core, seq


def test_learned_policy__acts_validly_under_the_mask(boxes, tmp_path):
    env_cfg = env_for(boxes)
    policy = LearnedPolicy(checkpoint=save_policy(tmp_path / "p", env_cfg), env_config=env_cfg)
    core, _ = first_observation(boxes, env_cfg)
    decisions = 0
    while not core.state.done and decisions < 12:
        obs = core.observe(policy.action_set, with_points=policy.needs_points)
        if not obs.candidates.mask.any():
            break
        slot, row = policy.select(obs)
        assert slot == 0 and obs.candidates.mask[row]
        core.commit(slot, row, obs)
        decisions += 1
    assert decisions >= 3
    core.close()


def test_learned_policy__refuses_a_mismatched_checkpoint_naming_the_key(boxes, tmp_path):
    env_cfg = env_for(boxes)
    ckpt = save_policy(tmp_path / "p", env_cfg)
    with pytest.raises(CheckpointMismatchError, match=r"env\.dtheta"):
        LearnedPolicy(checkpoint=ckpt, env_config=replace(env_cfg, dtheta=math.pi / 4))
    with pytest.raises(CheckpointMismatchError, match=r"env\.n_points: saved 1024, expected 512"):
        LearnedPolicy(checkpoint=ckpt, env_config=replace(env_cfg, n_points=512))
    with pytest.raises(CheckpointMismatchError, match=r"env\.container"):
        LearnedPolicy(checkpoint=ckpt, env_config=replace(env_cfg, container=replace(env_cfg.container, sz=0.2)))


def test_learned_policy__is_deterministic(boxes, tmp_path):
    from packbench.bench.runner import run_episode

    env_cfg = env_for(boxes)
    ckpt = save_policy(tmp_path / "p", env_cfg, seed=3)
    core, seq = first_observation(boxes, env_cfg)
    runs = [run_episode(core, LearnedPolicy(checkpoint=ckpt, env_config=env_cfg), "ours", seq, seed=11)
            for _ in range(2)]
    assert runs[0].placements == runs[1].placements and runs[0].n_packed > 0
    core.close()


def test_learned_policy__loads_the_online_net_of_a_training_checkpoint(boxes, tmp_path):
    from packbench.learned.rainbow import Learner

    env_cfg = env_for(boxes)
    net_cfg = NetConfig(container=env_cfg.container, dh=env_cfg.dh, seed=5)
    learner = Learner(net_cfg)
    save_checkpoint(tmp_path / "last", learner, policy_config(env_cfg, net_cfg))
    policy = LearnedPolicy(checkpoint=tmp_path / "last", env_config=env_cfg)
    for k, v in learner.online.state_dict().items():
        assert torch.equal(policy.net.state_dict()[k], v)


def test_learned_policy__for_dataset_loads_the_weights_named_after_the_dataset(boxes, tmp_path):
    from packbench.learned.checkpoint import CheckpointError
    from packbench.registry import methods

    env_cfg = env_for(boxes)
    weights = tmp_path / "weights"
    save_policy(weights / "aaa", env_cfg, boxes, seed=2)  # fits the environment too, and holds its objects
    with pytest.raises(CheckpointError, match="no shipped weights for dataset 'boxes' \\(have: aaa\\)"):
        LearnedPolicy.for_dataset(boxes, env_config=env_cfg, weights_dir=weights)
    save_policy(weights / "boxes", env_cfg, boxes, seed=1)
    assert LearnedPolicy.for_dataset(boxes, env_config=env_cfg, weights_dir=weights).source.name == "boxes"
    made = methods.make("ours", dataset=boxes, env_config=env_cfg, weights_dir=weights)
    assert made.source.name == "boxes" and made.env_config == env_cfg
    # without an environment the dataset's own is used (container and hints), and must fit
    assert LearnedPolicy.for_dataset(boxes, weights_dir=weights).env_config.dtheta == env_cfg.dtheta
    save_policy(weights / "boxes", replace(env_cfg, dtheta=math.pi / 4), boxes)
    with pytest.raises(CheckpointMismatchError, match=r"env\.dtheta"):
        LearnedPolicy.for_dataset(boxes, env_config=env_cfg, weights_dir=weights)
    # an explicit checkpoint wins over the shipped one
    other = save_policy(tmp_path / "other", env_cfg, seed=3)
    assert LearnedPolicy.for_dataset(boxes, other, env_cfg, weights_dir=weights).source == other


def test_weights_identity__follows_the_weights_not_the_path(boxes, tmp_path):
    from packbench.bench.runner import _method_identity

    env_cfg = env_for(boxes)
    first = _method_identity(LearnedPolicy(save_policy(tmp_path / "a", env_cfg, seed=1), env_cfg))
    assert len(first) == 16
    assert _method_identity(LearnedPolicy(tmp_path / "a.pt", env_cfg)) == first  # suffix or stem: same
    save_policy(tmp_path / "copy", env_cfg, seed=1)  # same weights under another name
    assert _method_identity(LearnedPolicy(tmp_path / "copy", env_cfg)) == first
    save_policy(tmp_path / "a", env_cfg, seed=2)  # retrained in place
    assert _method_identity(LearnedPolicy(tmp_path / "a", env_cfg)) != first


def test_learned_policy__is_registered_as_ours(boxes, tmp_path):
    from packbench.registry import methods

    env_cfg = env_for(boxes)
    m = methods.make("ours", dataset=boxes, checkpoint=str(save_policy(tmp_path / "p", env_cfg)), env_config=env_cfg)
    assert isinstance(m, LearnedPolicy) and m.action_set == "candidates" and m.needs_points


def test_for_dataset__missing_weights_name_both_ways_on(blockout_dataset, tmp_path):
    from packbench.learned.checkpoint import CheckpointError
    from packbench.learned.policy import LearnedPolicy

    with pytest.raises(CheckpointError, match=r"no shipped weights for dataset 'blockout'.*--checkpoint.*--weights"):
        LearnedPolicy.for_dataset(blockout_dataset, weights_dir=tmp_path)
