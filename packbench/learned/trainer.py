"""The training loop behind ``packbench train`` (:func:`packbench.learned.train.train`).

One :class:`Trainer` owns a run: Rainbow learner, replay and demonstration memories, experience
source, validation (best policy kept as ``checkpoints/best``) and atomic checkpoints. Schedule:
the teacher's ``demo_steps``, ``pretrain_updates`` updates on them, then acting and learning at
``replay_ratio`` sampled transitions per env step.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from packbench.config import ConfigError, to_dict, with_overrides
from packbench.learned.config import RESUMABLE, TrainConfig
from packbench.learned.demos import equivalent_rows, margin_loss
from packbench.learned.experience import AsyncSource, MetricsLog, SyncSource, fmt

__all__ = ["Trainer", "recorded_config", "local_paths", "PATH_FIELDS"]

#: TrainConfig fields that may hold a path (``dataset`` may also be a dataset name)
PATH_FIELDS = ("dataset", "init_from")


def _is_path(key: str, value: str) -> bool:
    if key != "dataset":
        return True
    from packbench.datasets.store import resolve_dataset_path

    return resolve_dataset_path(value) == Path(value).expanduser()  # not a name looked up under the root


def recorded_config(cfg: TrainConfig) -> dict:
    """``cfg`` as a run folder's ``config.json`` and an exported sidecar record it.

    Paths are written as :func:`packbench.paths.portable_path` names them (``<data root>/...``,
    ``packbench/...`` or the bare file name), so no machine folder is written; a dataset name
    stays a name.
    """
    from packbench.paths import portable_path

    d = to_dict(cfg)
    for key in PATH_FIELDS:
        if d.get(key) is not None and _is_path(key, str(d[key])):
            d[key] = portable_path(d[key])
    return d


def local_paths(recorded: dict) -> dict:
    """A recorded config with its path fields as paths on this machine (:func:`~packbench.paths.local_path`)."""
    from packbench.paths import local_path

    return {k: str(local_path(v)) if k in PATH_FIELDS and v is not None else v for k, v in recorded.items()}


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
        self.metrics = MetricsLog(out)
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
        record = recorded_config(self.cfg)  # portable paths: no machine folder in the run folder
        if path.exists():
            if not self.cfg.resume:
                raise ConfigError(f"{self.out}: already holds a training run; resume it (--resume) "
                                  "or use another --out")
            saved = json.loads(path.read_text())
            mine = {k: v for k, v in record.items() if k not in RESUMABLE}
            diffs = config_differences({k: v for k, v in saved.items() if k not in RESUMABLE}, mine)
            given = to_dict(self.cfg)  # a folder written before records were portable holds paths as given
            diffs = [(k, s, e) for k, s, e in diffs if s != given.get(k)]
            if diffs:
                raise ConfigError(f"{path}: cannot resume with another config: "
                                  + "; ".join(f"{k}: run has {s!r}, asked {e!r}" for k, s, e in diffs))
        atomic_write_json(path, record)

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
        from packbench.learned.networks import widen_state_dict

        state, saved = load_checkpoint(path, expected_config=self.expected)
        # The saved widths with this run's footprint switch (self.net_cfg: defaults + cfg.net): a
        # checkpoint from before the footprint statistics is widened with zero columns.
        self._build({**saved["net"], "footprint_features": self.net_cfg.footprint_features, "seed": self.cfg.seed})
        weights = widen_state_dict(state["online"] if "online" in state else state, self.learner.online)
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
        """Training wall seconds, summed over this run and every run it resumed."""
        return self._wall_base + now - self._t0

    # ------------------------------------------------------------------ loop
    def _start_source(self):
        import os as _os

        from packbench.learned.actors import ActorSpec

        cfg = self.cfg
        kind = cfg.env_kind
        if cfg.backend == "ray" and cfg.workers:
            from packbench._optional import import_ray

            import_ray()  # fail here, with the install hint, not inside the actor process
            kind = "ray"
        elif kind == "auto":
            kind = "process" if (_os.cpu_count() or 1) > 4 else "local"
        spec = ActorSpec(dataset=str(self.ds.root), env_overrides=self.env_overrides, net=to_dict(self.net_cfg),
                         seed=cfg.seed, n_envs=cfg.workers or cfg.sync_envs, env_kind=kind if cfg.workers else "local",
                         teacher=cfg.teacher, first_stream=int(self.c["next_stream"]),
                         first_index=int(self.c["next_index"]), torch_threads=1)
        if cfg.workers == 0:
            return SyncSource(spec, self.learner.online)
        return AsyncSource(spec, self.learner, self.c["env_steps"])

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
        from packbench.datasets.sequences import generate_sequences
        from packbench.env.core import PackingCore
        from packbench.env.episode import episode_seed, run_episode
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
        method = (methods.make(cfg.teacher, dataset=core.dataset) if teacher
                  else LearnedPolicy.from_network(self.learner.online, core.cfg))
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
        extra = self._extra(val)
        if best:
            c["best_val"] = val
            save_checkpoint(self.out / "checkpoints" / "best", self.learner.online, self.config, extra)
        if self.cfg.keep_evals:
            save_checkpoint(self.out / "checkpoints" / "evals" / f"u{self.learner.updates:07d}", self.learner.online,
                            self.config, extra)
        self.log(f"[train] validation utility {val:.4f} at update {self.learner.updates} "
                 f"({'new best' if best else 'best ' + fmt(c['best_val'])}; teacher {fmt(c['val_teacher'])}) "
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
                "teacher_prob": (1.0 if self.cfg.teacher and c["env_steps"] < self.cfg.demo_steps
                                 else self.cfg.teacher_mix),
                "suspended": self.last.get("suspended", 0), "killed": self.last.get("killed", 0)}

    def _log_progress(self, now: float) -> None:
        row = self._row(now)
        self.metrics.write(row)
        self._mark = (now, self.c["env_steps"], self.learner.updates)
        ru = row["recent_utility"]
        self.log(f"[train] env steps {row['env_steps']} ({row['env_steps_per_s']:.1f}/s) | updates {row['updates']} "
                 f"({row['updates_per_s']:.2f}/s) | episode utility {fmt(ru)} | loss {fmt(row['loss'])} | "
                 f"val {fmt(self.c['val_utility'])} (best {fmt(self.c['best_val'])}, "
                 f"teacher {fmt(self.c['val_teacher'])})")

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
        """Stop the actors and release their environments."""
        if self.source is not None:
            self.source.close()
            self.source = None
        if hasattr(self, "_eval_core"):
            self._eval_core.close()
        if hasattr(self, "metrics"):
            self.metrics.close()
