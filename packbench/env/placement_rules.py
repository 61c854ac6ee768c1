"""The heuristic placement rules as key functions over a candidate set (docs/method/heuristics.md).

One implementation of each rule, used twice: by the heuristic methods
(:mod:`packbench.baselines.heuristics`, which add buffers and ordering) and by the
``heuristics`` action space (:mod:`packbench.env.action_spaces`), whose rows are the placements
these rules choose. Each rule returns lexicographic keys, most significant first, lower is
better; :func:`best_row` takes the argmin over the valid rows.

Frame: x grows left -> right, y grows front -> back, z up; a candidate's (lx, ly) is the FLB
corner of the rotated object's AABB.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from packbench.env.candidates import HEIGHT_TOL_M
from packbench.types import Candidates

__all__ = ["RULES", "lexsort_argmin", "tie_keys", "first_fit_score", "mtpe_score", "heightmap_increase",
           "blbf_score", "blbf_tie_keys", "rule_keys", "best_row"]

#: rule names, in the order of the ``heuristics`` action space's rows
RULES: tuple[str, ...] = ("ff", "mtpe", "hm", "blbf")


def lexsort_argmin(keys: list[np.ndarray], valid: np.ndarray) -> int:
    """Index of the lexicographically smallest valid row; ``keys[0]`` is the primary key.

    Returns -1 when no row is valid.
    """
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return -1
    first = np.asarray(keys[0])[idx]
    tied = idx[first == first.min()]  # the rows of the smallest primary key (none if it is NaN)
    if len(tied):  # the order of the other keys decides among them alone
        idx = tied
    order = np.lexsort([np.asarray(k)[idx] for k in reversed(keys)])
    return int(idx[order[0]])


def tie_keys(cands: Candidates) -> list[np.ndarray]:
    """The common tie-break, most significant first: lz, rotation index, x, y."""
    return [cands.actions[:, 3], cands.rot_index, cands.cell[:, 0], cands.cell[:, 1]]


def first_fit_score(grid_shape: tuple[int, int], cands: Candidates) -> np.ndarray:
    """First Fit: the row's position in the (rotation, x, y) row-major scan order.

    Args:
        grid_shape: ``(nx, ny)`` heightmap cells.
        cands: the candidate set scored.
    """
    nx, ny = grid_shape[0] + 1, grid_shape[1] + 1
    return (cands.rot_index.astype(np.float64) * nx + cands.cell[:, 0]) * ny + cands.cell[:, 1]


def mtpe_score(com_z: float, cands: Candidates) -> np.ndarray:
    """MTPE: centre-of-mass height after placement, ``lz + com_z``, metres.

    The packed objects do not move under the placement model, so the lowest new centre of mass
    is the lowest total potential energy.
    """
    return cands.actions[:, 3].astype(np.float64) + float(com_z)


_INCREASE_BATCH = 1 << 20  # elements of one (cells x rows) block of heightmap_increase


def heightmap_increase(H: np.ndarray, maps: Sequence, cands: Candidates) -> np.ndarray:
    """Increase of the summed container heightmap (m x cells) for every candidate row.

    ``maps`` are the object's :class:`~packbench.env.heightmap.ObjectMaps` by rotation index.
    The map after placement is ``max(H, lz + top)`` over the footprint and H elsewhere; the
    increase of the whole map's sum is therefore the footprint sum of ``max(0, lz + top - H)``.
    One (footprint cells x rows) array per rotation, summed over the cells in footprint order
    (numpy reduces the leading axis row by row, so the sum is the same sequential float sum
    whatever the batch). Masked rows get ``inf``.
    """
    out = np.full(len(cands.mask), np.inf)
    H = H.astype(np.float64)
    flat, ny = H.ravel(), H.shape[1]
    for r in np.unique(cands.rot_index[cands.mask]):
        rows = np.flatnonzero(cands.mask & (cands.rot_index == r))
        top = maps[int(r)].top
        ii, jj = np.nonzero(np.isfinite(top))
        tops = top[ii, jj].astype(np.float64)[:, None]
        cells = (ii * ny + jj)[:, None]  # the footprint's flat offsets from its FLB cell
        step = max(1, _INCREASE_BATCH // max(1, len(ii)))
        for k in range(0, len(rows), step):  # bounded memory for large footprints
            part = rows[k:k + step]
            corner = cands.cell[part, 0].astype(np.int64) * ny + cands.cell[part, 1].astype(np.int64)
            lz = cands.actions[part, 3].astype(np.float64)
            rise = (lz[None, :] + tops) - flat.take(cells + corner[None, :])
            out[part] = np.add.reduce(np.maximum(0.0, rise), axis=0)
    return out


def blbf_score(cands: Candidates, height_tol: float = 0.01) -> np.ndarray:
    """BLBF's primary key: the landing-height band (``height_tol`` metres wide), bottom-most first."""
    # Slack of HEIGHT_TOL_M (1 µm): float32 lz of an exact multiple of the band width (0.06 m
    # -> 0.0599999987) must fall in its own band, not the one below.
    return np.floor((cands.actions[:, 3].astype(np.float64) + HEIGHT_TOL_M) / float(height_tol))


def blbf_tie_keys(maps: Sequence, cands: Candidates) -> list[np.ndarray]:
    """Within a BLBF band: left-most x, then back-most back face (``ly + footprint length``), lz, rotation."""
    length = np.array([maps[int(r)].shape[1] if r >= 0 else 0 for r in range(len(maps))] + [0])
    back = cands.cell[:, 1].astype(np.int64) + length[cands.rot_index.astype(np.int64)]
    return [cands.cell[:, 0], -back, cands.actions[:, 3], cands.rot_index]


def rule_keys(rule: str, H: np.ndarray, maps: Sequence, com_z: float, cands: Candidates) -> list[np.ndarray]:
    """The full key list of ``rule`` (one of :data:`RULES`) over ``cands``: score, then its tie keys.

    Args:
        rule: ``ff``, ``mtpe``, ``hm`` or ``blbf`` (BLBF with its default 1 cm bands).
        H: (nx, ny) container heightmap, metres.
        maps: the object's maps by rotation index.
        com_z: centre of mass above the AABB bottom, metres.
        cands: the candidate set scored.
    """
    if rule == "ff":
        return [first_fit_score(H.shape, cands), *tie_keys(cands)]
    if rule == "mtpe":
        return [mtpe_score(com_z, cands), *tie_keys(cands)]
    if rule == "hm":
        return [heightmap_increase(H, maps, cands), *tie_keys(cands)]
    if rule == "blbf":
        return [blbf_score(cands), *blbf_tie_keys(maps, cands)]
    raise ValueError(f"unknown placement rule {rule!r}; known: {', '.join(RULES)}")


def best_row(rule: str, H: np.ndarray, maps: Sequence, com_z: float, cands: Candidates) -> int:
    """The row of ``cands`` that ``rule`` places the object at (-1 when no row is valid)."""
    if not cands.mask.any():
        return -1
    keys = rule_keys(rule, H, maps, com_z, cands)
    return lexsort_argmin([np.asarray(k, dtype=np.float64) for k in keys], cands.mask)
