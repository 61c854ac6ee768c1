"""Removal of rotation-symmetric duplicate poses (SPEC §6.5, Algorithm 2).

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

from packbench.config import DedupConfig
from packbench.poses.stable import convex_hull_2d
from packbench.types import StablePose

__all__ = ["canonicalize", "canonical_yaw", "voxelize_solid", "dedup_poses"]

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


def canonical_yaw(xy: np.ndarray, com_xy: np.ndarray) -> float:
    """Yaw (radians) of Algorithm 2's canonical frame for a posed object.

    The minimum-area enclosing rectangle of a convex polygon has a side collinear with one of
    its edges, so every hull-edge direction is tested exactly (no angle grid). Among the four
    yaws ``a + k·π/2`` of each minimal rectangle we keep those with ``s_x <= s_y``, prefer
    ``m_x <= m_y`` (``m`` = COM measured from the AABB's FLB corner), then the smallest ``m_x``,
    then ``m_y``, then the smallest yaw. All but the last criterion are intrinsic to the shape, so
    two poses related by a yaw get the same frame; a remaining tie is an exact symmetry of the
    footprint, for which every choice gives the same occupancy.

    Args:
        xy: (n, 2) horizontal coordinates of the posed vertices, metres.
        com_xy: (2,) horizontal centre of mass, metres.

    Returns:
        The yaw in ``[0, 2π)``.
    """
    hull = convex_hull_2d(xy)
    if len(hull) < 3:
        raise ValueError("canonical_yaw: the footprint is degenerate (fewer than 3 hull vertices)")
    scale = float(np.ptp(hull, axis=0).max())
    tol = _REL_TOL * scale
    d = np.roll(hull, -1, axis=0) - hull
    psi = np.mod(-np.arctan2(d[:, 1], d[:, 0]), math.pi / 2)
    psi[psi > math.pi / 2 - 1e-9] = 0.0  # pi/2 - eps is the same rectangle as 0
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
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
    return float(min(yaws[i] for i in idx))


def canonicalize(mesh, transform: np.ndarray) -> np.ndarray:
    """Canonical version of a resting pose (Algorithm 2): min-AABB yaw, FLB corner at the origin.

    Args:
        mesh: watertight ``trimesh.Trimesh``, metres, in its own frame.
        transform: (4, 4) resting transform (object on ``z = 0``), e.g. from
            :func:`packbench.poses.stable.compute_stable_poses`.

    Returns:
        (4, 4) float64: ``translate(-FLB) @ rot_z(yaw) @ transform``; the posed AABB spans
        ``[0, s_x] x [0, s_y] x [0, s_z]`` with ``s_x <= s_y``.
    """
    tf = np.asarray(transform, dtype=np.float64)
    verts = _apply(tf, mesh.convex_hull.vertices)
    com = _apply(tf, np.asarray(mesh.center_mass)[None])[0]
    yaw = canonical_yaw(verts[:, :2], com[:2])
    rz = np.eye(4)
    rz[:2, :2] = _rot_z(yaw)
    out = rz @ tf
    out[:3, 3] -= _apply(out, mesh.convex_hull.vertices).min(axis=0)
    return out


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
        e0, e1 = p0[t, :2], p1[t, :2]
        d = e1 - e0
        w = d[:, 0] * (q[:, 1] - e0[:, 1]) - d[:, 1] * (q[:, 0] - e0[:, 0])
        owns_edge = (d[:, 1] > 0) | ((d[:, 1] == 0) & (d[:, 0] > 0))  # antisymmetric: top-left rule
        inside &= (w > 0) | ((w == 0) & owns_edge)
        weights.append(w)
    z = (weights[0] * a[t, 2] + weights[1] * b[t, 2] + weights[2] * c[t, 2]) / area2[t]
    col, z = (ii * ny + jj)[inside], z[inside]
    return _fill_columns(col, z, nx * ny, nz, pitch).reshape(nx, ny, nz)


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


def dedup_poses(mesh, poses: list[StablePose], cfg: DedupConfig = DedupConfig()) -> list[StablePose]:
    """Algorithm 2: keep one representative per group of yaw-equivalent poses.

    Poses are visited in order of decreasing probability (ties by index). A pose is dropped when
    ``|occ XOR occ_kept| / |occ| <= cfg.c`` for some kept pose; it then joins the kept pose with
    the smallest such ratio (ties: the earlier kept pose), which receives its probability.

    Args:
        mesh: watertight ``trimesh.Trimesh``, metres, in its own frame.
        poses: resting poses of ``mesh`` (raw or verified).
        cfg: ``c`` and ``voxel_pitch_m``.

    Returns:
        The kept poses with canonical transforms (:func:`canonicalize`), summed probabilities
        (not renormalised), the representative's evidence, and ``merged`` = sorted indices into
        ``poses`` of the poses each one stands for; sorted by probability descending.

    Raises:
        ValueError: a pose occupies no voxel (the object is too small for ``voxel_pitch_m``).
    """
    if not poses:
        return []
    pitch = float(cfg.voxel_pitch_m)
    canon = [canonicalize(mesh, p.transform) for p in poses]
    hull_v = np.asarray(mesh.convex_hull.vertices)
    size = np.max([_apply(tf, hull_v).max(axis=0) for tf in canon], axis=0)
    shape = tuple(int(max(1, math.ceil(s / pitch - 1e-9))) for s in size)
    faces = np.asarray(mesh.faces)
    occ = [voxelize_solid(_apply(tf, mesh.vertices), faces, shape, pitch) for tf in canon]
    own = [int(o.sum()) for o in occ]
    for i, n in enumerate(own):
        if n == 0:
            raise ValueError(f"pose {i}: the posed mesh occupies no voxel at pitch {pitch} m; lower voxel_pitch_m")
    kept: list[int] = []
    members: dict[int, list[int]] = {}
    prob: dict[int, float] = {}
    for i in sorted(range(len(poses)), key=lambda k: (-poses[k].probability, k)):
        ratios = [np.count_nonzero(occ[i] ^ occ[k]) / own[i] for k in kept]
        j = int(np.argmin(ratios)) if ratios else -1
        if j >= 0 and ratios[j] <= cfg.c:
            members[kept[j]].append(i)
            prob[kept[j]] += poses[i].probability
        else:
            kept.append(i)
            members[i], prob[i] = [i], poses[i].probability
    kept.sort(key=lambda k: (-prob[k], k))
    return [StablePose(canon[k], prob[k], poses[k].evidence, tuple(sorted(members[k]))) for k in kept]
