"""``packbench train``: Rainbow training of the placement policy, asynchronous by default.

One call of :func:`train` runs the learner in this process and (``workers >= 1``) one actor
process stepping ``workers`` environments with batched inference (:mod:`.actors`); ``workers=0``
interleaves acting and learning in this process (deterministic; tests, debugging).

What makes learning efficient on a few CPU cores — measured on BlockOut on the shared 2-core dev
machine (``benchmarks/train.py``; validation = 16 held-out sequences under full physics, where the
teacher HM-on-candidates scores 0.515):

* **The learner is the bottleneck**, not the simulator: the actor makes ~117 env steps/s in
  partial mode (4 in-process envs, one batched forward) but the learner does 4.2 updates/s at
  batch 32 with 1024-point clouds. Clouds are therefore subsampled to ``learner_points`` = 256
  inside the learner only (PointNet's max pool is invariant to the subset, and the per-axis
  extreme points are kept so the AABB features stay exact): 7.5 updates/s.
* **Partial simulation** while training: 117 env steps/s vs 16 with full physics, and the
  utilities it teaches match the full test protocol (BLBF: 0.475 both), while kinematic mode
  (221/s) scores physics-free placements ~7 points too high. Validation uses ``eval_sim_mode``
  (full by default).
* **Demonstrations** (DQfD, Hester et al. 2018): a heuristic teacher plays the first
  ``demo_steps`` steps; ``pretrain_updates`` updates (TD + a large-margin loss) run on them
  before the policy acts; the margin loss stays on over a permanent demonstration buffer. After
  3000 teacher steps and 1500 updates (~8 min) the greedy policy scored 0.530 (teacher 0.515);
  the same pretraining without the margin loss scored 0.452. The margin ignores rows that place
  the object exactly like the teacher's row (θ vs θ + π of a symmetric piece): no Q can
  separate identical placements. Longer pretraining overfits (4000 updates on 6000 steps: 0.494).
* **RL after pretraining** dips for ~2500 updates (0.530 -> 0.497) and recovers past the
  pretrained level (0.541 at 6000 updates, 39k env steps, 0.5 h). On 50 test sequences under
  full physics that policy scores 0.522 — HM on candidates
  0.524, HM 0.501, BLBF 0.485. Mixing 25 % teacher episodes into the RL phase
  (``teacher_mix``) showed no measurable gain (0.537 validation after 1.5 h, 0.515 test).
  Validation on 16 sequences is noisy (± 0.01 standard error), hence ``eval_episodes`` = 32.
* **Replay ratio** ``replay_ratio`` = sampled transitions per env step (4): the actor is
  throttled to it, so CPU goes to learning. In-process envs beat one process per env on 2
  cores (117 vs 64 steps/s); ``env_kind="process"`` is for larger machines.
* Reward scale 10 (returns in [0, 10], the C51 support), n = 3, and a faster learning rate
  (1e-4) and target copy (every 500 updates) than Atari Rainbow: runs here are 10^4-10^5 updates.

Run folder (``out_dir``)::

    config.json            the TrainConfig (a resume must match it, budgets aside)
    checkpoints/last.*     full learner state (nets, Adam, counters) + run counters, atomic
    checkpoints/best.*     the policy with the best validation utility so far
    replay.npz, demo.npz   replay memories (when ``save_replay``); else a resume refills them
    metrics.csv            one row per log interval and per evaluation (TensorBoard if installed)
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from packbench.config import ConfigError, from_dict, to_dict, with_overrides

__all__ = ["TrainConfig", "train", "load_run_config", "export_policy", "default_run_dir", "margin_loss",
           "equivalent_rows"]

#: TrainConfig fields that may change when a run is resumed (budgets, parallelism, logging).
RESUMABLE = ("steps", "hours", "workers", "sync_envs", "env_kind", "backend", "resume", "init_from",
             "log_every_s", "checkpoint_every_s", "eval_every", "torch_threads")


@dataclass(frozen=True)
class TrainConfig:
    """One training run (defaults: what worked best on the 2-core machine, see module docstring).

    Attributes:
        dataset: prepared dataset name or folder.
        steps / hours: budget in env steps / wall-clock hours, totals over all resumes (None:
            unlimited; training then runs until interrupted).
        workers: environment workers stepped by the actor process; 0 = synchronous mode.
        sync_envs: environments stepped per round in synchronous mode.
        env_kind: where async env workers live: ``local`` (inside the actor process: fastest on
            2 cores), ``process`` (one process each), ``auto`` (process when > 4 CPUs).
        backend: ``local`` or ``ray`` (env workers as Ray actors; ``pip install packbench[ray]``).
        seed: master seed (network init, train sequences, replay sampling).
        sim_mode: training physics, ``partial`` / ``kinematic`` / ``full``.
        env / net / rainbow: overrides of EnvConfig / NetConfig / RainbowConfig (nested dicts).
        lr, batch_size, n_step, target_update: the Rainbow settings tuned here.
        learner_points: points per cloud inside the learner (the actor sees all n_points).
        replay_capacity: transitions in the replay (1e5 ~ 0.44 GB).
        replay_ratio: sampled transitions per env step that the actor is throttled to.
        warmup_steps: env steps before learning starts (after the demonstrations).
        teacher: demonstrating heuristic (a ``*-candidates`` method id), or None.
        demo_steps: env steps the teacher plays at the start; pretrain_updates: updates on
            them before the policy acts; teacher_mix: later share of teacher episodes.
        demo_capacity / demo_batch / margin / demo_weight / margin_every: the permanent
            demonstration buffer and its large-margin loss (margin in return units).
        publish_every: push weights to the actor every this many updates.
        eval_every / eval_episodes / eval_sim_mode: validation (held-out split) cadence in
            updates, size and physics.
        checkpoint_every_s / log_every_s: seconds between checkpoints / progress lines.
        save_replay: write the replay memories with each checkpoint.
        init_from: start from this checkpoint's weights (policy or training checkpoint).
        resume: continue the run in ``out_dir``.
        torch_threads: intra-op threads of the learner.
    """

    dataset: str = "blockout"
    steps: int | None = None
    hours: float | None = None
    workers: int = 2
    sync_envs: int = 4
    env_kind: str = "auto"
    backend: str = "local"
    seed: int = 0
    sim_mode: str = "partial"
    env: dict = field(default_factory=dict)
    net: dict = field(default_factory=dict)
    rainbow: dict = field(default_factory=dict)
    lr: float = 1e-4
    batch_size: int = 32
    n_step: int = 3
    target_update: int = 500
    learner_points: int = 256
    replay_capacity: int = 50_000
    replay_ratio: float = 4.0
    warmup_steps: int = 500
    teacher: str | None = "hm-candidates"
    demo_steps: int = 3000
    pretrain_updates: int = 1500
    teacher_mix: float = 0.0
    demo_capacity: int = 20_000
    demo_batch: int = 16
    margin: float = 0.2
    demo_weight: float = 1.0
    margin_every: int = 1
    publish_every: int = 25
    eval_every: int = 1000
    eval_episodes: int = 32
    eval_sim_mode: str = "full"
    checkpoint_every_s: float = 600.0
    log_every_s: float = 30.0
    save_replay: bool = True
    init_from: str | None = None
    resume: bool = False
    torch_threads: int = 1

    def __post_init__(self):
        if self.steps is not None and self.steps < 1 or self.hours is not None and self.hours <= 0:
            raise ConfigError(f"TrainConfig: steps must be >= 1 and hours > 0, got {self.steps}, {self.hours}")
        if self.workers < 0 or self.sync_envs < 1 or self.replay_ratio <= 0:
            raise ConfigError("TrainConfig: need workers >= 0, sync_envs >= 1 and replay_ratio > 0")
        for key in ("sim_mode", "eval_sim_mode"):
            if getattr(self, key) not in ("full", "partial", "kinematic"):
                raise ConfigError(f"TrainConfig.{key}: unknown mode {getattr(self, key)!r}; known: full, partial, kinematic")
        if self.env_kind not in ("auto", "local", "process") or self.backend not in ("local", "ray"):
            raise ConfigError(f"TrainConfig: env_kind {self.env_kind!r} / backend {self.backend!r} unknown")

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        return from_dict(cls, data, "TrainConfig")


def default_run_dir(dataset: str) -> Path:
    """``<data root>/runs/<dataset>``: where ``packbench train`` writes without ``--out``."""
    from packbench.paths import data_root

    return data_root() / "runs" / Path(str(dataset)).name


def margin_loss(q, mask, expert, margin: float, same=None):
    """DQfD large-margin loss, mean over the batch.

    Args:
        q: (B, N) Q values, ``-inf`` on masked rows.
        mask: (B, N) bool valid rows; expert: (B,) int64 demonstrated rows (valid).
        margin: the margin m, in return units.
        same: optional (B, N) bool, rows that place the object exactly like the expert's row
            (see :func:`equivalent_rows`); they are left out of the max, because no Q can
            (or should) separate two identical placements.

    Returns:
        Scalar ``mean_b( max(q_E, max_{a not same} q_a + m) - q_E )`` (>= 0; 0 once the
        expert's Q leads every other valid placement by m).
    """
    import torch

    rows = torch.arange(q.shape[0], device=q.device)
    others = mask.clone()
    if same is not None:
        others &= ~same
    others[rows, expert] = False
    q_e = q[rows, expert]
    rival = torch.where(others, q + float(margin), torch.full_like(q, float("-inf"))).max(dim=1).values
    return (torch.maximum(rival, q_e) - q_e).mean()


def equivalent_rows(candidates, mask, points, expert, tol: float = 1e-3):
    """(B, N) bool: valid rows whose placement equals the expert row's up to symmetry.

    Two rows are taken as the same placement when their FLB corner ``(lx, ly, lz)`` and their
    rotated AABB footprint agree within ``tol`` metres — e.g. θ and θ + π of a centrally
    symmetric piece. (θ vs θ + π of an L-shape also match and are thereby only spared the
    margin, not confused: the TD loss still tells them apart.)

    Args:
        candidates: (B, N, 4) rows (θ, lx, ly, lz); mask: (B, N) bool; points: (B, P, 3)
            canonical clouds (their extents give the footprint); expert: (B,) rows.
    """
    import torch

    ext = points.amax(dim=1) - points.amin(dim=1)
    theta = candidates[..., 0]
    c, s = torch.cos(theta).abs(), torch.sin(theta).abs()
    wx = c * ext[:, :1] + s * ext[:, 1:2]
    wy = s * ext[:, :1] + c * ext[:, 1:2]
    key = torch.stack([candidates[..., 1], candidates[..., 2], candidates[..., 3], wx, wy], dim=-1)
    rows = torch.arange(candidates.shape[0], device=candidates.device)
    ref = key[rows, expert].unsqueeze(1)
    return mask & ((key - ref).abs() < tol).all(dim=-1)


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4f}"


class _Metrics:
    """metrics.csv (fixed columns, appended; resumed runs continue the file) + TensorBoard."""

    COLUMNS = ("wall_s", "env_steps", "updates", "episodes", "env_steps_per_s", "updates_per_s", "loss",
               "q_taken", "margin_loss", "recent_utility", "val_utility", "val_teacher", "replay_size",
               "teacher_prob", "suspended", "killed")

    def __init__(self, out: Path):
        self.path = out / "metrics.csv"
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tensorboard"))
        except Exception:  # TensorBoard is optional (ImportError, or a broken install)
            self.tb = None

    def write(self, row: dict) -> None:
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.COLUMNS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in self.COLUMNS})
            f.flush()
            os.fsync(f.fileno())
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v) and k not in ("env_steps", "wall_s"):
                    self.tb.add_scalar(k, v, int(row["env_steps"]))

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


# --------------------------------------------------------------------------- experience sources
class _SyncSource:
    """Acting in the learner's process: one actor round per poll, the learner's own network."""

    def __init__(self, spec, net):
        from packbench.learned.actors import Actor

        self.actor = Actor(spec, net=net)

    def set(self, teacher_prob: float, allowed_steps: int) -> None:
        self.actor.teacher_prob = teacher_prob

    def poll(self, timeout: float) -> list[dict]:
        a = self.actor
        t, e = a.round()
        return [{"transitions": t, "episodes": e, "next_index": a.next_index, "next_stream": a.next_stream,
                 "counters": {"suspended": a.counters.suspended, "killed": a.counters.killed}}]

    def publish(self, learner) -> None:
        """Nothing to do: the actor acts with the learner's online network itself."""

    def close(self) -> None:
        self.actor.close()


class _AsyncSource:
    """The actor process (:func:`~packbench.learned.actors.actor_main`) and its channels."""

    def __init__(self, spec, learner, base_steps: int):
        import multiprocessing as mp

        from packbench.learned.actors import SharedWeights, actor_main

        ctx = mp.get_context("spawn")
        self.shared = SharedWeights(learner.policy_state_dict(), ctx)
        self.queue, self.stop = ctx.Queue(maxsize=16), ctx.Event()
        self.budget, self.teacher_prob = ctx.Value("q", 0), ctx.Value("d", 0.0)
        self.base = int(base_steps)
        # Not a daemon: the actor may start env-worker processes of its own.
        self.proc = ctx.Process(target=actor_main, name="packbench-actor",
                                args=(spec, self.shared, self.queue, self.stop, self.budget, self.teacher_prob))
        self.proc.start()

    def set(self, teacher_prob: float, allowed_steps: int) -> None:
        self.teacher_prob.value = float(teacher_prob)
        self.budget.value = int(max(0, allowed_steps - self.base))

    def poll(self, timeout: float) -> list[dict]:
        import queue

        out = []
        try:
            out.append(self.queue.get(timeout=timeout) if timeout > 0 else self.queue.get_nowait())
            while len(out) < 64:
                out.append(self.queue.get_nowait())
        except queue.Empty:
            pass
        if not out and not self.proc.is_alive():
            raise RuntimeError(f"the actor process died (exit code {self.proc.exitcode}); see its traceback above")
        return out

    def publish(self, learner) -> None:
        self.shared.publish(learner.online.state_dict())

    def close(self) -> None:
        import queue

        self.stop.set()
        deadline = time.monotonic() + 15.0
        while self.proc.is_alive() and time.monotonic() < deadline:
            try:  # drain, so a put() in flight cannot keep the actor from seeing the stop
                self.queue.get(timeout=0.1)
            except queue.Empty:
                pass
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)


# --------------------------------------------------------------------------- the trainer
_COUNTERS = {"env_steps": 0, "episodes": 0, "next_index": 0, "next_stream": 0, "wall_s": 0.0,
             "best_val": None, "val_utility": None, "val_teacher": None, "margin_updates": 0}


class Trainer:
    """Learner, replays, experience source, evaluation and checkpoints of one run (see :func:`train`)."""

    def __init__(self, cfg: TrainConfig, out: Path, log: Callable[[str], None]):
        import torch

        from packbench.datasets.store import load_dataset
        from packbench.env.factory import env_config_for
        from packbench.learned.policy import policy_config

        torch.set_num_threads(max(1, cfg.torch_threads))
        self.cfg, self.out, self.log = cfg, out, log
        self.ds = load_dataset(cfg.dataset)
        sim = {**cfg.env.get("sim", {}), "mode": cfg.sim_mode}
        self.env_overrides = {**cfg.env, "sim": sim}
        self.env_cfg = env_config_for(self.ds, self.env_overrides)
        if self.env_cfg.buffer_size != 1:
            raise ConfigError(f"TrainConfig.env: training supports buffer_size 1, got {self.env_cfg.buffer_size}")
        self.expected = policy_config(self.env_cfg)
        self._prepare_folder()
        self._build()
        self.c = dict(_COUNTERS)
        if cfg.resume and (out / "checkpoints" / "last.json").exists():
            self._resume()
        elif cfg.init_from:
            self._init_from(cfg.init_from)
        self.metrics = _Metrics(out)
        self.source = None
        self.recent: list[float] = []
        self.last: dict[str, Any] = {}

    # ------------------------------------------------------------------ setup
    def _prepare_folder(self) -> None:
        import json

        from packbench._io import atomic_write_json
        from packbench.learned.checkpoint import config_differences

        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / "config.json"
        if path.exists():
            if not self.cfg.resume:
                raise ConfigError(f"{self.out}: already holds a training run; resume it (--resume) or use another --out")
            saved = json.loads(path.read_text())
            mine = {k: v for k, v in to_dict(self.cfg).items() if k not in RESUMABLE}
            diffs = config_differences({k: v for k, v in saved.items() if k not in RESUMABLE}, mine)
            if diffs:
                raise ConfigError(f"{path}: cannot resume with another config: "
                                  + "; ".join(f"{k}: run has {s!r}, asked {e!r}" for k, s, e in diffs))
        atomic_write_json(path, to_dict(self.cfg))

    def _build(self, net_dict: dict | None = None) -> None:
        from packbench.learned.actors import CloudProvider
        from packbench.learned.networks import NetConfig
        from packbench.learned.policy import policy_config
        from packbench.learned.rainbow import Learner, RainbowConfig
        from packbench.learned.replay import ReplayBuffer

        cfg, env = self.cfg, self.env_cfg
        if net_dict is None:
            base = NetConfig(container=env.container, dh=env.dh, n_points=env.n_points,
                             n_candidates=env.n_candidates, v_max=float(env.reward_scale), seed=cfg.seed)
            net_dict = {**to_dict(base), **cfg.net}
        self.net_cfg = NetConfig.from_dict(net_dict)
        self.rb_cfg = with_overrides(RainbowConfig(lr=cfg.lr, batch_size=cfg.batch_size, n_step=cfg.n_step,
                                                   target_update=cfg.target_update), cfg.rainbow)
        self.learner = Learner(self.net_cfg, self.rb_cfg)
        self.config = {**policy_config(env, self.net_cfg), "rainbow": to_dict(self.rb_cfg)}
        self.provider = CloudProvider(self.ds, cfg.learner_points, seed=cfg.seed + 2)
        grid = env.container.grid_shape(env.dh)

        def replay(capacity: int, alpha: float, seed: int) -> ReplayBuffer:
            rb = self.rb_cfg
            return ReplayBuffer(capacity, grid, env.n_candidates, cfg.learner_points, n_step=rb.n_step,
                                gamma=rb.gamma, alpha=alpha, priority_eps=rb.priority_eps,
                                points_provider=self.provider, seed=seed)

        self.replay = replay(cfg.replay_capacity, self.rb_cfg.alpha, cfg.seed + 1)
        # Demonstrations are sampled uniformly (alpha 0) for the margin loss only.
        self.demo = replay(cfg.demo_capacity, 0.0, cfg.seed + 3) if cfg.teacher else None

    def _init_from(self, path: str) -> None:
        from packbench.learned.checkpoint import load_checkpoint

        state, saved = load_checkpoint(path, expected_config=self.expected)
        self._build({**saved["net"], "seed": self.cfg.seed})
        weights = state["online"] if "online" in state else state
        self.learner.online.load_state_dict(weights)
        self.learner.target.load_state_dict(weights)
        self.log(f"[train] initialised from {path}")

    def _resume(self) -> None:
        from packbench.learned.checkpoint import load_checkpoint, read_checkpoint_meta

        stem = self.out / "checkpoints" / "last"
        state, saved = load_checkpoint(stem, expected_config=self.expected)
        self._build(saved["net"])
        self.learner.load_state_dict(state)
        extra = read_checkpoint_meta(stem)["extra"]
        self.c.update(extra["counters"])
        for name, buf in (("replay", self.replay), ("demo", self.demo)):
            info, path = extra.get(name) or {}, self.out / f"{name}.npz"
            if buf is None or not info.get("saved") or not path.exists():
                continue
            buf.load(path)
            if buf.steps_added != info.get("steps_added"):  # a crash between the two writes
                self.log(f"[train] {path.name} is from another moment than the checkpoint; refilling it")
                self._build(saved["net"])
                self.learner.load_state_dict(state)
                return
        self.log(f"[train] resumed {self.out} at env step {self.c['env_steps']}, update {self.learner.updates}, "
                 f"replay {len(self.replay)}")

    # ------------------------------------------------------------------ schedule
    @property
    def learning_start(self) -> int:
        """Env steps before the first update (enough for a few batches in any case)."""
        start = self.cfg.demo_steps if self.cfg.teacher else self.cfg.warmup_steps
        return max(int(start), 4 * self.cfg.batch_size)

    def _pretrain(self) -> int:
        return self.cfg.pretrain_updates if self.cfg.teacher else 0

    def _due_updates(self, factor: float = 1.0) -> float:
        """Updates the replay ratio allows after ``env_steps`` env steps."""
        steps = self.c["env_steps"] - self.learning_start
        if steps < 0:
            return 0
        return self._pretrain() + steps * self.cfg.replay_ratio * factor / self.cfg.batch_size

    def _allowed_steps(self) -> int:
        rl = max(0, self.learner.updates - self._pretrain())
        # Slack: each env stream holds up to n steps that are not sampleable yet.
        envs = self.cfg.workers or self.cfg.sync_envs
        slack = envs * (self.rb_cfg.n_step + 1)
        return int(self.learning_start + rl * self.cfg.batch_size / self.cfg.replay_ratio) + slack

    def _budget_left(self) -> bool:
        cfg, c = self.cfg, self.c
        if cfg.steps is not None and c["env_steps"] >= cfg.steps:
            return False
        return cfg.hours is None or self._wall(time.monotonic()) < cfg.hours * 3600.0

    def _wall(self, now: float) -> float:
        """Training wall seconds, summed over this session and every resumed one before it."""
        return self._wall_base + now - self._t0

    # ------------------------------------------------------------------ loop
    def _start_source(self):
        import os as _os

        from packbench.learned.actors import ActorSpec

        cfg = self.cfg
        kind = cfg.env_kind
        if cfg.backend == "ray" and cfg.workers:
            from packbench.bench.ray_backend import _import_ray

            _import_ray()  # fail here, with the install hint, not inside the actor process
            kind = "ray"
        elif kind == "auto":
            kind = "process" if (_os.cpu_count() or 1) > 4 else "local"
        spec = ActorSpec(dataset=str(self.ds.root), env_overrides=self.env_overrides, net=to_dict(self.net_cfg),
                         seed=cfg.seed, n_envs=cfg.workers or cfg.sync_envs, env_kind=kind if cfg.workers else "local",
                         teacher=cfg.teacher, first_stream=int(self.c["next_stream"]),
                         first_index=int(self.c["next_index"]), torch_threads=1)
        if cfg.workers == 0:
            return _SyncSource(spec, self.learner.online)
        return _AsyncSource(spec, self.learner, self.c["env_steps"])

    def run(self) -> dict:
        """Act and learn until the budget is spent (or Ctrl-C); checkpoint; return the summary."""
        cfg, c = self.cfg, self.c
        self.source = self._start_source()
        t0 = t_log = t_ckpt = time.monotonic()
        self._t0, self._wall_base = t0, float(c["wall_s"])
        start = (c["env_steps"], self.learner.updates)
        self._mark = (t0, *start)
        interrupted = False
        if cfg.teacher and c["val_teacher"] is None and cfg.eval_episodes > 0:
            c["val_teacher"] = self._evaluate(teacher=True)
            self.log(f"[train] teacher {cfg.teacher} validation utility {c['val_teacher']:.4f}")
        try:
            while self._budget_left():
                demo_phase = cfg.teacher is not None and c["env_steps"] < cfg.demo_steps
                self.source.set(1.0 if demo_phase else cfg.teacher_mix, self._allowed_steps())
                learn = (c["env_steps"] >= self.learning_start and len(self.replay) >= cfg.batch_size
                         and self.learner.updates < self._due_updates(1.0 if cfg.workers == 0 else 2.0))
                if cfg.workers == 0:
                    if not learn:
                        self._ingest(self.source.poll(0.0))
                else:
                    self._ingest(self.source.poll(0.0 if learn else 0.05))
                if learn:
                    self._learn()
                now = time.monotonic()
                if now - t_log >= cfg.log_every_s:
                    self._log_progress(now)
                    t_log = now
                if self._eval_due():
                    self._eval_and_keep_best()
                if now - t_ckpt >= cfg.checkpoint_every_s:
                    self._checkpoint()
                    t_ckpt = time.monotonic()
        except KeyboardInterrupt:
            interrupted = True
            self.log("[train] interrupted: writing a checkpoint")
        if not interrupted and cfg.eval_episodes > 0 and self.learner.updates > 0 \
                and self.c.get("_last_eval_updates") != self.learner.updates:
            self._eval_and_keep_best()
        self._checkpoint()
        self.metrics.write(self._row(time.monotonic()))
        return self._summary(t0, start, interrupted)

    def _ingest(self, messages: list[dict]) -> None:
        c, n = self.c, self.env_cfg.n_candidates
        for msg in messages:
            for t in msg["transitions"]:
                cand = np.zeros((n, 4), np.float32)
                mask = np.zeros(n, bool)
                cand[:len(t.rows)], mask[:len(t.mask)] = t.rows, t.mask
                self.replay.add(t.stream, t.heightmap, t.key, cand, mask, t.action, t.reward, t.done)
                if t.demo and self.demo is not None:
                    self.demo.add(t.stream, t.heightmap, t.key, cand, mask, t.action, t.reward, t.done)
                c["env_steps"] += 1
            for e in msg["episodes"]:
                c["episodes"] += 1
                if not e.demo:
                    self.recent = (self.recent + [e.utility])[-50:]
            c["next_index"] = max(c["next_index"], int(msg["next_index"]))
            c["next_stream"] = max(c["next_stream"], int(msg["next_stream"]))
            self.last.update({k: msg["counters"][k] for k in ("suspended", "killed")})

    def _learn(self) -> None:
        cfg = self.cfg
        m = self.learner.train_step(self.replay)
        self.last.update({k: m[k] for k in ("loss", "q_taken")})
        if (self.demo is not None and cfg.demo_weight > 0 and len(self.demo) >= cfg.demo_batch
                and self.learner.updates % max(1, cfg.margin_every) == 0):
            self.last["margin_loss"] = self._margin_step()
        if self.learner.updates % max(1, cfg.publish_every) == 0:
            self.source.publish(self.learner)

    def _margin_step(self) -> float:
        """One Adam step on the large-margin loss over a demonstration batch (DQfD J_E)."""
        import torch

        b = self.demo.sample(self.cfg.demo_batch, beta=1.0)
        net, opt = self.learner.online, self.learner.optimizer
        net.train()
        net.reset_noise()
        t = [torch.from_numpy(np.asarray(x)) for x in (b.heightmap, b.points, b.candidates, b.mask)]
        _, q = net(t[0].float(), t[1].float(), t[2].float(), t[3].bool())
        expert = torch.from_numpy(b.action)
        same = equivalent_rows(t[2].float(), t[3].bool(), t[1].float(), expert)
        loss = self.cfg.demo_weight * margin_loss(q, t[3].bool(), expert, self.cfg.margin, same)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), self.rb_cfg.grad_clip)
        opt.step()
        self.c["margin_updates"] += 1
        return float(loss.detach())

    # ------------------------------------------------------------------ evaluation
    def _eval_due(self) -> bool:
        u, cfg = self.learner.updates, self.cfg
        if cfg.eval_episodes <= 0 or u == 0 or self.c.get("_last_eval_updates") == u:
            return False
        return u % max(1, cfg.eval_every) == 0 or (cfg.teacher is not None and u == self._pretrain())

    def _evaluate(self, teacher: bool = False) -> float:
        """Mean utility on the held-out validation sequences (greedy policy, ``eval_sim_mode``)."""
        from packbench.bench.runner import episode_seed, run_episode
        from packbench.datasets.sequences import generate_sequences
        from packbench.env.core import PackingCore
        from packbench.env.factory import env_config_for, make_generator
        from packbench.learned.policy import LearnedPolicy
        from packbench.registry import methods

        cfg = self.cfg
        if not hasattr(self, "_eval_core"):
            env = env_config_for(self.ds, {**self.env_overrides, "sim": {**self.env_overrides["sim"],
                                                                         "mode": cfg.eval_sim_mode}})
            self._eval_core = PackingCore(self.ds, env)
            self._val = generate_sequences(make_generator(self.ds)[0], cfg.eval_episodes, cfg.seed, "validation")
        core = self._eval_core
        method = methods.make(cfg.teacher) if teacher else LearnedPolicy.from_network(self.learner.online, core.cfg)
        utils = [run_episode(core, method, "eval", s, episode_seed(cfg.seed, s.sequence_id)).utility for s in self._val]
        self.learner.online.train()
        return float(np.mean(utils))

    def _eval_and_keep_best(self) -> None:
        from packbench.learned.checkpoint import save_checkpoint

        c = self.c
        t = time.monotonic()
        val = self._evaluate()
        c["val_utility"], c["_last_eval_updates"] = val, self.learner.updates
        best = c["best_val"] is None or val > c["best_val"]
        if best:
            c["best_val"] = val
            save_checkpoint(self.out / "checkpoints" / "best", self.learner.online, self.config, self._extra(val))
        self.log(f"[train] validation utility {val:.4f} at update {self.learner.updates} "
                 f"({'new best' if best else 'best ' + _fmt(c['best_val'])}; teacher {_fmt(c['val_teacher'])}) "
                 f"[{time.monotonic() - t:.1f} s]")
        self.metrics.write({**self._row(time.monotonic()), "val_utility": val})

    # ------------------------------------------------------------------ records
    def _extra(self, val: float | None = None) -> dict:
        import platform

        return {"dataset": self.ds.name, "dataset_objects": [o.name for o in self.ds.objects],
                "dataset_config_hash": self.ds.config_hash, "val_utility": val, "env_steps": self.c["env_steps"],
                "updates": self.learner.updates, "train_hours": round(self._wall(time.monotonic()) / 3600.0, 4),
                "sim_mode": self.cfg.sim_mode, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs"}

    def _checkpoint(self) -> None:
        from packbench.learned.checkpoint import save_checkpoint

        self.c["wall_s"] = self._wall(time.monotonic())
        extra = {"counters": {k: v for k, v in self.c.items() if not k.startswith("_")}, **self._extra()}
        for name, buf in (("replay", self.replay), ("demo", self.demo)):
            if buf is not None:
                if self.cfg.save_replay:
                    buf.save(self.out / f"{name}.npz")
                extra[name] = {"saved": self.cfg.save_replay, "steps_added": buf.steps_added, "pos": buf.pos,
                               "size": len(buf)}
        save_checkpoint(self.out / "checkpoints" / "last", self.learner, self.config, extra)

    def _row(self, now: float) -> dict:
        t, steps, updates = self._mark
        dt = max(now - t, 1e-9)
        c = self.c
        return {"wall_s": round(self._wall(now), 1), "env_steps": c["env_steps"],
                "updates": self.learner.updates, "episodes": c["episodes"],
                "env_steps_per_s": round((c["env_steps"] - steps) / dt, 2),
                "updates_per_s": round((self.learner.updates - updates) / dt, 3),
                "loss": self.last.get("loss"), "q_taken": self.last.get("q_taken"),
                "margin_loss": self.last.get("margin_loss"),
                "recent_utility": round(float(np.mean(self.recent)), 4) if self.recent else None,
                "val_teacher": c["val_teacher"], "replay_size": len(self.replay),
                "teacher_prob": 1.0 if self.cfg.teacher and c["env_steps"] < self.cfg.demo_steps else self.cfg.teacher_mix,
                "suspended": self.last.get("suspended", 0), "killed": self.last.get("killed", 0)}

    def _log_progress(self, now: float) -> None:
        row = self._row(now)
        self.metrics.write(row)
        self._mark = (now, self.c["env_steps"], self.learner.updates)
        ru = row["recent_utility"]
        self.log(f"[train] env steps {row['env_steps']} ({row['env_steps_per_s']:.1f}/s) | updates {row['updates']} "
                 f"({row['updates_per_s']:.2f}/s) | episode utility {_fmt(ru)} | loss {_fmt(row['loss'])} | "
                 f"val {_fmt(self.c['val_utility'])} (best {_fmt(self.c['best_val'])}, teacher {_fmt(self.c['val_teacher'])})")

    def _summary(self, t0: float, start: tuple[int, int], interrupted: bool) -> dict:
        dt = max(time.monotonic() - t0, 1e-9)
        c = self.c
        return {"out_dir": str(self.out), "dataset": self.ds.name, "env_steps": c["env_steps"],
                "updates": self.learner.updates, "episodes": c["episodes"], "wall_s": round(c["wall_s"], 1),
                "env_steps_per_s": round((c["env_steps"] - start[0]) / dt, 2),
                "updates_per_s": round((self.learner.updates - start[1]) / dt, 3),
                "recent_utility": float(np.mean(self.recent)) if self.recent else None,
                "val_utility": c["val_utility"], "best_val": c["best_val"], "val_teacher": c["val_teacher"],
                "interrupted": interrupted, "checkpoint": str(self.out / "checkpoints" / "last")}

    def close(self) -> None:
        if self.source is not None:
            self.source.close()
            self.source = None
        if hasattr(self, "_eval_core"):
            self._eval_core.close()
        if hasattr(self, "metrics"):
            self.metrics.close()


def train(cfg: TrainConfig, out_dir: str | os.PathLike | None = None,
          log: Callable[[str], None] | None = None) -> dict:
    """Train the placement policy; returns a summary dict (counters, throughput, best validation).

    Args:
        cfg: the run's settings.
        out_dir: run folder (default :func:`default_run_dir`); must be empty or, with
            ``cfg.resume``, hold the run to continue.
        log: receives progress lines (default: stderr).

    Raises:
        ConfigError: resuming with a config that differs in a non-budget key, or a folder that
            already holds a run without ``resume``.
    """
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    out = Path(out_dir) if out_dir is not None else default_run_dir(cfg.dataset)
    trainer = Trainer(cfg, out.expanduser().resolve(), log)
    try:
        return trainer.run()
    finally:
        trainer.close()


def load_run_config(run_dir: str | os.PathLike, **overrides: Any) -> TrainConfig:
    """The :class:`TrainConfig` of the run in ``run_dir``, set to resume (what ``--resume`` needs).

    Args:
        run_dir: a folder written by :func:`train`.
        overrides: new values of resumable keys only (budgets, workers, logging; see
            ``RESUMABLE``), e.g. ``hours=4``.

    Raises:
        ConfigError: no run there, or an override of a key a resume must keep.
    """
    import json

    path = Path(run_dir).expanduser() / "config.json"
    if not path.exists():
        raise ConfigError(f"{path}: no training run to resume here")
    bad = sorted(set(overrides) - set(RESUMABLE))
    if bad:
        raise ConfigError(f"{path}: a resumed run keeps its config; cannot change {', '.join(bad)} "
                          f"(changeable: {', '.join(RESUMABLE)})")
    data = {**json.loads(path.read_text()), **overrides, "resume": True}
    return TrainConfig.from_dict(data)


def export_policy(run_dir: str | os.PathLike, dest: str | os.PathLike | None = None) -> tuple[Path, Path]:
    """Copy a run's best policy (by validation utility; else its last weights) to
    ``dest/<dataset>.{pt,json}`` (default: the shipped ``packbench/learned/weights/``)."""
    import json

    from packbench.learned.checkpoint import load_checkpoint, read_checkpoint_meta, save_checkpoint
    from packbench.learned.networks import CandidateQNet, NetConfig
    from packbench.learned.policy import WEIGHTS_DIR

    run = Path(run_dir).expanduser().resolve()
    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    stem = run / "checkpoints" / ("best" if (run / "checkpoints" / "best.json").exists() else "last")
    state, saved = load_checkpoint(stem)
    meta = read_checkpoint_meta(stem)
    net = CandidateQNet(NetConfig.from_dict(saved["net"]))
    net.load_state_dict(state["online"] if "online" in state else state)
    from packbench.datasets.store import load_dataset

    name = load_dataset(cfg.dataset).name
    extra = dict(meta.get("extra", {}))
    extra.update({"exported_from": str(stem), "train_config": to_dict(cfg)})
    return save_checkpoint(Path(dest or WEIGHTS_DIR) / name, net, saved, extra)
