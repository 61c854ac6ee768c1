"""Asynchronous acting for Rainbow training (docs/method/policies.md).

Environment workers, a batched-inference actor with a slow-worker watchdog, shared weights, and
the actor process.

Topology (``packbench train --workers W``, W >= 1)::

    learner process (packbench.learned.train)  <-- actor_message (mp.Queue, compact) ---
        owns Learner + replay, publishes weights --> SharedWeights (torch shared memory)
    actor process (actor_main): Actor over W EnvHandles, one batched forward per round
        EnvHandle = LocalEnv (in the actor process) | ProcessEnv (own process) | RayEnv (Ray actor)

``W = 0`` runs the same :class:`Actor` inside the learner's process (synchronous, for tests and
debuggers). Transitions travel in compact form (:class:`Transition`): float16 heightmap, the
candidate rows up to the last valid one in float16, and an ``(object, pose, 0)`` integer key
instead of the point cloud; the learner's replay resamples clouds from the key
(:class:`CloudProvider`), so no cloud ever crosses a process boundary twice.

Watchdog: a round waits for every busy worker until ``max(watchdog_min_s, watchdog_factor x
median reply latency)``; a worker still simulating then is *suspended* for this round (the batch
goes on without it) and rejoins the round after its reply arrives. A worker busy for longer than
``kill_after_s`` (hung physics) is killed and replaced by a fresh one on a new stream id (its
unfinished n-step window never becomes sampleable). In-process workers run synchronously, so
only process and Ray workers can be suspended.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import statistics
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from typing import Any

import numpy as np

from packbench.learned.config import ORDER, PLACEMENT
from packbench.learned.envs import KEY_SIZE, EnvReply, EpisodeStats, OrderTransition, ProcessEnv, Transition, make_env

__all__ = ["CloudProvider", "SharedWeights", "Actor", "ActorSpec", "ActorCounters", "actor_message", "actor_main"]


# --------------------------------------------------------------------------- replay clouds
class CloudProvider:
    """Replay points provider: keys ``(B, 3)`` -> ``(B, n, 3)`` float32 canonical clouds.

    Resamples ``n`` of the dataset's stored surface points in the keyed pose, exactly as
    :meth:`PackingCore.canonical_cloud` does, except that the per-axis extreme points are
    always kept: the network reads the object's AABB extents from ``max - min`` of the cloud,
    so a learner-side subsample (``n`` < the environment's 1024, which PointNet's max pool
    tolerates) keeps those features exact. No noise (training clouds are clean).
    """

    def __init__(self, dataset, n: int, seed: int = 0):
        self.ds, self.n = dataset, int(n)
        self.rng = np.random.default_rng(seed)
        self._clouds: dict[tuple[int, int], np.ndarray] = {}

    def cloud(self, obj: int, pose: int) -> np.ndarray:
        """All stored points of object ``obj`` in pose ``pose``: (M, 3) float32, canonical frame."""
        key = (int(obj), int(pose))
        if key not in self._clouds:
            o = self.ds.objects[key[0]]
            T = o.poses[key[1]].transform
            pts = self.ds.load_points(o.name).astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            ext = np.concatenate([pts.argmin(0), pts.argmax(0)])
            rest = np.setdiff1d(np.arange(len(pts)), ext)
            self._clouds[key] = np.concatenate([pts[ext], pts[rest]]).astype(np.float32)  # extremes first
        return self._clouds[key]

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        """(B, n, 3) float32 clouds for (B, 3) int keys ``(object index, pose index, 0)``.

        The first min(6, n) points of each cloud are the per-axis extremes; the rest are drawn
        from the other stored points with this provider's generator, once per distinct key of
        the call: rows with the same key get the same cloud, so the PointNet encodes it once
        (:class:`~packbench.learned.encoders.PointNet`).
        """
        keys = np.asarray(keys, np.int64).reshape(-1, KEY_SIZE)
        distinct, inverse = np.unique(keys, axis=0, return_inverse=True)
        clouds = np.empty((len(distinct), self.n, 3), np.float32)
        for b, (obj, pose, _) in enumerate(distinct):
            pts = self.cloud(obj, pose)
            k = min(6, self.n)
            idx = self.rng.choice(len(pts) - 6, size=self.n - k, replace=len(pts) - 6 < self.n - k) + 6
            clouds[b, :k] = pts[:k]
            clouds[b, k:] = pts[idx]
        return clouds[inverse.reshape(-1)]


# --------------------------------------------------------------------------- weights
class SharedWeights:
    """A policy ``state_dict`` in torch shared memory plus a version counter.

    The learner :meth:`publish` es every few updates; actors :meth:`pull` when the version
    moved. Passed to a ``spawn`` child as a process argument (tensors travel as shared-memory
    handles, not copies).
    """

    def __init__(self, state_dict: dict, ctx=None):
        ctx = ctx or mp.get_context("spawn")
        self.tensors = {k: v.detach().cpu().clone().share_memory_() for k, v in state_dict.items()}
        self.version = ctx.Value("q", 0)
        self.lock = ctx.Lock()

    def publish(self, state_dict: dict) -> int:
        """Copy ``state_dict`` (same keys and shapes as at construction) into shared memory.

        Returns:
            the new version, one more than before; actors holding an older one will pull.
        """
        with self.lock:
            for k, v in state_dict.items():
                self.tensors[k].copy_(v.detach())
            self.version.value += 1
            return int(self.version.value)

    def pull(self, module, seen: int) -> int:
        """Load the shared weights into ``module`` when newer than ``seen``; returns the version."""
        if self.version.value == seen:
            return seen
        with self.lock:
            module.load_state_dict(self.tensors)
            return int(self.version.value)


# --------------------------------------------------------------------------- the actor
@dataclass(frozen=True)
class ActorSpec:
    """Everything an actor (in this process or a child) needs; plain data, picklable.

    Attributes:
        dataset / env_overrides / seed / teacher / teacher_order: as for :class:`EnvWorker`.
        net: the :class:`~packbench.learned.networks.NetConfig` as a dict.
        order_net: the ordering network's :class:`~packbench.learned.ordering.OrderNetConfig`
            as a dict when π_s is trained (buffer K > 1), else None.
        n_envs: environment workers stepped per round (one batched forward for all).
        env_kind: ``local`` (in the actor's process), ``process`` or ``ray``.
        first_stream / first_index: first stream id and train-sequence index to use
            (a resumed run continues after the last ones used).
        watchdog_min_s / watchdog_factor: a busy worker is suspended for the round after
            ``max(watchdog_min_s, watchdog_factor x median reply latency)`` seconds.
        kill_after_s: a worker busy this long is killed and replaced.
        torch_threads: intra-op threads for inference (1: more threads only fight the learner).
    """

    dataset: str
    env_overrides: dict
    net: dict
    order_net: dict | None = None
    seed: int = 0
    n_envs: int = 4
    env_kind: str = "local"
    teacher: str | None = None
    teacher_order: str | None = None
    first_stream: int = 0
    first_index: int = 0
    watchdog_min_s: float = 2.0
    watchdog_factor: float = 5.0
    kill_after_s: float = 300.0
    torch_threads: int = 1


@dataclass
class _Slot:
    handle: Any
    decision: tuple | None = None  # (obs, slot, row, demo) awaiting the step reply
    suspended: bool = False


@dataclass
class ActorCounters:
    """Running totals of one actor: env steps, episodes started, suspensions, replaced workers."""

    env_steps: int = 0
    episodes: int = 0
    suspended: int = 0
    killed: int = 0
    inference_s: float = 0.0
    rounds: int = 0
    batch_sizes: deque = field(default_factory=lambda: deque(maxlen=256))


class Actor:
    """Steps ``spec.n_envs`` workers with one batched, noisy-net forward per round.

    Args:
        spec: the actor's settings.
        net: an existing :class:`CandidateQNet` to act with (synchronous mode shares the
            learner's online network); None builds one from ``spec.net`` (weights then come
            from :class:`SharedWeights`).
        order_net: likewise the :class:`~packbench.learned.ordering.OrderQNet` when
            ``spec.order_net`` is set (buffered training): π_s picks the slot with its noisy
            argmax, π places that slot's object, and each step yields a π row and a π_s row.
    """

    def __init__(self, spec: ActorSpec, net=None, order_net=None):
        import torch

        from packbench.learned.networks import CandidateQNet, NetConfig

        torch.set_num_threads(max(1, spec.torch_threads))
        self.spec = spec
        self.net = net if net is not None else CandidateQNet(NetConfig.from_dict(spec.net))
        self.order_net = order_net
        if spec.order_net is not None and order_net is None:
            from packbench.learned.ordering import OrderNetConfig, OrderQNet

            self.order_net = OrderQNet(OrderNetConfig.from_dict(spec.order_net))
        self.order_rows: list[OrderTransition] = []  # π_s rows of the rounds since the last message
        self.rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(8, spec.first_index)))
        self.teacher_prob = 0.0
        self.next_index, self.next_stream = int(spec.first_index), int(spec.first_stream)
        self.counters = ActorCounters()
        self.latency: deque = deque(maxlen=64)
        self.slots = [_Slot(self._new_handle()) for _ in range(spec.n_envs)]
        self._started = False  # first episodes start at the first round, under its teacher_prob

    def _new_handle(self):
        s = self.spec
        args = (s.dataset, s.env_overrides, s.seed, self.next_stream, s.teacher, s.teacher_order)
        self.next_stream += 1
        return make_env(s.env_kind, args)

    def _reset(self, slot: _Slot) -> None:
        use_teacher = bool(self.spec.teacher) and self.rng.random() < self.teacher_prob
        slot.decision = None
        slot.handle.submit(("reset", self.next_index, use_teacher))
        self.next_index += 1
        self.counters.episodes += 1

    # ------------------------------------------------------------------ watchdog
    def _deadline(self) -> float:
        med = statistics.median(self.latency) if self.latency else 0.0
        return max(self.spec.watchdog_min_s, self.spec.watchdog_factor * med)

    def _wait_ready(self) -> list[int]:
        """Indices of slots with a reply; slow workers past the deadline are left behind."""
        while True:
            now = time.monotonic()
            ready = [i for i, s in enumerate(self.slots) if s.handle.ready()]
            if len(ready) == len(self.slots):
                return ready
            limit = self._deadline()
            late = [i for i, s in enumerate(self.slots) if i not in ready and now - s.handle.sent > limit]
            for i in late:
                if now - self.slots[i].handle.sent > self.spec.kill_after_s:
                    self._replace(i)
                elif not self.slots[i].suspended:
                    self.slots[i].suspended = True
                    self.counters.suspended += 1
            if ready and len(ready) + len(late) == len(self.slots):
                return ready
            self._block(min(0.05, max(1e-3, limit)))

    def _block(self, timeout: float) -> None:
        conns = [s.handle.conn for s in self.slots if isinstance(s.handle, ProcessEnv)]
        if len(conns) == len(self.slots):
            wait(conns, timeout=timeout)
        else:
            time.sleep(min(timeout, 0.002))

    def _replace(self, i: int) -> None:
        """Kill a hung worker and start a fresh one on a new stream (its episode is dropped)."""
        slot = self.slots[i]
        if isinstance(slot.handle, ProcessEnv):
            slot.handle.proc.kill()
        slot.handle.close()
        self.counters.killed += 1
        self.slots[i] = _Slot(self._new_handle())
        self._reset(self.slots[i])

    # ------------------------------------------------------------------ acting
    def round(self) -> tuple[list[Transition], list[EpisodeStats]]:
        """Collect ready replies, act on their observations in one batch, submit the actions."""
        if not self._started:
            self._started = True
            for slot in self.slots:
                self._reset(slot)
        transitions: list[Transition] = []
        episodes: list[EpisodeStats] = []
        batch: list[tuple[int, dict]] = []
        for i in self._wait_ready():
            slot = self.slots[i]
            self.latency.append(time.monotonic() - slot.handle.sent)
            reply = slot.handle.take()
            slot.suspended = False
            if slot.decision is not None and reply.reward is not None:
                transitions.append(_compact(reply.stream, slot.decision, reply))
                if self.order_net is not None:
                    self.order_rows.append(_compact_order(reply.stream, slot.decision, reply))
                self.counters.env_steps += 1
            if reply.episode is not None:
                episodes.append(reply.episode)
            if reply.obs is None:
                self._reset(slot)
            else:
                batch.append((i, reply.obs))
        if batch:
            if self.order_net is None:
                rows = self._act([obs for _, obs in batch])
                for (i, obs), row in zip(batch, rows):
                    self.slots[i].decision = (obs, 0, int(row), obs["teacher_row"] >= 0)
                    self.slots[i].handle.submit(("step", int(row)))
            else:
                picks, rows = self._act_buffered([obs for _, obs in batch])
                for (i, obs), pick, row in zip(batch, picks, rows):
                    self.slots[i].decision = (obs, int(pick), int(row), obs["teacher_row"] >= 0)
                    self.slots[i].handle.submit(("step", int(row), int(pick)))
            self.counters.batch_sizes.append(len(batch))
        self.counters.rounds += 1
        return transitions, episodes

    def _act(self, batch: list[dict]) -> np.ndarray:
        """Teacher rows where the teacher drives, else the noisy-net argmax over valid rows."""
        import torch

        rows = np.array([obs["teacher_row"] for obs in batch], np.int64)
        learn = np.flatnonzero(rows < 0)
        if len(learn):
            t0 = time.perf_counter()
            stack = [torch.from_numpy(np.stack([batch[k][name] for k in learn]))
                     for name in ("heightmap", "points", "candidates", "mask")]
            self.net.train()  # noisy layers on: exploration (docs/method/policies.md, Rainbow)
            self.net.reset_noise()
            with torch.no_grad():
                q = self.net(stack[0].float(), stack[1].float(), stack[2].float(), stack[3].bool())[1]
            rows[learn] = q.argmax(dim=1).numpy()
            self.counters.inference_s += time.perf_counter() - t0
        return rows

    def _act_buffered(self, batch: list[dict]) -> tuple[np.ndarray, np.ndarray]:
        """(slots, rows): the teacher's where it drives, else π_s's noisy argmax slot and π's row for it."""
        import torch

        picks = np.array([obs["teacher_slot"] for obs in batch], np.int64)
        rows = np.array([obs["teacher_row"] for obs in batch], np.int64)
        learn = np.flatnonzero(rows < 0)
        if len(learn):
            t0 = time.perf_counter()
            stack = [torch.from_numpy(np.stack([batch[k][name] for k in learn]))
                     for name in ("heightmap", "slot_points", "slot_mask")]
            self.order_net.train()  # noisy layers on: π_s explores as π does
            self.order_net.reset_noise()
            with torch.no_grad():
                q = self.order_net(stack[0].float(), stack[1].float(), stack[2].bool())[1]
            chosen = q.argmax(dim=1).numpy()
            picks[learn] = chosen

            def slot_stack(name: str) -> torch.Tensor:  # the chosen slot's array of each observation
                return torch.from_numpy(np.stack([batch[k][name][s] for k, s in zip(learn, chosen)]))

            place = [stack[0].float(), slot_stack("slot_points").float(), slot_stack("slot_candidates").float(),
                     slot_stack("slot_rows_mask")]
            self.net.train()
            self.net.reset_noise()
            with torch.no_grad():
                qp = self.net(*place)[1]
            rows[learn] = qp.argmax(dim=1).numpy()
            self.counters.inference_s += time.perf_counter() - t0
        return picks, rows

    def take_order_rows(self) -> list[OrderTransition]:
        """The π_s rows collected since the last call (empty without an ordering network)."""
        rows, self.order_rows = self.order_rows, []
        return rows

    def close(self) -> None:
        """Close every environment handle, best effort (a dead worker has nothing to release)."""
        for slot in self.slots:
            try:
                slot.handle.close()
            except Exception:  # closing is best effort: a dead worker has nothing to release
                pass


def _compact(stream: int, decision: tuple, reply: EnvReply) -> Transition:
    """π's row of a step: the chosen slot's key and candidate rows."""
    obs, slot, row, demo = decision
    if "slot_keys" in obs:
        key, cand, mask = obs["slot_keys"][slot], obs["slot_candidates"][slot], obs["slot_rows_mask"][slot]
    else:
        key, cand, mask = obs["key"], obs["candidates"], obs["mask"]
    count = int(np.flatnonzero(mask)[-1]) + 1
    return Transition(stream, obs["heightmap"].astype(np.float16), key,
                      cand[:count].astype(np.float16), mask[:count].copy(), row,
                      float(reply.reward), bool(reply.done), bool(demo))


def _compact_order(stream: int, decision: tuple, reply: EnvReply) -> OrderTransition:
    """π_s's row of the same step: the buffer's keys and slot mask, the chosen slot, the shared reward."""
    obs, slot, _, demo = decision
    return OrderTransition(stream, obs["heightmap"].astype(np.float16), obs["slot_keys"].copy(),
                           obs["slot_mask"].copy(), slot, float(reply.reward), bool(reply.done), bool(demo))


# --------------------------------------------------------------------------- messages
def actor_message(actor: Actor, transitions: list[Transition], episodes: list[EpisodeStats],
                  weights_version: int = -1, order_weights_version: int = -1) -> dict:
    """One actor round as the learner receives it (the same in both experience sources).

    Returns:
        ``{"rows": {network name: [transitions]}, "episodes", "next_index", "next_stream",
        "weights_version", "order_weights_version", "counters"}`` (the versions of the published
        weights the actor acted with; -1: its initial ones, or no ordering network). ``rows``
        holds each trained network's transitions under its name (the learner stores them in
        that network's replay memory): the placement network's (``"place"``) and, with an
        ordering network, π_s's (``"order"``).
    """
    c = actor.counters
    rows = {PLACEMENT: transitions}
    if actor.order_net is not None:
        rows[ORDER] = actor.take_order_rows()
    return {"rows": rows, "episodes": episodes, "next_index": actor.next_index,
            "next_stream": actor.next_stream, "weights_version": weights_version,
            "order_weights_version": order_weights_version,
            "counters": {"env_steps": c.env_steps, "suspended": c.suspended, "killed": c.killed,
                         "inference_s": c.inference_s, "rounds": c.rounds}}


# --------------------------------------------------------------------------- actor process
def actor_main(spec: ActorSpec, shared: SharedWeights, out_q, stop, budget, teacher_prob,
               shared_order: SharedWeights | None = None) -> None:
    """Actor process: pull fresh weights, act while under the env-step ``budget``, send data.

    Args:
        spec: actor settings.
        shared: the learner's published weights.
        out_q: queue of :func:`actor_message` s to the learner.
        stop: ``Event`` set by the learner to end the loop.
        budget: shared int, env steps this actor may have taken in total (the learner raises
            it as it trains, which caps the replay ratio from below).
        teacher_prob: shared float, probability that a new episode is played by the teacher.
        shared_order: the ordering network's published weights (buffered training), else None.
    """
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    parent = os.getppid()
    actor = Actor(spec)
    seen = seen_order = -1
    try:
        while not stop.is_set() and os.getppid() == parent:  # the learner gone (killed): stop too
            seen = shared.pull(actor.net, seen)
            if shared_order is not None:
                seen_order = shared_order.pull(actor.order_net, seen_order)
            actor.teacher_prob = float(teacher_prob.value)
            if actor.counters.env_steps >= budget.value:
                time.sleep(0.02)
                continue
            transitions, episodes = actor.round()
            if not (transitions or episodes):
                continue
            msg = actor_message(actor, transitions, episodes, seen, seen_order)
            while not stop.is_set() and os.getppid() == parent:
                try:
                    out_q.put(msg, timeout=0.2)
                    break
                except Exception:  # queue.Full: the learner is busy (evaluating, saving)
                    continue
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group; the learner saves
        pass
    finally:
        actor.close()
