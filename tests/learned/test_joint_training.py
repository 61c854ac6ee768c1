"""Joint training of the ordering policy π_s with π (``train --set env.buffer_size=K``, K > 1):
π_s's replay and its n-step return over the joint decisions, a short joint run that updates both
networks and writes, reloads, exports and resumes the ``-order`` checkpoints, and ``eval --method
ours --buffer K`` on its output."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from packbench.learned.replay import OrderReplay  # noqa: E402
from packbench.learned.train import TrainConfig, export_policy, load_run_config, train  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_policy import make_box_dataset  # noqa: E402

K = 3
#: π_s small enough that a joint run of a few hundred steps takes seconds
TINY_ORDER = dict(cnn_channels=[4, 4, 4], map_dim=8, point_channels=[8, 8], node_dim=8, heads=2, gat_layers=1,
                  head_hidden=8)
JOINT = dict(workers=0, sync_envs=2, replay_capacity=2000, demo_capacity=500,
             demo_steps=60, pretrain_updates=5, batch_size=8, learner_points=32, eval_episodes=1, eval_every=10_000,
             eval_sim_mode="kinematic", log_every_s=3600.0, checkpoint_every_s=3600.0, save_replay=True,
             env={"buffer_size": K, "sim": {"mode": "kinematic"}}, order_net=TINY_ORDER,
             net=dict(cnn_channels=[4, 4, 4], point_channels=[8, 8], state_dim=16, cand_dim=8, head_hidden=16))


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    return make_box_dataset(tmp_path_factory.mktemp("ds"))


@pytest.fixture(scope="module")
def joint_run(boxes, tmp_path_factory):
    """A short joint run with K = 3: (run folder, summary, dataset folder)."""
    out = tmp_path_factory.mktemp("joint") / "run"
    summary = train(TrainConfig(dataset=str(boxes.root), steps=100, **JOINT), out, log=lambda m: None)
    return out, summary, str(boxes.root)


def _fake_clouds(keys: np.ndarray) -> np.ndarray:
    """(B, 2, 3) clouds whose coordinates are the key's object index (so gathering can be checked)."""
    return np.repeat(np.asarray(keys, np.float32)[:, None, :1], 2, axis=1).repeat(3, axis=2)


# --------------------------------------------------------------------------- π_s's replay
def test_order_replay__n_step_return_over_the_joint_decisions_by_hand():
    g = 0.9
    rb = OrderReplay(16, (2, 2), K, _fake_clouds, n_step=3, gamma=g, alpha=0.0)
    rewards = [0.1, 0.2, 0.3, 0.4]
    for t, r in enumerate(rewards):  # one stream, 4 joint decisions, the last ends the episode
        keys = np.array([[t, 0, 0], [t + 1, 0, 0], [0, 0, 0]], np.int32)
        mask = np.array([True, True, t < 2])  # the buffer runs out: the third slot empties
        rb.add(7, np.full((2, 2), t, np.float32), keys, mask, action=t % 2, reward=r, done=t == 3)
    assert len(rb) == 4
    b = rb._batch(np.arange(4), np.where(rb.done[:4], np.arange(4), rb.next_slot[:4]), np.ones(4, np.float32))
    # window of decision 0: r0 + γ r1 + γ² r2, bootstrapped γ³ from decision 3
    assert b.reward[0] == pytest.approx(0.1 + g * 0.2 + g * g * 0.3, rel=1e-6)
    assert b.gamma_n[0] == pytest.approx(g ** 3) and not b.done[0]
    assert b.next_heightmap[0, 0, 0] == 3 and b.next_mask[0].tolist() == [True, True, False]
    # windows that reach the terminal decision stop there and bootstrap nothing
    assert b.reward[1] == pytest.approx(0.2 + g * 0.3 + g * g * 0.4, rel=1e-6) and b.done[1]
    assert b.reward[3] == pytest.approx(0.4) and b.gamma_n[3] == pytest.approx(g) and b.done[3]
    assert not b.next_mask[1:].any()
    assert b.action.tolist() == [0, 1, 0, 1] and b.mask[2].tolist() == [True, True, False]
    assert b.points.shape == (4, K, 2, 3) and b.points[2, 1, 0, 0] == 3  # slot 1 of decision 2 holds object 3
    with pytest.raises(ValueError, match="not a placeable slot"):
        rb.add(7, np.zeros((2, 2)), np.zeros((K, 3), np.int32), np.array([True, False, False]), 1, 0.0, False)


# --------------------------------------------------------------------------- the buffered actor
def test_actor__buffered_rounds_send_one_pi_s_row_per_placement_row(boxes):
    from packbench.config import to_dict
    from packbench.env.factory import env_config_for
    from packbench.learned.actors import Actor, ActorSpec, actor_message
    from packbench.learned.networks import NetConfig
    from packbench.learned.ordering import OrderNetConfig

    env = {"sim": {"mode": "kinematic"}, "buffer_size": K}
    env_cfg = env_config_for(boxes, env)
    order = to_dict(OrderNetConfig(container=env_cfg.container, buffer_size=K, **TINY_ORDER))
    spec = ActorSpec(dataset=str(boxes.root), env_overrides=env, net=to_dict(NetConfig(dh=0.01, seed=0)),
                     order_net=order, n_envs=2, teacher="hm-candidates")
    actor = Actor(spec)
    actor.teacher_prob = 0.5
    place, picks, episodes = [], [], 0
    while episodes < 2:
        transitions, eps = actor.round()
        msg = actor_message(actor, transitions, eps)
        place += msg["rows"]["place"]
        picks += msg["rows"]["order"]
        episodes += len(eps)
    actor.close()
    assert len(picks) == len(place) > 0
    for p, o in zip(place, picks):  # the same step, seen by each network
        assert (p.stream, p.reward, p.done, p.demo) == (o.stream, o.reward, o.done, o.demo)
        assert o.keys.shape == (K, 3) and o.mask.shape == (K,) and o.mask[o.action]
        assert p.key.tolist() == o.keys[o.action].tolist()  # π placed the object π_s picked
        assert p.mask[p.action]
    assert any(o.action > 0 for o in picks)  # not always the arrival order


# --------------------------------------------------------------------------- a joint run
@pytest.mark.slow  # the shared joint run: ~10-30 s on a busy 2-core machine
def test_train__joint_run_updates_both_networks_and_writes_order_checkpoints(joint_run):
    from packbench.datasets.store import load_dataset
    from packbench.env.factory import env_config_for
    from packbench.learned.checkpoint import load_checkpoint
    from packbench.learned.ordering import OrderNetConfig, OrderQNet, load_order_net
    from packbench.learned.policy import policy_config

    out, summary, dataset = joint_run
    assert summary["env_steps"] >= 100 and summary["updates"] > 5 and summary["best_val"] is not None
    state, saved = load_checkpoint(out / "checkpoints" / "last")
    order_cfg = OrderNetConfig.from_dict(saved["order_net"])
    assert order_cfg.buffer_size == K and order_cfg.node_dim == 8
    fresh = OrderQNet(order_cfg).state_dict()  # the seeded initial weights: π_s must have moved
    trained = state["networks"]["order"]["online"]
    assert any(not torch.equal(fresh[k], trained[k]) for k in fresh)
    assert (out / "order_replay.npz").exists()
    expected = policy_config(env_config_for(load_dataset(dataset), {"buffer_size": K}))
    for stem in ("best", "last"):
        net, meta = load_order_net(out / "checkpoints" / f"{stem}-order", expected, K)
        assert meta["config"]["buffer_size"] == K and net.cfg == order_cfg
    last_order = load_checkpoint(out / "checkpoints" / "last-order")[0]
    assert all(torch.equal(last_order[k], trained[k]) for k in trained)
    import csv

    with open(out / "metrics.csv") as f:  # π_s's loss is logged beside π's
        final = list(csv.DictReader(f))[-1]
    assert float(final["order_loss"]) > 0 and float(final["loss"]) > 0 and final["order_q_taken"] != ""
    extra = __import__("json").loads((out / "checkpoints" / "last.json").read_text())["extra"]
    assert extra["order_demo"]["size"] > 0  # the teacher's picks are π_s's demonstrations
    assert float(final["order_margin_loss"]) >= 0


@pytest.mark.slow  # the shared joint run: ~10-30 s on a busy 2-core machine
def test_train__joint_run_resumes_with_pi_s_restored_and_exports_it(joint_run, tmp_path):
    from packbench.learned.checkpoint import load_checkpoint

    out, summary, dataset = joint_run
    before = load_checkpoint(out / "checkpoints" / "last")[0]
    # no budget left: the resumed learner writes back exactly what it restored, π_s included
    again = train(load_run_config(out, steps=summary["env_steps"], dataset=dataset), out, log=lambda m: None)
    assert again["updates"] == summary["updates"]
    after = load_checkpoint(out / "checkpoints" / "last")[0]
    for part in ("online", "target"):
        w0, w1 = before["networks"]["order"][part], after["networks"]["order"][part]
        assert all(torch.equal(w0[k], w1[k]) for k in w0)
    # a resume that leaves the buffer out would drop π_s: refused
    from packbench.config import ConfigError

    no_buffer = {**JOINT, "env": {"sim": {"mode": "kinematic"}}, "order_net": {}}
    with pytest.raises(ConfigError, match="env.buffer_size: run has 3, asked 1"):
        train(TrainConfig(dataset=dataset, steps=summary["env_steps"] + 40, resume=True, **no_buffer), out,
              log=lambda m: None)
    more = train(load_run_config(out, steps=summary["env_steps"] + 40, dataset=dataset), out, log=lambda m: None)
    assert more["env_steps"] >= summary["env_steps"] + 40 and more["updates"] > summary["updates"]
    pt, _ = export_policy(out, tmp_path / "weights")
    assert pt.name == "boxes.pt" and (tmp_path / "weights" / "boxes-order.pt").exists()
    assert (tmp_path / "weights" / "boxes-order.json").exists()


@pytest.mark.slow  # the shared joint run: ~10-30 s on a busy 2-core machine
def test_eval__ours_with_a_buffer_runs_on_a_joint_run_checkpoint(joint_run, tmp_path):
    from click.testing import CliRunner

    from packbench.cli import main

    out, _, dataset = joint_run
    r = CliRunner().invoke(main, ["eval", "--dataset", dataset, "--method", "ours", "--buffer", str(K),
                                  "--checkpoint", str(out / "checkpoints" / "best"), "-n", "2", "--workers", "0",
                                  "--sim-mode", "kinematic", "--out", str(tmp_path / "eval"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "ours" in r.output


@pytest.mark.slow
def test_train__joint_run_with_an_actor_process_stores_pi_s_rows_and_saves_pi_s(boxes, tmp_path):
    from packbench.learned.checkpoint import load_checkpoint

    cfg = TrainConfig(dataset=str(boxes.root), steps=80, **{**JOINT, "workers": 1, "env_kind": "local",
                                                            "publish_every": 2, "eval_episodes": 0})
    summary = train(cfg, tmp_path / "run", log=lambda m: None)
    assert summary["env_steps"] >= 80 and summary["updates"] > 5
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "last")[0]
    assert "order" in state["networks"] and (tmp_path / "run" / "order_replay.npz").exists()


@pytest.mark.slow
def test_async_source__actor_process_acts_with_the_published_pi_s_weights(boxes):
    import time

    from packbench.config import to_dict
    from packbench.env.factory import env_config_for
    from packbench.learned.actors import ActorSpec
    from packbench.learned.experience import AsyncSource
    from packbench.learned.networks import NetConfig
    from packbench.learned.ordering import OrderNetConfig, OrderQNet
    from packbench.learned.rainbow import Learner

    env = {"sim": {"mode": "kinematic"}, "buffer_size": K}
    env_cfg = env_config_for(boxes, env)
    order_cfg = OrderNetConfig(container=env_cfg.container, buffer_size=K, **TINY_ORDER)
    net_cfg = NetConfig(dh=0.01, cnn_channels=(4, 4, 4), point_channels=(8, 8), state_dim=16, cand_dim=8,
                        head_hidden=16)
    learner = Learner(net_cfg)
    learner.add_network("order", OrderQNet(order_cfg), OrderQNet(order_cfg))
    spec = ActorSpec(dataset=str(boxes.root), env_overrides=env, net=to_dict(net_cfg), order_net=to_dict(order_cfg),
                     n_envs=1, env_kind="local")
    source = AsyncSource(spec, learner, 0)
    try:
        with torch.no_grad():
            for p in learner.nets["order"].online.parameters():
                p.add_(0.01)
        source.publish(learner)
        assert all(torch.equal(source.shared_order.tensors[k], v)
                   for k, v in learner.nets["order"].online.state_dict().items())
        source.set(0.0, 10_000)
        seen, deadline = [], time.monotonic() + 60
        while time.monotonic() < deadline and not any(m["order_weights_version"] >= 1 for m in seen):
            seen += source.poll(0.5)
        assert any(m["order_weights_version"] >= 1 and m["rows"]["order"] for m in seen)
    finally:
        source.close()


# --------------------------------------------------------------------------- π_s learns
#: Big and small cubes: the big ones tile the bin in two layers when they go first, and every
#: small cube placed before them costs a big one its place. With K = 5, BLBF scores 81% with
#: largest-first ordering and 74% with random ordering (kinematic, 20 sequences).
ORDER_MATTERS = ((0.15, 0.15, 0.15), (0.05, 0.05, 0.05))
#: the stated margin: π_s must beat random ordering by this many utility points (of ~7.5 available;
#: the untrained π_s scores 4.6 points below random ordering, after 450 steps of this run 6.3 above)
LEARNED_MARGIN = 5.0


@pytest.mark.slow  # ~30-60 s: a joint run of 450 steps and 2 x 20 kinematic episodes
def test_train__joint_run_learns_an_ordering_that_beats_random_ordering(tmp_path):
    from click.testing import CliRunner

    from packbench.cli import main

    ds = make_box_dataset(tmp_path / "ds", name="cubes", extents=ORDER_MATTERS)
    k = 5
    # π_s learns from the teacher's picks (largest first) and its own rewards; π alongside
    cfg = TrainConfig(dataset=str(ds.root), steps=450, **{
        **JOINT, "env": {"buffer_size": k, "sim": {"mode": "kinematic"}}, "teacher": "blbf-candidates",
        "teacher_order": "lfss",
        "demo_steps": 300, "pretrain_updates": 200, "eval_episodes": 0, "save_replay": False})
    train(cfg, tmp_path / "run", log=lambda m: None)

    def utility(method: str, *extra: str) -> np.ndarray:
        out = tmp_path / f"eval-{method}"
        r = CliRunner().invoke(main, ["eval", "--dataset", str(ds.root), "--method", method, "--buffer", str(k),
                                      "-n", "20", "--workers", "0", "--sim-mode", "kinematic", "--out", str(out),
                                      "--no-progress", *extra])
        assert r.exit_code == 0, r.output
        import pandas as pd

        return pd.read_json(out / "episodes.jsonl", lines=True).sort_values("sequence_id")["utility"].to_numpy()

    learned = utility("pis-blbf", "--checkpoint", str(tmp_path / "run" / "checkpoints" / "last"))
    random_order = utility("blbf", "--order", "random")
    gain = 100 * (learned.mean() - random_order.mean())
    assert gain >= LEARNED_MARGIN, f"π_s + BLBF beat random ordering + BLBF by only {gain:.2f} points"
