"""Training: the margin loss, the cloud provider, the actor and its watchdog, the loop's results
against the loop it replaced, progress lines, checkpoints and resume (after a kill, with the
counters exact), export, and a short real training run that must beat random-candidate."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from packbench.learned.actors import Actor, ActorSpec, CloudProvider, _Slot  # noqa: E402
from packbench.learned.demos import equivalent_rows, margin_loss  # noqa: E402
from packbench.learned.envs import EnvReply, EpisodeStats  # noqa: E402
from packbench.learned.train import TrainConfig, export_policy, load_run_config, train  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_policy import make_box_dataset  # noqa: E402

#: Small everything: a run of a few hundred steps takes seconds on one core.
QUICK = dict(workers=0, sync_envs=2, replay_capacity=3000, demo_capacity=1000,
             demo_steps=150, pretrain_updates=10, batch_size=16, learner_points=64, eval_episodes=0,
             log_every_s=3600.0, checkpoint_every_s=3600.0, save_replay=True)


@pytest.fixture(scope="module")
def boxes(tmp_path_factory):
    return make_box_dataset(tmp_path_factory.mktemp("ds"))


def quick(ds, **over) -> TrainConfig:
    """A tiny run in kinematic physics (``env`` overrides are merged into that)."""
    env = {**over.pop("env", {}), "sim": {"mode": "kinematic"}}
    return TrainConfig(dataset=str(ds.root), env=env, **{**QUICK, **over})


# --------------------------------------------------------------------------- pieces
def test_margin_loss__matches_the_closed_form():
    q = torch.tensor([[1.0, 0.5, -float("inf")], [0.0, 2.0, 1.0]])
    mask = torch.tensor([[True, True, False], [True, True, True]])
    expert = torch.tensor([0, 0])
    # Row 0: expert leads by 0.5 >= m = 0.2 -> 0. Row 1: max(0, 2.2, 1.2) - 0 = 2.2.
    assert float(margin_loss(q, mask, expert, 0.2)) == pytest.approx(1.1)
    assert float(margin_loss(q[:1], mask[:1], expert[:1], 0.6)) == pytest.approx(0.1)
    # A row placing the object exactly like the expert's is no rival: row 1 then ties at 1.2.
    same = torch.tensor([[True, False, False], [True, True, False]])
    assert float(margin_loss(q, mask, expert, 0.2, same)) == pytest.approx(0.6)


def test_equivalent_rows__match_position_and_rotated_footprint():
    import math

    box = torch.tensor([[0.0, 0.0, 0.0], [0.12, 0.06, 0.06]]).repeat(8, 1)[None]  # extents 12 x 6 x 6 cm
    rows = torch.tensor([[[0.0, 0.1, 0.1, 0.0], [math.pi, 0.1, 0.1, 0.0], [math.pi / 2, 0.1, 0.1, 0.0],
                          [0.0, 0.2, 0.1, 0.0], [0.0, 0.1, 0.1, 0.06], [0.0, 0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, True, True, True, False]])
    same = equivalent_rows(rows, mask, box, torch.tensor([0]))
    assert same.tolist() == [[True, True, False, False, False, False]]


def test_cloud_provider__resamples_per_call_keeping_the_exact_extents(boxes):
    prov = CloudProvider(boxes, 32, seed=0)
    keys = np.array([[1, 0, 0], [1, 0, 0], [2, 1, 0]])
    clouds = prov(keys)
    assert clouds.shape == (3, 32, 3) and clouds.dtype == np.float32
    for b, (obj, pose, _) in enumerate(keys):
        full = prov.cloud(obj, pose)
        np.testing.assert_allclose(np.ptp(clouds[b], axis=0), np.ptp(full, axis=0), atol=1e-7)
        np.testing.assert_allclose(clouds[b].min(axis=0), 0.0, atol=1e-6)  # canonical: FLB at 0
    assert np.array_equal(clouds[0], clouds[1])  # one subsample per key and call: encoded once
    assert not np.array_equal(prov(keys[:1])[0], clouds[0])  # resampled per call


def _spec(ds, **over) -> ActorSpec:
    from packbench.config import to_dict
    from packbench.learned.networks import NetConfig

    return ActorSpec(dataset=str(ds.root), env_overrides={"sim": {"mode": "kinematic"}},
                     net=to_dict(NetConfig(dh=0.01, seed=0)), **{"n_envs": 2, "teacher": "hm-candidates", **over})


def test_actor__sends_compact_valid_transitions_and_ends_episodes(boxes):
    actor = Actor(_spec(boxes))
    actor.teacher_prob = 0.5
    trans, eps = [], []
    while len(eps) < 3:
        t, e = actor.round()
        trans += t
        eps += e
    for t in trans:
        assert t.heightmap.dtype == np.float16 and t.rows.dtype == np.float16 and t.key.shape == (3,)
        assert t.mask[t.action] and t.mask[-1] and len(t.rows) == len(t.mask)
    assert {t.stream for t in trans} == {0, 1}
    assert sum(t.done for t in trans) == len(eps)  # one terminal transition per finished episode
    assert all(0 < e.utility < 1 for e in eps)
    for s in (0, 1):  # the teacher drives whole episodes, never single steps
        flags, cur = [], []
        for t in (t for t in trans if t.stream == s):
            cur.append(t.demo)
            if t.done:
                flags.append(set(cur))
                cur = []
        assert all(len(f) == 1 for f in flags)
    actor.close()


class _FakeEnv:
    """A worker whose reply takes ``delay`` seconds (watchdog test; no simulator)."""

    def __init__(self, stream: int, delay: float):
        self.stream, self.delay, self.sent = stream, delay, time.monotonic()

    def submit(self, msg):
        self.sent = time.monotonic()

    def ready(self):
        return time.monotonic() - self.sent >= self.delay

    def take(self):
        return EnvReply(self.stream, None, 0.0, True, EpisodeStats(0.5, 1, "sequence_end", False))

    def close(self):
        pass


def test_actor__watchdog_suspends_a_slow_worker_and_lets_it_rejoin(boxes):
    actor = Actor(_spec(boxes, n_envs=1, watchdog_min_s=0.05, watchdog_factor=1.0, kill_after_s=60.0))
    actor.close()
    actor.slots = [_Slot(_FakeEnv(0, 0.0)), _Slot(_FakeEnv(1, 0.6))]
    t0 = time.monotonic()
    assert actor._wait_ready() == [0]  # the batch goes on without the slow worker ...
    assert time.monotonic() - t0 < 0.4 and actor.counters.suspended == 1 and actor.slots[1].suspended
    time.sleep(0.6)
    assert actor._wait_ready() == [0, 1]  # ... which rejoins once its reply is there
    # A worker busy past kill_after_s is replaced on a fresh stream.
    actor.spec = type(actor.spec)(**{**actor.spec.__dict__, "kill_after_s": 0.1})
    actor._new_handle = lambda: _FakeEnv(99, 0.0)
    actor.slots[1] = _Slot(_FakeEnv(1, 30.0))
    actor._wait_ready()  # suspended first (past the deadline) ...
    time.sleep(0.15)
    actor._wait_ready()  # ... killed on a later round (past kill_after_s)
    assert actor.counters.killed == 1 and actor.slots[1].handle.stream == 99


def test_train__refuses_an_existing_run_and_a_changed_config_on_resume(boxes, tmp_path):
    from packbench.config import ConfigError

    lines = []
    train(quick(boxes, steps=40, teacher=None, warmup_steps=20, resume=True), tmp_path / "run", log=lines.append)
    # a resume with nothing to resume from says that it starts the run from the beginning
    assert any("holds no checkpoints/last" in ln and "starts from the beginning" in ln for ln in lines), lines
    said = []
    export_policy(tmp_path / "run", tmp_path / "w", log=said.append)  # eval_episodes 0: no best checkpoint
    assert len(said) == 1 and "no validated best checkpoint" in said[0] and "exporting checkpoints/last" in said[0]
    with pytest.raises(ConfigError, match="already holds a training run"):
        train(quick(boxes, steps=80, teacher=None), tmp_path / "run", log=lambda m: None)
    with pytest.raises(ConfigError, match="lr: run has 0.0001, asked 0.001"):
        train(quick(boxes, steps=80, teacher=None, lr=1e-3, resume=True), tmp_path / "run", log=lambda m: None)
    cfg = load_run_config(tmp_path / "run", steps=80)  # what `packbench train --resume` builds
    assert cfg.resume and cfg.steps == 80 and cfg.teacher is None and cfg.sync_envs == 2
    with pytest.raises(ConfigError, match="cannot change lr"):
        load_run_config(tmp_path / "run", lr=1e-3)
    assert load_run_config(tmp_path / "run", lr=1e-4, teacher=None).lr == 1e-4  # a repeated command line
    with pytest.raises(ConfigError, match="cannot change init_from .a resumed run continues from its checkpoints/last"):
        load_run_config(tmp_path / "run", init_from=str(tmp_path / "other"))


def test_cli_train__resume_takes_the_runs_config_and_what_the_command_line_changes(boxes, tmp_path):
    import json

    from click.testing import CliRunner

    from packbench.cli import main

    run = tmp_path / "run"
    train(quick(boxes, steps=40, teacher=None, warmup_steps=20), run, log=lambda m: None)
    record = json.loads((run / "config.json").read_text())
    del record["teacher_order"]  # a run recorded before the field existed ran at its default
    (run / "config.json").write_text(json.dumps(record))
    # (a dataset outside the data root is recorded by its name only, so it is given again)
    r = CliRunner().invoke(main, ["train", "--resume", "--out", str(run), "--dataset", str(boxes.root),
                                  "--steps", "60", "--workers", "0"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output[r.output.index("{"):])["env_steps"] >= 60  # the run's own settings: no teacher
    r = CliRunner().invoke(main, ["train", "--resume", "--out", str(run), "--dataset", str(boxes.root),
                                  "--steps", "80", "--set", "lr=0.001"])
    assert r.exit_code == 2 and "cannot change lr" in r.output


def test_train__config_json_records_portable_paths_and_resumes_from_them(tmp_path, _packbench_home):
    from packbench.config import ConfigError

    inside = make_box_dataset(_packbench_home / "datasets")  # a dataset folder inside the data root
    first = _packbench_home / "runs" / "first"
    train(quick(inside, steps=40, teacher=None, warmup_steps=20), first, log=lambda m: None)
    cfg = quick(inside, steps=40, teacher=None, warmup_steps=20, init_from=str(first / "checkpoints" / "last"))
    train(cfg, tmp_path / "run", log=lambda m: None)
    text = (tmp_path / "run" / "config.json").read_text()
    recorded = json.loads(text)
    assert str(tmp_path) not in text  # the data root lies inside tmp_path: no machine folder at all
    assert recorded["dataset"] == "<data root>/datasets/boxes"
    assert recorded["init_from"] == "<data root>/runs/first/checkpoints/last"
    back = load_run_config(tmp_path / "run", steps=60)
    assert back.dataset == str(inside.root) and back.init_from == cfg.init_from
    assert train(back, tmp_path / "run", log=lambda m: None)["env_steps"] >= 60  # the record resumes
    # a dataset outside the data root is recorded by its folder name; a resume names it again
    outside = make_box_dataset(tmp_path / "elsewhere")
    train(quick(outside, steps=40, teacher=None, warmup_steps=20), tmp_path / "out", log=lambda m: None)
    assert json.loads((tmp_path / "out" / "config.json").read_text())["dataset"] == "boxes"
    assert load_run_config(tmp_path / "out", dataset=str(outside.root)).dataset == str(outside.root)
    with pytest.raises(ConfigError, match="trained on dataset 'boxes', not"):
        load_run_config(tmp_path / "out", dataset=str(tmp_path / "elsewhere" / "other"))


def test_train__ray_backend_without_ray_says_what_to_install(boxes, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail, installed or not
    with pytest.raises(ImportError, match=r"pip install 'packbench\[ray\]'"):
        train(quick(boxes, steps=10, workers=1, backend="ray"), tmp_path / "run", log=lambda m: None)


@pytest.mark.slow
def test_train__ray_backend_runs_env_workers_as_ray_actors(boxes, tmp_path):
    pytest.importorskip("ray")
    summary = train(quick(boxes, workers=2, backend="ray", steps=150, demo_steps=60, pretrain_updates=3),
                    tmp_path / "run", log=lambda m: None)
    assert summary["env_steps"] >= 150 and summary["updates"] > 3


# --------------------------------------------------------------------------- resume after a kill
_CHILD = textwrap.dedent("""
    import sys
    from packbench.learned.train import TrainConfig, train
    if __name__ == "__main__":
        cfg = TrainConfig.from_dict(__import__("json").loads(sys.argv[1]))
        train(cfg, sys.argv[2], log=lambda m: None)
""")


def test_train__resumes_after_a_kill_and_continues_the_counters(boxes, tmp_path):
    from packbench.config import to_dict
    from packbench.learned.checkpoint import load_checkpoint, read_checkpoint_meta

    run = tmp_path / "run"
    cfg = quick(boxes, steps=100_000, checkpoint_every_s=1.0)
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    proc = subprocess.Popen([sys.executable, str(script), json.dumps(to_dict(cfg)), str(run)], env=dict(os.environ))
    last = run / "checkpoints" / "last.json"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if last.exists() and read_checkpoint_meta(last)["extra"]["counters"]["env_steps"] > 200:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "training child exited early"
    finally:
        proc.kill()  # SIGKILL mid-run: no clean shutdown, no final checkpoint
        proc.wait()
    state, _ = load_checkpoint(last)  # torch.load(weights_only=True) + SHA-256 check: not torn
    meta = read_checkpoint_meta(last)
    before = meta["extra"]["counters"]
    assert state["counters"]["updates"] > 0 and meta["extra"]["replay"]["saved"]
    resumed = train(quick(boxes, steps=before["env_steps"] + 60, resume=True), run, log=lambda m: None)
    assert resumed["env_steps"] >= before["env_steps"] + 60
    assert resumed["updates"] > state["counters"]["updates"]
    after = read_checkpoint_meta(last)["extra"]["counters"]
    assert after["next_index"] > before["next_index"] and after["next_stream"] > before["next_stream"]
    assert after["wall_s"] > before["wall_s"]


def test_train__sigterm_stops_a_run_with_an_actor_process_like_ctrl_c_with_a_checkpoint(boxes, tmp_path):
    """kill (SIGTERM; a background run ignores SIGINT) takes the Ctrl-C path: a final checkpoint, exit 0."""
    from packbench.config import to_dict
    from packbench.learned.checkpoint import read_checkpoint_meta

    run = tmp_path / "run"
    cfg = quick(boxes, steps=100_000, workers=1, checkpoint_every_s=3600.0, log_every_s=0.5)
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    proc = subprocess.Popen([sys.executable, str(script), json.dumps(to_dict(cfg)), str(run)], env=dict(os.environ))
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            rows = (run / "metrics.csv").read_text().splitlines() if (run / "metrics.csv").exists() else []
            if len(rows) > 1 and int(rows[-1].split(",")[2] or 0) > 0:  # the learner has updated
                break
            time.sleep(0.2)
        assert proc.poll() is None, "training child exited early"
        proc.terminate()
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    counters = read_checkpoint_meta(run / "checkpoints" / "last.json")["extra"]["counters"]
    assert counters["env_steps"] > 0


# --------------------------------------------------------------------------- learning
@pytest.mark.slow
def test_train__short_run_beats_random_candidate_by_a_margin(boxes, tmp_path):
    """~1.5 min on one core: 600 kinematic env steps (300 of them demonstrations by HM), 16x
    fewer points in the learner. On the 3-box dataset random-candidate packs ~0.42 and HM
    ~0.75; the trained greedy policy (measured: 0.75) must beat random-candidate by 0.15
    utility on 12 fixed test sequences it never trained on."""
    from packbench.bench.runner import episode_seed, run_episode
    from packbench.datasets.sequences import generate_sequences
    from packbench.env.core import PackingCore
    from packbench.env.factory import env_config_for, make_generator
    from packbench.learned.policy import LearnedPolicy
    from packbench.registry import methods

    cfg = quick(boxes, steps=600, demo_steps=300, pretrain_updates=150, replay_ratio=2.0, eval_episodes=4,
                eval_sim_mode="kinematic", eval_every=100)
    summary = train(cfg, tmp_path / "run", log=lambda m: None)
    assert summary["env_steps"] >= 600 and summary["best_val"] is not None
    dest = export_policy(tmp_path / "run", tmp_path / "weights")
    assert dest[0].name == "boxes.pt" and dest[0].stat().st_size < 20e6
    sidecar = dest[1].read_text()
    assert str(tmp_path) not in sidecar  # the shipped sidecar names no machine folder

    env_cfg = env_config_for(boxes, {"sim": {"mode": "kinematic"}})
    core = PackingCore(boxes, env_cfg)
    seqs = generate_sequences(make_generator(boxes)[0], 12, 123, "test")
    ours = LearnedPolicy.for_dataset(boxes, env_config=env_cfg, weights_dir=tmp_path / "weights")
    rnd = methods.make("random-candidate")
    u = {name: np.mean([run_episode(core, m, name, s, episode_seed(123, s.sequence_id)).utility for s in seqs])
         for name, m in (("ours", ours), ("random", rnd))}
    core.close()
    assert u["ours"] >= u["random"] + 0.15, u


@pytest.mark.slow
def test_train__asynchronous_actor_process_feeds_the_learner(boxes, tmp_path):
    # Env workers in processes of their own (env_kind="process"), under the actor process.
    cfg = quick(boxes, workers=2, env_kind="process", steps=300, demo_steps=100, pretrain_updates=5, publish_every=2)
    summary = train(cfg, tmp_path / "run", log=lambda m: None)
    assert summary["env_steps"] >= 300 and summary["updates"] > 5
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("wall_s,env_steps,updates")


def test_train__init_from_an_older_narrower_checkpoint_widens_it_and_keeps_every_evaluation(boxes, tmp_path):
    """A policy saved without the footprint statistics starts the new run with the same Q values
    (zero columns), and ``keep_evals`` leaves one loadable checkpoint per validation."""
    from packbench.learned.checkpoint import load_checkpoint, save_checkpoint
    from packbench.learned.networks import CandidateQNet, NetConfig

    first = train(quick(boxes, steps=100, demo_steps=64, net={"footprint_features": False}), tmp_path / "old",
                  log=lambda m: None)
    assert first["updates"] > 0
    old_stem = tmp_path / "old" / "checkpoints" / "last"
    state, saved = load_checkpoint(old_stem)
    assert saved["net"]["footprint_features"] is False
    narrow = CandidateQNet(NetConfig.from_dict(saved["net"])).eval()
    narrow.load_state_dict(state["online"])
    save_checkpoint(tmp_path / "narrow", narrow, saved)

    # Started from the narrow policy, before any update the run's network acts exactly like it.
    untrained = train(quick(boxes, steps=10, demo_steps=100, init_from=str(tmp_path / "narrow")), tmp_path / "same",
                      log=lambda m: None)
    assert untrained["updates"] == 0
    # One that does not fit the run's environment is refused before the run folder is written.
    from packbench.learned.checkpoint import CheckpointMismatchError

    with pytest.raises(CheckpointMismatchError, match="env.action_space: saved 'candidates', expected 'orientation'"):
        train(quick(boxes, steps=10, init_from=str(tmp_path / "narrow"), env={"action_space": "orientation"}),
              tmp_path / "refused", log=lambda m: None)
    assert not (tmp_path / "refused" / "config.json").exists()
    state, saved = load_checkpoint(tmp_path / "same" / "checkpoints" / "last")
    wide = CandidateQNet(NetConfig.from_dict(saved["net"])).eval()
    wide.load_state_dict(state["online"])
    assert wide.cfg.footprint_features and wide.cand_mlp[0].in_features == narrow.cand_mlp[0].in_features + 6
    g = torch.Generator().manual_seed(1)
    hm, pts = torch.rand(1, 10, 10, generator=g) * 0.1, torch.rand(1, 50, 3, generator=g) * 0.03
    cand = torch.rand(1, 7, 4, generator=g) * torch.tensor([3.0, 0.07, 0.07, 0.05])
    mask = torch.ones(1, 7, dtype=torch.bool)
    with torch.no_grad():
        torch.testing.assert_close(wide(hm, pts, cand, mask)[1], narrow(hm, pts, cand, mask)[1])

    cfg = quick(boxes, steps=200, demo_steps=100, init_from=str(tmp_path / "narrow"), eval_episodes=2, eval_every=20,
                eval_sim_mode="kinematic", keep_evals=True, pretrain_updates=10)
    train(cfg, tmp_path / "new", log=lambda m: None)
    evals = sorted((tmp_path / "new" / "checkpoints" / "evals").glob("u*.pt"))
    assert len(evals) >= 2
    load_checkpoint(evals[-1].with_suffix(""))
    pt, meta = export_policy(tmp_path / "new", tmp_path / "w", checkpoint=f"evals/{evals[0].stem}")
    assert pt.name == "boxes.pt" and json.loads(meta.read_text())["extra"]["exported_from"].endswith(evals[0].stem)
    with pytest.raises(FileNotFoundError, match="u9999999"):
        export_policy(tmp_path / "new", tmp_path / "w", checkpoint="evals/u9999999")


# --------------------------------------------------------------------------- the loop itself
#: What the training loop produced on this run, with torch 2.13.0 on x86-64 in ``workers=0`` mode,
#: which is deterministic: counts, the summed weights and squared weights of the final online
#: network, and (env steps, updates, loss, Q taken, validation utility) of each validation row of
#: metrics.csv. The loop before its rewrite (one ``Trainer`` class) gave the same figures without a
#: teacher (with one it differs on purpose: the margin loss now shares the TD loss's optimiser
#: step); they were re-recorded when the cloud provider began drawing one subsample per key and
#: batch (every figure moved in the fourth digit or later, except the last validation episode).
#: Counts and validation utilities are exact; sums, losses and Q values are compared to 1e-5
#: relative: on another x86-64 CPU model (other vectorised kernels) they moved in the 7th digit.
_BEFORE = {"env_steps": 200, "updates": 34, "episodes": 4, "weights": [3500.6722023021257, 3390.760826821282],
           "evals": [[102, 10, 3.9283580780029297, 5.03515100479126, 0.41328124999999993],
                     [141, 20, 3.0436978340148926, 5.036204814910889, 0.41328124999999993],
                     [182, 30, 3.9309637546539307, 4.984095573425293, 0.42734374999999997],
                     [200, 34, 3.1098527908325195, 5.00991678237915, 0.39218749999999997]]}


def test_train__reproduces_the_previous_loop_under_a_fixed_seed(boxes, tmp_path):
    import csv

    from packbench.learned.checkpoint import load_checkpoint

    if torch.__version__.split("+")[0] != "2.13.0":
        pytest.skip("the reference numbers were recorded with torch 2.13.0")
    cfg = quick(boxes, steps=200, teacher=None, warmup_steps=64, eval_episodes=1, eval_every=10,
                eval_sim_mode="kinematic")
    summary = train(cfg, tmp_path / "run", log=lambda m: None)
    assert {k: summary[k] for k in ("env_steps", "updates", "episodes")} == {
        k: _BEFORE[k] for k in ("env_steps", "updates", "episodes")}
    w = load_checkpoint(tmp_path / "run" / "checkpoints" / "last")[0]["online"]
    stats = [float(sum(v.double().sum() for v in w.values())), float(sum((v.double() ** 2).sum() for v in w.values()))]
    assert stats == pytest.approx(_BEFORE["weights"], rel=1e-5)
    with open(tmp_path / "run" / "metrics.csv") as f:
        evals = [[int(r["env_steps"]), int(r["updates"]), float(r["loss"]), float(r["q_taken"]),
                  float(r["val_utility"])] for r in csv.DictReader(f) if r["val_utility"]]
    assert [e[:2] + e[4:] for e in evals] == [e[:2] + e[4:] for e in _BEFORE["evals"]]  # counts, utility: exact
    assert evals == [pytest.approx(e, rel=1e-5) for e in _BEFORE["evals"]]


def test_train__says_what_it_does_from_the_start_and_counts_updates(boxes, tmp_path):
    """A budget spent inside the demonstrations: the plan says so at once, progress lines name
    the phase while the teacher plays, and the last line counts the updates and says why 0."""
    lines = []
    summary = train(quick(boxes, steps=120, demo_steps=300, log_every_s=0.01), tmp_path / "run", log=lines.append)
    assert summary["updates"] == 0
    assert any("ends before the first update" in m for m in lines[:3])  # the plan, before any step
    assert any(m.startswith("[train] demonstrations ") and "/300 env steps" in m for m in lines)
    assert "0 updates" in lines[-1] and "no update ran" in lines[-1]
    lines.clear()
    done = train(quick(boxes, steps=100, teacher=None, warmup_steps=64), tmp_path / "learned", log=lines.append)
    assert f"{done['updates']} updates" in lines[-1] and done["updates"] > 0 and "no update ran" not in lines[-1]


def test_train__margin_loss_is_in_every_update_and_resume_restores_the_counters_exactly(boxes, tmp_path):
    from packbench.learned.checkpoint import read_checkpoint_meta

    cfg = quick(boxes, steps=120, demo_steps=64, eval_episodes=1, eval_every=10, eval_sim_mode="kinematic")
    first = train(cfg, tmp_path / "run", log=lambda m: None)
    before = read_checkpoint_meta(tmp_path / "run" / "checkpoints" / "last")["extra"]["counters"]
    assert first["updates"] > 0 and before["margin_updates"] == first["updates"]  # margin_every 1
    assert before["last_eval_updates"] == first["updates"]
    lines = []  # resumed with the budget spent: nothing to do, nothing validated twice
    again = train(load_run_config(tmp_path / "run", dataset=str(boxes.root)), tmp_path / "run", log=lines.append)
    after = read_checkpoint_meta(tmp_path / "run" / "checkpoints" / "last")["extra"]["counters"]
    assert {k: v for k, v in after.items() if k != "wall_s"} == {k: v for k, v in before.items() if k != "wall_s"}
    assert after["wall_s"] >= before["wall_s"] and again["updates"] == first["updates"]
    assert not any("validation utility" in m for m in lines)


def test_same_cloud__marks_the_expert_slot_and_identical_objects_only():
    from packbench.learned.demos import same_cloud

    a, b = torch.zeros(4, 3), torch.ones(4, 3)
    points = torch.stack([torch.stack([a, b, a]), torch.stack([b, b, a])])  # (2, 3, 4, 3)
    same = same_cloud((torch.zeros(2, 2, 2), points, torch.ones(2, 3, dtype=torch.bool)), torch.tensor([0, 2]))
    assert same.tolist() == [[True, False, True], [False, False, True]]
