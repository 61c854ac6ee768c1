"""Removal of rotation-symmetric duplicate poses.

The method is Algorithm 2 of docs/method/data-preparation.md#duplicate-poses-algorithm-2.

Two resting poses of one object are duplicates when the posed shapes differ only by a rotation
about the vertical axis (and a translation): a cube's six faces, the two ends of a cylinder. The
algorithm brings every pose into a canonical frame — the yaw of the smallest axis-aligned
bounding box (AABB) with ``s_x <= s_y`` and ``m_x <= m_y``, FLB corner at the origin — voxelises
all poses in one shared grid and drops a pose whose voxel XOR with an already kept pose, relative
to its own occupancy, is at most ``c``.

A reflection is not a rotation: the two flat poses of an L-tetromino (lying on its top or on its
bottom face) are mirror images and stay distinct, as they should — a robot that only yaws the
object cannot turn one into the other.
"""

from __future__ import annotations

import math

import numpy as np

from packbench import _libm as libm
from packbench.config import DedupConfig
from packbench.poses.stable import convex_hull_2d
from packbench.types import StablePose

__all__ = ["canonicalize", "canonical_transforms", "canonical_yaws", "voxelize_solid", "dedup_poses"]

_REL_TOL = 1e-7  # ties in areas / lengths, relative to the object's size (round-off, not geometry)


def _apply(tf: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.asarray(pts) @ tf[:3, :3].T + tf[:3, 3]


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _argmin_tol(values: np.ndarray, idx: list[int], tol: float) -> list[int]:
    """Indices among ``idx`` whose value is within ``tol`` of the smallest."""
    best = min(values[i] for i in idx)
    return [i for i in idx if values[i] <= best + tol]


def canonical_yaws(xy: np.ndarray, com_xy: np.ndarray) -> list[float]:
    """Yaws (radians) of Algorithm 2's canonical frame for a posed object, all equally canonical.

    The minimum-area enclosing rectangle of a convex polygon has a side collinear with one of
    its edges, so every hull-edge direction is tested exactly (no angle grid). Among the four
    yaws ``a + k·π/2`` of each minimal rectangle we keep those with ``s_x <= s_y``, prefer
    ``m_x <= m_y`` (``m`` = COM measured from the AABB's FLB corner), then the smallest ``m_x``,
    then ``m_y``. These criteria are intrinsic to the posed shape, so the *set* of yaws that tie
    on all of them is too: two poses related by a yaw have tie sets that differ by that yaw.
    A tie with more than one member comes from a symmetry of footprint and COM that the 3D body
    need not share (an icosahedron on a face has a hexagonal outline but only 3-fold symmetry;
    a Z-tetromino on its side has a centred COM in a rectangle), which is why dedup compares
    against every member, not only the first.

    Args:
        xy: (n, 2) horizontal coordinates of the posed vertices, metres.
        com_xy: (2,) horizontal centre of mass, metres.

    Returns:
        The tied yaws in ``[0, 2π)``, ascending (at least one).
    """
    hull = convex_hull_2d(xy)
    if len(hull) < 3:
        raise ValueError("canonical_yaw: the footprint is degenerate (fewer than 3 hull vertices)")
    scale = float(np.ptp(hull, axis=0).max())
    tol = _REL_TOL * scale
    d = np.roll(hull, -1, axis=0) - hull
    psi = np.mod(-libm.arctan2(d[:, 1], d[:, 0]), math.pi / 2)
    psi[psi > math.pi / 2 - 1e-9] = 0.0  # pi/2 - eps is the same rectangle as 0
    c, s = libm.cos(psi)[:, None], libm.sin(psi)[:, None]
    area = np.ptp(c * hull[:, 0] - s * hull[:, 1], axis=1) * np.ptp(s * hull[:, 0] + c * hull[:, 1], axis=1)
    base = sorted({round(float(p), 9) for p in psi[area <= area.min() + tol * scale]})
    yaws = [b + k * math.pi / 2 for b in base for k in range(4)]
    sx, sy, mx, my = (np.zeros(len(yaws)) for _ in range(4))
    for i, yaw in enumerate(yaws):
        r = _rot_z(yaw)
        p, m = hull @ r.T, r @ com_xy
        lo = p.min(axis=0)
        sx[i], sy[i] = np.ptp(p, axis=0)
        mx[i], my[i] = m - lo
    idx = [i for i in range(len(yaws)) if sx[i] <= sy[i] + tol]
    idx = [i for i in idx if mx[i] <= my[i] + tol] or idx
    idx = _argmin_tol(mx, idx, tol)
    idx = _argmin_tol(my, idx, tol)
    return sorted(float(yaws[i]) for i in idx)


def canonical_transforms(mesh, transform: np.ndarray) -> list[np.ndarray]:
    """Every canonical version of a resting pose, one per tied yaw of :func:`canonical_yaws`.

    Args:
        mesh: watertight ``trimesh.Trimesh``, metres, in its own frame.
        transform: (4, 4) resting transform (object on ``z = 0``).

    Returns:
        List of (4, 4) float64 ``translate(-FLB) @ rot_z(yaw) @ transform``, ascending yaw.
    """
    tf = np.asarray(transform, dtype=np.float64)
    hull_v = np.asarray(mesh.convex_hull.vertices)
    verts = _apply(tf, hull_v)
    com = _apply(tf, np.asarray(mesh.center_mass)[None])[0]
    out = []
    for yaw in canonical_yaws(verts[:, :2], com[:2]):
        rz = np.eye(4)
        rz[:2, :2] = _rot_z(yaw)
        c = rz @ tf
        c[:3, 3] -= _apply(c, hull_v).min(axis=0)
        out.append(c)
    return out


def canonicalize(mesh, transform: np.ndarray) -> np.ndarray:
    """Canonical version of a resting pose (Algorithm 2): min-AABB yaw, FLB corner at the origin.

    Args:
        mesh: watertight ``trimesh.Trimesh``, metres, in its own frame.
        transform: (4, 4) resting transform (object on ``z = 0``), e.g. from
            :func:`packbench.poses.stable.compute_stable_poses`.

    Returns:
        (4, 4) float64: ``translate(-FLB) @ rot_z(yaw) @ transform`` for the smallest tied yaw of
        :func:`canonical_yaws`; the posed AABB spans ``[0, s_x] x [0, s_y] x [0, s_z]`` with
        ``s_x <= s_y``.
    """
    return canonical_transforms(mesh, transform)[0]


def voxelize_solid(vertices: np.ndarray, faces: np.ndarray, shape: tuple[int, int, int], pitch: float) -> np.ndarray:
    """Solid occupancy of a closed mesh on the grid of voxel centres ``(i + 0.5) * pitch``.

    Vertical rays through the voxel-centre columns are intersected with every triangle; along
    each column the crossings pair up (even-odd rule) into inside intervals. A ray through a
    shared edge or vertex is counted exactly once by the rasteriser's top-left rule (an edge
    belongs to a triangle only from one side), so the result is deterministic and exact up to
    round-off for any watertight mesh, whatever its concavities.

    Args:
        vertices: (n, 3) float64, metres, in the grid frame (grid origin at ``(0, 0, 0)``).
        faces: (m, 3) int triangle indices.
        shape: grid size ``(nx, ny, nz)``.
        pitch: voxel edge, metres.

    Returns:
        (nx, ny, nz) bool occupancy.
    """
    nx, ny, nz = shape
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = area2 != 0  # vertical triangles are never crossed by a vertical ray's interior
    a, b, c, area2 = a[keep], b[keep], c[keep], area2[keep]
    flip = area2 < 0  # orient every projected triangle counter-clockwise
    b, c = np.where(flip[:, None], c, b), np.where(flip[:, None], b, c)
    area2 = np.abs(area2)
    lo = np.minimum(np.minimum(a, b), c)[:, :2] / pitch - 0.5
    hi = np.maximum(np.maximum(a, b), c)[:, :2] / pitch - 0.5
    i0 = np.clip(np.ceil(lo), 0, None).astype(np.int64)
    i1 = np.minimum(np.floor(hi).astype(np.int64), [nx - 1, ny - 1])
    span = np.clip(i1 - i0 + 1, 0, None)
    counts = span[:, 0] * span[:, 1]
    t = np.repeat(np.arange(len(a)), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    ii = i0[t, 0] + local // np.maximum(span[t, 1], 1)
    jj = i0[t, 1] + local % np.maximum(span[t, 1], 1)
    q = np.stack([(ii + 0.5) * pitch, (jj + 0.5) * pitch], axis=1)
    inside = np.ones(len(t), dtype=bool)
    weights = []
    for p0, p1 in ((b, c), (c, a), (a, b)):  # the weight of a vertex is the edge opposite it
        w, owns_edge = _edge_function(p0[t, :2], p1[t, :2], q)
        inside &= (w > 0) | ((w == 0) & owns_edge)
        weights.append(w)
    z = (weights[0] * a[t, 2] + weights[1] * b[t, 2] + weights[2] * c[t, 2]) / area2[t]
    col, z = (ii * ny + jj)[inside], z[inside]
    return _fill_columns(col, z, nx * ny, nz, pitch).reshape(nx, ny, nz)


def _edge_function(e0: np.ndarray, e1: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge function ``cross(e1 - e0, q - e0)`` (n,) and the top-left ownership of the edge.

    Both are evaluated from the lexicographically smaller end point and negated for the other
    direction, so the two triangles sharing an edge get exactly opposite values (consistent
    signs, whatever the round-off) and exactly one of them owns the edge.
    """
    swap = (e0[:, 0] > e1[:, 0]) | ((e0[:, 0] == e1[:, 0]) & (e0[:, 1] > e1[:, 1]))
    base = np.where(swap[:, None], e1, e0)
    d = np.where(swap[:, None], e0, e1) - base
    w = d[:, 0] * (q[:, 1] - base[:, 1]) - d[:, 1] * (q[:, 0] - base[:, 0])
    owns = (d[:, 1] > 0) | ((d[:, 1] == 0) & (d[:, 0] > 0))
    return np.where(swap, -w, w), owns ^ swap


def _fill_columns(col: np.ndarray, z: np.ndarray, n_cols: int, nz: int, pitch: float) -> np.ndarray:
    """Even-odd fill of sorted crossings per column into (n_cols, nz) bool voxels."""
    order = np.lexsort((z, col))
    col, z = col[order], z[order]
    first = np.searchsorted(col, col, side="left")
    count = np.bincount(col, minlength=n_cols)[col]
    rank = np.arange(len(col)) - first
    # a column with an odd number of crossings (open mesh, round-off) drops its last one
    enter = (rank % 2 == 0) & (rank < count - (count % 2))
    e = np.nonzero(enter)[0]
    k0 = np.clip(np.ceil(z[e] / pitch - 0.5), 0, nz).astype(np.int64)
    k1 = np.clip(np.ceil(z[e + 1] / pitch - 0.5), 0, nz).astype(np.int64)
    diff = np.zeros((n_cols, nz + 1), dtype=np.int32)
    np.add.at(diff, (col[e], k0), 1)
    np.add.at(diff, (col[e], k1), -1)
    return np.cumsum(diff, axis=1)[:, :nz] > 0


class _SharedGrid:
    """Every pose's canonical frames, voxelised lazily in one grid sized by the largest AABB."""

    def __init__(self, mesh, frames: list[list[np.ndarray]], pitch: float):
        hull_v = np.asarray(mesh.convex_hull.vertices)
        size = np.max([_apply(tf, hull_v).max(axis=0) for fr in frames for tf in fr], axis=0)
        self.shape = tuple(int(max(1, math.ceil(s / pitch - 1e-9))) for s in size)
        self.verts, self.faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        self.frames, self.pitch = frames, pitch
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    def __call__(self, i: int, v: int = 0) -> np.ndarray:
        """(nx, ny, nz) bool occupancy of pose ``i`` in its tied frame ``v``."""
        if (i, v) not in self._cache:  # extra tied frames are needed only while nothing matched
            grid = voxelize_solid(_apply(self.frames[i][v], self.verts), self.faces, self.shape, self.pitch)
            if v == 0 and not grid.any():
                raise ValueError(
                    f"pose {i}: the posed mesh occupies no voxel at pitch {self.pitch} m; lower voxel_pitch_m"
                )
            self._cache[(i, v)] = grid
        return self._cache[(i, v)]


def dedup_poses(mesh, poses: list[StablePose], cfg: DedupConfig = DedupConfig()) -> list[StablePose]:
    """Algorithm 2: keep one representative per group of yaw-equivalent poses.

    Poses are visited in order of decreasing probability (ties by index). A pose is dropped when
    ``|occ XOR occ_kept| / |occ| <= cfg.c`` for a kept pose, where ``occ`` ranges over the pose's
    equally canonical frames (:func:`canonical_transforms`, at most ``cfg.max_yaw_ties``) and
    ``occ_kept`` is the kept pose's first frame; it joins the first kept pose it matches (the
    most probable one), which receives its probability.

    Args:
        mesh: watertight ``trimesh.Trimesh``, metres, in its own frame.
        poses: resting poses of ``mesh`` (raw or verified).
        cfg: ``c``, ``voxel_pitch_m``, ``max_yaw_ties``.

    Returns:
        The kept poses with canonical transforms (:func:`canonicalize`), summed probabilities
        (not renormalised), the representative's evidence, and ``merged`` = sorted indices into
        ``poses`` of the poses each one stands for; sorted by probability descending.

    Raises:
        ValueError: a pose occupies no voxel (the object is too small for ``voxel_pitch_m``).
    """
    if not poses:
        return []
    frames = [canonical_transforms(mesh, p.transform)[: max(1, cfg.max_yaw_ties)] for p in poses]
    occ = _SharedGrid(mesh, frames, float(cfg.voxel_pitch_m))
    members: dict[int, list[int]] = {}  # kept pose -> raw poses it stands for, in kept order
    for i in sorted(range(len(poses)), key=lambda k: (-poses[k].probability, k)):
        own = np.count_nonzero(occ(i))
        match = next((k for k in members for v in range(len(frames[i]))
                      if np.count_nonzero(occ(i, v) ^ occ(k)) <= cfg.c * own), None)
        members.setdefault(i if match is None else match, []).append(i)
    prob = {k: sum(poses[i].probability for i in m) for k, m in members.items()}
    kept = sorted(members, key=lambda k: (-prob[k], k))
    return [StablePose(frames[k][0], prob[k], poses[k].evidence, tuple(sorted(members[k])), poses[k].knife_edge)
            for k in kept]
