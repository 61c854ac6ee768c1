"""Heuristic placement baselines (docs/method/heuristics.md), each a score over a candidate set.

Frame: x grows left -> right, y grows front -> back, z up; a candidate's (lx, ly) is the FLB
(front-left-bottom) corner of the rotated object's AABB. Every method here is deterministic
given the observation, except the two random ones, which draw from a ``numpy.random.Generator``
seeded in :meth:`reset`.

Which set they score (``action_set``): the ``*-v0`` ids score the resolution-complete set — every
feasible (θ, x, y) at grid stride 1, as the classic heuristics search all positions — and the
``*-candidates-v0`` ids score docs/method/candidates.md's convex-vertex candidates, which is the comparison
"same candidates" in the paper's action-space study needs.

The rules themselves (scores and tie keys) live in :mod:`packbench.env.placement_rules`, where
the ``heuristics`` action space uses them too; the classes here add masking, buffers and ordering.
"""

from __future__ import annotations

import numpy as np

from packbench.baselines.base import Action, ScoredMethod
from packbench.env import placement_rules as rules
from packbench.env.placement_rules import heightmap_increase
from packbench.types import Candidates, Observation

__all__ = ["RandomMethod", "FirstFit", "MTPE", "HeightmapMin", "BLBF", "heightmap_increase"]


class RandomMethod:
    """Uniform random choice among the valid rows of a candidate set.

    ``random-v0`` draws over the resolution-complete action set (all feasible θ x grid
    positions, docs/method/heuristics.md "Random"); ``random-candidate-v0`` over the generated candidates
    ("Random π"). With a buffer, the slot is drawn uniformly among slots with a valid row (or
    chosen by ``order``).
    """

    run_settings = ("order",)

    def __init__(self, action_set: str = "complete", order=None, name: str = "random"):
        self.action_set = action_set
        self.order = order
        self.name = name
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: the draws follow ``seed``."""
        self._rng = np.random.default_rng(seed)
        if self.order is not None:
            self.order.reset(seed)

    def select(self, obs: Observation) -> Action:
        """A uniformly drawn valid ``(slot, row)`` (the slot from the ordering policy if there is one)."""
        sets = obs.candidates_per_item or (obs.candidates,)
        slot = self.order.choose(obs) if self.order is not None and len(sets) > 1 else None
        if slot is None:
            live = [k for k, c in enumerate(sets) if c.mask.any()]
            if not live:
                return 0, -1
            slot = live[int(self._rng.integers(len(live)))]
        rows = np.flatnonzero(sets[slot].mask)
        if len(rows) == 0:
            return slot, -1
        return slot, int(rows[self._rng.integers(len(rows))])


class FirstFit(ScoredMethod):
    """First Fit: the first feasible placement in a fixed scan order.

    Scan order: rotation index ascending (θ = 0 first), then x ascending (left to right), then
    y ascending (front to back) — i.e. the first grid position, in row-major order of the
    smallest rotation, at which the object fits (lands inside the bin, top below Sz).
    """

    name = "ff"

    def score(self, obs: Observation, slot: int, cands: Candidates) -> np.ndarray:
        """The candidate's position in the first-fit scan order (see the class docstring)."""
        return rules.first_fit_score(obs.heightmap.shape, cands)


class MTPE(ScoredMethod):
    """Minimum total potential energy: the placement whose resulting centre of mass is lowest.

    The objects already packed do not move under the placement model, so the total potential
    energy after placement is minimised by the lowest centre-of-mass height of the new object,
    ``lz + com_z`` (com_z: the centre of mass above the AABB bottom in the arrival pose; a
    rotation about z does not change it, but it differs between buffered objects).
    """

    name = "mtpe"

    def score(self, obs: Observation, slot: int, cands: Candidates) -> np.ndarray:
        """Centre-of-mass height after placement, ``lz + com_z``, metres."""
        return rules.mtpe_score(obs.items[slot].com_z, cands)


class HeightmapMin(ScoredMethod):
    """HM, heightmap minimisation: the placement that least increases Σ H.

    Σ H is the volume seen from the top, computed on the whole map after placement minus before
    (see :func:`heightmap_increase`).
    """

    name = "hm"

    def score(self, obs: Observation, slot: int, cands: Candidates) -> np.ndarray:
        """Increase of Σ H for every row, m x cells."""
        return heightmap_increase(obs.heightmap, obs.items[slot].maps, cands)


class BLBF(ScoredMethod):
    """Bottom-left-back fill: the bottom-most, then left-most, then back-most placement.

    Bottom-most compares landing heights in bands of ``height_tol`` metres (default 1 cm =
    Δz, so sub-centimetre differences do not override left/back); within a band, the smallest x
    wins, then the back-most back face (largest ``ly + footprint length``, so a footprint
    pushed against the back wall wins whatever its rotation), then the exact lz.
    """

    name = "blbf"

    def __init__(self, height_tol: float = 0.01, **kwargs):
        super().__init__(**kwargs)
        self.height_tol = float(height_tol)

    def score(self, obs: Observation, slot: int, cands: Candidates) -> np.ndarray:
        """The landing-height band of every row (``height_tol`` wide): bottom-most first."""
        return rules.blbf_score(cands, self.height_tol)

    def tie_keys(self, obs: Observation, slot: int, cands: Candidates) -> list[np.ndarray]:
        """Within a band: left-most x, then back-most back face, then the exact lz."""
        return rules.blbf_tie_keys(obs.items[slot].maps, cands)
