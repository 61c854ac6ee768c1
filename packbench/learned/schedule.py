"""When a training run acts, learns, validates and stops (docs/method/training.md).

:class:`Schedule` turns a :class:`~packbench.learned.config.TrainConfig` into the decisions the
loop of :func:`packbench.learned.train.train` takes at every iteration, as pure functions of the
run's counters (environment steps, learner updates, wall seconds), so each one is testable alone.

The phases of a run with a teacher (units: environment steps ``s``, updates ``u``)::

    demonstrations  s < demo_steps           the teacher plays whole episodes; no update
    pretraining     u < pretrain_updates     updates on the demonstrations; actors wait
    learning        after both               actors throttled to replay_ratio sampled
                                             transitions per env step

Without a teacher the first ``warmup_steps`` steps are the network's own (``warm-up``).
"""

from __future__ import annotations

from dataclasses import dataclass

from packbench.learned.config import TrainConfig

__all__ = ["Schedule"]


@dataclass(frozen=True)
class Schedule:
    """The replay-ratio schedule, phases, validation cadence and budget of one run.

    Args:
        cfg: the run's settings.
    """

    cfg: TrainConfig

    @property
    def learning_start(self) -> int:
        """Env steps before the first update: the demonstrations (or warm-up), and at least 4 batches."""
        start = self.cfg.demo_steps if self.cfg.teacher else self.cfg.warmup_steps
        return max(int(start), 4 * self.cfg.batch_size)

    @property
    def pretrain(self) -> int:
        """Updates on the demonstrations before the network acts (0 without a teacher)."""
        return self.cfg.pretrain_updates if self.cfg.teacher else 0

    def updates_allowed(self, env_steps: int, slack: float = 1.0) -> float:
        """Updates the replay ratio allows after ``env_steps`` env steps, times ``slack``."""
        steps = env_steps - self.learning_start
        if steps < 0:
            return 0
        return self.pretrain + steps * self.cfg.replay_ratio * slack / self.cfg.batch_size

    def update_due(self, env_steps: int, updates: int, sampleable: int) -> bool:
        """Whether the learner should update now.

        Args:
            env_steps: env steps stored so far.
            updates: learner updates so far.
            sampleable: completed transitions in the replay (a batch needs ``batch_size``).

        Asynchronous actors may run ahead of the ratio by a factor 2 before the learner
        catches up, since they are throttled by :meth:`steps_allowed` from the other side.
        """
        slack = 1.0 if self.cfg.workers == 0 else 2.0
        return (env_steps >= self.learning_start and sampleable >= self.cfg.batch_size
                and updates < self.updates_allowed(env_steps, slack))

    def steps_allowed(self, updates: int) -> int:
        """Env steps the actors may have taken in total after ``updates`` updates (the throttle).

        Pretraining updates earn no steps; the slack of ``n_step + 1`` steps per environment
        covers the steps each stream holds that are not sampleable yet.
        """
        cfg = self.cfg
        learned = max(0, updates - self.pretrain)
        slack = (cfg.workers or cfg.sync_envs) * (cfg.n_step + 1)
        return int(self.learning_start + learned * cfg.batch_size / cfg.replay_ratio) + slack

    def teacher_prob(self, env_steps: int) -> float:
        """Probability that a new episode is the teacher's: 1 during the demonstrations, then ``teacher_mix``."""
        if self.cfg.teacher is not None and env_steps < self.cfg.demo_steps:
            return 1.0
        return self.cfg.teacher_mix

    def phase(self, env_steps: int, updates: int) -> str:
        """The phase for the progress line, e.g. ``demonstrations 2195/3000 env steps``.

        One of ``demonstrations`` / ``warm-up`` (with env steps towards :attr:`learning_start`),
        ``pretraining`` (with updates towards :attr:`pretrain`) or ``learning``.
        """
        if env_steps < self.learning_start:
            name = "demonstrations" if self.cfg.teacher else "warm-up"
            return f"{name} {env_steps}/{self.learning_start} env steps"
        if updates < self.pretrain:
            return f"pretraining {updates}/{self.pretrain} updates"
        return "learning"

    def describe(self) -> str:
        """The run's plan in one line: budget, demonstrations or warm-up, pretraining, the throttle.

        Says so when the ``steps`` budget ends before the first update.
        """
        cfg = self.cfg
        budget = " and ".join(b for b in (f"{cfg.steps} env steps" if cfg.steps else "",
                                          f"{cfg.hours:g} h" if cfg.hours else "") if b) or "no budget (Ctrl-C stops)"
        if cfg.teacher:
            start = (f"{cfg.teacher} demonstrates the first {cfg.demo_steps} env steps, then {self.pretrain} "
                     "pretraining updates")
            if cfg.demo_anneal > 0 and cfg.demo_weight > 0:
                start += f", then the margin weight falls to 0 over {cfg.demo_anneal} updates"
        else:
            start = f"{cfg.warmup_steps} warm-up env steps"
        plan = (f"budget {budget}; {start}; learning from env step {self.learning_start} at {cfg.replay_ratio:g} "
                "sampled transitions per env step")
        if cfg.steps is not None and cfg.steps <= self.learning_start:
            plan += f" (the {cfg.steps}-step budget ends before the first update)"
        return plan

    def no_update_note(self, updates: int) -> str:
        """Why a run made no update (``""`` when it made some): for the final summary line."""
        if updates:
            return ""
        return (f"; no update ran: learning starts after {self.learning_start} env steps "
                f"({'demonstrations' if self.cfg.teacher else 'warm-up'}), more than this run took")

    def eval_due(self, updates: int, last_eval_updates: int | None) -> bool:
        """Validate every ``eval_every`` updates and once when pretraining ends, never twice per update."""
        cfg = self.cfg
        if cfg.eval_episodes <= 0 or updates == 0 or last_eval_updates == updates:
            return False
        return updates % max(1, cfg.eval_every) == 0 or (cfg.teacher is not None and updates == self.pretrain)

    def margin_scale(self, updates: int) -> float:
        """Factor on ``demo_weight`` for update number ``updates + 1``: 1, or the ``demo_anneal`` ramp to 0.

        The ramp starts when pretraining ends: update ``pretrain + k`` (k >= 0) gets
        ``max(0, 1 - k / demo_anneal)``.
        """
        cfg = self.cfg
        if cfg.demo_anneal <= 0:
            return 1.0
        return max(0.0, 1.0 - max(0, updates - self.pretrain) / cfg.demo_anneal)

    def margin_due(self, updates: int) -> bool:
        """Whether update number ``updates + 1`` includes the demonstration (margin) loss."""
        cfg = self.cfg
        return (cfg.teacher is not None and cfg.demo_weight > 0 and self.margin_scale(updates) > 0
                and (updates + 1) % max(1, cfg.margin_every) == 0)

    def budget_left(self, env_steps: int, wall_s: float) -> bool:
        """Whether the ``steps`` / ``hours`` budgets (totals over resumes) still allow a step."""
        cfg = self.cfg
        if cfg.steps is not None and env_steps >= cfg.steps:
            return False
        return cfg.hours is None or wall_s < cfg.hours * 3600.0
