"""The ordering policy π_s: masking, permutation equivariance, checkpoints, and the buffered methods
``ours`` (π_s & π), ``pis-blbf`` (π_s & BLBF) and ``lfss-ours`` (LFSS & π)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_policy import make_box_dataset  # noqa: E402

from packbench.learned.checkpoint import CheckpointError, CheckpointMismatchError, save_checkpoint  # noqa: E402
from packbench.learned.networks import CandidateQNet, NetConfig  # noqa: E402
from packbench.learned.ordering import (  # noqa: E402
    LearnedOrder,
    OrderNetConfig,
    OrderQNet,
    load_order_net,
    order_config,
    order_weights_path,
)
from packbench.learned.policy import LearnedOrderHeuristic, LearnedPolicy, policy_config  # noqa: E402

TINY = dict(cnn_channels=(4, 4, 4), map_dim=16, point_channels=(8, 16), node_dim=16, heads=2, head_hidden=16,
            atoms=11)
TINY_PLACEMENT = dict(cnn_channels=(4, 4, 4), point_channels=(8, 16), state_dim=16, cand_dim=8, head_hidden=16,
                      atoms=11)
N_POINTS = 64


def _net(seed: int = 0, **kw) -> OrderQNet:
    return OrderQNet(OrderNetConfig(**{**TINY, "seed": seed, **kw})).eval()


def _batch(b=2, k=5, p=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    hmap = torch.rand(b, 32, 32, generator=g) * 0.2
    pts = torch.rand(b, k, p, 3, generator=g) * torch.tensor([0.1, 0.06, 0.05])
    mask = torch.ones(b, k, dtype=torch.bool)
    return hmap, pts, mask


# ----------------------------------------------------------------------------- the network
def test_order_q_net__shapes_and_masked_slots_are_minus_inf():
    hmap, pts, mask = _batch()
    mask[0, 2] = mask[1, 1:] = False
    log_p, q = _net()(hmap, pts, mask)
    assert log_p.shape == (2, 5, 11) and q.shape == (2, 5)
    assert torch.isneginf(q[~mask]).all() and torch.isfinite(q[mask]).all()
    assert torch.allclose(log_p.exp().sum(-1), torch.ones(2, 5), atol=1e-5)
    assert q[mask].min() >= 0.0 and q[mask].max() <= 10.0


def test_order_q_net__an_empty_slot_never_wins():
    net = _net(seed=3)
    hmap, pts, mask = _batch(b=3, seed=1)
    mask[0, 0] = mask[1, 4] = False
    mask[2, :] = torch.tensor([False, False, True, False, False])
    _, q_ref = net(hmap, pts, mask)
    # whatever a masked slot holds (huge values, NaN, inf) it never wins and no live Q moves
    for garbage in (1e6, float("nan"), float("inf")):
        bad = pts.clone()
        bad[~mask] = garbage
        log_p, q = net(hmap, bad, mask)
        assert mask[torch.arange(3), q.argmax(1)].all()
        assert torch.isfinite(log_p).all()
        assert torch.allclose(q[mask], q_ref[mask], atol=1e-6)
    assert int(q_ref[2].argmax()) == 2  # the only live slot


def test_order_q_net__permuting_the_buffer_permutes_q():
    net = _net(seed=5, gat_layers=2)
    rng = np.random.default_rng(0)
    for seed in range(4):
        hmap, pts, mask = _batch(b=2, k=6, seed=seed)
        mask[1, seed % 6] = False  # a masked slot travels with its object
        _, q = net(hmap, pts, mask)
        perm = torch.from_numpy(rng.permutation(6))
        _, q_perm = net(hmap, pts[:, perm], mask[:, perm])
        live = mask[:, perm]
        assert torch.equal(torch.isneginf(q_perm), ~live)
        assert torch.allclose(q_perm[live], q[:, perm][live], atol=1e-5)


def test_order_q_net__same_seed_same_weights_and_global_rng_untouched():
    state = torch.random.get_rng_state()
    a, b, c = _net(seed=1), _net(seed=1), _net(seed=2)
    assert torch.equal(torch.random.get_rng_state(), state)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_order_q_net__uses_the_placement_policys_pointnet_class():
    from packbench.learned.networks import PointNet

    assert isinstance(_net().pointnet, PointNet) and isinstance(CandidateQNet(NetConfig()).pointnet, PointNet)


def test_order_q_net__gradients_finite_with_masked_garbage_and_no_live_slot():
    net = _net().train()
    net.reset_noise()
    hmap, pts, mask = _batch(b=2, k=4)
    mask[0, 1:] = False
    mask[1, :] = False  # a state without any placeable object
    pts[~mask] = float("nan")
    log_p, _ = net(hmap, pts, mask)
    (-log_p[0, 0].sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_order_net_config__from_dict_round_trip_and_bad_heads():
    from packbench.config import ConfigError, to_dict

    cfg = OrderNetConfig(**TINY, buffer_size=5)
    assert OrderNetConfig.from_dict(to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="unknown key"):
        OrderNetConfig.from_dict({"headz": 2})
    with pytest.raises(ValueError, match="heads dividing node_dim"):
        OrderNetConfig(node_dim=10, heads=4)


# ----------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    return make_box_dataset(tmp_path_factory.mktemp("ds"))


def _env(ds, k=3, **over):
    from packbench.env.factory import env_config_for

    return env_config_for(ds, {"sim": {"mode": "kinematic"}, "buffer_size": k, "n_points": N_POINTS, **over})


def _save_pair(stem, env_cfg, trained_k=None, seed=0, placement=True):
    """A placement checkpoint at ``stem`` and π_s at ``stem-order`` (tiny random networks)."""
    if placement:
        net_cfg = NetConfig(**TINY_PLACEMENT, container=env_cfg.container, dh=env_cfg.dh, n_points=env_cfg.n_points,
                            seed=seed)
        save_checkpoint(stem, CandidateQNet(net_cfg), policy_config(env_cfg, net_cfg))
    order_cfg = OrderNetConfig(**TINY, container=env_cfg.container, dh=env_cfg.dh, n_points=env_cfg.n_points,
                               buffer_size=trained_k or env_cfg.buffer_size, seed=seed)
    save_checkpoint(order_weights_path(stem), OrderQNet(order_cfg), order_config(policy_config(env_cfg), order_cfg))
    return stem


def _first_obs(ds, env_cfg, seed=0):
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.core import PackingCore
    from packbench.env.factory import make_generator

    core = PackingCore(ds, env_cfg)
    core.reset(generate_sequences(make_generator(ds)[0], 1, seed, "test")[0], seed=seed)
    return core, core.observe("candidates")


def test_order_weights_path__sits_beside_the_placement_weights(tmp_path):
    assert order_weights_path(tmp_path / "blockout.pt") == tmp_path / "blockout-order"
    assert order_weights_path(tmp_path / "best") == tmp_path / "best-order"


def test_order_checkpoint__round_trip_gives_the_same_q(boxes, tmp_path):
    env_cfg = _env(boxes)
    stem = _save_pair(tmp_path / "p", env_cfg, seed=4)
    net, meta = load_order_net(order_weights_path(stem), policy_config(env_cfg), env_cfg.buffer_size)
    order_cfg = OrderNetConfig(**TINY, container=env_cfg.container, n_points=N_POINTS, buffer_size=3, seed=4)
    hmap, pts, mask = _batch(b=1, k=3)
    assert torch.allclose(net(hmap, pts, mask)[1], OrderQNet(order_cfg).eval()(hmap, pts, mask)[1])
    assert meta["config"]["buffer_size"] == 3 and len(meta["weights_sha256"]) == 64


def test_order_checkpoint__refuses_a_larger_buffer_and_another_container_naming_each_key(boxes, tmp_path):
    env_cfg = _env(boxes, k=3)
    stem = order_weights_path(_save_pair(tmp_path / "p", env_cfg))
    with pytest.raises(CheckpointMismatchError, match=r"buffer_size: saved 3, expected >= 5"):
        load_order_net(stem, policy_config(env_cfg), 5)
    bigger = replace(env_cfg, container=replace(env_cfg.container, sz=0.2))
    with pytest.raises(CheckpointMismatchError, match=r"\(1 key\(s\)\): env\.container: saved"):
        load_order_net(stem, policy_config(bigger), 3)
    three = r"\(3 key\(s\)\): env\.dtheta.*; env\.rotations.*; buffer_size: saved 3"
    with pytest.raises(CheckpointMismatchError, match=three):
        load_order_net(stem, policy_config(replace(env_cfg, dtheta=math.pi / 4)), 4)
    # the method's protocol: trained with a larger K, used on a smaller buffer
    assert isinstance(load_order_net(stem, policy_config(env_cfg), 2)[0], OrderQNet)


def test_order_checkpoint__weights_that_do_not_fit_the_recorded_network_are_refused(boxes, tmp_path):
    env_cfg = _env(boxes)
    stem = order_weights_path(_save_pair(tmp_path / "p", env_cfg))
    wide = OrderNetConfig(**{**TINY, "node_dim": 32}, container=env_cfg.container, n_points=N_POINTS, buffer_size=3)
    save_checkpoint(stem, OrderQNet(wide), order_config(policy_config(env_cfg), replace(wide, node_dim=16)))
    with pytest.raises(CheckpointError, match="do not fit the network its 'net' records"):
        load_order_net(stem, policy_config(env_cfg), 3)


# ----------------------------------------------------------------------------- the methods
def test_ours__buffered_without_ordering_weights_is_refused_naming_the_file_and_command(boxes, tmp_path):
    env_cfg = _env(boxes, k=3)
    stem = _save_pair(tmp_path / "p", env_cfg)
    order_weights_path(stem).with_name("p-order.pt").unlink()
    with pytest.raises(CheckpointError, match=r"p-order\.\{pt,json\}: no ordering weights \(π_s\), which 'ours' "
                                              r"needs .* K = 3; train them with `packbench train --dataset boxes "
                                              r"--set env.buffer_size=10`"):
        LearnedPolicy.for_dataset(boxes, stem, env_cfg)
    with pytest.raises(CheckpointError, match="which 'pis-blbf' needs"):
        LearnedOrderHeuristic.for_dataset(boxes, checkpoint=stem, env_config=env_cfg)
    # K = 1 has nothing to pick: no ordering weights are read
    assert LearnedPolicy.for_dataset(boxes, stem, _env(boxes, k=1)).order is None


def test_ours__buffered_packs_the_slot_pi_s_picks_at_its_best_placement(boxes, tmp_path):
    env_cfg = _env(boxes, k=3)
    policy = LearnedPolicy.for_dataset(boxes, _save_pair(tmp_path / "p", env_cfg, seed=2), env_cfg)
    assert isinstance(policy.order, LearnedOrder)
    core, obs = _first_obs(boxes, env_cfg)
    slot, row = policy.select(obs)
    assert slot == int(np.argmax(policy.order.q_values(obs)))
    c = obs.candidates_per_item[slot]
    args = [torch.from_numpy(np.asarray(a)[None]) for a in (obs.heightmap, obs.points_per_item[slot], c.actions)]
    with torch.no_grad():
        q = policy.net(args[0].float(), args[1].float(), args[2].float(), torch.from_numpy(c.mask[None]))[1][0]
    assert row == int(q.argmax()) and c.mask[row]
    core.close()


def test_lfss_ours__packs_the_largest_object_with_pi(boxes, tmp_path):
    from packbench.registry import methods

    env_cfg = _env(boxes, k=3)
    stem = _save_pair(tmp_path / "p", env_cfg, placement=True)
    order_weights_path(stem).with_name("p-order.json").unlink()  # LFSS reads no ordering weights
    m = methods.make("lfss-ours", dataset=boxes, checkpoint=str(stem), env_config=env_cfg)
    core, obs = _first_obs(boxes, env_cfg)
    vols = [it.volume for it in obs.items]
    assert m.name == "lfss-ours" and m.select(obs)[0] == int(np.argmax(vols))
    core.close()


@pytest.mark.parametrize("method_id", ["ours", "pis-blbf", "lfss-ours"])
def test_buffered_methods__keep_the_method_contract(boxes, tmp_path, method_id):
    from packbench.registry import methods
    from packbench.testing import check_method

    env_cfg = _env(boxes, k=3)
    stem = _save_pair(tmp_path / "p", env_cfg, seed=1)
    m = methods.make(method_id, dataset=boxes, checkpoint=str(stem), env_config=env_cfg)
    check_method(m, boxes, n_sequences=1, buffer=3)


def test_pis_blbf__places_pi_s_choice_with_blbf(boxes, tmp_path):
    from packbench.baselines.heuristics import BLBF
    from packbench.registry import methods

    env_cfg = _env(boxes, k=3)
    m = methods.make("pis-blbf", dataset=boxes, checkpoint=str(_save_pair(tmp_path / "p", env_cfg)), env_config=env_cfg)
    assert m.action_set == "complete" and m.needs_points and m.weights_identity() != ""
    core = _first_obs(boxes, env_cfg)[0]
    obs = core.observe(m.action_set)
    slot, row = m.select(obs)
    assert slot == int(np.argmax(m.order.q_values(obs)))
    assert (slot, row) == BLBF(order=m.order).select(obs)
    core.close()


def test_weights_identity__of_buffered_ours_follows_both_weights(boxes, tmp_path):
    env_cfg = _env(boxes, k=3)
    a = LearnedPolicy.for_dataset(boxes, _save_pair(tmp_path / "a", env_cfg, seed=1), env_cfg).weights_identity()
    _save_pair(tmp_path / "a", env_cfg, seed=2, placement=False)  # π_s retrained, π unchanged
    assert LearnedPolicy.for_dataset(boxes, tmp_path / "a", env_cfg).weights_identity() != a
    # with K = 1 only π counts, as before π_s existed
    one = _env(boxes, k=1)
    assert (LearnedPolicy.for_dataset(boxes, tmp_path / "a", one).weights_identity()
            == LearnedPolicy(tmp_path / "a", one).weights_identity())


def test_train_config__order_net_is_refused_without_a_buffer():
    from packbench.config import ConfigError
    from packbench.learned.config import TrainConfig

    with pytest.raises(ConfigError, match=r"TrainConfig.order_net: the ordering network is trained only with a buffer"):
        TrainConfig.from_dict({"order_net": {"heads": 2}})
    assert TrainConfig().order_net == {}


def test_shipped_blockout_pi_s__loads_beside_the_shipped_pi_up_to_k_10(blockout_dataset):
    from packbench.env.factory import env_config_for
    from packbench.learned.ordering import LearnedOrder

    for k in (3, 10):
        policy = LearnedPolicy.for_dataset(blockout_dataset, env_config=env_config_for(blockout_dataset,
                                                                                        {"buffer_size": k}))
        assert isinstance(policy.order, LearnedOrder) and policy.order.net.cfg.buffer_size == 10
    with pytest.raises(CheckpointMismatchError, match="buffer_size: saved 10, expected >= 11"):
        LearnedPolicy.for_dataset(blockout_dataset, env_config=env_config_for(blockout_dataset, {"buffer_size": 11}))
