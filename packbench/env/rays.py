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

import functools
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

    @functools.cached_property
    def real(self) -> np.ndarray:
        """(P, F) 1.0 for a face plane, 0.0 for padding (a plane pushed out by the margin is a face)."""
        return (np.abs(self.normals).sum(axis=2) > 0).astype(np.float64)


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
    first = np.maximum(0, np.ceil((lo[:, :2] - pad) / dh - 0.5)).astype(np.int64)  # (P, 2): i0, j0
    last = np.minimum(shape, np.floor((hi[:, :2] + pad) / dh - 0.5).astype(np.int64) + 1)  # i1, j1
    span = last - first
    live = np.flatnonzero((span > 0).all(axis=1))
    if len(live) == 0:
        return 0, 0, np.zeros((0, 0))
    if len(live) < len(span):
        first, last, span = first[live], last[live], span[live]
    count = span[:, 0] * span[:, 1]
    starts = np.cumsum(count) - count
    part, i0, j0, w, start = np.repeat(np.column_stack([live, first, span[:, 1], starts]), count, axis=0).T
    row, col = np.divmod(np.arange(int(count.sum())) - start, w)  # each tested cell, part by part
    ii, jj = i0 + row, j0 + col
    normals = planes.normals @ rot.T  # (P, F, 3) in the world
    offsets = planes.offsets + margin * planes.real + normals @ pos
    if radius > 0:
        offsets = offsets + radius * np.hypot(normals[..., 0], normals[..., 1])
    n = normals[part]  # (R, F, 3): each tested cell against its part's planes
    room = offsets[part] - n[..., 0] * ((ii + 0.5) * dh)[:, None] - n[..., 1] * ((jj + 0.5) * dh)[:, None]
    nz = n[..., 2]
    up, down = nz > _FLAT_NZ, nz < -_FLAT_NZ
    slanted = up | down
    with np.errstate(divide="ignore", invalid="ignore"):
        z = room / np.where(slanted, nz, 1.0)  # the height at which the line crosses each plane
    top = np.where(up, z, np.inf).min(axis=1)
    bottom = np.where(down, z, -np.inf).max(axis=1)
    inside = (slanted | (room >= 0.0)).all(axis=1) & (top >= bottom)
    (bi, bj), (ei, ej) = first.min(axis=0).tolist(), last.max(axis=0).tolist()
    tops = np.full((ei - bi, ej - bj), -np.inf)
    np.maximum.at(tops, (ii[inside] - bi, jj[inside] - bj), np.minimum(top[inside], float(hi[:, 2].max()) + margin))
    return bi, bj, tops
