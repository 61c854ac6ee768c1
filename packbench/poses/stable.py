"""Planar-stable resting poses with quasi-static probabilities (SPEC §6.2).

Model (Goldberg et al. 1999, "Part pose statistics: estimators and experiments"): a rigid,
uniform-density object dropped from a uniformly random orientation first touches the plane with
the convex-hull face hit by the ray from the centre of mass (COM) pointing straight down. The
probability of landing on a hull face is therefore its solid angle seen from the COM over 4π.
A face is *stable* when the COM projects strictly inside it; otherwise the object rolls, quasi
statically, over the face edge nearest to the projected COM onto the neighbouring face, and the
face's probability mass flows along this *toppling graph* until it reaches a stable face.

What we do differently from :func:`trimesh.poses.compute_stable_poses`:

* **Coplanar hull triangles are merged into one face** (region growing from the largest triangle:
  normals within ``coplanar_tol_rad`` of the seed's and vertices within ``coplanar_dist_m`` of its
  plane). A 32-sided prism ("cylinder") thus has 2 + 32 hull faces, not 2·30 + 64 triangles.
  The issue's phrase "a 32-sided cylinder has 3 resting faces, not 34" does not match Goldberg's
  definition: each of the 32 lateral quads is a distinct hull face on which the COM projects
  inside, so all 32 are (raw) stable poses. Our reading: raw stable faces = 2 caps + n sides,
  which :func:`packbench.poses.dedup.dedup_poses` collapses to 2 (standing, lying).
* **Knife edges are not stable**: a face whose projected COM lies within
  ``max(knife_edge_m, knife_edge_rel * largest extent)`` of the support-polygon boundary (or
  outside it) topples. This removes exact balance points (a Z-tetromino on its end, a torus on
  its equator ring) robustly against round-off; marginal but real poses are left to the
  simulator check (:mod:`packbench.poses.verify`).
* **No randomness at all**: the COM is the exact one of the watertight mesh.
* Toppling cycles (possible only among knife-edge faces, whose rolling need not lower the COM)
  cannot be resolved quasi-statically; their mass, like all mass, is distributed over the stable
  faces by renormalising, so returned probabilities always sum to 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from packbench.config import StableConfig
from packbench.types import StablePose

__all__ = [
    "RestingFace",
    "compute_stable_poses",
    "resting_faces",
    "support_polygon_margin",
    "convex_hull_2d",
    "resting_transform",
    "pose_height",
]


@dataclass(frozen=True, eq=False)
class RestingFace:
    """One (merged) face of the convex hull, seen as a candidate resting face.

    Attributes:
        normal: (3,) outward unit normal in the mesh frame.
        polygon: (k, 2) support polygon, CCW, in the face-plane basis ``(u, v)``, metres.
        com_2d: (2,) the projected centre of mass in the same basis, metres.
        margin_m: signed distance of ``com_2d`` to the polygon boundary (positive inside).
        own_probability: solid angle of the face seen from the COM / 4π.
        stable: True when ``margin_m`` exceeds the knife-edge tolerance.
        topples_to: index of the face this one rolls onto (-1 when stable).
    """

    normal: np.ndarray
    polygon: np.ndarray
    com_2d: np.ndarray
    margin_m: float
    own_probability: float
    stable: bool
    topples_to: int


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Convex hull of 2D points by Andrew's monotone chain (deterministic, no qhull).

    Args:
        points: (n, 2) float64.

    Returns:
        (k, 2) hull vertices in counter-clockwise order, collinear points removed.
    """
    pts = np.unique(np.asarray(points, dtype=np.float64).reshape(-1, 2), axis=0)  # sorted by x, y
    if len(pts) < 3:
        return pts
    scale = float(np.ptp(pts, axis=0).max()) or 1.0
    eps = 1e-12 * scale * scale  # cross products below this are treated as collinear

    def half(seq: np.ndarray) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for p in seq:
            while len(out) >= 2:
                a, b = out[-2], out[-1]
                if (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) > eps:
                    break
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def support_polygon_margin(polygon: np.ndarray, point: np.ndarray) -> float:
    """Signed distance from a point to the boundary of a convex polygon.

    Args:
        polygon: (k, 2) convex polygon, counter-clockwise, metres (k >= 3).
        point: (2,) query point, metres.

    Returns:
        Positive inside (distance to the nearest edge line), negative outside (minus the distance
        to the polygon), metres.
    """
    poly = np.asarray(polygon, dtype=np.float64)
    p = np.asarray(point, dtype=np.float64)
    a, b = poly, np.roll(poly, -1, axis=0)
    d = b - a
    length = np.linalg.norm(d, axis=1)
    # inward distance to each edge line (CCW polygon: interior is on the left)
    inward = (d[:, 0] * (p[1] - a[:, 1]) - d[:, 1] * (p[0] - a[:, 0])) / length
    if np.all(inward >= 0):
        return float(inward.min())
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / length**2, 0.0, 1.0)
    return -float(np.linalg.norm(a + t[:, None] * d - p, axis=1).min())


def _check_mesh(mesh) -> np.ndarray:
    """Validate the input and return its centre of mass (3,)."""
    name = mesh.metadata.get("name", "mesh") if hasattr(mesh, "metadata") else "mesh"
    if len(mesh.faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{name}: empty mesh or non-finite vertices; cannot compute stable poses")
    if not mesh.is_watertight:
        raise ValueError(f"{name}: mesh is not watertight; its centre of mass is undefined")
    if abs(float(mesh.volume)) <= 1e-15:
        raise ValueError(f"{name}: mesh has zero volume; cannot compute stable poses")
    return np.asarray(mesh.center_mass, dtype=np.float64)


def _merge_coplanar(hull, cfg: StableConfig) -> np.ndarray:
    """Label each hull triangle with its merged face id, (n_tri,) int64.

    Region growing over triangle adjacency, seeded from the largest unassigned triangle (ties by
    index), comparing every candidate with the *seed's* plane so that a finely tessellated curved
    surface cannot chain into one big non-planar face.
    """
    normals = np.asarray(hull.face_normals)
    tris = np.asarray(hull.triangles)
    n = len(normals)
    neighbours: list[list[int]] = [[] for _ in range(n)]
    for a, b in np.asarray(hull.face_adjacency):
        neighbours[a].append(int(b))
        neighbours[b].append(int(a))
    cos_tol = np.cos(cfg.coplanar_tol_rad)
    label = np.full(n, -1, dtype=np.int64)
    order = np.lexsort((np.arange(n), -np.asarray(hull.area_faces)))
    n_faces = 0
    for seed in order:
        if label[seed] >= 0:
            continue
        ns, off = normals[seed], float(normals[seed] @ tris[seed, 0])
        label[seed] = n_faces
        stack = [int(seed)]
        while stack:
            for t in neighbours[stack.pop()]:
                if label[t] >= 0 or normals[t] @ ns < cos_tol:
                    continue
                if np.abs(tris[t] @ ns - off).max() > cfg.coplanar_dist_m:
                    continue
                label[t] = n_faces
                stack.append(t)
        n_faces += 1
    return label


def _solid_angles(tris: np.ndarray, com: np.ndarray) -> np.ndarray:
    """Solid angle (steradians) of each triangle (m, 3, 3) seen from ``com`` (Van Oosterom-Strackee)."""
    a, b, c = (tris[:, i] - com for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    num = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb
           + np.einsum("ij,ij->i", b, c) * la)
    return 2.0 * np.arctan2(num, den)


def _plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic orthonormal (u, v) with u x v = n (so polygons are CCW seen from outside)."""
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = np.cross(helper, n)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _topple_target(f: int, com2: np.ndarray, basis, edges: list[tuple[int, np.ndarray]]) -> int:
    """Face that face ``f`` rolls onto: across the boundary edge nearest to the projected COM.

    Args:
        edges: ``(neighbour face, (2, 3) edge endpoints)`` for every hull-triangle edge on the
            boundary of face ``f``.

    Ties (the COM projecting outside near a polygon vertex) go to the edge whose line the COM is
    farther outside of — the edge the object starts rotating about — then to the lower face id.
    """
    u, v = basis
    best, best_key = -1, None
    for nb, ends in edges:
        p0, p1 = np.array([ends[0] @ u, ends[0] @ v]), np.array([ends[1] @ u, ends[1] @ v])
        d = p1 - p0
        t = np.clip((com2 - p0) @ d / (d @ d), 0.0, 1.0)
        dist = float(np.linalg.norm(p0 + t * d - com2))
        side = float(d[0] * (com2[1] - p0[1]) - d[1] * (com2[0] - p0[0])) / float(np.linalg.norm(d))
        key = (round(dist, 12), round(side, 12), nb)  # side < 0: outside this edge's line
        if best_key is None or key < best_key:
            best, best_key = nb, key
    if best < 0:
        raise ValueError(f"hull face {f} has no neighbour; the convex hull is degenerate")
    return best


def resting_faces(mesh, cfg: StableConfig = StableConfig()) -> tuple[list[RestingFace], np.ndarray]:
    """Analyse every merged convex-hull face as a resting face.

    Args:
        mesh: watertight ``trimesh.Trimesh`` of uniform density, metres.
        cfg: tolerances.

    Returns:
        ``(faces, com)``: one :class:`RestingFace` per merged hull face (in a deterministic order)
        and the centre of mass (3,) in the mesh frame.

    Raises:
        ValueError: the mesh is empty, non-finite, not watertight or of zero volume.
    """
    com = _check_mesh(mesh)
    hull = mesh.convex_hull
    label = _merge_coplanar(hull, cfg)
    n_faces = int(label.max()) + 1
    tris = np.asarray(hull.triangles)
    areas = np.asarray(hull.area_faces)
    omega = _solid_angles(tris, com)
    own = np.bincount(label, weights=omega, minlength=n_faces)
    own = own / own.sum()  # the hull encloses the COM: the total is 4π up to round-off
    normals = np.zeros((n_faces, 3))
    np.add.at(normals, label, np.asarray(hull.face_normals) * areas[:, None])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    boundary: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(n_faces)]
    verts = np.asarray(hull.vertices)
    for (ta, tb), e in zip(np.asarray(hull.face_adjacency), np.asarray(hull.face_adjacency_edges)):
        fa, fb = int(label[ta]), int(label[tb])
        if fa != fb:
            boundary[fa].append((fb, verts[e]))
            boundary[fb].append((fa, verts[e]))

    tol = max(cfg.knife_edge_m, cfg.knife_edge_rel * float(np.max(mesh.extents)))
    faces: list[RestingFace] = []
    for f in range(n_faces):
        u, v = _plane_basis(normals[f])
        pts = tris[label == f].reshape(-1, 3)
        poly = convex_hull_2d(np.stack([pts @ u, pts @ v], axis=1))
        com2 = np.array([com @ u, com @ v])
        margin = support_polygon_margin(poly, com2) if len(poly) >= 3 else -np.inf
        stable = margin > tol
        target = -1 if stable else _topple_target(f, com2, (u, v), boundary[f])
        faces.append(RestingFace(normals[f], poly, com2, float(margin), float(own[f]), bool(stable), target))
    return faces, com


def _sink_probabilities(faces: list[RestingFace]) -> np.ndarray:
    """Push each face's own probability along the toppling graph to its stable sink.

    Mass that ends in a cycle (knife-edge faces rolling onto each other) is discarded here and
    implicitly redistributed by the caller's renormalisation.
    """
    n = len(faces)
    sink = np.full(n, -2, dtype=np.int64)  # -2 unknown, -1 cycle
    for start in range(n):
        path, f = [], start
        while sink[f] == -2 and f not in path:
            if faces[f].stable:
                sink[f] = f
                break
            path.append(f)
            f = faces[f].topples_to
        end = sink[f] if sink[f] != -2 else -1
        for p in path:
            sink[p] = end
    prob = np.zeros(n)
    for f in range(n):
        if sink[f] >= 0:
            prob[sink[f]] += faces[f].own_probability
    return prob


def resting_transform(normal: np.ndarray, vertices: np.ndarray, com: np.ndarray) -> np.ndarray:
    """4x4 transform putting a face with outward ``normal`` down on ``z = 0``.

    The rotation is the smallest one taking ``normal`` to ``-z``; the translation puts the lowest
    vertex on ``z = 0`` (object above) and the centre of mass over the origin.

    Args:
        normal: (3,) outward unit face normal, mesh frame.
        vertices: (n, 3) vertices (hull vertices suffice), metres.
        com: (3,) centre of mass, metres.

    Returns:
        (4, 4) float64 homogeneous transform, mesh frame -> resting frame.
    """
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    target = np.array([0.0, 0.0, -1.0])
    c = float(n @ target)
    if c < -1.0 + 1e-12:  # normal is +z: turn over about x
        rot = np.diag([1.0, -1.0, -1.0])
    else:
        w = np.cross(n, target)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        rot = np.eye(3) + k + k @ k / (1.0 + c)
    tf = np.eye(4)
    tf[:3, :3] = rot
    moved_com = rot @ com
    tf[:3, 3] = [-moved_com[0], -moved_com[1], -float((np.asarray(vertices) @ rot.T)[:, 2].min())]
    return tf


def compute_stable_poses(mesh, cfg: StableConfig = StableConfig()) -> list[StablePose]:
    """Planar-stable poses of a watertight, uniform-density mesh (see the module docstring).

    Args:
        mesh: watertight ``trimesh.Trimesh``, metres (any frame).
        cfg: merge and knife-edge tolerances, probability floor.

    Returns:
        One :class:`StablePose` per stable merged hull face, sorted by probability descending
        (ties by face normal, so the order is deterministic); ``transform`` (4, 4) takes the mesh
        to the resting frame (face on ``z = 0``, object in ``z >= 0``, COM over the origin);
        probabilities sum to 1. Empty when no face is stable beyond the knife-edge tolerance.

    Raises:
        ValueError: the mesh is empty, non-finite, not watertight or of zero volume.
    """
    faces, com = resting_faces(mesh, cfg)
    prob = _sink_probabilities(faces)
    stable = [f for f in range(len(faces)) if faces[f].stable]
    total = prob[stable].sum() if stable else 0.0
    if total <= 0:
        return []
    prob = prob / total
    keep = [f for f in stable if prob[f] >= cfg.min_probability] or stable
    prob = prob / prob[keep].sum()
    keep.sort(key=lambda f: (-round(float(prob[f]), 12), tuple(np.round(faces[f].normal, 9))))
    hull_v = np.asarray(mesh.convex_hull.vertices)
    return [StablePose(resting_transform(faces[f].normal, hull_v, com), float(prob[f])) for f in keep]


def pose_height(mesh, transform: np.ndarray) -> float:
    """Height (metres) of the mesh in a pose: z extent of its vertices after ``transform`` (4, 4)."""
    tf = np.asarray(transform, dtype=np.float64)
    z = np.asarray(mesh.vertices) @ tf[2, :3] + tf[2, 3]
    return float(z.max() - z.min())
