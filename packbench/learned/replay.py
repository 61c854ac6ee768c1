"""Compact, prioritised, n-step replay memory for the candidate-Q learner (docs/method/training.md).

:class:`NStepReplay` is the part every network's replay shares — the ring of slots, the per-stream
n-step windows, the sum-tree of priorities, eviction and persistence; :class:`ReplayBuffer` adds
the placement network's observations. :class:`Memory` pairs a network's replay with its
permanent demonstration buffer, and :func:`placement_memory` builds the placement network's pair:
the one place the training run's replays are made.

Layout (why it is small): every environment step is stored **once**, in a ring of slots; the
n-step transition of slot ``t`` points at slot ``t + n`` of the same worker as its next state,
so no observation is duplicated. Per slot:

* heightmap ``float16`` (nx, ny) — 0.24 mm resolution at 0.3 m, far below Δh;
* the cloud as an integer key ``(object, pose, rotation)`` when a *points provider* is given
  (the cloud is looked up per key at sampling time), else the cloud in ``float16`` (P, 3);
* only the candidate rows up to the last valid one, ``float16`` (theta, lx, ly, lz) + a bool
  mask, in a shared row pool: padding (usually most of the N = 500 rows) is never stored;
* action ``int16``, reward ``float32``, plus the n-step return, γ^m and done flag.

The row pool holds ``rows_per_slot * capacity`` rows. If the observed mean candidate count is
larger, the oldest slots are evicted early (``len()`` then stays below ``capacity``).

Transitions of different workers are never mixed: each worker has its own stream of pending
steps, completed when n later steps of *that* worker arrived or when its episode ended.

Prioritised replay (Schaul et al., 2016): a numpy sum-tree over ``p_i^α``; new transitions
get the maximum priority seen so far; stratified sampling; importance weights
``w_i = (M P(i))^-β / max_batch w`` with M the number of sampleable transitions (normalised by
the batch maximum, as in Kaixhin's Rainbow that the reference code derives from).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:  # annotations only: the replay does not depend on the training modules
    from packbench.config import EnvConfig
    from packbench.learned.config import TrainConfig
    from packbench.learned.envs import OrderTransition, Transition

__all__ = ["SumTree", "NStepReplay", "ReplayBuffer", "TransitionBatch", "Memory", "placement_memory", "linear_beta",
           "OrderReplay", "OrderBatch", "OrderMemory", "order_memory"]

PointsProvider = Callable[[np.ndarray], np.ndarray]


def linear_beta(step: int, beta0: float = 0.4, steps: int = 100_000) -> float:
    """Importance-sampling exponent annealed linearly from ``beta0`` to 1 over ``steps``."""
    return float(min(1.0, beta0 + (1.0 - beta0) * max(step, 0) / max(steps, 1)))


class SumTree:
    """Binary sum-tree over ``capacity`` non-negative leaf values (numpy, float64)."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"SumTree: capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.size = 1 << max(0, (self.capacity - 1).bit_length())
        self.tree = np.zeros(2 * self.size, dtype=np.float64)

    @property
    def total(self) -> float:
        """Sum of all leaves."""
        return float(self.tree[1])

    def get(self, idx: np.ndarray) -> np.ndarray:
        """Leaf values at ``idx`` (any int array)."""
        return self.tree[np.asarray(idx, dtype=np.int64) + self.size]

    def update(self, idx: np.ndarray, values: np.ndarray) -> None:
        """Set leaves ``idx`` to ``values`` (for repeated indices the last one wins)."""
        idx = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        values = np.broadcast_to(np.asarray(values, dtype=np.float64), idx.shape)
        if idx.size == 0:
            return
        if np.any(values < 0) or not np.all(np.isfinite(values)):
            raise ValueError("SumTree.update: values must be finite and non-negative")
        # Keep the last occurrence of each index so the result does not depend on numpy's
        # unspecified order of repeated fancy assignment.
        _, last = np.unique(idx[::-1], return_index=True)
        keep = idx.size - 1 - last
        nodes = idx[keep] + self.size
        self.tree[nodes] = values[keep]
        nodes = np.unique(nodes >> 1)
        while nodes[0] >= 1:
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]
            if nodes[0] == 1:
                break
            nodes = np.unique(nodes >> 1)

    def find(self, mass: np.ndarray) -> np.ndarray:
        """Leaf index whose cumulative-sum interval contains each ``mass`` in [0, total).

        Never returns a zero-valued leaf while the total is positive (float drift at interval
        boundaries is steered towards the side that has mass).
        """
        mass = np.asarray(mass, dtype=np.float64).copy()
        node = np.ones(mass.shape, dtype=np.int64)
        while node.size and node[0] < self.size:  # all nodes descend one level per pass
            left = 2 * node
            lm, rm = self.tree[left], self.tree[left + 1]
            right = ((mass >= lm) & (rm > 0)) | (lm <= 0)
            mass = np.where(right, np.maximum(mass - lm, 0.0), mass)
            node = np.where(right, left + 1, left)
        return node - self.size


@dataclass
class TransitionBatch:
    """A sampled batch of n-step transitions (numpy, float32 unless noted).

    Attributes:
        heightmap / next_heightmap: (B, nx, ny) metres.
        points / next_points: (B, P, 3) metres, canonical.
        candidates / next_candidates: (B, N, 4) rows (theta, lx, ly, lz); padding zeros.
        mask / next_mask: (B, N) bool; ``next_mask`` is all False where ``done``.
        action: (B,) int64 index of the chosen candidate.
        reward: (B,) n-step discounted return ``sum_k γ^k r_{t+k}`` (k < m).
        gamma_n: (B,) γ^m, m = steps summed (n, or fewer when the episode ended).
        done: (B,) bool, the episode ended within the window (bootstrap 0).
        weights: (B,) importance-sampling weights, max 1.
        indices: (B,) int64 slots, for :meth:`ReplayBuffer.update_priorities`.
    """

    heightmap: np.ndarray
    points: np.ndarray
    candidates: np.ndarray
    mask: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    gamma_n: np.ndarray
    done: np.ndarray
    next_heightmap: np.ndarray
    next_points: np.ndarray
    next_candidates: np.ndarray
    next_mask: np.ndarray
    weights: np.ndarray
    indices: np.ndarray

    def inputs(self) -> tuple[np.ndarray, ...]:
        """The placement network's inputs of the states: (heightmap, points, candidates, mask)."""
        return self.heightmap, self.points, self.candidates, self.mask

    def next_inputs(self) -> tuple[np.ndarray, ...]:
        """The placement network's inputs of the next states (mask all False where ``done``)."""
        return self.next_heightmap, self.next_points, self.next_candidates, self.next_mask


class NStepReplay:
    """Prioritised n-step replay without observations: ring, streams, priorities, persistence.

    A subclass stores one network's observation per slot and builds its batch; this class
    keeps, per slot, the action, the step reward, the n-step return, γ^m, the done flag, the
    next slot of the same stream and the priority. Its subclass protocol:

    * ``add``: check the observation, call :meth:`_claim` for the slot (overwriting the oldest,
      see :meth:`_release`), write the observation arrays, then :meth:`_commit`;
    * ``_gather(slots, use)``: the observation arrays of ``slots`` (zeros where not ``use``),
      and :meth:`_batch` to assemble a batch from the sampled and next slots;
    * :meth:`_release` / :meth:`_rebuild`: hooks to drop a slot's extra storage and to rebuild
      derived structures after :meth:`load_state_dict`.

    Observation arrays must be ``numpy`` attributes of the instance: :meth:`state_dict` saves
    every array attribute.

    Args:
        capacity: number of stored steps (slots).
        n_step: return horizon n.
        gamma: discount γ.
        alpha: priority exponent α (0 = uniform).
        priority_eps: added to |priority| so no transition becomes unreachable.
        seed: seed of the sampling generator.
    """

    #: scalar attributes saved by :meth:`state_dict`, in this order
    _SCALARS: tuple[str, ...] = ("max_priority", "pos", "n_ready", "steps_added")

    def __init__(self, capacity: int, *, n_step: int = 3, gamma: float = 0.99, alpha: float = 0.5,
                 priority_eps: float = 1e-6, seed: int = 0):
        if capacity < 2 or n_step < 1:
            raise ValueError(f"{type(self).__name__}: need capacity >= 2 and n_step >= 1, got {capacity}, {n_step}")
        self.capacity = cap = int(capacity)
        self.n_step, self.gamma = int(n_step), float(gamma)
        self.alpha, self.priority_eps = float(alpha), float(priority_eps)
        self.rng = np.random.default_rng(seed)
        self.action = np.zeros(cap, np.int16)
        self.step_reward = np.zeros(cap, np.float32)
        self.ret = np.zeros(cap, np.float32)
        self.gamma_n = np.zeros(cap, np.float32)
        self.done = np.zeros(cap, bool)
        self.next_slot = np.full(cap, -1, np.int64)
        self.live = np.zeros(cap, bool)
        self.ready = np.zeros(cap, bool)
        self.pending_owner = np.full(cap, -1, np.int64)
        self.tree = SumTree(cap)
        self.max_priority = 1.0
        self.pos = 0
        self.n_ready = 0
        self.steps_added = 0
        self._pending: dict[int, deque] = {}

    # ------------------------------------------------------------------ size
    def __len__(self) -> int:
        """Number of sampleable (completed, live) transitions."""
        return self.n_ready

    @property
    def nbytes(self) -> int:
        """Bytes held by the storage arrays (the buffer's memory at full capacity)."""
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray)) + self.tree.tree.nbytes

    # ------------------------------------------------------------------ adding
    def _claim(self) -> int:
        """The slot the next step goes to: the ring's oldest, evicted first if it is live."""
        slot = self.pos
        if self.live[slot]:
            self._release(slot)
            self._evict(slot)
        return slot

    def _commit(self, slot: int, worker: int, action: int, reward: float, done: bool) -> int:
        """Record the step whose observation was just written to ``slot``; returns the slot."""
        self.action[slot], self.step_reward[slot] = int(action), float(reward)
        self.live[slot], self.ready[slot], self.next_slot[slot] = True, False, -1
        self.pos = (self.pos + 1) % self.capacity
        self.steps_added += 1
        self._advance_stream(int(worker), slot, bool(done))
        return slot

    def _advance_stream(self, worker: int, slot: int, done: bool) -> None:
        """n-step bookkeeping of one worker's stream after ``slot`` was written."""
        queue = self._pending.setdefault(worker, deque())
        if len(queue) == self.n_step:
            # ``slot`` is n steps after the oldest pending one: its window is complete.
            self._complete(list(queue), next_slot=slot, done=False)
            self.pending_owner[queue.popleft()] = -1
        queue.append(slot)
        self.pending_owner[slot] = worker
        if done:
            chain = list(queue)
            for k in range(len(chain)):
                self._complete(chain[k:], next_slot=-1, done=True)
            for s in chain:
                self.pending_owner[s] = -1
            queue.clear()

    def _complete(self, chain: list[int], next_slot: int, done: bool) -> None:
        """Mark ``chain[0]`` sampleable with the return over the rewards of ``chain``."""
        first = chain[0]
        rewards = self.step_reward[chain].astype(np.float64)
        self.ret[first] = float(np.sum(rewards * self.gamma ** np.arange(len(chain))))
        self.gamma_n[first] = self.gamma ** len(chain)
        self.done[first], self.next_slot[first] = done, next_slot
        self.ready[first] = True
        self.n_ready += 1
        self.tree.update([first], [self.max_priority ** self.alpha])

    # ------------------------------------------------------------------ eviction
    def _evict(self, slot: int) -> None:
        """Drop a live slot: not sampleable any more, and out of its worker's pending stream."""
        if self.ready[slot]:
            self.n_ready -= 1
        self.live[slot] = self.ready[slot] = False
        self.tree.update([slot], [0.0])
        owner = int(self.pending_owner[slot])
        if owner >= 0:
            # Slots die in insertion order, so a pending slot is the oldest of its stream.
            queue = self._pending[owner]
            assert queue[0] == slot, "replay invariant: eviction out of stream order"
            queue.popleft()
            self.pending_owner[slot] = -1

    def _release(self, slot: int) -> None:
        """Hook: the ring is about to overwrite live ``slot`` (free the subclass's extra storage)."""

    # ------------------------------------------------------------------ sampling
    def sample(self, batch_size: int, beta: float):
        """Draw ``batch_size`` transitions with probability ∝ p^α (stratified over the tree).

        Args:
            batch_size: B.
            beta: importance-sampling exponent in [0, 1] (see :func:`linear_beta`).

        Returns:
            The subclass's batch (:meth:`_batch`).
        """
        if self.n_ready == 0:
            raise ValueError(f"{type(self).__name__}.sample: no completed transition stored yet")
        total = self.tree.total
        mass = (np.arange(batch_size) + self.rng.random(batch_size)) * (total / batch_size)
        idx = self.tree.find(np.minimum(mass, np.nextafter(total, 0)))
        prob = self.tree.get(idx) / total
        weights = (self.n_ready * prob) ** (-float(beta))
        weights = (weights / weights.max()).astype(np.float32)
        return self._batch(idx, np.where(self.done[idx], idx, self.next_slot[idx]), weights)

    def _fields(self, idx: np.ndarray, weights: np.ndarray) -> dict[str, np.ndarray]:
        """The batch fields every network shares: action, reward (n-step return), gamma_n, done, weights, indices."""
        return {"action": self.action[idx].astype(np.int64), "reward": self.ret[idx].copy(),
                "gamma_n": self.gamma_n[idx].copy(), "done": self.done[idx].copy(), "weights": weights,
                "indices": idx.astype(np.int64)}

    def _batch(self, idx: np.ndarray, next_slots: np.ndarray, weights: np.ndarray):
        """Hook: the batch of sampled slots ``idx`` with next states at ``next_slots`` (unused where done)."""
        raise NotImplementedError

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """Set the priorities of sampled transitions to ``(|priority| + eps)^α``.

        Transitions evicted since they were sampled (asynchronous training) are skipped.
        """
        indices = np.asarray(indices, dtype=np.int64)
        raw = np.abs(np.asarray(priorities, dtype=np.float64)) + self.priority_eps
        if raw.shape != indices.shape or not np.all(np.isfinite(raw)):
            raise ValueError(f"{type(self).__name__}.update_priorities: need finite priorities, one per index")
        keep = self.ready[indices]
        self.tree.update(indices[keep], raw[keep] ** self.alpha)
        if keep.any():
            self.max_priority = max(self.max_priority, float(raw[keep].max()))

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, np.ndarray]:
        """All storage as plain numpy arrays (no pickles), for :meth:`save` / resuming."""
        state = {k: v for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        state["tree"] = self.tree.tree
        state["scalars"] = np.array([float(getattr(self, k)) for k in self._SCALARS])
        state["rng_state"] = np.array(json.dumps(self.rng.bit_generator.state))
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict` output into a buffer built with the same arguments."""
        name = type(self).__name__
        for key, value in state.items():
            if key in ("scalars", "rng_state"):
                continue
            target = self.tree.tree if key == "tree" else getattr(self, key, None)
            if not isinstance(target, np.ndarray) or target.shape != value.shape:
                got = None if target is None else getattr(target, "shape", None)
                raise ValueError(f"{name}.load_state_dict: array {key!r} has shape {value.shape}, "
                                 f"this buffer expects {got} (built with other arguments?)")
            target[...] = value
        for key, value in zip(self._SCALARS, state["scalars"]):
            setattr(self, key, float(value) if key == "max_priority" else int(value))
        self.rng.bit_generator.state = json.loads(str(state["rng_state"]))
        # Streams are implied by the arrays: rebuild them in insertion order (the ring's oldest
        # slot is ``pos``).
        order = (self.pos + np.arange(self.capacity)) % self.capacity
        self._pending = {}
        for s in order[self.pending_owner[order] >= 0]:
            self._pending.setdefault(int(self.pending_owner[s]), deque()).append(int(s))
        self._rebuild(order)

    def _rebuild(self, order: np.ndarray) -> None:
        """Hook: rebuild derived structures after loading; ``order`` lists the slots oldest first."""

    def save(self, path: str | os.PathLike) -> Path:
        """Write the buffer atomically to an uncompressed ``.npz`` (fast for 100s of MB)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **self.state_dict())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @staticmethod
    def saved_steps_added(path: str | os.PathLike, like: "NStepReplay") -> int:
        """``steps_added`` of the buffer saved at ``path`` by a buffer of ``like``'s class (reads nothing else)."""
        with np.load(path, allow_pickle=False) as data:
            return int(data["scalars"][like._SCALARS.index("steps_added")])

    def load(self, path: str | os.PathLike) -> None:
        """Restore a buffer written by :meth:`save` (``allow_pickle=False``)."""
        with np.load(path, allow_pickle=False) as data:
            self.load_state_dict({k: data[k] for k in data.files})


class ReplayBuffer(NStepReplay):
    """The placement network's replay: heightmap, cloud key and candidate rows per step (module docstring).

    Args:
        capacity: number of stored steps (slots).
        map_shape: heightmap shape (nx, ny).
        n_candidates: candidate rows N per observation.
        n_points: cloud size P.
        n_step: return horizon n.
        gamma: discount γ.
        alpha: priority exponent α (0 = uniform).
        priority_eps: added to |priority| so no transition becomes unreachable.
        rows_per_slot: mean candidate rows budgeted per slot in the row pool.
        points_provider: ``keys (B, key_size) int64 -> (B, P, 3) float32``; when given,
            :meth:`add` takes a key instead of a cloud.
        key_size: length of a points key (object index, pose index, rotation index).
        seed: seed of the sampling generator.
    """

    _SCALARS = ("max_priority", "pos", "row_head", "n_ready", "steps_added")  # the order replay.npz files hold

    def __init__(self, capacity: int, map_shape: tuple[int, int], n_candidates: int = 500,
                 n_points: int = 1024, *, n_step: int = 3, gamma: float = 0.99, alpha: float = 0.5,
                 priority_eps: float = 1e-6, rows_per_slot: int = 256,
                 points_provider: PointsProvider | None = None, key_size: int = 3, seed: int = 0):
        super().__init__(capacity, n_step=n_step, gamma=gamma, alpha=alpha, priority_eps=priority_eps, seed=seed)
        self.n_candidates, self.n_points = int(n_candidates), int(n_points)
        self.map_shape = tuple(int(s) for s in map_shape)
        self.points_provider, self.key_size = points_provider, int(key_size)
        cap, self.row_capacity = self.capacity, max(int(rows_per_slot) * self.capacity, self.n_candidates)
        self.heightmap = np.zeros((cap, *self.map_shape), np.float16)
        if points_provider is None:
            self.points = np.zeros((cap, self.n_points, 3), np.float16)
        else:
            self.keys = np.zeros((cap, self.key_size), np.int32)
        self.rows = np.zeros((self.row_capacity, 4), np.float16)
        self.row_mask = np.zeros(self.row_capacity, bool)
        self.row_start = np.zeros(cap, np.int64)
        self.row_count = np.zeros(cap, np.int16)
        self.row_head = 0
        self._row_queue: deque = deque()  # (slot, start, end) of live slots, insertion order

    # ------------------------------------------------------------------ adding
    def add(self, worker: int, heightmap: np.ndarray, points: np.ndarray, candidates: np.ndarray,
            mask: np.ndarray, action: int, reward: float, done: bool) -> int:
        """Store one environment step of ``worker``; returns its slot.

        Args:
            worker: id of the environment stream the step belongs to.
            heightmap: (nx, ny) metres, the state *before* the action.
            points: (P, 3) cloud, or a (key_size,) int key when a provider is configured.
            candidates: (N, 4) rows.
            mask: (N,) bool valid rows.
            action: index of the chosen candidate (must be valid under ``mask``).
            reward: reward of this step.
            done: the episode ended with this step.
        """
        mask = np.asarray(mask, bool)
        candidates = np.asarray(candidates)
        self._check_step(heightmap, candidates, mask, action)
        count = int(np.flatnonzero(mask)[-1]) + 1  # rows after the last valid one are padding
        slot = self._claim()
        start = self._alloc_rows(count)
        self.heightmap[slot] = heightmap
        if self.points_provider is None:
            self.points[slot] = np.asarray(points).reshape(self.n_points, 3)
        else:
            self.keys[slot] = np.asarray(points, dtype=np.int64).reshape(self.key_size)
        self.rows[start:start + count] = candidates[:count]
        self.row_mask[start:start + count] = mask[:count]
        self.row_start[slot], self.row_count[slot] = start, count
        self._row_queue.append((slot, start, start + count))
        return self._commit(slot, worker, action, reward, done)

    def _check_step(self, heightmap, candidates, mask, action) -> None:
        n = self.n_candidates
        if np.shape(heightmap) != self.map_shape:
            raise ValueError(f"ReplayBuffer.add: heightmap shape {np.shape(heightmap)} != {self.map_shape}")
        if candidates.shape != (n, 4) or mask.shape != (n,):
            raise ValueError(f"ReplayBuffer.add: candidates {candidates.shape} / mask {mask.shape}, "
                             f"expected ({n}, 4) / ({n},)")
        if not (0 <= int(action) < n and mask[int(action)]):
            raise ValueError(f"ReplayBuffer.add: action {action} is not a valid candidate")

    # ------------------------------------------------------------------ the row pool
    def _release(self, slot: int) -> None:
        # The ring overwrites the oldest slot, which heads the row queue.
        assert self._row_queue[0][0] == slot, "replay invariant: ring and row pool out of order"
        self._row_queue.popleft()

    def _alloc_rows(self, count: int) -> int:
        """Contiguous rows for a new slot, evicting the oldest slots whose rows it reuses."""
        head = self.row_head
        if head + count > self.row_capacity:
            # Wrap: rows in [head, end) belong to the oldest slots of the previous lap.
            while self._row_queue and self._row_queue[0][1] >= head:
                self._evict(self._row_queue.popleft()[0])
            head = 0
        while self._row_queue and self._row_queue[0][1] < head + count and self._row_queue[0][2] > head:
            self._evict(self._row_queue.popleft()[0])
        self.row_head = head + count
        return head

    def _rebuild(self, order: np.ndarray) -> None:
        self._row_queue = deque((int(s), int(self.row_start[s]), int(self.row_start[s] + self.row_count[s]))
                                for s in order if self.live[s])

    # ------------------------------------------------------------------ sampling
    def sample(self, batch_size: int, beta: float) -> TransitionBatch:
        """Draw ``batch_size`` transitions with probability ∝ p^α (stratified over the tree).

        Args:
            batch_size: B.
            beta: importance-sampling exponent in [0, 1] (see :func:`linear_beta`).
        """
        return super().sample(batch_size, beta)

    def _batch(self, idx: np.ndarray, next_slots: np.ndarray, weights: np.ndarray) -> TransitionBatch:
        cur = self._gather(idx, np.ones(len(idx), bool))
        nxt = self._gather(next_slots, ~self.done[idx])
        return TransitionBatch(*cur, next_heightmap=nxt[0], next_points=nxt[1], next_candidates=nxt[2],
                               next_mask=nxt[3], **self._fields(idx, weights))

    def _gather(self, slots: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, ...]:
        """Decode slots into float32 (heightmap, points, candidates, mask).

        Rows with ``use`` False come back as zeros with an all-False mask.
        """
        b, n = len(slots), self.n_candidates
        hmap = self.heightmap[slots].astype(np.float32)
        hmap[~use] = 0.0
        cand = np.zeros((b, n, 4), np.float32)
        mask = np.zeros((b, n), bool)
        for k in np.flatnonzero(use):
            s, c = self.row_start[slots[k]], self.row_count[slots[k]]
            cand[k, :c] = self.rows[s:s + c]
            mask[k, :c] = self.row_mask[s:s + c]
        pts = np.zeros((b, self.n_points, 3), np.float32)
        if self.points_provider is None:
            pts[use] = self.points[slots[use]]
        elif use.any():
            pts[use] = self.points_provider(self.keys[slots[use]].astype(np.int64))
        return hmap, pts, cand, mask


@dataclass
class Memory:
    """One network's replay and its permanent demonstration buffer (DQfD), as the training loop keeps them.

    Attributes:
        replay: every transition, prioritised.
        demo: the teacher's transitions only, sampled uniformly for the margin loss; never
            overwritten by the network's own experience (None: no teacher).
    """

    replay: ReplayBuffer
    demo: ReplayBuffer | None = None

    def add(self, t: "Transition") -> None:
        """Store one compact placement transition from an actor (rows padded back to N)."""
        n = self.replay.n_candidates
        cand = np.zeros((n, 4), np.float32)
        mask = np.zeros(n, bool)
        cand[:len(t.rows)], mask[:len(t.mask)] = t.rows, t.mask
        self.replay.add(t.stream, t.heightmap, t.key, cand, mask, t.action, t.reward, t.done)
        if t.demo and self.demo is not None:
            self.demo.add(t.stream, t.heightmap, t.key, cand, mask, t.action, t.reward, t.done)

    def buffers(self) -> dict[str, ReplayBuffer]:
        """``{"replay": ..., "demo": ...}``, the buffers that exist (what a checkpoint saves)."""
        return {k: b for k, b in (("replay", self.replay), ("demo", self.demo)) if b is not None}


def placement_memory(cfg: "TrainConfig", rainbow, env: "EnvConfig",
                     points_provider: PointsProvider) -> Memory:
    """The placement network's replay and demonstration buffer for a training run.

    Both share the learner's n-step horizon, γ and priority ε, the environment's heightmap
    grid and N, and ``cfg.learner_points`` clouds from ``points_provider``; the replay uses
    α = ``rainbow.alpha``, the demonstrations α = 0 (uniform). Seeds ``cfg.seed + 1`` and
    ``+ 3``.

    Args:
        cfg: the run's settings (capacities, teacher, seed, learner points).
        rainbow: the learner's :class:`~packbench.learned.rainbow.RainbowConfig` (``n_step``,
            ``gamma``, ``alpha``, ``priority_eps``).
        env: the training environment (container, Δh, N).
        points_provider: clouds for the stored keys (:class:`~packbench.learned.actors.CloudProvider`).
    """
    grid = env.container.grid_shape(env.dh)

    def buffer(capacity: int, alpha: float, seed: int) -> ReplayBuffer:
        return ReplayBuffer(capacity, grid, env.n_candidates, cfg.learner_points, n_step=rainbow.n_step,
                            gamma=rainbow.gamma, alpha=alpha, priority_eps=rainbow.priority_eps,
                            points_provider=points_provider, seed=seed)

    demo = buffer(cfg.demo_capacity, 0.0, cfg.seed + 3) if cfg.teacher else None
    return Memory(buffer(cfg.replay_capacity, rainbow.alpha, cfg.seed + 1), demo)


# --------------------------------------------------------------------------- the ordering network's replay
@dataclass
class OrderBatch:
    """A sampled batch of π_s's n-step transitions (numpy, float32 unless noted).

    Attributes:
        heightmap / next_heightmap: (B, nx, ny) metres.
        points / next_points: (B, K, P, 3) metres, each buffered object's canonical cloud.
        mask / next_mask: (B, K) bool placeable slots; ``next_mask`` is all False where ``done``.
        action: (B,) int64 chosen slot; reward / gamma_n / done / weights / indices: as in
            :class:`TransitionBatch` (the n-step return over the joint decisions).
    """

    heightmap: np.ndarray
    points: np.ndarray
    mask: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    gamma_n: np.ndarray
    done: np.ndarray
    next_heightmap: np.ndarray
    next_points: np.ndarray
    next_mask: np.ndarray
    weights: np.ndarray
    indices: np.ndarray

    def inputs(self) -> tuple[np.ndarray, ...]:
        """π_s's inputs of the states: (heightmap, points, mask)."""
        return self.heightmap, self.points, self.mask

    def next_inputs(self) -> tuple[np.ndarray, ...]:
        """π_s's inputs of the next states (mask all False where ``done``)."""
        return self.next_heightmap, self.next_points, self.next_mask


class OrderReplay(NStepReplay):
    """π_s's replay: per decision the heightmap, the K buffered objects' cloud keys and the slot mask.

    One row per joint decision (π_s picks a slot, π places it; the step's reward is shared),
    on the same streams as the placement replay, so the n-step return runs over the joint
    decisions. Clouds are resampled from the keys by ``points_provider`` (as the placement
    replay does); a padding slot (the buffer holds fewer than K objects near a sequence's
    end) is masked and its key is zeros.

    Args:
        capacity: number of stored decisions (slots).
        map_shape: heightmap shape (nx, ny).
        buffer_size: K, slots per decision.
        points_provider: ``keys (B, key_size) int64 -> (B, P, 3) float32``.
        n_step / gamma / alpha / priority_eps / seed: as for :class:`NStepReplay`.
        key_size: length of a points key.
    """

    def __init__(self, capacity: int, map_shape: tuple[int, int], buffer_size: int,
                 points_provider: PointsProvider, *, n_step: int = 3, gamma: float = 0.99, alpha: float = 0.5,
                 priority_eps: float = 1e-6, key_size: int = 3, seed: int = 0):
        super().__init__(capacity, n_step=n_step, gamma=gamma, alpha=alpha, priority_eps=priority_eps, seed=seed)
        self.map_shape, self.buffer_size = tuple(int(s) for s in map_shape), int(buffer_size)
        self.points_provider, self.key_size = points_provider, int(key_size)
        cap = self.capacity
        self.heightmap = np.zeros((cap, *self.map_shape), np.float16)
        self.keys = np.zeros((cap, self.buffer_size, self.key_size), np.int32)
        self.slot_mask = np.zeros((cap, self.buffer_size), bool)

    def add(self, worker: int, heightmap: np.ndarray, keys: np.ndarray, mask: np.ndarray, action: int,
            reward: float, done: bool) -> int:
        """Store one joint decision of stream ``worker``; returns its slot.

        Args:
            worker: id of the environment stream.
            heightmap: (nx, ny) metres, the state before the action.
            keys: (K, key_size) int cloud keys of the buffer slots (zeros for padding).
            mask: (K,) bool placeable slots.
            action: the chosen slot (must be placeable).
            reward: the step's reward (shared with π's row of the same step).
            done: the episode ended with this step.

        Raises:
            ValueError: shapes that do not fit the buffer, or an action on a masked slot.
        """
        mask = np.asarray(mask, bool)
        keys = np.asarray(keys)
        k = self.buffer_size
        if np.shape(heightmap) != self.map_shape or keys.shape != (k, self.key_size) or mask.shape != (k,):
            raise ValueError(f"OrderReplay.add: heightmap {np.shape(heightmap)} / keys {keys.shape} / mask "
                             f"{mask.shape}, expected {self.map_shape} / ({k}, {self.key_size}) / ({k},)")
        if not (0 <= int(action) < k and mask[int(action)]):
            raise ValueError(f"OrderReplay.add: action {action} is not a placeable slot")
        slot = self._claim()
        self.heightmap[slot], self.keys[slot], self.slot_mask[slot] = heightmap, keys, mask
        return self._commit(slot, worker, action, reward, done)

    def _batch(self, idx: np.ndarray, next_slots: np.ndarray, weights: np.ndarray) -> OrderBatch:
        cur = self._gather(idx, np.ones(len(idx), bool))
        nxt = self._gather(next_slots, ~self.done[idx])
        return OrderBatch(*cur, next_heightmap=nxt[0], next_points=nxt[1], next_mask=nxt[2],
                          **self._fields(idx, weights))

    def _gather(self, slots: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, ...]:
        """(heightmap, points (B, K, P, 3), mask) of ``slots``; zeros and an all-False mask where not ``use``."""
        b, k = len(slots), self.buffer_size
        hmap = self.heightmap[slots].astype(np.float32)
        hmap[~use] = 0.0
        mask = self.slot_mask[slots].copy()
        mask[~use] = False
        pts = None
        if use.any():
            got = self.points_provider(self.keys[slots[use]].reshape(-1, self.key_size).astype(np.int64))
            pts = np.zeros((b, k, got.shape[1], 3), np.float32)
            pts[use] = got.reshape(int(use.sum()), k, got.shape[1], 3)
        else:
            pts = np.zeros((b, k, 1, 3), np.float32)
        return hmap, pts, mask


@dataclass
class OrderMemory:
    """π_s's replay memory for the training loop, with the teacher's picks as its demonstrations.

    Attributes:
        replay: every joint decision, prioritised.
        demo: the teacher's decisions only (its slot picks), sampled uniformly for π_s's margin
            loss; None without a teacher.
    """

    replay: OrderReplay
    demo: OrderReplay | None = None

    def add(self, t: "OrderTransition") -> None:
        """Store one compact π_s row from an actor."""
        self.replay.add(t.stream, t.heightmap, t.keys, t.mask, t.action, t.reward, t.done)
        if t.demo and self.demo is not None:
            self.demo.add(t.stream, t.heightmap, t.keys, t.mask, t.action, t.reward, t.done)

    def buffers(self) -> dict[str, OrderReplay]:
        """``{"replay": ..., "demo": ...}``, the buffers that exist (what a checkpoint saves)."""
        return {k: b for k, b in (("replay", self.replay), ("demo", self.demo)) if b is not None}


def order_memory(cfg: "TrainConfig", rainbow, env: "EnvConfig", points_provider: PointsProvider) -> OrderMemory:
    """π_s's replay and demonstrations for a training run, as :func:`placement_memory` builds π's.

    The replay has the placement replay's capacity, n, γ, α and clouds (seed ``cfg.seed + 5``);
    with a teacher, the demonstrations ``cfg.demo_capacity`` decisions, α = 0 (seed ``+ 6``).
    """
    def buffer(capacity: int, alpha: float, seed: int) -> OrderReplay:
        return OrderReplay(capacity, env.container.grid_shape(env.dh), env.buffer_size, points_provider,
                           n_step=rainbow.n_step, gamma=rainbow.gamma, alpha=alpha,
                           priority_eps=rainbow.priority_eps, seed=seed)

    demo = buffer(cfg.demo_capacity, 0.0, cfg.seed + 6) if cfg.teacher else None
    return OrderMemory(buffer(cfg.replay_capacity, rainbow.alpha, cfg.seed + 5), demo)
