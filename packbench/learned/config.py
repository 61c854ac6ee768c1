"""The training run's configuration (:class:`TrainConfig`) and its running totals (:class:`TrainCounters`).

:class:`TrainConfig` holds every setting of ``packbench train`` (recorded as the run folder's
``config.json``); :class:`TrainCounters` is the state of the run's bookkeeping that a checkpoint
saves and a resume restores.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

from packbench.config import ConfigError, RangeChecked, SimMode, checked_env, from_dict

__all__ = ["TrainConfig", "TrainCounters", "RESUMABLE", "PLACEMENT", "ORDER", "TRAIN_SIM_MODE", "upgrade_record"]

#: Name of the placement network π: its learner entry, its replay memory and its actor rows.
PLACEMENT = "place"
#: Name of the ordering network π_s (trained with ``env.buffer_size`` > 1): likewise.
ORDER = "order"


#: TrainConfig fields that may change when a run is resumed (budgets, parallelism, logging).
RESUMABLE = ("steps", "hours", "workers", "sync_envs", "env_kind", "backend", "resume", "init_from",
             "log_every_s", "checkpoint_every_s", "eval_every", "torch_threads")


#: Training physics when ``env.sim.mode`` is not given (evaluation's default is ``full``).
TRAIN_SIM_MODE = "partial"
#: NetConfig / OrderNetConfig fields that the environment or the run sets: not a second door.
_NET_FROM = {"container": "env.container", "dh": "env.dh", "n_points": "env.n_points",
             "n_candidates": "env.n_candidates", "seed": "seed"}
_ORDER_NET_FROM = {"container": "env.container", "dh": "env.dh", "n_points": "env.n_points",
                   "buffer_size": "env.buffer_size", "seed": "seed", "atoms": "net.atoms", "v_min": "net.v_min",
                   "v_max": "net.v_max"}


@dataclass(frozen=True)
class TrainConfig(RangeChecked):
    """One training run (defaults: what worked best on a 2-core machine; benchmarks/results/training.md).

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
        env / net / rainbow: overrides of EnvConfig / NetConfig / RainbowConfig (nested dicts).
            ``env.sim.mode`` is the training physics (``partial`` when not given; ``full`` or
            ``kinematic``), spelt as in ``eval`` and ``tune``. The network's container, Δh, N,
            P and seed are the environment's and the run's (``env.container``, ``env.dh``,
            ``env.n_candidates``, ``env.n_points``, ``seed``), as are π_s's and its K
            (``env.buffer_size``): ``net`` / ``order_net`` refuse them.
            ``env.buffer_size`` K > 1 trains the ordering network π_s jointly with π (its own
            replay, the same updates; its weights are saved beside π's as ``<stem>-order``).
        order_net: overrides of OrderNetConfig, the ordering network π_s trained with a buffer
            (``env.buffer_size`` > 1); refused without one.
        lr, batch_size, n_step, target_update: the Rainbow settings tuned here.
        learner_points: points per cloud inside the learner (the actor sees all n_points).
        replay_capacity: transitions in the replay (1e5 ~ 0.44 GB).
        replay_ratio: sampled transitions per env step that the actor is throttled to.
        warmup_steps: env steps before learning starts (after the demonstrations).
        teacher: demonstrating heuristic (a ``*-candidates`` method id), or None. It scores
            the rows of ``env.action_space`` like the policy, so its demonstrations are rows of
            the space trained in (under ``inline``, HM's best in-line row); a heuristic that
            scans the resolution-complete set itself is refused.
        teacher_order: with a buffer (K > 1), how the teacher picks the object it places:
            ``joint`` (its own score over every slot's candidates), ``lfss`` (largest volume
            first) or ``random``; None = joint. Its picks are π_s's demonstrations. Refused
            without a teacher or without a buffer.
        demo_steps: env steps the teacher plays at the start; pretrain_updates: updates on
            them before the policy acts; teacher_mix: later share of teacher episodes.
        demo_capacity / demo_batch / margin / demo_weight / margin_every: the permanent
            demonstration buffer and its large-margin loss (margin in return units), a term
            of every ``margin_every``-th update's loss.
        demo_anneal: updates after pretraining over which the large-margin term's weight falls
            linearly from ``demo_weight`` to 0 (0: it keeps ``demo_weight`` throughout).
        publish_every: push weights to the actor every this many updates.
        eval_every / eval_episodes / eval_sim_mode: validation (held-out split) cadence in
            updates, size and physics. keep_evals: also keep every evaluated policy as
            ``checkpoints/evals/u<updates>`` (for a second, larger selection round afterwards).
        checkpoint_every_s / log_every_s: seconds between checkpoints / progress lines (the
            first line comes after at most 5 s, whatever the phase).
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
    env_kind: Literal["auto", "local", "process"] = "auto"
    backend: Literal["local", "ray"] = "local"
    seed: int = 0
    env: dict = field(default_factory=dict)
    net: dict = field(default_factory=dict)
    order_net: dict = field(default_factory=dict)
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
    teacher_order: str | None = None
    demo_steps: int = 3000
    pretrain_updates: int = 1500
    teacher_mix: float = 0.0
    demo_capacity: int = 20_000
    demo_batch: int = 16
    margin: float = 0.2
    demo_weight: float = 1.0
    margin_every: int = 1
    demo_anneal: int = 0
    publish_every: int = 25
    eval_every: int = 1000
    eval_episodes: int = 32
    eval_sim_mode: SimMode = "full"
    keep_evals: bool = False
    checkpoint_every_s: float = 600.0
    log_every_s: float = 30.0
    save_replay: bool = True
    init_from: str | None = None
    resume: bool = False
    torch_threads: int = 1

    def __post_init__(self):
        super().__post_init__()  # the Literal fields (eval_sim_mode, env_kind, backend)
        for key in ("net", "order_net", "rainbow"):
            if not isinstance(getattr(self, key), dict):
                raise ConfigError(f"TrainConfig.{key}: expected a mapping of settings (--set {key}.KEY=VALUE), "
                                  f"got {getattr(self, key)!r}")
        object.__setattr__(self, "env", checked_env(self.env, "TrainConfig.env", TRAIN_SIM_MODE))
        for group, taken in (("net", _NET_FROM), ("order_net", _ORDER_NET_FROM)):
            doubled = sorted(set(getattr(self, group)) & set(taken))
            if doubled:
                raise ConfigError(f"TrainConfig.{group}.{doubled[0]}: the network takes it from {taken[doubled[0]]} "
                                  f"(--set {taken[doubled[0]]}=...); {group}.{doubled[0]} is not a second door")
        doubled = sorted(set(self.rainbow) & {"lr", "batch_size", "n_step", "target_update"})
        if doubled:
            raise ConfigError(f"TrainConfig.rainbow.{doubled[0]}: set it as TrainConfig.{doubled[0]} "
                              f"(--set {doubled[0]}=...); rainbow.{doubled[0]} is not a second door")
        if self.steps is not None and self.steps < 1 or self.hours is not None and self.hours <= 0:
            raise ConfigError(f"TrainConfig: steps must be >= 1 and hours > 0, got {self.steps}, {self.hours}")
        if self.workers < 0 or self.sync_envs < 1 or self.replay_ratio <= 0:
            raise ConfigError("TrainConfig: need workers >= 0, sync_envs >= 1 and replay_ratio > 0")
        if self.demo_anneal < 0:
            raise ConfigError(f"TrainConfig.demo_anneal: updates must be >= 0, got {self.demo_anneal}")
        if self.order_net and self.env.get("buffer_size", 1) == 1:
            raise ConfigError(f"TrainConfig.order_net: the ordering network is trained only with a buffer "
                              f"(env.buffer_size > 1); got order_net {self.order_net!r} with buffer_size 1")
        k = self.env.get("buffer_size", 1)
        if self.teacher_order is not None:
            from packbench.baselines.ordering import ORDER_NAMES

            if self.teacher_order not in ORDER_NAMES:
                raise ConfigError(f"TrainConfig.teacher_order: unknown order {self.teacher_order!r}; "
                                  f"known: {', '.join(ORDER_NAMES)}")
            if not self.teacher or k == 1:
                lacks = "no teacher" if not self.teacher else "no buffer (env.buffer_size 1)"
                raise ConfigError(f"TrainConfig.teacher_order: {self.teacher_order!r} orders a teacher's buffer; "
                                  f"this run has {lacks}")

    def inert_settings(self) -> dict[str, str]:
        """Settings this run's other settings leave without effect, each with the reason.

        Keys are dotted paths as ``--set`` spells them (``warmup_steps``, ``net.width``).
        ``packbench train`` refuses such a setting when it is given; defaults stay silent.
        """
        out: dict[str, str] = {}

        def inert(keys, why):
            out.update(dict.fromkeys(keys, why))

        if self.teacher:
            inert(("warmup_steps",), "the teacher's demonstrations (demo_steps) precede the first update; "
                                     "warm-up steps are used only with teacher=null")
        else:
            inert(("demo_steps", "pretrain_updates", "teacher_mix", "demo_capacity", "demo_batch", "margin",
                   "demo_weight", "margin_every", "demo_anneal"),
                  "it sets the teacher's demonstrations or margin term, and this run has teacher=null")
        if self.workers >= 1:
            inert(("sync_envs",), f"the synchronous mode's environment count, used only with workers 0 "
                                  f"(this run steps {self.workers} workers)")
        if self.workers == 0 or self.backend == "ray":
            inert(("env_kind",), "where the local actor's env workers run, used only with workers >= 1 and the "
                                 "local backend")
        if self.workers == 0:
            inert(("backend",), "workers 0 is the synchronous in-process mode, which uses no backend (Ray's "
                                "actors step environment workers: give --workers N)")
        if self.eval_episodes == 0:
            inert(("eval_every", "eval_sim_mode", "keep_evals"), "it sets the validations, and eval_episodes is 0")
        if self.init_from:
            inert((f"net.{k}" for k in self.net if k != "footprint_features"),
                  "the network keeps the widths of the init_from checkpoint (only net.footprint_features applies)")
        return out

    @property
    def sim_mode(self) -> str:
        """The training physics, ``env.sim.mode``."""
        return self.env["sim"]["mode"]

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        """Build from a (possibly partial) dict, e.g. a run's ``config.json``; unknown keys are an error.

        A record written before the training physics moved to ``env.sim.mode`` (its
        ``sim_mode`` key) is read as that.
        """
        return from_dict(cls, upgrade_record(data), "TrainConfig")


def upgrade_record(data: dict) -> dict:
    """A TrainConfig record with an older layout in today's: ``sim_mode`` becomes ``env.sim.mode``.

    Raises:
        ConfigError: the record gives both, and they differ.
    """
    if not isinstance(data, dict) or "sim_mode" not in data:
        return data
    data = dict(data)
    mode = data.pop("sim_mode")
    env = data.get("env") if isinstance(data.get("env"), dict) else {}
    sim = env.get("sim") if isinstance(env.get("sim"), dict) else {}
    if sim.get("mode", mode) != mode:
        raise ConfigError(f"TrainConfig: sim_mode {mode!r} contradicts env.sim.mode {sim['mode']!r}; the training "
                          f"physics is env.sim.mode (--set env.sim.mode=...), give one")
    if "env" in data and not isinstance(data["env"], dict):
        return data  # refused by the construction, naming the key
    data["env"] = {**env, "sim": {**sim, "mode": mode}}
    return data


@dataclass
class TrainCounters:
    """Running totals of one training run, saved with ``checkpoints/last`` and restored on resume.

    The learner's update count is not repeated here: it lives in the learner's own state
    (:attr:`packbench.learned.rainbow.Learner.updates`), saved in the same checkpoint.

    Attributes:
        env_steps: environment steps stored in the replay, over all resumes.
        episodes: training episodes finished (teacher's included).
        next_index: the next train-sequence index an actor starts (a resume continues there).
        next_stream: the next environment stream id (n-step windows never cross streams).
        wall_s: training wall-clock seconds, summed over the run and every run it resumed.
        best_val: best validation utility so far (None before the first validation).
        val_utility: the latest validation utility.
        val_teacher: the teacher's validation utility (measured once per run).
        margin_updates: updates whose loss included the demonstration (margin) term.
        last_eval_updates: the update count of the latest validation (None before it).
    """

    env_steps: int = 0
    episodes: int = 0
    next_index: int = 0
    next_stream: int = 0
    wall_s: float = 0.0
    best_val: float | None = None
    val_utility: float | None = None
    val_teacher: float | None = None
    margin_updates: int = 0
    last_eval_updates: int | None = None

    def to_dict(self) -> dict:
        """The counters as the checkpoint's ``extra.counters`` records them (plain JSON values)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainCounters":
        """Counters from a checkpoint's ``extra.counters``; unknown keys are an error.

        A checkpoint written before ``last_eval_updates`` was recorded lacks it; it then starts
        as None (the next due validation runs).
        """
        return from_dict(cls, data, "checkpoint extra.counters")
