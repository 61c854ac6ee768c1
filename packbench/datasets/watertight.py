"""Watertight reconstruction of raw meshes (SPEC §6.1).

:func:`make_watertight` picks one route and reports it as ``WatertightResult.method``:

* ``pass``: the mesh is already one closed, consistently oriented 2-manifold (checked with our
  edge counts and with ``manifold3d``) without self-intersections (a ray-parity winding probe).
  Its geometry is returned unchanged; only lossless clean-up is applied (exact duplicate
  vertices merged, unreferenced vertices, repeated-index, zero-area and duplicate faces dropped,
  winding made consistent, an inverted mesh flipped) and recorded in ``qa["cleanup"]``.
  Meshes above ``cfg.max_pass_faces`` are simplified with manifold3d to ``cfg.face_budget``.
* ``union``: the source ships convex parts (``Shape.parts``), or the mesh is several closed
  bodies (which may overlap); they are united with one manifold3d batch boolean.
* ``tsdf``: everything else (open scans, holes, non-manifold CAD, self-intersections, soups).
  Depth fusion in the spirit of Stutz & Geiger: boundary loops are capped (a scan missing its
  bottom is closed flat), orthographic depth maps are ray cast (embree) from ``cfg.n_views``
  directions on a Fibonacci sphere, and a grid point is *outside* when any view sees it in
  free space (space carving: cavities no camera sees are filled, as a gripper and a simulator
  need; a bowl's concavity is seen from above and kept). The signed field is ± the unsigned
  distance to the input (KD-tree on dense surface samples) with the carving's sign; marching
  cubes extracts the surface, manifold3d keeps the largest body and simplifies it to the face
  budget.
* ``voxel`` (fast backend, ``cfg.backend="voxel"``): the capped surface is rasterised, enclosed
  voxels filled (``scipy.ndimage.binary_fill_holes``), same extraction; biased outwards by up
  to half a voxel.

Grid: ``h = largest extent / cfg.resolution``. Inputs above ``cfg.max_input_faces`` are first
vertex-clustered at ``h/2`` (detail below a voxel is lost by fusion anyway), which keeps a
1M-face scan at a few seconds. Every result carries a QA dict (see :func:`_qa`); objects beyond
the tolerances raise :class:`WatertightError` whose message is the reason with the numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from packbench.config import WatertightConfig
from packbench.types import Shape

__all__ = ["WatertightError", "WatertightResult", "make_watertight", "sample_surface"]

_PAD = 2  # empty grid layers around the object, so marching cubes always closes the surface
_QA_SEED = 0  # QA sampling is seeded, so the same mesh always gets the same QA numbers


class WatertightError(ValueError):
    """The object cannot be made watertight within tolerance; ``str(err)`` is the reason."""


@dataclass(frozen=True, eq=False)
class WatertightResult:
    """A closed, consistently oriented (outward) 2-manifold of positive volume.

    Attributes:
        vertices: (n, 3) float64, metres, same frame as the input.
        faces: (m, 3) int64.
        method: ``pass``, ``union``, ``tsdf`` or ``voxel``.
        qa: volumes/extents before and after, watertightness, components, surface distances.
    """

    vertices: np.ndarray
    faces: np.ndarray
    method: str
    qa: dict = field(default_factory=dict)


def make_watertight(shape: Shape, cfg: WatertightConfig | None = None) -> WatertightResult:
    """Return a watertight version of ``shape`` (see the module docstring for the routes).

    Args:
        shape: the raw mesh (metres); ``shape.parts`` are used for the ``union`` route.
        cfg: backend, resolution and tolerances.

    Raises:
        WatertightError: empty or non-finite input, nothing enclosed, several bodies, or a
            QA number beyond its tolerance; the message names the object and the numbers.
    """
    cfg = cfg or WatertightConfig()
    if cfg.backend not in ("auto", "tsdf", "voxel"):
        raise WatertightError(f"{shape.name}: unknown watertight backend {cfg.backend!r} (auto, tsdf, voxel)")
    t0 = time.perf_counter()
    try:
        v, f, cleanup = _clean(*_validated(shape))
        return _route(shape, v, f, cleanup, cfg, t0)
    except WatertightError as exc:
        msg = str(exc)
        raise WatertightError(msg if msg.startswith(f"{shape.name}:") else f"{shape.name}: {msg}") from None


def _route(shape: Shape, v: np.ndarray, f: np.ndarray, cleanup: dict, cfg: WatertightConfig, t0: float):
    h = float(np.ptp(v, axis=0).max()) / cfg.resolution
    f, closed, consistent = _orient(v, f, cleanup)
    labels, n_bodies = _bodies(v, f)
    before = {"faces": int(len(f)), "vertices": int(len(v)), "extents": _extents(v),
              "components": n_bodies, "watertight": bool(closed and consistent), "volume": None}
    if closed and consistent and n_bodies == 1 and _self_intersecting(v, f):
        cleanup["self_intersecting"] = True  # the volume of such a mesh means nothing
    elif closed and consistent:
        before["volume"] = float(_signed_volume(v, f))
    if cfg.backend == "auto" and before["volume"] is not None and n_bodies == 1 and _manifold_ok(v, f):
        method, out = "pass", (v, f)
        if len(f) > cfg.max_pass_faces:
            out = _finish(_to_manifold(v, f), cfg, h)
    elif cfg.backend == "auto" and shape.parts:
        method, out = "union", _finish(_union([_part_manifold(pv, pf) for pv, pf in shape.parts]), cfg, h)
    elif cfg.backend == "auto" and closed and consistent and n_bodies > 1:
        bodies = [_to_manifold(v, f[labels == k]) for k in range(n_bodies)]
        before["volume"] = None  # overlapping bodies: the sum of their volumes double counts
        method, out = "union", _finish(_union(bodies), cfg, h)
    else:
        method = "voxel" if cfg.backend == "voxel" else "tsdf"
        out = _finish(_reconstruct(v, f, h, cfg, method), cfg, h)
    qa = _qa(v, f, out, h, cfg, before, identical=out[0] is v and out[1] is f)
    qa.update(method=method, cleanup=cleanup, seconds=round(time.perf_counter() - t0, 4))
    _check_tolerances(qa, cfg)
    return WatertightResult(np.ascontiguousarray(out[0], np.float64), np.ascontiguousarray(out[1], np.int64), method, qa)


# --------------------------------------------------------------------------- analysis
def _validated(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(shape.vertices, dtype=np.float64)
    f = np.asarray(shape.faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise WatertightError("empty mesh (no vertices or no triangle faces)")
    if f.min() < 0 or f.max() >= len(v):
        raise WatertightError(f"faces index vertices outside 0..{len(v) - 1}")
    if not np.isfinite(v[np.unique(f)]).all():
        raise WatertightError("NaN/inf vertices")
    if np.ptp(v[f.ravel()], axis=0).max() <= 0:
        raise WatertightError("empty mesh (all vertices coincide)")
    return v, f.astype(np.int64)


def _clean(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Lossless clean-up; returns the *same* arrays when nothing needed changing."""
    info: dict = {}
    used = np.unique(f)
    uv, first, inv = np.unique(v[used], axis=0, return_index=True, return_inverse=True)
    if len(uv) < len(v):  # duplicates or unreferenced vertices: renumber in first-seen order
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        remap = np.full(len(v), -1, np.int64)
        remap[used] = rank[inv.ravel()]
        info["merged_vertices"] = int(len(v) - len(uv))
        v, f = v[used][first[order]], remap[f]
    tri = v[f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    scale2 = float(np.ptp(v, axis=0).max()) ** 2
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2]) | (area2 <= 1e-18 * scale2)
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    unique = np.zeros(len(f), bool)
    unique[keep] = True
    good = unique & ~degenerate
    if not good.all():
        info.update(degenerate_faces=int(degenerate.sum()), duplicate_faces=int((~unique & ~degenerate).sum()))
        f = f[good]
    if len(f) == 0:
        raise WatertightError("empty mesh (every face is degenerate)")
    return v, f, info


def _edge_keys(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = int(f.max()) + 1
    s = np.sort(e, axis=1)
    return s[:, 0] * n + s[:, 1], e[:, 0] * n + e[:, 1]


def _orient(v: np.ndarray, f: np.ndarray, info: dict) -> tuple[np.ndarray, bool, bool]:
    """Edge topology; makes a closed mesh's winding consistent and outward (volume > 0)."""
    undirected, directed = _edge_keys(f)
    _, counts = np.unique(undirected, return_counts=True)
    closed = bool((counts == 2).all())
    consistent = closed and len(np.unique(directed)) == len(directed)
    if closed and not consistent:  # some flipped faces: a BFS over faces re-orients them
        import trimesh

        mesh = trimesh.Trimesh(v, f, process=False)
        trimesh.repair.fix_winding(mesh)
        f2 = np.asarray(mesh.faces, np.int64)
        if len(np.unique(_edge_keys(f2)[1])) == len(f2) * 3:
            info["rewound_faces"] = int((f2 != f).any(axis=1).sum())
            f, consistent = f2, True
    if consistent:
        labels, n = _bodies(v, f)
        vol = np.bincount(labels, weights=_face_volumes(v, f), minlength=n)
        if (vol < 0).any():  # inverted bodies (normals pointing in): flip each one
            flip = vol[labels] < 0
            f = f.copy()
            f[flip] = f[flip][:, ::-1]
            info["flipped_bodies"] = int((vol < 0).sum())
    return f, closed, consistent


def _bodies(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, int]:
    """Per-face body label (faces connected through shared vertices) and body count."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a = np.concatenate([f[:, 0], f[:, 1]])
    b = np.concatenate([f[:, 1], f[:, 2]])
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(len(v), len(v)))
    _, vert_label = connected_components(graph, directed=False)
    _, labels = np.unique(vert_label[f[:, 0]], return_inverse=True)
    return labels.ravel(), int(labels.max()) + 1


def _face_volumes(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    t = v[f]
    return np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    return float(_face_volumes(v, f).sum())


def _extents(v: np.ndarray) -> list[float]:
    return [float(x) for x in np.ptp(v, axis=0)]


def _self_intersecting(v: np.ndarray, f: np.ndarray, n: int = 256) -> bool:
    """Ray-parity winding probe: a closed mesh without self-intersection has winding 0 or 1.

    Winding numbers along a ray are the signed count of crossings; a point counted twice
    inside (overlapping folds) or -1 (an inverted pocket) proves a self-intersection. Each
    point is cast along three random directions and must agree in two, so a ray grazing an
    edge (counted twice) cannot raise a false alarm.
    """
    import trimesh

    rng = np.random.default_rng(_QA_SEED)
    mesh = trimesh.Trimesh(v, f, process=False)
    near, face = sample_surface(v, f, n, rng)
    pts = np.concatenate([rng.uniform(v.min(0), v.max(0), (n, 3)),
                          near - mesh.face_normals[face] * 1e-3 * np.ptp(v, axis=0).max()])
    bad = np.zeros(len(pts), int)
    for _ in range(3):
        d = rng.normal(size=3)
        dirs = np.tile(d / np.linalg.norm(d), (len(pts), 1))
        _, ir, it = mesh.ray.intersects_location(pts, dirs, multiple_hits=True)
        w = np.bincount(ir, weights=np.sign(mesh.face_normals[it] @ dirs[0]), minlength=len(pts))
        bad += (np.rint(w) < 0) | (np.rint(w) > 1)
    return bool((bad >= 2).any())


# --------------------------------------------------------------------------- manifold3d
def _to_manifold(v: np.ndarray, f: np.ndarray):
    import manifold3d as m3d

    # copies: nanobind refuses read-only arrays (manifold3d returns read-only ones)
    return m3d.Manifold(m3d.Mesh64(np.array(v, np.float64, order="C"), np.array(f, np.uint64, order="C")))


def _manifold_ok(v: np.ndarray, f: np.ndarray) -> bool:
    import manifold3d as m3d

    man = _to_manifold(v, f)
    return man.status() == m3d.Error.NoError and man.volume() > 0


def _part_manifold(v: np.ndarray, f: np.ndarray):
    """A source part as a solid: itself when it is a valid manifold, else its convex hull."""
    import manifold3d as m3d

    man = _to_manifold(np.asarray(v, np.float64), np.asarray(f))
    if man.status() == m3d.Error.NoError and man.volume() > 0:
        return man
    return m3d.Manifold.hull_points(np.ascontiguousarray(v, np.float64))


def _union(solids: list):
    import manifold3d as m3d

    solids = [s for s in solids if not s.is_empty()]
    if not solids:
        raise WatertightError("no part encloses a volume")
    return m3d.Manifold.batch_boolean(solids, m3d.OpType.Add)


def _finish(man, cfg: WatertightConfig, h: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Keep the largest body (specks dropped, several real bodies rejected), then simplify."""
    import manifold3d as m3d

    if man.status() != m3d.Error.NoError:
        raise WatertightError(f"manifold3d rejected the result: {man.status()}")
    bodies = sorted((b for b in man.decompose() if b.volume() > 0), key=lambda b: -b.volume())
    vols = np.array([b.volume() for b in bodies])
    if not len(vols) or vols.sum() <= 0:
        raise WatertightError("reconstruction is empty: the input encloses no volume (triangle soup or open sheet?)")
    dropped = float(vols[1:].sum() / vols.sum())
    if dropped > cfg.max_dropped_volume_frac:
        raise WatertightError(
            f"{len(vols)} disconnected bodies (volumes {', '.join(f'{x:.3g}' for x in vols[:5])} m^3): the "
            f"smaller ones hold {dropped:.1%} > max_dropped_volume_frac {cfg.max_dropped_volume_frac:.1%}")
    body, tol = bodies[0], 0.0
    if body.num_tri() > cfg.face_budget:
        body, tol = _decimate(body, cfg.face_budget, 0.1 * h)
    mesh = body.to_mesh64()
    info = {"components_dropped": len(vols) - 1, "dropped_volume_frac": dropped, "simplify_tol_m": tol}
    return np.asarray(mesh.vert_properties)[:, :3].astype(np.float64), np.asarray(mesh.tri_verts, np.int64), info


def _decimate(man, budget: int, tol: float):
    """Smallest tolerance (geometric steps) at which manifold3d's simplify meets the budget."""
    extent = float(np.ptp(np.asarray(man.bounding_box()).reshape(2, 3), axis=0).max())
    while True:
        out = man.simplify(tol)
        if out.num_tri() <= budget or tol > extent:
            return out, tol
        # triangle count falls roughly like 1/tol on smooth surfaces: step by the excess
        tol *= float(np.clip(out.num_tri() / budget, 1.3, 4.0))


# --------------------------------------------------------------------------- reconstruction
def _reconstruct(v: np.ndarray, f: np.ndarray, h: float, cfg: WatertightConfig, method: str):
    """TSDF fusion or voxel fill of the capped input on a grid of pitch ``h``; a Manifold."""
    import manifold3d as m3d
    from skimage.measure import marching_cubes

    if len(f) > cfg.max_input_faces:
        v, f = _cluster(v, f, 0.5 * h)
    cv, cf = _caps(v, f)
    lo = v.min(0) - _PAD * h
    dims = tuple(int(x) for x in np.ceil(np.ptp(v, axis=0) / h) + 2 * _PAD + 1)
    axes = [lo[i] + h * np.arange(dims[i]) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    udf = _Udf(cv, cf, h)
    if method == "tsdf":
        inside = _carve(cv, cf, pts, h, cfg.n_views).reshape(dims)
    else:
        inside = _fill(udf.samples, lo, h, dims)
    inside[[0, -1]] = inside[:, [0, -1]] = inside[:, :, [0, -1]] = False
    field_ = _signed_field(inside, pts.reshape(*dims, 3), udf, h)
    if not (field_ < 0).any():
        raise WatertightError("reconstruction is empty: the input encloses no volume (triangle soup or open sheet?)")
    mv, mf, _, _ = marching_cubes(field_, 0.0, spacing=(h, h, h), allow_degenerate=False)
    mv = mv.astype(np.float64) + lo
    mf = mf.astype(np.int64)
    if _signed_volume(mv, mf) < 0:
        mf = mf[:, ::-1]
    man = _to_manifold(mv, mf)
    if man.status() != m3d.Error.NoError:
        raise WatertightError(f"marching cubes gave a non-manifold surface ({man.status()})")
    return man


def _cluster(v: np.ndarray, f: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: one vertex (the mean) per cell of side ``pitch``; drops collapsed faces."""
    key = np.floor((v - v.min(0)) / pitch).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    counts = np.bincount(inv)
    nv = np.stack([np.bincount(inv, weights=v[:, i]) for i in range(3)], 1) / counts[:, None]
    nf = inv[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    return nv, np.unique(np.sort(nf, axis=1), axis=0)


def _caps(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Append a fan from its centroid over every connected set of boundary edges.

    Only used to render depth and distances, so fan orientation and overlap do not matter; a
    hole's fan occludes the hole, so cameras cannot see (and carve) through it.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    border = uniq[counts == 1]
    if not len(border):
        return v, f
    graph = coo_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(len(v), len(v)))
    _, lab = connected_components(graph, directed=False)
    loops, loop_of_edge = np.unique(lab[border[:, 0]], return_inverse=True)
    loop_of_edge = loop_of_edge.ravel()
    ends = np.concatenate([border[:, 0], border[:, 1]])
    cnt = np.bincount(np.tile(loop_of_edge, 2), minlength=len(loops))
    centroid = np.stack([np.bincount(np.tile(loop_of_edge, 2), weights=v[ends, i]) for i in range(3)], 1)
    centroid /= cnt[:, None]
    fan = np.column_stack([border, len(v) + loop_of_edge])
    return np.concatenate([v, centroid]), np.concatenate([f, fan])


def _fibonacci(n: int) -> np.ndarray:
    """(n, 3) unit directions spread evenly over the sphere."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _carve(v: np.ndarray, f: np.ndarray, pts: np.ndarray, h: float, n_views: int) -> np.ndarray:
    """Space carving with orthographic depth maps: True where no view sees a point in free space.

    A point is free for a view when it lies in front of the *nearest* of the four depth pixels
    around its projection (conservative near silhouettes and steep slopes, so interior points
    next to the surface are not carved by pixel aliasing). Pixels have the voxel pitch ``h``.
    """
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    centre = 0.5 * (v.min(0) + v.max(0))
    radius = 0.5 * float(np.linalg.norm(np.ptp(pts, axis=0))) + h
    npx = int(np.ceil(2 * radius / h)) + 2
    grid = (np.arange(npx) - (npx - 1) / 2) * h
    gu, gv = (a.reshape(-1, 1) for a in np.meshgrid(grid, grid, indexing="ij"))
    alive = np.arange(len(pts))
    # one contiguous float32 column per axis: three axpy's beat an (n,3)@(3,3) BLAS call here
    xyz = [np.ascontiguousarray(pts[:, i] - centre[i], np.float32) for i in range(3)]
    half = (npx - 1) / 2
    for d in _fibonacci(n_views):
        e1 = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        origins = centre + radius * d + gu * e1 + gv * e2
        depth = np.full(npx * npx, np.inf, np.float32)
        loc, ir, _ = mesh.ray.intersects_location(origins, np.tile(-d, (len(origins), 1)), multiple_hits=False)
        depth[ir] = (origins[ir] - loc) @ d
        depth = depth.reshape(npx, npx)
        near = np.full_like(depth, -np.inf)  # min over each pixel's 2x2 block, precomputed once
        near[:-1, :-1] = np.minimum(np.minimum(depth[:-1, :-1], depth[1:, :-1]),
                                    np.minimum(depth[:-1, 1:], depth[1:, 1:]))
        u, w, z = (_dot(xyz, a) for a in (e1 / h, e2 / h, d))
        cell = (u + half).astype(np.int32) * npx + (w + half).astype(np.int32)
        free = radius - z < near.ravel()[cell] - 0.05 * h  # 0.05 h: points on the surface stay in
        if free.any():
            keep = ~free
            alive, xyz = alive[keep], [c[keep] for c in xyz]
    inside = np.zeros(len(pts), bool)
    inside[alive] = True
    return inside


def _dot(xyz: list[np.ndarray], a: np.ndarray) -> np.ndarray:
    return xyz[0] * np.float32(a[0]) + xyz[1] * np.float32(a[1]) + xyz[2] * np.float32(a[2])


def _fill(samples: np.ndarray, lo: np.ndarray, h: float, dims: tuple[int, int, int]) -> np.ndarray:
    """Voxel backend: grid points whose cell holds a surface sample, plus what they enclose.

    Random samples leave the odd empty cell, through which a flood fill would leak; filling the
    one-voxel dilation and eroding it back closes such pinholes.
    """
    from scipy.ndimage import binary_dilation, binary_erosion, binary_fill_holes

    idx = np.clip(np.rint((samples - lo) / h).astype(np.int64), 0, np.array(dims) - 1)
    occ = np.zeros(dims, bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return binary_erosion(binary_fill_holes(binary_dilation(occ)), border_value=0) | occ


class _Udf:
    """Unsigned distance to a surface, from a KD-tree on dense area-weighted samples."""

    def __init__(self, v: np.ndarray, f: np.ndarray, h: float, max_samples: int = 300_000):
        from scipy.spatial import cKDTree

        area = float(_areas(v, f).sum())
        n = int(np.clip(area / (h / 3) ** 2, 20_000, max_samples))  # spacing ~ h/3
        self.samples, _ = sample_surface(v, f, n, np.random.default_rng(_QA_SEED))
        self.tree = cKDTree(self.samples)

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        return self.tree.query(pts, workers=1)[0]


def _signed_field(inside: np.ndarray, pts: np.ndarray, udf: _Udf, h: float) -> np.ndarray:
    """-distance inside, +distance outside; exact distances only where the sign changes."""
    field_ = np.where(inside, -3.0 * h, 3.0 * h).astype(np.float32)
    band = np.zeros_like(inside)
    for ax in range(3):
        change = np.diff(inside, axis=ax)
        lo_sl = [slice(None)] * 3
        hi_sl = [slice(None)] * 3
        lo_sl[ax], hi_sl[ax] = slice(None, -1), slice(1, None)
        band[tuple(lo_sl)] |= change
        band[tuple(hi_sl)] |= change
    dist = np.clip(udf(pts[band]), 1e-3 * h, 3.0 * h)  # the floor keeps the carving's sign
    field_[band] = np.where(inside[band], -dist, dist)
    return field_


# --------------------------------------------------------------------------- QA
def _areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    t = v[f]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def sample_surface(v: np.ndarray, f: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform surface samples.

    Args:
        v: (V, 3) float64 vertices, metres.  f: (F, 3) int faces.
        n: number of samples.  rng: the generator (the only randomness used).

    Returns:
        points (n, 3) float64 and the index (n,) of the face each lies on.
    """
    area = _areas(v, f)
    idx = np.searchsorted(np.cumsum(area), rng.random(n) * area.sum()).clip(0, len(f) - 1)
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = v[f[idx]]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0]), idx


def _qa(v, f, out, h: float, cfg: WatertightConfig, before: dict, identical: bool) -> dict:
    """QA numbers: before/after volume, extents, components, watertightness, distances.

    ``surface_dist_*``: distance from ``cfg.qa_samples`` points on the result to the input
    surface (metres, and relative to the input's largest extent). ``input_coverage``: fraction
    of input samples within ``2h`` of the result.
    """
    ov, of = out[0], out[1]
    extent = float(np.ptp(v, axis=0).max())
    volume = _signed_volume(ov, of)
    qa = {f"{k}_before": val for k, val in before.items()}
    qa.update(faces_after=int(len(of)), vertices_after=int(len(ov)), extents_after=_extents(ov),
              volume_after=volume, components_after=1, watertight_after=True, voxel_m=h)
    qa.update(out[2] if len(out) > 2 else {})
    if before["volume"]:
        qa["volume_drift"] = abs(volume - before["volume"]) / before["volume"]
    if identical:  # the output is the input: distances are zero by construction
        qa.update(surface_dist_mean=0.0, surface_dist_max=0.0, input_coverage=1.0)
    else:
        rng = np.random.default_rng(_QA_SEED)
        d_out = _Udf(v, f, h)(sample_surface(ov, of, cfg.qa_samples, rng)[0])
        d_in = _Udf(ov, of, h)(sample_surface(v, f, cfg.qa_samples, rng)[0])
        qa.update(surface_dist_mean=float(d_out.mean()), surface_dist_max=float(d_out.max()),
                  input_coverage=float((d_in <= 2 * h).mean()))
    qa["surface_dist_mean_rel"] = qa["surface_dist_mean"] / extent
    qa["surface_dist_max_rel"] = qa["surface_dist_max"] / extent
    return qa


def _check_tolerances(qa: dict, cfg: WatertightConfig) -> None:
    if qa.get("volume_drift", 0.0) > cfg.max_volume_drift:
        raise WatertightError(
            f"volume drift {qa['volume_drift']:.1%} > max_volume_drift {cfg.max_volume_drift:.1%} "
            f"({qa['volume_before']:.4g} -> {qa['volume_after']:.4g} m^3, method {qa['method']})")
    if qa["surface_dist_mean_rel"] > cfg.max_surface_dist_rel:
        raise WatertightError(
            f"mean surface distance {qa['surface_dist_mean']:.3g} m = {qa['surface_dist_mean_rel']:.1%} of the "
            f"largest extent > max_surface_dist_rel {cfg.max_surface_dist_rel:.1%} (method {qa['method']})")
    if qa["input_coverage"] < cfg.min_input_coverage:
        raise WatertightError(
            f"only {qa['input_coverage']:.0%} of the input surface lies within 2 voxels of the result "
            f"(< min_input_coverage {cfg.min_input_coverage:.0%}; stray or soup geometry?)")
