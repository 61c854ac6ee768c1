"""Training environments for the Rainbow actor (docs/method/policies.md).

One :class:`EnvWorker` per stream and the handles that run it in the actor's process, in a
``spawn`` child or as a Ray actor.

An :class:`EnvWorker` plays *train* sequences on a :class:`~packbench.env.core.PackingCore`
(partial simulation by default) and answers ``reset`` / ``step`` with an :class:`EnvReply`: the
next decision's arrays, the reward of the step just taken and, when the episode ends, its
:class:`EpisodeStats`. A handle (:class:`LocalEnv`, :class:`ProcessEnv`, :class:`RayEnv`, built by
:func:`make_env`) exposes the same non-blocking ``submit`` / ``ready`` / ``take`` / ``close`` to
the actor (:mod:`packbench.learned.actors`), which batches inference over them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass

import numpy as np

__all__ = ["KEY_SIZE", "Transition", "OrderTransition",
           "EpisodeStats", "EnvReply", "EnvWorker", "EnvWorkerError", "LocalEnv", "ProcessEnv",
           "RayEnv", "make_env", "episode_rng_seed"]

KEY_SIZE = 3  # replay key (object index, pose index, 0): the cloud is canonical, θ is per row


def episode_rng_seed(seed: int, index: int) -> int:
    """Seed of training episode ``index`` (point resampling, teacher draw); stream key 7."""
    return int(np.random.SeedSequence(int(seed), spawn_key=(7, int(index))).generate_state(1)[0])


@dataclass
class Transition:
    """One compact environment step, as sent actor -> learner.

    Attributes:
        stream: id of the environment stream (n-step windows never cross streams).
        heightmap: (nx, ny) float16, metres, the state before the action.
        key: (3,) int32 cloud key ``(object index, pose index, 0)``.
        rows: (n, 4) float16 candidate rows up to the last valid one; mask: (n,) bool.
        action: chosen row; reward: step reward; done: the episode ended with this step.
        demo: the teacher (heuristic) chose the action.
    """

    stream: int
    heightmap: np.ndarray
    key: np.ndarray
    rows: np.ndarray
    mask: np.ndarray
    action: int
    reward: float
    done: bool
    demo: bool


@dataclass
class OrderTransition:
    """One compact decision of the ordering network π_s (buffer K > 1), as sent actor -> learner.

    Attributes:
        stream: id of the environment stream (the placement row of the same step shares it).
        heightmap: (nx, ny) float16, metres, the state before the action.
        keys: (K, 3) int32 cloud keys of the buffer slots (zeros for an empty slot).
        mask: (K,) bool, the slot's object has a valid candidate.
        action: the chosen slot; reward / done: the step's, shared with the placement row.
        demo: the teacher chose the slot.
    """

    stream: int
    heightmap: np.ndarray
    keys: np.ndarray
    mask: np.ndarray
    action: int
    reward: float
    done: bool
    demo: bool


@dataclass(frozen=True)
class EpisodeStats:
    """A finished training episode: utility, objects packed, why it ended, teacher-driven."""

    utility: float
    n_packed: int
    termination: str
    demo: bool


@dataclass
class EnvReply:
    """A worker's answer to ``reset`` or ``step``.

    Attributes:
        stream: the worker's stream id.
        obs: the next decision's arrays (``heightmap`` (nx, ny), ``points`` (P, 3), ``candidates``
            (N, 4) float32, ``mask`` (N,) bool, ``key`` (3,) int32, ``teacher_row``: the
            teacher's choice or -1), or None when the episode is over.
        reward / done: of the step just taken (None / False for a reset).
        episode: stats when the episode ended.
        sim_s: wall seconds of physics in this step.
    """

    stream: int
    obs: dict | None
    reward: float | None = None
    done: bool = False
    episode: EpisodeStats | None = None
    sim_s: float = 0.0


class EnvWorker:
    """One training environment: a :class:`~packbench.env.core.PackingCore` on train sequences.

    Args:
        dataset: prepared dataset name or folder.
        env_overrides: EnvConfig overrides (nested dict; ``sim.mode`` selects partial /
            kinematic / full simulation). With ``buffer_size`` K > 1 every observation also
            carries each slot's arrays, padded to K (see :meth:`_pack`), and ``step`` names the slot.
        seed: master seed; sequence ``i`` is ``sequence_rng(seed, i, "train")``.
        stream: stream id reported with every reply.
        teacher: registered method id of the demonstrating heuristic (action_set
            ``candidates``), or None.
        teacher_order: the teacher's buffer ordering (``TrainConfig.teacher_order``).
    """

    def __init__(self, dataset: str, env_overrides: dict, seed: int, stream: int, teacher: str | None = None,
                 teacher_order: str | None = None):
        from packbench.datasets.store import load_dataset
        from packbench.env.core import PackingCore
        from packbench.env.factory import env_config_for, make_generator

        self.ds = load_dataset(dataset)
        self.cfg = env_config_for(self.ds, env_overrides)
        self.core = PackingCore(self.ds, self.cfg)
        self.gen, _ = make_generator(self.ds, shapes=self.cfg.shapes)  # env.shapes: e.g. seen only
        self.seed, self.stream = int(seed), int(stream)
        self.teacher = None
        if teacher:
            from packbench.learned.demos import make_teacher

            self.teacher = make_teacher(teacher, self.core.dataset, teacher_order)
        self._obs = None
        self._use_teacher = False

    def reset(self, index: int, use_teacher: bool = False) -> EnvReply:
        """Start train sequence ``index``; the teacher drives the whole episode when asked."""
        from packbench.datasets.sequences import sequence_rng

        seq = self.gen(sequence_rng(self.seed, index, "train"))
        self.core.reset(seq, seed=episode_rng_seed(self.seed, index))
        self._use_teacher = bool(use_teacher and self.teacher is not None)
        if self._use_teacher:
            self.teacher.reset(episode_rng_seed(self.seed, index))
        return self._reply(None, 0.0)

    def step(self, row: int, slot: int = 0) -> EnvReply:
        """Commit candidate ``row`` of buffer slot ``slot`` of the last observation; observe the next decision."""
        if self._obs is None:
            raise RuntimeError("EnvWorker.step: no open decision; call reset")
        out = self.core.commit(int(slot), int(row), self._obs)
        return self._reply(float(out.reward), out.sim_seconds)

    def _reply(self, reward: float | None, sim_s: float) -> EnvReply:
        st = self.core.state
        obs = None
        if not st.done:
            o = self.core.observe("candidates", with_points=True)
            if not st.done:  # else the bin is full: the step that led here is terminal
                obs = self._pack(o)
        self._obs = None if st.done else self._obs
        episode = None
        if st.done:
            episode = EpisodeStats(self.core.utility, len(st.placements), st.reason, self._use_teacher)
        return EnvReply(self.stream, obs, reward, st.done, episode, sim_s)

    def _pack(self, o) -> dict:
        """The decision's arrays for the actor.

        Always slot 0's ``heightmap``, ``points`` (P, 3), ``candidates`` (N, 4), ``mask`` (N,),
        ``key`` (3,) and the teacher's ``teacher_row`` (-1 without the teacher). With K > 1
        also, padded to K slots (an empty slot: zeros, masked): ``slot_points`` (K, P, 3),
        ``slot_candidates`` (K, N, 4), ``slot_rows_mask`` (K, N), ``slot_keys`` (K, 3),
        ``slot_mask`` (K,) (the slot's object has a valid candidate) and ``teacher_slot``.
        """
        self._obs = o
        keys = np.array([[self.ds.index_of(it.object), it.pose, 0] for it in o.buffer], np.int32)
        teacher_slot, teacher_row = -1, -1
        if self._use_teacher:
            teacher_slot, teacher_row = (int(v) for v in self.teacher.select(o))
        out = {"heightmap": o.heightmap, "points": o.points, "candidates": o.candidates.actions,
               "mask": o.candidates.mask, "teacher_row": teacher_row, "key": keys[0]}
        k = self.cfg.buffer_size
        if k > 1:
            n, live = self.cfg.n_candidates, len(o.buffer)
            pts = np.zeros((k, *np.shape(o.points_per_item[0])), np.float32)
            cand, rows_mask = np.zeros((k, n, 4), np.float32), np.zeros((k, n), bool)
            pts[:live] = np.stack(o.points_per_item)
            cand[:live] = np.stack([c.actions for c in o.candidates_per_item])
            rows_mask[:live] = np.stack([c.mask for c in o.candidates_per_item])
            slot_keys = np.zeros((k, KEY_SIZE), np.int32)
            slot_keys[:live] = keys
            out.update({"slot_points": pts, "slot_candidates": cand, "slot_rows_mask": rows_mask,
                        "slot_keys": slot_keys, "slot_mask": rows_mask.any(axis=1),
                        "teacher_slot": teacher_slot})
        return out

    def close(self) -> None:
        """Disconnect the simulator."""
        self.core.close()


# --------------------------------------------------------------------------- env handles
class EnvWorkerError(RuntimeError):
    """A reset or step that raised in an env worker process (sent back and raised in the actor)."""


def _env_server(conn, args: tuple) -> None:
    """Process-worker main loop: ("reset", index, teacher) / ("step", row[, slot]) / None to stop."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    env = EnvWorker(*args)
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                return
            try:
                reply = env.reset(msg[1], msg[2]) if msg[0] == "reset" else env.step(*msg[1:])
            except Exception as exc:  # raised in the actor, as an EnvWorker in its own process would
                import traceback

                reply = EnvWorkerError(f"env worker of stream {env.stream}: {type(exc).__name__}: {exc}\n"
                                       f"{traceback.format_exc()}")
            conn.send(reply)
    except (KeyboardInterrupt, EOFError):  # Ctrl-C, or the actor is gone
        pass
    finally:
        env.close()


class LocalEnv:
    """An :class:`EnvWorker` in the actor's own process (requests run at once)."""

    def __init__(self, args: tuple):
        self.env, self.stream = EnvWorker(*args), int(args[3])
        self._reply: EnvReply | None = None
        self.sent = 0.0

    def submit(self, msg: tuple) -> None:
        """Send one request: ``("reset", index, use_teacher)`` or ``("step", row[, slot])``.

        Every handle answers one request at a time: submit, wait for :meth:`ready`, then
        :meth:`take` the :class:`EnvReply`. ``sent`` records the monotonic time of the request
        (the actor's watchdog measures slow workers by it). Here the request runs at once.
        """
        self.sent = time.monotonic()
        self._reply = self.env.reset(msg[1], msg[2]) if msg[0] == "reset" else self.env.step(*msg[1:])

    def ready(self) -> bool:
        """Whether the reply to the last request can be taken without waiting."""
        return self._reply is not None

    def take(self) -> EnvReply:
        """The reply to the last request (call once per :meth:`submit`, after :meth:`ready`)."""
        reply, self._reply = self._reply, None
        return reply

    def close(self) -> None:
        """Close the worker's simulator."""
        self.env.close()


class ProcessEnv:
    """An :class:`EnvWorker` in its own ``spawn`` process, spoken to over a pipe."""

    def __init__(self, args: tuple, ctx=None):
        ctx = ctx or mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_env_server, args=(child, args), daemon=True)
        self.proc.start()
        child.close()
        self.stream, self.sent = int(args[3]), 0.0

    def submit(self, msg: tuple) -> None:
        """Send a request to the child (protocol as :meth:`LocalEnv.submit`)."""
        self.sent = time.monotonic()
        self.conn.send(msg)

    def ready(self) -> bool:
        """Whether the child's reply has arrived."""
        return self.conn.poll()

    def take(self) -> EnvReply:
        """The child's reply (blocks until it arrives).

        Raises:
            EnvWorkerError: the request raised in the child (its traceback in the message);
                it is not turned into an ended episode, which would enter the replay.
        """
        reply = self.conn.recv()
        if isinstance(reply, EnvWorkerError):
            raise reply
        return reply

    def close(self) -> None:
        """Ask the child to stop, kill it if it has not within 2 s, and close the pipe."""
        try:
            if self.proc.is_alive():
                self.conn.send(None)
                self.proc.join(timeout=2)
        except (OSError, BrokenPipeError):
            pass
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5)
        self.conn.close()


class RayEnv:
    """An :class:`EnvWorker` as a Ray actor (``backend="ray"``; ``pip install packbench[ray]``)."""

    def __init__(self, args: tuple):
        from packbench._optional import import_ray

        ray = self.ray = import_ray()
        if not ray.is_initialized():
            ray.init(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        self.actor = ray.remote(EnvWorker).remote(*args)
        self.stream, self.sent, self.ref = int(args[3]), 0.0, None

    def submit(self, msg: tuple) -> None:
        """Send a request to the Ray actor (protocol as :meth:`LocalEnv.submit`)."""
        self.sent = time.monotonic()
        self.ref = self.actor.reset.remote(msg[1], msg[2]) if msg[0] == "reset" else self.actor.step.remote(*msg[1:])

    def ready(self) -> bool:
        """Whether the actor's reply is ready."""
        return bool(self.ray.wait([self.ref], timeout=0)[0])

    def take(self) -> EnvReply:
        """The actor's reply (blocks until it is ready)."""
        ref, self.ref = self.ref, None
        return self.ray.get(ref)

    def close(self) -> None:
        """Kill the Ray actor."""
        self.ray.kill(self.actor)


def make_env(kind: str, args: tuple):
    """One env handle: ``local`` (in this process), ``process`` or ``ray``."""
    if kind == "local":
        return LocalEnv(args)
    if kind == "process":
        return ProcessEnv(args)
    if kind == "ray":
        return RayEnv(args)
    raise ValueError(f"unknown env worker kind {kind!r}; known: local, process, ray")
