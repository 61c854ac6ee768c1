"""The one ``Method`` protocol shared by heuristics and learned policies, and the scoring base.

A method sees an :class:`~packbench.types.Observation` and returns an action: ``(slot, row)`` —
the buffer slot of the object to pack (0 when K = 1) and the row of that slot's candidate set
(``observation.candidates_per_item[slot]``). Which candidate set the environment computes is
the method's ``action_set``: ``"candidates"`` (the convex-vertex candidates, N = 500, padded
and masked) or ``"complete"`` (every feasible (θ, x, y) on the grid; docs/method/heuristics.md's resolution-complete
set).

Heuristics are small score functions over a candidate set (lower is better); masking,
tie-breaking and the argmin are written once here, in :class:`ScoredMethod`.

What the environment provides per buffer slot ``k`` besides the candidates
(:class:`~packbench.types.ItemInfo`, ``observation.items[k]``):

* ``maps``: the object's :class:`~packbench.env.heightmap.ObjectMaps`, indexed by rotation index;
* ``com_z``: the object's centre-of-mass height above its AABB bottom, metres;
* ``volume``: the object's volume, m^3;

and for the whole decision ``observation.container`` (the bin) and ``observation.dh`` (cell
size, metres).
"""

from __future__ import annotations

import abc
from typing import Protocol, runtime_checkable

import numpy as np

from packbench.env.placement_rules import lexsort_argmin
from packbench.env.placement_rules import tie_keys as _default_tie_keys
from packbench.types import Candidates, Observation

__all__ = ["Action", "Method", "ScoredMethod", "OrderPolicy", "lexsort_argmin"]

Action = tuple[int, int]


@runtime_checkable
class Method(Protocol):
    """Anything that packs: ``reset`` once per episode, ``select`` once per decision.

    How the benchmark runner builds one (:func:`packbench.bench.runner.make_method`): through
    the registry, with the dataset it is evaluated on (``for_dataset(dataset, **kwargs)`` when
    the class has that constructor), and with the run settings its class names in an optional
    ``run_settings`` tuple, passed by keyword: ``"order"`` (an :class:`OrderPolicy` or None),
    ``"checkpoint"`` (a path or None), ``"env_config"`` (the :class:`~packbench.config.EnvConfig`).
    """

    #: registry id, e.g. ``"blbf-v0"``
    name: str
    #: which candidate set the environment must compute: "candidates" or "complete"
    action_set: str

    def reset(self, seed: int | None = None) -> None:
        """Start an episode; ``seed`` (the episode's, equal for every method) drives any randomness."""
        ...

    def select(self, observation: Observation) -> Action:
        """The action for one decision: ``(slot, row)``.

        ``slot`` is the buffer slot to pack and ``row`` the row of that slot's candidate set
        (``observation.candidates_per_item[slot]``) whose mask is True; row -1 when no row is valid.
        """
        ...


class OrderPolicy(abc.ABC):
    """Buffered ordering π_s (docs/method/policies.md): which buffer slot to pack next."""

    name: str = "order"

    def reset(self, seed: int | None = None) -> None:
        """Called at the start of every episode."""

    @abc.abstractmethod
    def choose(self, observation: Observation) -> int | None:
        """A slot index, or None to let the placement method score all slots jointly."""


class ScoredMethod(abc.ABC):
    """A heuristic = a score per candidate (lower is better) + a deterministic tie-break.

    Subclasses implement :meth:`score`. The base class masks invalid rows, breaks ties by
    landing height, then rotation index, then x, then y (so the choice never depends on array
    order), takes the argmin, and handles buffers: with an :class:`OrderPolicy` the policy picks
    the slot; without one (or when it returns None) all slots are scored jointly.
    """

    name = "scored"
    action_set = "complete"
    run_settings = ("order",)

    def __init__(self, action_set: str | None = None, order: OrderPolicy | None = None):
        if action_set is not None:
            if action_set not in ("candidates", "complete"):
                raise ValueError(f"action_set must be 'candidates' or 'complete', got {action_set!r}")
            self.action_set = action_set
        self.order = order

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (resets the ordering policy, the only stateful part)."""
        if self.order is not None:
            self.order.reset(seed)

    @abc.abstractmethod
    def score(self, obs: Observation, slot: int, cands: Candidates) -> np.ndarray:
        """(N,) float scores for the rows of ``cands`` (lower is better; masked rows ignored)."""

    def tie_keys(self, obs: Observation, slot: int, cands: Candidates) -> list[np.ndarray]:
        """Keys that break equal scores, most significant first: lz, rotation, x, y."""
        return _default_tie_keys(cands)

    def _best(self, obs: Observation, slot: int) -> tuple[tuple[float, ...], int]:
        """The best row of one slot and its full key tuple (score, *tie keys)."""
        cands = obs.candidates_per_item[slot] if obs.candidates_per_item else obs.candidates
        if not cands.mask.any():
            return (np.inf,), -1
        keys = [np.asarray(self.score(obs, slot, cands), dtype=np.float64), *self.tie_keys(obs, slot, cands)]
        row = lexsort_argmin(keys, cands.mask)
        return tuple(float(np.asarray(k)[row]) for k in keys), row

    def select(self, obs: Observation) -> Action:
        """The lowest-scoring valid ``(slot, row)``; see the class docstring for ties and buffers."""
        n_slots = max(1, len(obs.candidates_per_item))
        slot = self.order.choose(obs) if self.order is not None and n_slots > 1 else None
        if slot is not None:
            return slot, self._best(obs, slot)[1]
        # Slots compare by the whole key tuple, not the score alone: BLBF's score is only the
        # height band, so left/back must also decide between slots; equal keys -> earlier slot.
        (_, row), k = min(((self._best(obs, k), k) for k in range(n_slots)), key=lambda t: (t[0][0], t[1]))
        return k, row
