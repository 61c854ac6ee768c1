"""C51 projection, masked double-Q targets, the whole loss in one step, a second network, state round trip."""

import dataclasses

import numpy as np
import pytest
import torch

from packbench.learned.demos import margin_loss, same_placement
from packbench.learned.networks import CandidateQNet, NetConfig
from packbench.learned.rainbow import PLACEMENT, DemoLoss, Learner, RainbowConfig, project_distribution
from packbench.learned.replay import TransitionBatch

NET = NetConfig(cnn_channels=(8, 8, 8), point_channels=(16, 32), state_dim=32, cand_dim=16,
                head_hidden=32, atoms=11, v_min=0.0, v_max=10.0)
B, N, P, MAP = 6, 12, 32, (8, 8)




def _batch(seed=0, done=None, next_valid=None):
    rng = np.random.default_rng(seed)

    def state():
        cand = np.zeros((B, N, 4), np.float32)
        mask = np.zeros((B, N), bool)
        for k in range(B):
            v = int(rng.integers(2, N))
            cand[k, :v] = rng.random((v, 4)) * [6.28, 0.3, 0.3, 0.2]
            mask[k, :v] = True
        return (rng.random((B, *MAP), np.float32) * 0.2, rng.random((B, P, 3), np.float32) * 0.08,
                cand, mask)

    s, s2 = state(), state()
    if next_valid is not None:
        s2[3][:] = s2[3] & next_valid[:, None]
    return TransitionBatch(
        *s, action=np.zeros(B, np.int64), reward=rng.random(B).astype(np.float32) * 3,
        gamma_n=np.full(B, 0.99**3, np.float32),
        done=np.zeros(B, bool) if done is None else done, next_heightmap=s2[0],
        next_points=s2[1], next_candidates=s2[2], next_mask=s2[3],
        weights=np.ones(B, np.float32), indices=np.arange(B))


def test_project_distribution__hand_computed_small_case():
    support = torch.arange(5, dtype=torch.float32)  # atoms 0..4, spacing 1
    probs = torch.tensor([[0.2, 0.3, 0.5, 0.0, 0.0]] * 4)
    rewards = torch.tensor([0.5, 2.25, 10.0, -1.0])
    gamma = torch.full((4,), 0.5)
    terminal = torch.tensor([False, True, False, False])
    out = project_distribution(probs, rewards, gamma, terminal, support)
    # Row 0: r + 0.5 z = (0.5, 1, 1.5) carrying (0.2, 0.3, 0.5).
    np.testing.assert_allclose(out[0], [0.1, 0.1 + 0.3 + 0.25, 0.25, 0, 0], atol=1e-6)
    # Row 1: terminal -> all mass at r = 2.25, split 0.75 / 0.25 between atoms 2 and 3.
    np.testing.assert_allclose(out[1], [0, 0, 0.75, 0.25, 0], atol=1e-6)
    # Rows 2, 3: clipped to the support's ends.
    np.testing.assert_allclose(out[2], [0, 0, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(out[3], [1, 0, 0, 0, 0], atol=1e-6)


def _deterministic_learner(**kw):
    """Noise-free nets (sigma 0), so the expected target can be computed outside update()."""
    learner = Learner(dataclasses.replace(NET, noisy_std=0.0), RainbowConfig(**kw))
    with torch.no_grad():  # make the target net differ from the online net (double Q matters)
        for name, p in learner.target.named_parameters():
            if "sigma" not in name:
                p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(7)) * 0.3)
    return learner


def _expected_priorities(learner, batch):
    """Double-Q C51 target by hand: online argmax over valid next rows, target distribution."""
    t = lambda x: torch.as_tensor(x)
    with torch.no_grad():
        nxt = [t(batch.next_heightmap), t(batch.next_points), t(batch.next_candidates), t(batch.next_mask)]
        _, q_next = learner.online.eval()(*nxt)
        next_log_p, _ = learner.target.eval()(*nxt)
        log_p, _ = learner.online(t(batch.heightmap), t(batch.points), t(batch.candidates), t(batch.mask))
    support = learner.online.support
    out = []
    for k in range(B):
        valid = np.flatnonzero(batch.next_mask[k])
        if batch.done[k] or valid.size == 0:
            m = project_distribution(torch.ones(1, 11) / 11, t(batch.reward[k:k + 1]), t([0.0]),
                                     torch.tensor([True]), support)[0]
        else:
            a_star = valid[int(torch.argmax(q_next[k, valid]))]
            m = project_distribution(next_log_p[k, a_star].exp()[None], t(batch.reward[k:k + 1]),
                                     t(batch.gamma_n[k:k + 1]), torch.tensor([False]), support)[0]
        out.append(float(-(m * log_p[k, batch.action[k]]).sum()))
    return np.array(out)


def test_learner__double_q_target_with_terminal_and_empty_next_states():
    learner = _deterministic_learner()
    done = np.array([False, True, False, False, True, False])
    batch = _batch(1, done=done, next_valid=np.array([True, True, False, True, True, True]))
    expected = _expected_priorities(learner, batch)
    result = learner.update({PLACEMENT: batch})
    np.testing.assert_allclose(result.priorities[PLACEMENT], expected, rtol=1e-5)


def test_learner__never_bootstraps_from_padding():
    a, b = _deterministic_learner(), _deterministic_learner()
    batch = _batch(2)
    garbage = dataclasses.replace(batch, next_candidates=batch.next_candidates.copy())
    garbage.next_candidates[~batch.next_mask] = 1e4  # padded next rows with huge features
    ma, mb = a.update({PLACEMENT: batch}), b.update({PLACEMENT: garbage})
    np.testing.assert_allclose(ma.priorities[PLACEMENT], mb.priorities[PLACEMENT], rtol=1e-6)


def test_learner__loss_decreases_on_a_fixed_batch():
    learner = Learner(NET, RainbowConfig(lr=1e-3, target_update=10**6))
    # Terminal transitions: the target is a fixed two-atom distribution at r, so the
    # cross-entropy can fall far below its initial value (~log 11) — a near-uniform bootstrap
    # target would bound it by its own entropy instead.
    batch = _batch(3, done=np.ones(B, bool))
    losses = [learner.update({PLACEMENT: batch}).loss for _ in range(100)]
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses[::10]
    assert learner.updates == 100


def test_learner__target_network_hard_and_soft_updates():
    hard = Learner(NET, RainbowConfig(lr=1e-3, target_update=3))
    batch = _batch(4)
    same = lambda l: all(torch.equal(x, y) for x, y in zip(l.online.parameters(), l.target.parameters()))

    def step(learner):
        learner.update({PLACEMENT: batch})
        learner.sync_target()

    step(hard)
    assert not same(hard)
    step(hard)
    step(hard)
    assert same(hard)
    hard.update({PLACEMENT: batch})
    assert not same(hard)  # the update itself never touches the target: the loop syncs it
    soft = Learner(NET, RainbowConfig(lr=1e-3, tau=0.25))
    before = [p.clone() for p in soft.target.parameters()]
    step(soft)
    for p_t, p0, p in zip(soft.target.parameters(), before, soft.online.parameters()):
        torch.testing.assert_close(p_t, 0.75 * p0 + 0.25 * p)


def test_learner__act_picks_valid_candidates_and_minus_one_when_none():
    learner = Learner(NET)
    batch = _batch(5)
    mask = batch.mask.copy()
    mask[2] = False
    obs = {"heightmap": batch.heightmap, "points": batch.points, "candidates": batch.candidates, "mask": mask}
    for explore in (True, False):
        idx = learner.act(obs, explore=explore)
        assert idx[2] == -1
        assert all(mask[k, idx[k]] for k in range(B) if k != 2)
    np.testing.assert_array_equal(learner.act(obs, explore=False), learner.act(obs, explore=False))
    assert learner.online.training  # acting does not change the learner's mode


def test_learner__state_dict_round_trip_resumes_identically():
    a = Learner(NET, RainbowConfig(lr=1e-3))
    for s in range(3):
        a.update({PLACEMENT: _batch(s)})
    b = Learner(dataclasses.replace(NET, seed=123), RainbowConfig(lr=1e-3))
    b.load_state_dict(a.state_dict())
    assert b.updates == 3
    ma, mb = a.update({PLACEMENT: _batch(9)}), b.update({PLACEMENT: _batch(9)})
    assert ma.loss == pytest.approx(mb.loss, rel=1e-6)
    np.testing.assert_allclose(ma.priorities[PLACEMENT], mb.priorities[PLACEMENT], rtol=1e-6)
    with pytest.raises(KeyError, match="optimizer"):
        b.load_state_dict({"online": {}, "target": {}, "counters": {}})


def _demo_learner(weight=1.0, margin=0.5):
    return Learner(dataclasses.replace(NET, noisy_std=0.0), RainbowConfig(lr=1e-3),
                   demo=DemoLoss(weight, margin, same_placement))


def test_learner__update_takes_one_step_on_td_plus_margin_loss():
    """The demonstration loss is part of the update's loss: one Adam step on the sum, whose
    margin term is λ x the margin loss computed by hand on the demonstration batch."""
    batch, demo = _batch(10), _batch(11)
    a, b = _demo_learner(weight=0.7), _demo_learner(weight=0.7)  # b: the same weights, untouched
    result = a.update({PLACEMENT: batch}, {PLACEMENT: demo})
    m = result.metrics[PLACEMENT]
    assert result.loss == pytest.approx(m["loss"] + m["margin_loss"], rel=1e-6) and m["margin_loss"] > 0
    assert {s["step"].item() for s in a.optimizer.state.values()} == {1.0}  # one optimiser step
    assert m["loss"] == pytest.approx(result.priorities[PLACEMENT].mean(), rel=1e-5)  # IS weights are 1 here
    hm, pts, cand, mask = (torch.as_tensor(x) for x in demo.inputs())
    with torch.no_grad():
        _, q = b.online.train()(hm, pts, cand, mask)
    expert = torch.as_tensor(demo.action)
    margin = 0.7 * margin_loss(q, mask, expert, 0.5, same_placement((hm, pts, cand, mask), expert))
    assert m["margin_loss"] == pytest.approx(float(margin), rel=1e-5)
    plain = Learner(dataclasses.replace(NET, noisy_std=0.0), RainbowConfig(lr=1e-3))
    assert "margin_loss" not in plain.update({PLACEMENT: batch}).metrics[PLACEMENT]
    c = _demo_learner(weight=0.7)  # the schedule's demo_anneal ramp scales λ for one step
    scaled = c.update({PLACEMENT: batch}, {PLACEMENT: demo}, demo_scale=0.25).metrics[PLACEMENT]
    assert scaled["margin_loss"] == pytest.approx(0.25 * float(margin), rel=1e-5)


def test_learner__margin_term_pulls_the_expert_ahead():
    learner = Learner(dataclasses.replace(NET, noisy_std=0.0), RainbowConfig(lr=1e-2),
                      demo=DemoLoss(1.0, 0.5, same_placement))
    batch, demo = _batch(12, done=np.ones(B, bool)), _batch(13)
    losses = [learner.update({PLACEMENT: batch}, {PLACEMENT: demo}).metrics[PLACEMENT]["margin_loss"]
              for _ in range(40)]
    assert losses[0] > 0.4 and losses[-1] < 0.1 * losses[0], losses[::5]  # the expert leads by the margin


def test_learner__refuses_batches_it_cannot_use():
    plain = Learner(NET)
    with pytest.raises(KeyError, match="no network named order"):
        plain.update({"order": _batch(0)})
    with pytest.raises(KeyError, match="demonstration batch for place"):
        plain.update({PLACEMENT: _batch(0)}, {PLACEMENT: _batch(1)})  # no DemoLoss registered
    with pytest.raises(KeyError, match="demonstration batch for order"):
        _demo_learner().update({PLACEMENT: _batch(0)}, {"order": _batch(1)})  # a margin term without its TD batch
    with pytest.raises(ValueError, match="no replay batch"):
        plain.update({})


def test_learner__a_second_network_trains_in_the_same_step_and_round_trips():
    """The extension point for π_s: a second (network, batch, loss) in the same update, with
    parameters shared with the placement network optimised once."""
    def with_second(seed):
        learner = Learner(dataclasses.replace(NET, seed=seed), RainbowConfig(lr=1e-3))
        online, target = CandidateQNet(dataclasses.replace(NET, seed=seed + 5)), CandidateQNet(NET)
        online.pointnet = learner.online.pointnet  # a shared encoder, as π_s shares π's PointNet
        target.load_state_dict(online.state_dict())
        learner.add_network("order", online, target)
        return learner

    a = with_second(0)
    shared = {id(p) for p in a.online.pointnet.parameters()}
    params = [p for g in a.optimizer.param_groups for p in g["params"]]
    assert len(params) == len({id(p) for p in params})  # the shared PointNet is optimised once
    assert shared <= {id(p) for p in params}
    order = a.nets["order"].online
    before = {k: v.clone() for k, v in order.state_dict().items()}
    result = a.update({PLACEMENT: _batch(20), "order": _batch(21)})
    assert set(result.priorities) == {PLACEMENT, "order"} and result.priorities["order"].shape == (B,)
    assert result.loss == pytest.approx(result.metrics[PLACEMENT]["loss"] + result.metrics["order"]["loss"], rel=1e-6)
    assert not torch.equal(order.state_dict()["adv2.weight_mu"], before["adv2.weight_mu"])
    with pytest.raises(ValueError, match="before the first update"):
        a.add_network("late", CandidateQNet(NET), CandidateQNet(NET))

    b = with_second(1)
    b.load_state_dict(a.state_dict())
    ra, rb = (x.update({PLACEMENT: _batch(22), "order": _batch(23)}) for x in (a, b))
    np.testing.assert_allclose(ra.priorities["order"], rb.priorities["order"], rtol=1e-6)
    with pytest.raises(KeyError, match="networks.order"):
        b.load_state_dict(Learner(NET).state_dict())


def test_learner__one_network_checkpoint_layout_is_unchanged():
    assert set(Learner(NET).state_dict()) == {"online", "target", "optimizer", "counters", "noise"}
