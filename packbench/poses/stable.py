"""Planar-stable resting poses with quasi-static probabilities (docs/method/data-preparation.md#stable-poses).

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
* **Knife edges are not stable**: a face whose projected COM lies outside its support polygon,
  or inside but within ``max(knife_edge_m, knife_edge_rel * largest extent)`` of an edge across
  which the object would roll onto a *lower* face, topples. This removes exact balance points
  (a Z-tetromino on its end) robustly against round-off, while the tiny facets at the bottom of a
  potential valley (the pole of a finely tessellated ellipsoid, narrower than any sensible
  tolerance, whose neighbours all roll back onto them) stay stable. Marginal but real poses are
  left to the simulator check (:mod:`packbench.poses.verify`). The relative default (0.5%) is
  kept small on purpose: the band only has to swallow round-off and near-balance, and a larger
  one would reject thin objects lying flat.
* **No randomness at all**: the COM is the exact one of the watertight mesh.
* Rolling strictly lowers the COM, so the toppling graph is acyclic; should round-off on merged,
  slightly non-planar faces create a cycle, its mass is distributed over the stable faces by
  renormalising, so returned probabilities always sum to 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from packbench import _libm as libm
from packbench.config import StableConfig
from packbench.types import StablePose

__all__ = [
    "HullFaces",
    "compute_stable_poses",
    "diameter",
    "resting_faces",
    "support_polygon_margin",
    "convex_hull_2d",
    "resting_transform",
    "pose_height",
]


@dataclass(frozen=True, eq=False)
class HullFaces:
    """The merged convex-hull faces of a mesh, each seen as a candidate resting face.

    Attributes:
        normals: (F, 3) outward unit normals, mesh frame.
        areas: (F,) face areas, m^2.
        heights: (F,) distance from the centre of mass to each face plane, metres (the COM
            height when resting on that face).
        margins: (F,) signed distance of the projected COM to the support polygon boundary,
            metres (positive inside).
        own_probability: (F,) solid angle of each face seen from the COM / 4π (sums to 1).
        stable: (F,) bool, see :func:`resting_faces`.
        topples_to: (F,) index of the face each unstable face rolls onto (-1 when stable).
        com: (3,) centre of mass, mesh frame, metres.
    """

    normals: np.ndarray
    areas: np.ndarray
    heights: np.ndarray
    margins: np.ndarray
    own_probability: np.ndarray
    stable: np.ndarray
    topples_to: np.ndarray
    com: np.ndarray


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


def _edge_geometry(points, normals, centroids, edge_face, p0, p1) -> tuple[np.ndarray, np.ndarray]:
    """Per boundary segment, two (E,) distances in metres.

    The inward distance of its face's point to the segment's line, and the distance to the
    segment itself.
    """
    pt, n, cen = points[edge_face], normals[edge_face], centroids[edge_face]
    d = p1 - p0
    dd = np.einsum("ij,ij->i", d, d)
    # A zero-length segment (coincident hull vertices) bounds nothing: it must not turn the
    # face's margin into NaN, so it gets an infinite distance and is ignored by the minimum.
    degenerate = dd <= 1e-24 * max(float(np.max(dd, initial=0.0)), 1e-300)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = np.cross(n, d)
        m *= np.sign(np.einsum("ij,ij->i", cen - p0, m))[:, None]  # orient towards the face interior
        m /= np.linalg.norm(m, axis=1, keepdims=True)
        inward = np.einsum("ij,ij->i", pt - p0, m)
        t = np.clip(np.einsum("ij,ij->i", pt - p0, d) / dd, 0.0, 1.0)
        seg = np.linalg.norm(p0 + t[:, None] * d - pt, axis=1)
    bad = degenerate | ~np.isfinite(inward) | ~np.isfinite(seg)
    inward[bad] = np.inf
    seg[bad] = np.inf
    return inward, seg


def _reduce_margin(n_faces: int, edge_face, inward, seg) -> np.ndarray:
    min_in = np.full(n_faces, np.inf)
    min_seg = np.full(n_faces, np.inf)
    np.minimum.at(min_in, edge_face, inward)
    np.minimum.at(min_seg, edge_face, seg)
    return np.where(min_in >= 0, min_in, -min_seg)


def support_polygon_margin(points, normals, centroids, edge_face, p0, p1) -> np.ndarray:
    """Signed distance of points to the boundaries of convex planar polygons (vectorised).

    Each polygon is given by its boundary segments (any subdivision of its edges will do).

    Args:
        points: (F, 3) one query point per polygon, in the polygon's plane, metres.
        normals: (F, 3) unit normals of the polygon planes.
        centroids: (F, 3) a point strictly inside each polygon (orients the segments).
        edge_face: (E,) int, the polygon each segment belongs to (every polygon needs >= 3).
        p0: (E, 3) segment start points, metres.
        p1: (E, 3) segment end points, metres.

    Returns:
        (F,) margins: positive inside (distance to the nearest edge line), negative outside
        (minus the distance to the polygon), metres.
    """
    inward, seg = _edge_geometry(points, normals, centroids, edge_face, p0, p1)
    return _reduce_margin(len(points), edge_face, inward, seg)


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
    cos_tol = math.cos(cfg.coplanar_tol_rad)
    adj = np.asarray(hull.face_adjacency).reshape(-1, 2)
    # only pairs that could ever merge are walked (most pairs on a curved hull cannot)
    adj = adj[np.einsum("ij,ij->i", normals[adj[:, 0]], normals[adj[:, 1]]) >= cos_tol]
    neighbours: list[list[int]] = [[] for _ in range(n)]
    for a, b in adj.tolist():
        neighbours[a].append(b)
        neighbours[b].append(a)
    label = np.full(n, -1, dtype=np.int64)
    n_faces = 0
    for seed in np.lexsort((np.arange(n), -np.asarray(hull.area_faces))).tolist():
        if label[seed] >= 0:
            continue
        label[seed] = n_faces
        if neighbours[seed]:
            ns, off = normals[seed], float(normals[seed] @ tris[seed, 0])
            stack = [seed]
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
    return 2.0 * libm.arctan2(num, den)


def diameter(points: np.ndarray) -> float:
    """Largest distance between two of the points, metres; O(n^2) in blocks.

    The object's largest extent in any direction: unlike an AABB extent, independent of the frame.
    """
    pts = np.asarray(points, dtype=np.float64)
    best = 0.0
    for i in range(0, len(pts), 512):
        block = pts[i : i + 512]
        d2 = (block**2).sum(1)[:, None] + (pts**2).sum(1)[None, :] - 2.0 * block @ pts.T
        best = max(best, float(d2.max()))
    return math.sqrt(max(best, 0.0))


def _face_planes(hull, label: np.ndarray, com: np.ndarray):
    """Merged-face normals (F,3), areas (F,), centroids (F,3) and COM heights (F,)."""
    n_faces = int(label.max()) + 1
    tris = np.asarray(hull.triangles)
    areas_t = np.asarray(hull.area_faces)
    normals = np.zeros((n_faces, 3))
    np.add.at(normals, label, np.asarray(hull.face_normals) * areas_t[:, None])
    areas = np.bincount(label, weights=areas_t, minlength=n_faces)
    centroids = np.zeros((n_faces, 3))
    np.add.at(centroids, label, tris.mean(axis=1) * areas_t[:, None])
    # qhull can emit zero-area slivers; a face made only of them has no area-weighted normal or
    # centroid. It gets its triangles' plain mean (and, having no area, no probability).
    flat = areas <= 0
    if flat.any():
        counts = np.bincount(label, minlength=n_faces)[flat][:, None]
        plain_n = np.zeros((n_faces, 3))
        np.add.at(plain_n, label,
                  np.asarray(hull.face_normals) + np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]))
        plain_c = np.zeros((n_faces, 3))
        np.add.at(plain_c, label, tris.mean(axis=1))
        normals[flat] = plain_n[flat]
        centroids[flat] = plain_c[flat] / counts
        areas_div = np.where(flat, 1.0, areas)
    else:
        areas_div = areas
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(norm > 0, normals / np.where(norm > 0, norm, 1.0), np.array([0.0, 0.0, 1.0]))
    centroids[~flat] /= areas_div[~flat, None]
    # supporting plane: the outermost vertex of the face (all of them, for exactly planar faces)
    offset = np.full(n_faces, -np.inf)
    np.maximum.at(offset, label, np.einsum("tij,tj->ti", tris, normals[label]).max(axis=1))
    return normals, areas, centroids, offset - normals @ com


def resting_faces(mesh, cfg: StableConfig = StableConfig()) -> HullFaces:
    """Analyse every merged convex-hull face as a resting face.

    A face is stable when the projected COM lies inside its support polygon by more than the
    knife-edge tolerance ``max(knife_edge_m, knife_edge_rel * largest extent)`` (the largest
    extent is the :func:`diameter` of the hull, so the test does not depend on the frame), or inside by
    less but no boundary edge within the tolerance leads to a lower face (the COM then sits in a
    valley: e.g. the pole of a finely tessellated ellipsoid, whose tiny facets are all narrower
    than any sensible tolerance). An unstable face rolls over the boundary edge nearest to the
    projected COM (for a knife-edge face: the nearest edge that leads lower); ties go to the edge
    the COM is farther outside of — the one the object starts rotating about — then the lower id.

    Args:
        mesh: watertight ``trimesh.Trimesh`` of uniform density, metres.
        cfg: tolerances.

    Returns:
        :class:`HullFaces`, faces in a deterministic order.

    Raises:
        ValueError: the mesh is empty, non-finite, not watertight or of zero volume.
    """
    com = _check_mesh(mesh)
    hull = mesh.convex_hull
    label = _merge_coplanar(hull, cfg)
    normals, areas, centroids, heights = _face_planes(hull, label, com)
    n_faces = len(normals)
    own = np.bincount(label, weights=_solid_angles(np.asarray(hull.triangles), com), minlength=n_faces)
    own = own / own.sum()  # the hull encloses the COM: the total is 4π up to round-off

    adj = np.asarray(hull.face_adjacency).reshape(-1, 2)
    ends = np.asarray(hull.vertices)[np.asarray(hull.face_adjacency_edges).reshape(-1, 2)]
    fa, fb = label[adj[:, 0]], label[adj[:, 1]]
    cut = fa != fb  # hull-triangle edges on the boundary of a merged face, seen from both sides
    face = np.concatenate([fa[cut], fb[cut]])
    nb = np.concatenate([fb[cut], fa[cut]])
    p0, p1 = np.concatenate([ends[cut, 0]] * 2), np.concatenate([ends[cut, 1]] * 2)
    proj = com + heights[:, None] * normals  # the COM projected onto each face plane
    inward, seg = _edge_geometry(proj, normals, centroids, face, p0, p1)
    margins = _reduce_margin(n_faces, face, inward, seg)

    size = diameter(hull.vertices)
    tol = max(cfg.knife_edge_m, cfg.knife_edge_rel * size)
    lower = heights[nb] < heights[face] - 1e-9 * size
    near_lower = np.zeros(n_faces, dtype=bool)
    np.logical_or.at(near_lower, face, lower & (seg <= tol))
    stable = (margins > tol) | ((margins > 0) & ~near_lower)

    excluded = (margins[face] > 0) & ~lower  # a knife-edge face never rolls uphill
    order = np.lexsort((nb, np.round(inward, 12), np.round(seg, 12), excluded, face))
    first_face, first = np.unique(face[order], return_index=True)
    topples = np.full(n_faces, -1, dtype=np.int64)
    topples[first_face] = nb[order[first]]
    topples[stable] = -1
    if np.any((topples < 0) & ~stable):
        raise ValueError("resting_faces: a hull face has no neighbour; the convex hull is degenerate")
    return HullFaces(normals, areas, heights, margins, own, stable, topples, com)


def _sink_probabilities(faces: HullFaces) -> np.ndarray:
    """Push each face's own probability along the toppling graph to its stable sink, (F,).

    Rolling strictly lowers the COM, so the graph is acyclic up to round-off on merged,
    slightly non-planar faces; mass caught in such a cycle is dropped here and redistributed
    by the caller's renormalisation.
    """
    n = len(faces.normals)
    sink = np.where(faces.stable, np.arange(n), -2)  # -2 unknown, -1 cycle
    for start in range(n):
        path, f = [], start
        while sink[f] == -2 and f not in path:
            path.append(f)
            f = int(faces.topples_to[f])
        end = sink[f] if sink[f] != -2 else -1
        sink[path] = end
    prob = np.zeros(n)
    ok = sink >= 0
    np.add.at(prob, sink[ok], faces.own_probability[ok])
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

    Every stable merged hull face is one raw pose: a cube gives 6, an n-sided prism 2 + n (the
    issue's "3 resting faces, not 34" for a 32-gon is read as what dedup then leaves: 2), an
    icosahedron 20 of probability 0.05. Symmetric duplicates are removed later, by
    :func:`packbench.poses.dedup.dedup_poses`.

    Args:
        mesh: watertight ``trimesh.Trimesh``, metres (any frame).
        cfg: merge and knife-edge tolerances, probability floor, and the axis-aligned
            restriction (with admitted knife edges) of pose sets such as BlockOut's. Faces left
            out by ``axis_aligned`` give up their probability mass (the rest is renormalised).

    Returns:
        One :class:`StablePose` per stable merged hull face, sorted by probability descending
        (ties by face normal, so the order is deterministic); ``transform`` (4, 4) takes the mesh
        to the resting frame (face on ``z = 0``, object in ``z >= 0``, COM over the origin);
        probabilities sum to 1. Empty when no face is stable.

    Raises:
        ValueError: the mesh is empty, non-finite, not watertight or of zero volume.
    """
    if cfg.keep_knife_edges and not cfg.axis_aligned:
        raise ValueError("stable.keep_knife_edges needs stable.axis_aligned (it admits balance points of "
                         "axis-aligned sets such as BlockOut only)")
    faces = resting_faces(mesh, cfg)
    prob = _sink_probabilities(faces)
    chosen = faces.stable.copy()
    knife = np.zeros_like(chosen)
    if cfg.axis_aligned:
        axial = np.isclose(np.abs(faces.normals).max(axis=1), 1.0, atol=1e-9)
        chosen &= axial
        if cfg.keep_knife_edges:
            tol = max(cfg.knife_edge_m, cfg.knife_edge_rel * diameter(mesh.convex_hull.vertices))
            knife = axial & ~faces.stable & (faces.margins >= -tol)
            # a balance point receives no toppled mass: only what lands on it directly
            prob = np.where(knife, faces.own_probability, prob)
            chosen |= knife
    stable = np.flatnonzero(chosen).tolist()
    total = prob[stable].sum() if stable else 0.0
    if total <= 0:
        return []
    prob = prob / total
    keep = [f for f in stable if prob[f] >= cfg.min_probability] or stable
    prob = prob / prob[keep].sum()
    keep.sort(key=lambda f: (-round(float(prob[f]), 12), tuple(np.round(faces.normals[f], 9))))
    hull_v = np.asarray(mesh.convex_hull.vertices)
    return [StablePose(resting_transform(faces.normals[f], hull_v, faces.com), float(prob[f]),
                       knife_edge=bool(knife[f])) for f in keep]


def pose_height(mesh, transform: np.ndarray) -> float:
    """Height (metres) of the mesh in a pose: z extent of its vertices after ``transform`` (4, 4)."""
    tf = np.asarray(transform, dtype=np.float64)
    z = np.asarray(mesh.vertices) @ tf[2, :3] + tf[2, 3]
    return float(z.max() - z.min())
