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

__all__ = ["PartPlanes", "part_planes", "ray_tops", "ray_tops_many"]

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
    return ray_tops_many([(planes, rot, pos)], margin, dh, shape, pad, radius)[0]


def ray_tops_many(posed: Sequence[tuple[PartPlanes, np.ndarray, np.ndarray]], margin: float, dh: float,
                  shape: tuple[int, int], pad: float = 1e-3,
                  radius: float = 0.0) -> list[tuple[int, int, np.ndarray]]:
    """:func:`ray_tops` of several posed compounds ``(planes, rot, pos)`` at once, one result each.

    The compounds with as many planes per part are tested in one batch of array operations (a
    rescan re-casts every object that moved; for small compounds such as BlockOut's the fixed
    cost of the operations dominates, while padding large ones to a common width would cost more
    than it saves). Each compound's numbers are those :func:`ray_tops` gives it alone: the
    operations are per cell and plane.
    """
    out: list[tuple[int, int, np.ndarray]] = [(0, 0, np.zeros((0, 0)))] * len(posed)
    groups: dict[int, list[int]] = {}
    for k, (planes, _, _) in enumerate(posed):
        groups.setdefault(planes.normals.shape[1], []).append(k)
    for ks in groups.values():
        for k, got in zip(ks, _ray_tops_batch([posed[k] for k in ks], margin, dh, shape, pad, radius)):
            out[k] = got
    return out


def _ray_tops_batch(posed: Sequence[tuple[PartPlanes, np.ndarray, np.ndarray]], margin: float, dh: float,
                    shape: tuple[int, int], pad: float, radius: float) -> list[tuple[int, int, np.ndarray]]:
    """:func:`ray_tops_many` of compounds with parts of one plane width, in one batch."""
    pad = max(pad, radius)
    parts = [planes.normals.shape[0] for planes, _, _ in posed]
    count_v = max(planes.corners.shape[1] for planes, _, _ in posed)
    total, ends = sum(parts), np.cumsum(parts)
    # every part of every compound in one stack, the corners padded as part_planes pads them
    # within a compound (the first one repeated)
    corners = np.empty((total, count_v, 3))
    for (planes, _, _), e, n in zip(posed, ends.tolist(), parts):
        v = planes.corners.shape[1]
        corners[e - n:e, :v] = planes.corners
        corners[e - n:e, v:] = planes.corners[:, :1]
    normals = np.concatenate([planes.normals for planes, _, _ in posed])
    offsets = np.concatenate([planes.offsets + margin * planes.real for planes, _, _ in posed])
    owner = np.repeat(np.arange(len(posed)), parts)
    rot = np.asarray([r for _, r, _ in posed], dtype=np.float64).reshape(-1, 3, 3)[owner].transpose(0, 2, 1)
    pos = np.asarray([t for _, _, t in posed], dtype=np.float64).reshape(-1, 3)[owner]
    world = corners @ rot + pos[:, None, :]  # (P, V, 3): each part's corners in the world
    lo, hi = world.min(axis=1), world.max(axis=1)
    normals = normals @ rot  # (P, F, 3) in the world
    offsets = offsets + (normals @ pos[:, :, None])[..., 0]
    if radius > 0:
        offsets = offsets + radius * np.hypot(normals[..., 0], normals[..., 1])
    caps = np.maximum.reduceat(hi[:, 2], ends - parts) + margin
    first = np.maximum(0, np.ceil((lo[:, :2] - pad) / dh - 0.5)).astype(np.int64)  # (P, 2): i0, j0
    last = np.minimum(shape, np.floor((hi[:, :2] + pad) / dh - 0.5).astype(np.int64) + 1)  # i1, j1
    span = last - first
    live = np.flatnonzero((span > 0).all(axis=1))
    out: list[tuple[int, int, np.ndarray]] = [(0, 0, np.zeros((0, 0)))] * len(posed)
    if len(live) == 0:
        return out
    # per compound with a live part: its block's corner and size, and where it starts in one buffer
    if len(posed) == 1:  # (the lone compound of a rescan on General: no grouping to do)
        seen = at_first = np.zeros(1, np.int64)
        which = np.zeros(len(live), np.int64)
    else:
        seen, at_first = np.unique(owner[live], return_index=True)  # live is ascending, so by compound
        which = np.searchsorted(seen, owner[live])
    b_lo, b_hi = np.minimum.reduceat(first[live], at_first), np.maximum.reduceat(last[live], at_first)
    b_size = b_hi - b_lo
    b_start = np.cumsum(b_size[:, 0] * b_size[:, 1]) - b_size[:, 0] * b_size[:, 1]
    corner, stride, base = b_lo[which], b_size[which, 1], b_start[which]
    size = int(b_start[-1] + b_size[-1, 0] * b_size[-1, 1])
    first, span = first[live], span[live]
    count = span[:, 0] * span[:, 1]
    starts = np.cumsum(count) - count
    part, i0, j0, w, start, di, dj, row_w, at = np.repeat(
        np.column_stack([live, first, span[:, 1], starts, first - corner, stride, base]), count, axis=0).T
    row, col = np.divmod(np.arange(int(count.sum())) - start, w)  # each tested cell, part by part
    ii, jj = i0 + row, j0 + col
    n = normals[part]  # (R, F, 3): each tested cell against its part's planes
    x, y = ((ii + 0.5) * dh)[:, None], ((jj + 0.5) * dh)[:, None]
    room = offsets[part] - n[..., 0] * x - n[..., 1] * y
    nz = n[..., 2]
    up, down = nz > _FLAT_NZ, nz < -_FLAT_NZ
    slanted = up | down
    with np.errstate(divide="ignore", invalid="ignore"):
        z = room / np.where(slanted, nz, 1.0)  # the height at which the line crosses each plane
    top = np.where(up, z, np.inf).min(axis=1)
    bottom = np.where(down, z, -np.inf).max(axis=1)
    inside = (slanted | (room >= 0.0)).all(axis=1) & (top >= bottom)
    buf = np.full(size, -np.inf)
    cap = caps[owner[part]]
    np.maximum.at(buf, (at + (di + row) * row_w + dj + col)[inside], np.minimum(top[inside], cap[inside]))
    for k, (bi, bj), (h, w_), off in zip(seen.tolist(), b_lo.tolist(), b_size.tolist(), b_start.tolist()):
        out[k] = (bi, bj, buf[off:off + h * w_].reshape(h, w_))
    return out
