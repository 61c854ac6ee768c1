"""The action spaces of the method's ablations (docs/method/heuristics.md): which rows a method is offered.

``EnvConfig.action_space`` selects the rows that methods acting on the environment's rows (the
learned policy, the ``*-candidates`` heuristics; ``Method.action_set == "candidates"``) choose
from. Every space has the candidate set's row format ``(θ, lx, ly, lz)`` with ``rot_index`` and
``cell``, padded with masked zero rows to ``EnvConfig.n_candidates``, so the same candidate-Q
network and trainer act in all of them:

* ``candidates``: the convex-vertex candidates (:func:`~packbench.env.candidates.generate_candidates`).
* ``complete``: every feasible ``(θ, lx, ly)`` on the Δg grid (the candidates' FLB grid, with
  its far boundary positions). Usually more than N rows: they are **sorted by lz (ties:
  rotation, x, y) and the first N kept**, exactly as the candidate set is truncated, and
  ``n_generated`` records the count before truncation (episode records carry it); raise
  ``n_candidates`` to keep more.
* ``inline`` (act-in-line): for each θ and each grid lx with a feasible position, the grid ly
  of lowest lz (ties: the smallest ly); sorted by lz like the others.
* ``orientation`` (act-on-orientation): for each θ with a feasible position, the grid
  position of lowest lz (ties: smallest lx, then ly).
* ``heuristics`` (act-on-heuristics): row ``k`` is the placement the rule ``RULES[k]`` (FF,
  MTPE, HM, BLBF of :mod:`packbench.env.placement_rules`) chooses on the candidate set, in
  that order (not sorted by lz), named in ``Candidates.labels``; two rules that agree give two
  equal rows. Choosing a row is choosing a heuristic.

Methods that scan the resolution-complete set themselves (``action_set == "complete"``: ``hm``,
``blbf``, ``random``, ...) ignore these rows, so they refuse any space but ``candidates``
(:func:`check_action_set`) instead of silently acting in another one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from packbench.config import ACTION_SPACES, EnvConfig
from packbench.env.candidates import _check_inputs, _pack, _rotation_grids, _rows, generate_candidates
from packbench.env.placement_rules import RULES, best_row
from packbench.types import Candidates

__all__ = ["ACTION_SETS", "action_rows", "check_action_set"]

#: what a method may ask the environment for (``Method.action_set``)
ACTION_SETS = ("candidates", "complete")


def check_action_set(method: str | None, action_set: str, cfg: EnvConfig) -> None:
    """Refuse a method whose action set cannot honour ``cfg.action_space``.

    Args:
        method: the method's name (for the message; None where it is not known).
        action_set: its ``action_set``: ``candidates`` (the environment's rows, any space) or
            ``complete`` (its own resolution-complete scan: only with the default space).
        cfg: the environment (its ``action_space``).

    Raises:
        ValueError: an unknown action set, or a ``complete`` method under another space.
    """
    who = f"method {method!r}" if method is not None else f"a method of action_set {action_set!r}"
    if action_set not in ACTION_SETS:
        raise ValueError(f"{who}: action_set must be one of {', '.join(ACTION_SETS)}, got {action_set!r}")
    if action_set == "complete" and cfg.action_space != "candidates":
        raise ValueError(
            f"{who} scans the resolution-complete set itself, so it cannot act in "
            f"env.action_space={cfg.action_space!r}; evaluate it without that setting, or use its "
            "'-candidates' form (e.g. hm-candidates), which scores the environment's rows")


def action_rows(space: str, H: np.ndarray, maps: Sequence, thetas: np.ndarray, cfg: EnvConfig,
                com_z: float = 0.0) -> Candidates:
    """The rows of action space ``space`` for one object (see the module docstring).

    Args:
        space: one of :data:`~packbench.config.ACTION_SPACES`.
        H: (nx, ny) float32 container heightmap, metres.
        maps: one :class:`~packbench.env.heightmap.ObjectMaps` per rotation of ``thetas``.
        thetas: (R,) rotation angles, radians.
        cfg: uses ``dh``, ``dg``, ``dz``, ``n_candidates``, ``container``, ``bounds_tol_m``.
        com_z: centre of mass above the AABB bottom, metres (MTPE's rule, ``heuristics`` only).

    Returns:
        :class:`Candidates` of exactly ``cfg.n_candidates`` rows, the real ones first.

    Raises:
        ValueError: an unknown space, or inputs that do not fit ``cfg``.
    """
    if space == "candidates":
        return generate_candidates(H, maps, thetas, cfg)
    if space == "heuristics":
        return _heuristic_rows(np.asarray(H, dtype=np.float32), maps, thetas, cfg, com_z)
    if space not in ACTION_SPACES:
        raise ValueError(f"unknown action space {space!r}; known: {', '.join(ACTION_SPACES)}")
    H = np.asarray(H, dtype=np.float32)
    _check_inputs(H, maps, thetas, cfg)
    L, XS, YS = _rotation_grids(H, maps, cfg)
    keys = _grid_keys(space, L)
    rows, rot, cell = _rows(keys, L, XS, YS, thetas, cfg.dh)
    return _pack(rows, rot, cell, cfg.n_candidates)


def _grid_keys(space: str, L: np.ndarray) -> np.ndarray:
    """Flat (r, i, j) indices into the (R, GX, GY) landing-height grid kept by ``space``."""
    R, gx, gy = L.shape
    fin = np.isfinite(L)
    if space == "complete":
        return np.flatnonzero(fin)
    if space == "inline":  # one per (r, i) with a feasible j: argmin takes the first (smallest y)
        r, i = np.nonzero(fin.any(axis=2))
        j = np.argmin(L[r, i], axis=1)
        return (r * gx + i) * gy + j
    # orientation: one per rotation; row-major argmin = smallest x, then y, among equal lz
    r = np.flatnonzero(fin.reshape(R, -1).any(axis=1))
    return r * gx * gy + np.argmin(L.reshape(R, -1)[r], axis=1)


def _heuristic_rows(H: np.ndarray, maps: Sequence, thetas: np.ndarray, cfg: EnvConfig, com_z: float) -> Candidates:
    """Row k = the candidate that rule ``RULES[k]`` chooses; no rows when there is no candidate."""
    cands = generate_candidates(H, maps, thetas, cfg)
    picks = [best_row(rule, H, maps, com_z, cands) for rule in RULES]
    if min(picks) < 0:  # no candidate at all: every rule returns -1
        picks = []
    n = cfg.n_candidates
    k = min(len(picks), n)
    idx = np.asarray(picks[:k], dtype=np.int64)
    actions = np.zeros((n, 4), dtype=np.float32)
    actions[:k] = cands.actions[idx]
    mask = np.zeros(n, dtype=bool)
    mask[:k] = True
    rot_index = np.full(n, -1, dtype=np.int16)
    rot_index[:k] = cands.rot_index[idx]
    cell = np.full((n, 2), -1, dtype=np.int16)
    cell[:k] = cands.cell[idx]
    return Candidates(actions, mask, rot_index, cell, n_valid=k, n_generated=len(picks),
                      labels=tuple(RULES[:k]) if picks else ())
