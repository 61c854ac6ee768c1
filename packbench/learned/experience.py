"""Where the training loop's experience comes from: actors in this process or in an actor process.

:class:`SyncSource` acts in the learner's process with the learner's own network (``workers=0``:
deterministic; tests, debugging); :class:`AsyncSource` drives the actor process of
:mod:`packbench.learned.actors` (``workers >= 1``). Both answer ``set`` (teacher probability and
env-step throttle), ``poll`` (a list of :func:`~packbench.learned.actors.actor_message` s),
``publish`` (new weights for the actors) and ``close``; :func:`start_source` picks one for a run.
"""

from __future__ import annotations

import os
import time

__all__ = ["SyncSource", "AsyncSource", "start_source"]


def start_source(cfg, dataset_root: str, env_overrides: dict, net: dict, learner, first_stream: int,
                 first_index: int, env_steps: int, order_net: dict | None = None):
    """The experience source of a training run, its actors started.

    Args:
        cfg: the run's :class:`~packbench.learned.config.TrainConfig` (workers, sync_envs,
            env_kind, backend, seed, teacher).
        dataset_root: the prepared dataset's folder.
        env_overrides: the training environment's EnvConfig overrides (``sim.mode`` included).
        net: the placement network's NetConfig as a dict.
        learner: the :class:`~packbench.learned.rainbow.Learner` (synchronous actors act with
            its online network; asynchronous ones start from its weights).
        first_stream: the first environment stream id (a resumed run continues after the ones used).
        first_index: the first train-sequence index (likewise).
        env_steps: env steps taken before this start (the asynchronous throttle counts from here).
        order_net: the ordering network's OrderNetConfig as a dict when π_s is trained (the
            learner then holds it as :data:`~packbench.learned.config.ORDER`), else None.

    Raises:
        ImportError: ``backend="ray"`` without Ray installed (with the install hint).
    """
    from packbench.learned.actors import ActorSpec

    kind = cfg.env_kind
    if cfg.backend == "ray" and cfg.workers:
        from packbench._optional import import_ray

        import_ray()  # fail here, with the install hint, not inside the actor process
        kind = "ray"
    elif kind == "auto":
        kind = "process" if (os.cpu_count() or 1) > 4 else "local"
    spec = ActorSpec(dataset=dataset_root, env_overrides=env_overrides, net=net, order_net=order_net, seed=cfg.seed,
                     n_envs=cfg.workers or cfg.sync_envs, env_kind=kind if cfg.workers else "local",
                     teacher=cfg.teacher, teacher_order=cfg.teacher_order, first_stream=int(first_stream),
                     first_index=int(first_index),
                     torch_threads=1)
    if cfg.workers == 0:
        from packbench.learned.config import ORDER

        return SyncSource(spec, learner.online, learner.nets[ORDER].online if order_net is not None else None)
    return AsyncSource(spec, learner, env_steps)


# --------------------------------------------------------------------------- experience sources
class SyncSource:
    """Acting in the learner's process: one actor round per poll, the learner's own network."""

    def __init__(self, spec, net, order_net=None):
        from packbench.learned.actors import Actor

        self.actor = Actor(spec, net=net, order_net=order_net)

    def set(self, teacher_prob: float, allowed_steps: int) -> None:
        """Set the probability that a new episode is the teacher's.

        ``allowed_steps`` is not needed here: the learner calls :meth:`poll` only when no
        update is due, which keeps the replay ratio by itself.
        """
        self.actor.teacher_prob = teacher_prob

    def poll(self, timeout: float) -> list[dict]:
        """Run one actor round and return it as one :func:`~packbench.learned.actors.actor_message`."""
        from packbench.learned.actors import actor_message

        transitions, episodes = self.actor.round()
        return [actor_message(self.actor, transitions, episodes)]

    def publish(self, learner) -> None:
        """Nothing to do: the actor acts with the learner's online networks themselves."""

    def close(self) -> None:
        """Close the actor's environments."""
        self.actor.close()


class AsyncSource:
    """The actor process (:func:`~packbench.learned.actors.actor_main`) and its channels."""

    def __init__(self, spec, learner, base_steps: int):
        import multiprocessing as mp

        from packbench.learned.actors import SharedWeights, actor_main
        from packbench.learned.config import ORDER

        ctx = mp.get_context("spawn")
        self.shared = SharedWeights(learner.policy_state_dict(), ctx)
        self.shared_order = (SharedWeights(learner.policy_state_dict(ORDER), ctx)
                             if spec.order_net is not None else None)
        self.queue, self.stop = ctx.Queue(maxsize=16), ctx.Event()
        self.budget, self.teacher_prob = ctx.Value("q", 0), ctx.Value("d", 0.0)
        self.base = int(base_steps)
        # Not a daemon: the actor may start env-worker processes of its own.
        self.proc = ctx.Process(target=actor_main, name="packbench-actor",
                                args=(spec, self.shared, self.queue, self.stop, self.budget, self.teacher_prob,
                                      self.shared_order))
        self.proc.start()

    def set(self, teacher_prob: float, allowed_steps: int) -> None:
        """Share the teacher probability and the env-step budget with the actor process.

        Args:
            teacher_prob: probability that a new episode is played by the teacher.
            allowed_steps: environment steps the run may have taken in total; steps taken before
                a resume (``base_steps``) are subtracted, since the actor counts from zero.
        """
        self.teacher_prob.value = float(teacher_prob)
        self.budget.value = int(max(0, allowed_steps - self.base))

    def poll(self, timeout: float) -> list[dict]:
        """Up to 64 actor messages, waiting up to ``timeout`` seconds for the first.

        Each message is an :func:`~packbench.learned.actors.actor_message`. An empty list means
        nothing arrived in time.

        Raises:
            RuntimeError: the actor process has died.
        """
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
        """Publish the learner's online networks to the actor (it pulls at its next round)."""
        from packbench.learned.config import ORDER

        self.shared.publish(learner.online.state_dict())
        if self.shared_order is not None:
            self.shared_order.publish(learner.nets[ORDER].online.state_dict())

    def close(self) -> None:
        """Stop the actor process: signal, drain the queue up to 15 s, then kill."""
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
