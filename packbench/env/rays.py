"""Exact top-down rays through convex parts: where a vertical line first meets a compound of hulls.

The container heightmap reads, at each cell centre, the height where a ray from above first
meets an object (:meth:`packbench.env.sim.PackingSim.heightmap`). PyBullet's ``rayTestBatch``
answers that with a GJK convex cast per hull, which stops once the ray is within 0.001 of its
own units of a surface (0.1 mm at the default world scale of 10): a ray passing that close to a
steep face without touching it reports a hit somewhere down that face. Here each convex part is
the intersection of its face planes pushed out by the collision margin, and a vertical line
``(x, y)`` meets it on the interval of ``z`` that every plane allows; the ray's hit is the top of
that interval. It is exact up to rounding, except that the margin's rounded edges and corners
are taken as the pushed-out planes' sharp ones (the same on every face, a fraction of the
margin beyond it at an edge: a line grazing an edge may meet one and not the other). It costs
a few array operations per object instead of one GJK cast per ray and hull.

A part is described in its body frame by :class:`PartPlanes`; :func:`ray_tops` evaluates one
posed body over the cell centres near it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["PartPlanes", "part_planes", "ray_tops"]

#: A plane whose normal's vertical component is below this is vertical: it bounds where a
#: vertical line may pass, not the height at which it meets the part.
_FLAT_NZ = 1e-9


@dataclass(frozen=True, eq=False)
class PartPlanes:
    """The face planes of convex parts: a point x is inside part k when ``normals[k] @ x <= offsets[k]``.

    Attributes:
        normals: (P, F, 3) unit outward normals in the body frame, F the most faces of any part;
            a part with fewer faces is padded with zero normals, which every point satisfies.
        offsets: (P, F) plane offsets, metres (padding: 1).
        corners: (P, V, 3) each part's vertices in the body frame, V the most of any part (a
            part with fewer repeats its first): where its rays can hit.
    """

    normals: np.ndarray
    offsets: np.ndarray
    corners: np.ndarray


def part_planes(parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> PartPlanes:
    """The face planes of each part's convex hull (the shape Bullet collides and ray-tests).

    Coplanar hull facets share one plane. A part too flat or small for a hull of its own (no
    volume: Qhull refuses it) is hulled with Qhull's joggle, a sliver within 1e-11 m of it.

    Args:
        parts: ``[(vertices (n, 3) metres, faces), ...]`` in the body frame.
    """
    from scipy.spatial import ConvexHull, QhullError

    if len(parts) == 0:
        raise ValueError("part_planes: no parts given")
    planes, points = [], []
    for v, _ in parts:
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        try:
            eq = ConvexHull(v).equations
        except (QhullError, ValueError):
            eq = ConvexHull(v, qhull_options="QJ").equations
        planes.append(np.unique(eq, axis=0))
        points.append(v)
    width, count = max(len(e) for e in planes), max(len(v) for v in points)
    normals = np.zeros((len(planes), width, 3))
    offsets = np.ones((len(planes), width))
    corners = np.stack([np.concatenate([v, np.repeat(v[:1], count - len(v), axis=0)]) for v in points])
    for k, eq in enumerate(planes):  # Qhull: n . x + c <= 0 inside
        normals[k, :len(eq)] = eq[:, :3]
        offsets[k, :len(eq)] = -eq[:, 3]
    return PartPlanes(normals, offsets, corners)


def ray_tops(planes: PartPlanes, rot: np.ndarray, pos: np.ndarray, margin: float, dh: float,
             shape: tuple[int, int], pad: float = 1e-3, radius: float = 0.0) -> tuple[int, int, np.ndarray]:
    """Where the vertical lines through cell centres first meet a posed compound, from above.

    Only the cells whose centre lies within ``pad`` of a part's AABB are tested (a surface
    pushed out by the margin reaches no further, up to the sharp-edge caveat of the module
    docstring), each against that part alone.

    Args:
        planes: the compound's parts in its body frame.
        rot: (3, 3) body-to-world rotation.
        pos: (3,) body origin in the world, metres.
        margin: how far every plane is pushed out (the collision margin), metres.
        dh: cell size, metres; cell ``(i, j)`` has its centre at ``((i + 0.5) dh, (j + 0.5) dh)``.
        shape: (nx, ny) cells of the grid.
        pad: metres around each part's AABB whose cell centres are tested (at least
            ``radius``).
        radius: the rays' radius, metres: each plane is pushed out further by this times the
            horizontal part of its (world) normal, so a line hits what passes within about
            ``radius`` of it across, while a flat top reads the same.

    Returns:
        ``(i0, j0, tops)``: the block of cells from ``(i0, j0)`` that holds every tested cell,
        with the height (metres) of the highest point of any part on each cell's line, capped
        at the highest vertex plus the margin, and ``-inf`` where a line misses every part;
        an empty block when no cell centre is near the compound.
    """
    rot, pos = np.asarray(rot, dtype=np.float64), np.asarray(pos, dtype=np.float64)
    pad = max(pad, radius)
    world = planes.corners @ rot.T + pos  # (P, V, 3)
    lo, hi = world.min(axis=1), world.max(axis=1)
    i0 = np.maximum(0, np.ceil((lo[:, 0] - pad) / dh - 0.5)).astype(np.int64)
    i1 = np.minimum(shape[0], np.floor((hi[:, 0] + pad) / dh - 0.5).astype(np.int64) + 1)
    j0 = np.maximum(0, np.ceil((lo[:, 1] - pad) / dh - 0.5)).astype(np.int64)
    j1 = np.minimum(shape[1], np.floor((hi[:, 1] + pad) / dh - 0.5).astype(np.int64) + 1)
    live = np.flatnonzero((i1 > i0) & (j1 > j0))
    if len(live) == 0:
        return 0, 0, np.zeros((0, 0))
    w = j1[live] - j0[live]
    count = (i1[live] - i0[live]) * w
    part = np.repeat(live, count)  # each tested cell, part by part
    local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    ii = np.repeat(i0[live], count) + local // np.repeat(w, count)
    jj = np.repeat(j0[live], count) + local % np.repeat(w, count)
    normals = planes.normals @ rot.T  # (P, F, 3) in the world
    offsets = planes.offsets + margin * (np.abs(planes.normals).sum(axis=2) > 0) + normals @ pos
    if radius > 0:
        offsets = offsets + radius * np.hypot(normals[..., 0], normals[..., 1])
    n = normals[part]  # (R, F, 3): each tested cell against its part's planes
    room = offsets[part] - n[..., 0] * ((ii + 0.5) * dh)[:, None] - n[..., 1] * ((jj + 0.5) * dh)[:, None]
    nz = n[..., 2]
    up, down = nz > _FLAT_NZ, nz < -_FLAT_NZ
    with np.errstate(divide="ignore", invalid="ignore"):
        z = room / np.where(up | down, nz, 1.0)  # the height at which the line crosses each plane
    top = np.where(up, z, np.inf).min(axis=1)
    bottom = np.where(down, z, -np.inf).max(axis=1)
    inside = np.where(up | down, True, room >= 0.0).all(axis=1) & (top >= bottom)
    bi, bj = int(i0[live].min()), int(j0[live].min())
    tops = np.full((int(i1[live].max()) - bi, int(j1[live].max()) - bj), -np.inf)
    np.maximum.at(tops, (ii[inside] - bi, jj[inside] - bj), np.minimum(top[inside], float(hi[:, 2].max()) + margin))
    return bi, bj, tops
