"""Buffered ordering policies π_s (docs/method/policies.md, heuristics.md), composable with any placement method."""

from __future__ import annotations

import numpy as np

from packbench.baselines.base import OrderPolicy
from packbench.types import Observation

__all__ = ["LFSS", "RandomOrder", "JointOrder", "make_order", "ORDER_NAMES"]


def _live(obs: Observation) -> list[int]:
    """Slots whose candidate set has at least one valid row."""
    return [k for k, c in enumerate(obs.candidates_per_item) if c.mask.any()]


class LFSS(OrderPolicy):
    """Largest volume first: pack the buffered object of largest volume that can be placed.

    Ties (equal volume) go to the earlier arrival (lower slot). Slots with no feasible
    placement are skipped; with none left, slot 0 is returned (the episode then ends).
    """

    name = "lfss"

    def choose(self, obs: Observation) -> int | None:
        """The buffered object with the largest volume that has a valid candidate."""
        live = _live(obs)
        if not live:
            return 0
        vol = np.array([obs.items[k].volume for k in live])
        # "Equal" is relative 1e-9: mesh volumes of equal-sized pieces differ in the last bits
        # (BlockOut's square 8.639999e-4 vs L4 8.640000e-4 m^3), which must not beat arrival order.
        return live[int(np.flatnonzero(vol >= vol.max() * (1.0 - 1e-9))[0])]


class RandomOrder(OrderPolicy):
    """A uniformly random buffered object among those that can be placed."""

    name = "random"

    def __init__(self):
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: the draws follow ``seed``."""
        # Offset stream: the order draws must not coincide with a random placement method's.
        self._rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7,)) if seed is not None else None)

    def choose(self, obs: Observation) -> int | None:
        """A uniformly random buffered object among those with a valid candidate."""
        live = _live(obs)
        return live[int(self._rng.integers(len(live)))] if live else 0


class JointOrder(OrderPolicy):
    """No separate ordering: the best (slot, candidate) pair over the whole buffer wins.

    The placement method scores every buffered object jointly.
    """

    name = "joint"

    def choose(self, obs: Observation) -> int | None:
        """None: the placement method chooses the slot as well."""
        return None


_ORDERS = {"lfss": LFSS, "random": RandomOrder, "joint": JointOrder}
#: the buffer orderings a heuristic can be given (``--order``, ``TrainConfig.teacher_order``)
ORDER_NAMES = tuple(sorted(_ORDERS))


def make_order(name: str | None) -> OrderPolicy | None:
    """``"lfss"``, ``"random"``, ``"joint"`` or None (= joint)."""
    if name is None:
        return None
    try:
        return _ORDERS[name]()
    except KeyError:
        raise ValueError(f"unknown order {name!r}; known: {', '.join(sorted(_ORDERS))}") from None
