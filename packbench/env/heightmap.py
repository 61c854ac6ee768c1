"""Object top/bottom heightmaps per pose and in-plane rotation, and their cache.

See docs/method/observation.md and candidates.md.

The container heightmap ``H`` is produced by :mod:`packbench.env.sim`; this module rasterises
the *object* onto the same grid so that :mod:`packbench.env.candidates` can compute landing
heights as a max-plus correlation.

Grid convention (shared with the container map): cell ``(i, j)`` covers
``x in [i*dh, (i+1)*dh)``, ``y in [j*dh, (j+1)*dh)``.

Frames. A pose transform ``T`` (4x4) puts the mesh resting on ``z = 0``. The posed object is
then rotated about the vertical axis through the centre ``c`` of its AABB by ``theta`` and
re-translated so that the rotated AABB's front-left-bottom (FLB) corner is at the origin::

    q = Rz(theta) (T p - c) + c + (offset_x, offset_y, -z_min)

``ObjectMaps.transform`` is that whole mesh-frame -> rotated-FLB-frame map, so the world pose
of a placement with FLB corner ``(lx, ly, lz)`` is ``translate(lx, ly, lz) @ transform``.

Rasterisation is exact (not sampled): the surface is the union of planar triangles, and the
extreme height of a plane over the convex set "triangle ∩ cell" is attained at a vertex of that
intersection polygon. Those vertices are among (a) triangle vertices inside the cell, (b) cell
corners inside the projected triangle, (c) crossings of triangle edges with the four cell border
lines — all computed vectorised over every (triangle, cell) pair (triangles inside one cell
just use their vertices). Measured on the 2-core dev machine: ~2 ms per rotation for a 1k-face
mesh, ~8 ms for a 5k-face icosphere; deterministic and conservative by construction. Dense
sampling was rejected: 100k surface samples of a 6 cm capsule still miss the cell extremes by
up to 0.7 mm (always on the unsafe side), and the miss grows with slope on near-vertical
walls; embree ray casts through a supersampled grid have the same flaw (rays, not areas).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["ObjectMaps", "object_maps", "ObjectMapCache", "rotation_grid", "surface_top", "CELL_EPS_M"]

#: Cells are shrunk by this much (metres) on every side before intersecting them with the
#: surface. A face lying exactly on a cell border (every BlockOut cube face at dh = 1 cm) then
#: claims neither neighbour, so a 6 cm cube covers 6 cells, not 7; the height error this admits
#: is at most slope x 1 µm.
CELL_EPS_M = 1e-6

MeshProvider = Callable[[str, int], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True, eq=False)
class ObjectMaps:
    """Heightmaps of one object in one pose and one in-plane rotation.

    Attributes:
        bottom: (w, l) float32, metres: the lowest surface point over each cell, measured from
            the bottom of the object's AABB (so its minimum is 0); ``+inf`` where the object does
            not cover the cell. Never above the true minimum over the cell's area.
        top: (w, l) float32, metres: the highest surface point over each cell from the AABB
            bottom; ``-inf`` where empty (so ``np.maximum(H, lz + top)`` updates a heightmap
            without special cases). Never below the true maximum.
        height: AABB height of the posed object, metres.
        theta: the in-plane rotation, radians.
        offset: (2,) float64 xy shift (metres) applied after rotating about the AABB centre, so
            the rotated AABB's FLB corner sits at the origin.
        transform: (4, 4) float64 map from the mesh's own frame to the rotated FLB frame.
        size: (3,) float64 rotated AABB size, metres.
        dh: cell size, metres.
    """

    bottom: np.ndarray
    top: np.ndarray
    height: float
    theta: float
    offset: np.ndarray
    transform: np.ndarray
    size: np.ndarray
    dh: float

    @property
    def shape(self) -> tuple[int, int]:
        """Footprint ``(w, l)`` in cells."""
        return self.bottom.shape  # type: ignore[return-value]

    @property
    def covered(self) -> np.ndarray:
        """(w, l) bool, cells the object's footprint covers."""
        return np.isfinite(self.bottom)


def rotation_grid(dtheta: float) -> np.ndarray:
    """In-plane rotations ``k * dtheta`` in ``[0, 2π)``.

    Args:
        dtheta: step, radians (π/4 gives 8 angles, π/2 gives 4).

    Returns:
        (n,) float64 angles, radians, ``n = ceil(2π / dtheta)`` (a step that does not divide
        2π still stops short of 2π).
    """
    if not dtheta > 0:
        raise ValueError(f"rotation_grid: dtheta must be positive, got {dtheta!r}")
    n = int(math.ceil(2.0 * math.pi / dtheta - 1e-9))
    return np.arange(n, dtype=np.float64) * float(dtheta)


def _rotation_about_centre(bounds: np.ndarray, theta: float) -> np.ndarray:
    """(4, 4) rotation by ``theta`` about the vertical axis through the AABB centre."""
    c = 0.5 * (np.asarray(bounds[0], dtype=np.float64) + np.asarray(bounds[1], dtype=np.float64))
    co, si = math.cos(theta), math.sin(theta)
    # Snap to exact 0/±1 so rotations by multiples of π/2 keep grid-aligned faces on grid lines.
    co = float(round(co)) if abs(co - round(co)) < 1e-12 else co
    si = float(round(si)) if abs(si - round(si)) < 1e-12 else si
    m = np.eye(4)
    m[:2, :2] = [[co, -si], [si, co]]
    m[:2, 3] = c[:2] - m[:2, :2] @ c[:2]
    return m


def object_maps(
    vertices: np.ndarray,
    faces: np.ndarray,
    transform: np.ndarray | None,
    theta: float,
    dh: float,
) -> ObjectMaps:
    """Rasterise a watertight mesh in a pose and rotation into bottom/top heightmaps.

    Args:
        vertices: (n, 3) float64 mesh vertices in the mesh's own frame, metres.
        faces: (m, 3) int triangle indices.
        transform: (4, 4) pose transform (mesh -> resting on z = 0), or None for identity.
        theta: in-plane rotation about the AABB centre, radians.
        dh: cell size, metres.

    Returns:
        The :class:`ObjectMaps`, footprint ``w = ceil((size_x - eps) / dh)`` by the same in y.

    Raises:
        ValueError: for an empty mesh, bad shapes or a non-positive ``dh``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"object_maps: need (n,3) vertices and (m,3) faces, got {v.shape} and {f.shape}")
    if not dh > 0:
        raise ValueError(f"object_maps: dh must be positive, got {dh!r}")
    t = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
    posed = v @ t[:3, :3].T + t[:3, 3]
    rot = _rotation_about_centre(np.stack([posed.min(0), posed.max(0)]), theta)
    q = posed @ rot[:3, :3].T + rot[:3, 3]
    # The FLB shift is taken from the rotated vertices themselves, so the corner is at the
    # origin exactly (z too: a pose a hair off z = 0 is re-based on its own bottom).
    shift = q.min(0)
    q -= shift
    rot[:3, 3] -= shift
    offset = -shift[:2]
    size = q.max(0)
    w = max(1, int(math.ceil((size[0] - CELL_EPS_M) / dh)))
    l = max(1, int(math.ceil((size[1] - CELL_EPS_M) / dh)))
    bottom, top = _rasterise(q[f], dh, w, l)
    return ObjectMaps(
        bottom=bottom,
        top=top,
        height=float(size[2]),
        theta=float(theta),
        offset=offset,
        transform=rot @ t,
        size=size,
        dh=float(dh),
    )


def surface_top(tri: np.ndarray, dh: float, shape: tuple[int, int],
                eps: float = CELL_EPS_M) -> tuple[int, int, np.ndarray]:
    """Highest surface over each cell of a grid, for triangles in the grid's frame (exact).

    Args:
        tri: (m, 3, 3) triangles, metres; cell ``(i, j)`` covers ``[i dh, (i+1) dh) x [j dh, (j+1) dh)``.
        dh: cell size, metres.
        shape: ``(nx, ny)`` of the grid; triangles beyond it are clipped away.
        eps: each cell is shrunk by this much on every side first (a surface reaching less
            than ``eps`` into a cell does not count for it).

    Returns:
        ``(i0, j0, top)``: the covered block's first cell and its (w, l) float32 map of the
        highest surface, ``-inf`` where no triangle meets a cell. ``top`` is empty (0, 0) when
        no triangle meets the grid.
    """
    tri = np.asarray(tri, dtype=np.float64)
    lo, hi = tri[:, :, :2].min((0, 1)), tri[:, :, :2].max((0, 1))
    i0, j0 = (max(0, int(math.floor((v + eps) / dh))) for v in lo)
    i1 = min(shape[0], int(math.ceil((hi[0] - eps) / dh)))
    j1 = min(shape[1], int(math.ceil((hi[1] - eps) / dh)))
    if i1 <= i0 or j1 <= j0:
        return i0, j0, np.zeros((0, 0), np.float32)
    shifted = tri - np.array([i0 * dh, j0 * dh, 0.0])
    _, top = _rasterise(shifted, dh, i1 - i0, j1 - j0, eps, exact=True)
    return i0, j0, top


def _pairs(tri: np.ndarray, dh: float, w: int, l: int, eps: float = CELL_EPS_M) -> tuple[np.ndarray, ...]:
    """Every (triangle, cell) pair whose shrunk cell meets the triangle's xy bounding box.

    Returns ``(tid, ci, cj, alone)``; ``alone`` marks triangles that meet a single cell.
    """
    lo, hi = tri[:, :, :2].min(1), tri[:, :, :2].max(1)
    c0 = np.floor((lo + eps) / dh).astype(np.int64)
    c1 = np.ceil((hi - eps) / dh).astype(np.int64) - 1
    c0 = np.maximum(c0, 0)
    c1 = np.minimum(c1, [w - 1, l - 1])
    ni = np.maximum(c1[:, 0] - c0[:, 0] + 1, 0)
    nj = np.maximum(c1[:, 1] - c0[:, 1] + 1, 0)
    counts = ni * nj
    tid = np.repeat(np.arange(len(tri)), counts)
    # position of each pair within its triangle's block of cells
    k = np.arange(len(tid)) - np.repeat(np.cumsum(counts) - counts, counts)
    ci = c0[tid, 0] + k // nj[tid]
    cj = c0[tid, 1] + k % nj[tid]
    return tid, ci, cj, counts[tid] == 1


def _rasterise(tri: np.ndarray, dh: float, w: int, l: int, eps: float = CELL_EPS_M,
               exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Min/max surface height over each cell; see the module docstring.

    Most triangles of a fine mesh lie within one cell (plus at most the 1 µm rim): their vertex
    extremes are the answer (conservative by at most slope x 1 µm), so only triangles that span
    several cells go through the exact clipping.
    """
    tid, ci, cj, alone = _pairs(tri, dh, w, l, eps)
    if exact:  # no vertex shortcut: a vertex in the rim beyond the shrunk cell must not count
        alone = np.zeros_like(alone)
    zt = tri[tid[alone], :, 2]
    zmin_a, zmax_a = zt.min(1), zt.max(1)
    zmin_m, zmax_m = _clipped_extremes(tri[tid[~alone]], ci[~alone], cj[~alone], dh, eps)
    cell = np.concatenate([ci[alone] * l + cj[alone], ci[~alone] * l + cj[~alone]])
    bottom = np.full(w * l, np.inf)
    top = np.full(w * l, -np.inf)
    np.minimum.at(bottom, cell, np.concatenate([zmin_a, zmin_m]))
    np.maximum.at(top, cell, np.concatenate([zmax_a, zmax_m]))
    # Rounding can put the lowest vertex a hair under 0; the AABB bottom is 0 by definition.
    bottom = np.where(np.isfinite(bottom), np.maximum(bottom, 0.0), np.inf)
    return bottom.reshape(w, l).astype(np.float32), top.reshape(w, l).astype(np.float32)


def _clipped_extremes(t: np.ndarray, ci: np.ndarray, cj: np.ndarray, dh: float,
                      eps: float = CELL_EPS_M) -> tuple[np.ndarray, np.ndarray]:
    """Exact min/max height of triangles ``t`` (P, 3, 3) over the shrunk cells ``(ci, cj)``.

    Pairs that turn out not to intersect give ``(+inf, -inf)``.
    """
    x, y, z = t[..., 0], t[..., 1], t[..., 2]
    x0 = ci * dh + eps
    x1 = (ci + 1) * dh - eps
    y0 = cj * dh + eps
    y1 = (cj + 1) * dh - eps
    zs, ok = [], []

    def inside(px, py):
        return (px >= x0[:, None]) & (px <= x1[:, None]) & (py >= y0[:, None]) & (py <= y1[:, None])

    # (a) triangle vertices inside the cell
    zs.append(z)
    ok.append(inside(x, y))
    # (b) cell corners inside the projected triangle (skipped for vertical triangles, whose
    # extremes over a cell are reached on their edges)
    ex, ey = x[:, 1:] - x[:, :1], y[:, 1:] - y[:, :1]
    det = ex[:, 0] * ey[:, 1] - ex[:, 1] * ey[:, 0]
    flat = np.abs(det) > 1e-14 * (np.abs(ex).max(1) * np.abs(ey).max(1) + 1e-30)
    sdet = np.where(flat, det, 1.0)
    px = np.stack([x0, x1, x1, x0], 1)
    py = np.stack([y0, y0, y1, y1], 1)
    dx, dy = px - x[:, :1], py - y[:, :1]
    b1 = (dx * ey[:, 1:2] - dy * ex[:, 1:2]) / sdet[:, None]
    b2 = (ex[:, 0:1] * dy - ey[:, 0:1] * dx) / sdet[:, None]
    tol = -1e-12
    zs.append(z[:, :1] + b1 * (z[:, 1:2] - z[:, :1]) + b2 * (z[:, 2:3] - z[:, :1]))
    ok.append(flat[:, None] & (b1 >= tol) & (b2 >= tol) & (b1 + b2 <= 1 - tol))
    # (c) triangle edges crossing the four cell border lines
    a, b = [0, 1, 2], [1, 2, 0]
    xa, xb, ya, yb, za, zb = x[:, a], x[:, b], y[:, a], y[:, b], z[:, a], z[:, b]
    for u_a, u_b, v_a, v_b, lines, (v0, v1) in (
        (xa, xb, ya, yb, (x0, x1), (y0, y1)),
        (ya, yb, xa, xb, (y0, y1), (x0, x1)),
    ):
        du = u_b - u_a
        sdu = np.where(du != 0, du, 1.0)
        for line in lines:
            s = (line[:, None] - u_a) / sdu
            v = v_a + s * (v_b - v_a)
            zs.append(za + s * (zb - za))
            ok.append((du != 0) & (s >= 0) & (s <= 1) & (v >= v0[:, None]) & (v <= v1[:, None]))
    zc = np.concatenate(zs, 1)
    okc = np.concatenate(ok, 1)
    return np.where(okc, zc, np.inf).min(1), np.where(okc, zc, -np.inf).max(1)


class ObjectMapCache:
    """LRU cache of :class:`ObjectMaps` per (object name, pose index, rotation index).

    Args:
        provider: ``provider(name, pose) -> (vertices (n,3), faces (m,3), transform (4,4))``,
            called on a miss (the mesh in its own frame and the pose transform).
        dh: cell size, metres.
        maxsize: most entries kept (None: unbounded). 500 objects x 2.3 poses x 8 rotations of
            small float32 maps is a few tens of MB, so the default keeps a whole dataset.
    """

    def __init__(self, provider: MeshProvider, dh: float, maxsize: int | None = 16384):
        if not dh > 0:
            raise ValueError(f"ObjectMapCache: dh must be positive, got {dh!r}")
        self.provider = provider
        self.dh = float(dh)
        self.maxsize = maxsize
        self._store: OrderedDict[tuple[str, int, int], ObjectMaps] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._store)

    def has(self, name: str, pose: int) -> bool:
        """All rotations of (name, pose) are in memory (they are stored together)."""
        return (name, int(pose), 0) in self._store

    def put_all(self, name: str, pose: int, maps: list[ObjectMaps]) -> None:
        """Store the maps of every rotation of one pose (e.g. loaded from disk)."""
        for k, m in enumerate(maps):
            self._put((name, int(pose), k), m)

    def clear(self) -> None:
        """Drop every entry (counters too)."""
        self._store.clear()
        self.hits = self.misses = 0

    def get(self, name: str, pose: int, rot_index: int, theta: float) -> ObjectMaps:
        """Maps of ``name`` in pose ``pose`` at rotation ``rot_index`` (angle ``theta`` radians).

        Raises:
            ValueError: when a cached entry for this key was made at another angle (two rotation
                grids mixed in one cache).
        """
        key = (name, int(pose), int(rot_index))
        maps = self._store.get(key)
        if maps is None:
            self.misses += 1
            vertices, faces, transform = self.provider(name, pose)
            maps = object_maps(vertices, faces, transform, theta, self.dh)
            self._put(key, maps)
            return maps
        if abs(maps.theta - theta) > 1e-9:
            raise ValueError(
                f"ObjectMapCache: {name!r} pose {pose} rotation {rot_index} was cached at theta="
                f"{maps.theta:.6f}, asked for {theta:.6f}; use one rotation grid per cache"
            )
        self.hits += 1
        self._store.move_to_end(key)
        return maps

    def get_all(self, name: str, pose: int, thetas: np.ndarray) -> list[ObjectMaps]:
        """Maps for every rotation of ``thetas`` (computed on a miss, mesh loaded once)."""
        keys = [(name, int(pose), k) for k in range(len(thetas))]
        if not all(k in self._store for k in keys):
            return self.precompute(name, pose, thetas)
        return [self.get(name, pose, k, float(th)) for k, th in enumerate(thetas)]

    def precompute(self, name: str, pose: int, thetas: np.ndarray) -> list[ObjectMaps]:
        """Compute (or refresh) the maps of all rotations of one pose; returns them in order."""
        vertices, faces, transform = self.provider(name, pose)
        out = []
        for k, th in enumerate(thetas):
            key = (name, int(pose), k)
            maps = self._store.get(key)
            if maps is None or abs(maps.theta - float(th)) > 1e-9:
                self.misses += 1
                maps = object_maps(vertices, faces, transform, float(th), self.dh)
                self._put(key, maps)
            out.append(maps)
        return out

    def _put(self, key: tuple[str, int, int], maps: ObjectMaps) -> None:
        self._store[key] = maps
        self._store.move_to_end(key)
        if self.maxsize is not None:
            while len(self._store) > self.maxsize:
                self._store.popitem(last=False)
