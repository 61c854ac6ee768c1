"""Convex-hull helpers for the collision parts: volumes, hulls, vertex caps, hull merging.

All coordinates are metres; a part is ``(vertices (n, 3) float64, faces (m, 3) int64)``.
"""

from __future__ import annotations

import numpy as np

Part = tuple[np.ndarray, np.ndarray]

def concat_parts(parts) -> Part:
    """One triangle soup ``(vertices, faces)`` of several parts, faces re-indexed into it.

    Vertices keep their dtype; faces are int64.
    """
    offsets = np.cumsum([0] + [len(v) for v, _ in parts])[:-1]
    return (np.concatenate([np.asarray(v) for v, _ in parts]),
            np.concatenate([np.asarray(f, dtype=np.int64) + o for (_, f), o in zip(parts, offsets)]))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume (m^3) enclosed by a closed triangle mesh; negative when faces point inward."""
    tri = vertices[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def convex_hull_of(points: np.ndarray):
    """The SciPy ``ConvexHull`` of ``points``, or None when they span no volume (flat, too few)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(points) if len(points) >= 4 else None
    except (QhullError, ValueError):
        return None
    return hull if hull is not None and hull.volume > 0 else None


def hull_mesh(points: np.ndarray) -> Part:
    """Closed, outward-oriented hull mesh of ``points`` (which must span a volume)."""
    hull = convex_hull_of(points)
    keep = np.sort(hull.vertices)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    faces = remap[hull.simplices]
    tri = points[keep][faces]
    # qhull's simplex winding is arbitrary; orient each triangle along its facet's outward normal.
    flip = np.einsum("ij,ij->i", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), hull.equations[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    return points[keep].copy(), faces


def cap_vertices(points: np.ndarray, k: int) -> np.ndarray:
    """At most ``k`` points whose hull stands in for the hull of ``points`` (metres).

    Greedy farthest-from-hull insertion (quickhull's order): from an extreme tetrahedron, keep
    adding the point farthest outside the current hull. That inner hull loses volume on round
    parts (a 64-vertex sphere keeps 91%), so it is then scaled about its vertex centroid to the
    full hull's volume: measured, this covers 98.5% of a sphere's hull and protrudes by at most
    1.7% of its diameter (32 vertices: 96%, 3.6%); a cylinder or box is barely changed.
    """
    hull = convex_hull_of(points)
    verts = points[hull.vertices]
    if len(verts) <= k:
        return verts
    c = verts.mean(axis=0)
    i0 = int(np.argmax(np.linalg.norm(verts - c, axis=1)))  # extreme tetrahedron: far point, ...
    i1 = int(np.argmax(np.linalg.norm(verts - verts[i0], axis=1)))  # ... farthest from it, ...
    line = verts[i1] - verts[i0]
    i2 = int(np.argmax(np.linalg.norm(np.cross(verts - verts[i0], line), axis=1)))  # ... from the line,
    i3 = int(np.argmax(np.abs((verts - verts[i0]) @ np.cross(line, verts[i2] - verts[i0]))))  # ... the plane
    chosen = list(dict.fromkeys([i0, i1, i2, i3]))
    while len(chosen) < k:
        sub = convex_hull_of(verts[chosen])
        if sub is None:  # degenerate seed; fall back to adding the farthest remaining point
            rest = np.setdiff1d(np.arange(len(verts)), chosen)
            chosen.append(int(rest[np.argmax(np.linalg.norm(verts[rest] - c, axis=1))]))
            continue
        dist = (verts @ sub.equations[:, :3].T + sub.equations[:, 3]).max(axis=1)
        j = int(np.argmax(dist))
        if dist[j] <= 1e-12:
            break
        chosen.append(j)
    sub = verts[chosen]
    centre = sub.mean(axis=0)
    return centre + (sub - centre) * (hull.volume / convex_hull_of(sub).volume) ** (1.0 / 3.0)


def merge_convex_parts(parts: list[Part], rtol: float = 1e-9) -> list[Part]:
    """Fuse convex parts whose union is itself convex, leaving the solid unchanged.

    Two parts are fused when a face plane of one has every vertex of the other on its outer
    side (their interiors are disjoint) and the convex hull of both has the volume of the two
    together (relative error ``rtol``): the hull then *is* their union. Repeated until no pair
    fuses. BlockOut's polycubes are unions of unit cubes: an I3 becomes one box, an L4 two.
    Unlike :func:`merge_to_cap`, nothing is added to the solid.

    Args:
        parts: ``[(vertices (n, 3) metres, faces (m, 3)), ...]``.
        rtol: relative volume tolerance of the convexity test.

    Returns:
        Parts in the same frame: the fused ones as outward-oriented hull meshes, the others as
        given (in their original order, fused ones last).
    """
    items = [(np.asarray(v, dtype=np.float64), np.asarray(f), None) for v, f in parts]
    items = [(v, f, convex_hull_of(v)) for v, f, _ in items]

    def separated(a, b, eps: float) -> bool:  # some face plane of a has all of b outside
        return bool(np.any(np.all(a.equations[:, :3] @ b.points.T + a.equations[:, 3:] >= -eps, axis=1)))

    def fusable(i: int, j: int) -> bool:
        (vi, _, hi), (vj, _, hj) = items[i], items[j]
        if hi is None or hj is None:
            return False
        eps = 1e-9 * float(np.ptp(np.vstack([vi, vj]), axis=0).max())
        lo, up = np.maximum(vi.min(0), vj.min(0)), np.minimum(vi.max(0), vj.max(0))
        if np.any(lo > up + eps) or not (separated(hi, hj, eps) or separated(hj, hi, eps)):
            return False
        both = convex_hull_of(np.vstack([vi, vj]))
        return both is not None and abs(both.volume - hi.volume - hj.volume) <= rtol * both.volume

    pair = next(((i, j) for i in range(len(items)) for j in range(i + 1, len(items)) if fusable(i, j)), None)
    while pair is not None:
        i, j = pair
        v, f = hull_mesh(np.vstack([items[i][0], items[j][0]]))
        items = [it for k, it in enumerate(items) if k not in (i, j)] + [(v, f, convex_hull_of(v))]
        pair = next(((i, j) for i in range(len(items)) for j in range(i + 1, len(items)) if fusable(i, j)), None)
    return [(v, f) for v, f, _ in items]


def merge_to_cap(clouds: list[np.ndarray], max_hulls: int) -> list[np.ndarray]:
    """Greedily merge hulls (vertex clouds, metres) until at most ``max_hulls`` remain.

    Each step merges the pair whose joint hull adds the least volume over the two parts (the
    V-HACD merge cost). Only pairs whose boxes lie within 10% of the object's size of each other
    are priced (127 random_urdfs parts: 2 s -> 0.6 s); isolated parts fall back to all pairs.
    """
    clouds: list = list(clouds)
    vols, n = [convex_hull_of(c).volume for c in clouds], len(clouds)
    margin = 0.1 * float(np.ptp(np.vstack(clouds), axis=0).max())
    cost = np.full((n, n), np.inf)

    def refresh(i: int, first: int = 0) -> None:
        for m in range(first, n):
            if m == i or clouds[m] is None:
                continue
            a, b = min(i, m), max(i, m)
            gap = np.max(np.maximum(clouds[a].min(0) - clouds[b].max(0), clouds[b].min(0) - clouds[a].max(0)))
            h = convex_hull_of(np.vstack([clouds[a], clouds[b]])) if gap <= margin else None
            cost[a, b] = np.inf if h is None else h.volume - vols[a] - vols[b]

    for i in range(n):
        refresh(i, first=i + 1)
    for _ in range(n - max_hulls):
        if not np.isfinite(cost.min()):
            margin = np.inf
            for i in range(n):
                if clouds[i] is not None:
                    refresh(i, first=i + 1)
        i, j = np.unravel_index(int(np.argmin(cost)), cost.shape)
        merged = np.vstack([clouds[i], clouds[j]])
        h = convex_hull_of(merged)
        clouds[i], vols[i], clouds[j] = merged[h.vertices], h.volume, None
        cost[j, :] = cost[:, j] = np.inf
        refresh(i)
    return [c for c in clouds if c is not None]
