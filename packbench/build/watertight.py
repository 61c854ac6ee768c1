"""Watertight reconstruction of raw meshes (docs/method/data-preparation.md#watertight-reconstruction).

:func:`make_watertight` picks one route and reports it as ``WatertightResult.method``:

* ``pass``: the mesh is already one closed, consistently oriented 2-manifold (our edge counts
  and ``manifold3d``) without self-intersections (a ray-parity winding probe). Its geometry is
  returned unchanged; only lossless clean-up is applied (exact duplicate vertices merged;
  unreferenced vertices, repeated-index and duplicate faces dropped; winding made
  consistent; inverted bodies flipped), recorded in ``qa["cleanup"]``. Meshes above
  ``cfg.max_pass_faces`` are simplified with manifold3d towards ``cfg.face_budget``.
* ``union``: the source ships convex parts (``Shape.parts``), or the mesh is several closed
  bodies (which may overlap): one manifold3d batch union.
* ``tsdf``: everything else (open scans, holes, non-manifold CAD, self-intersections, soups):
  depth fusion with space carving, see :mod:`packbench.build.fusion`.
* ``voxel``: the fast backend (``cfg.backend="voxel"``): voxelise, fill, marching cubes.

After every route one body is kept: bodies other than the largest are dropped as specks when
they hold at most ``cfg.max_dropped_volume_frac`` of the volume, otherwise the object is
rejected (several real bodies are not one rigid object). Grid pitch: ``h = largest extent /
cfg.resolution``. Every result carries a QA dict (:func:`_qa`); an object beyond a tolerance
raises :class:`WatertightError`, whose message is the reason with the numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from packbench.build import fusion
from packbench.config import WatertightConfig
from packbench.types import Shape

__all__ = ["WatertightError", "WatertightResult", "make_watertight"]

_SEED = 0  # QA and probe sampling is seeded: the same mesh always gets the same numbers
_WELD_REL = 2e-4  # convex parts are grown by this fraction of the largest extent before union


class WatertightError(ValueError):
    """The object cannot be made watertight within tolerance; ``str(err)`` is the reason."""


@dataclass(frozen=True, eq=False)
class WatertightResult:
    """A closed, consistently (outward) oriented 2-manifold of positive volume.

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
        shape: the raw mesh (metres); ``shape.parts`` are used by the ``union`` route.
        cfg: backend, resolution and tolerances.

    Raises:
        WatertightError: empty or non-finite input, nothing enclosed, several bodies, or a QA
            number beyond its tolerance; the message names the object and the numbers.
    """
    cfg = cfg or WatertightConfig()
    if cfg.backend not in ("auto", "tsdf", "voxel"):
        raise WatertightError(f"{shape.name}: unknown watertight backend {cfg.backend!r} (auto, tsdf, voxel)")
    t0 = time.perf_counter()
    try:
        v, f, cleanup = _clean(*_validated(shape))
        method, out, before, surface = _route(shape, v, f, cleanup, cfg)
        h = float(np.ptp(v, axis=0).max()) / cfg.resolution
        # pass keeps the geometry (clean-up is lossless), so its distances are zero exactly
        identical = method == "pass" and "simplify_tol_m" not in out[2]
        qa = _qa(v, f, out, h, cfg, before, surface, identical)
    except (WatertightError, fusion.FusionError) as exc:
        raise WatertightError(f"{shape.name}: {exc}") from None
    qa.update(method=method, cleanup=cleanup, seconds=round(time.perf_counter() - t0, 4))
    reason = _beyond_tolerance(qa, cfg)
    if reason:
        raise WatertightError(f"{shape.name}: {reason}")
    vertices, faces = np.ascontiguousarray(out[0], np.float64), np.ascontiguousarray(out[1], np.int64)
    return WatertightResult(vertices, faces, method, qa)


def _route(shape: Shape, v: np.ndarray, f: np.ndarray, cleanup: dict, cfg: WatertightConfig):
    """Choose pass / union / tsdf / voxel.

    Returns ``(method, (vertices, faces, info), before, surface)``: ``before`` the input's QA
    numbers, ``surface`` the fusion's distance-to-input (None when no fusion ran).
    """
    import manifold3d as m3d

    h = float(np.ptp(v, axis=0).max()) / cfg.resolution
    topo = _orient(v, f, cleanup)
    f, n_bodies = topo.faces, len(topo.volumes)
    solid = topo.consistent and n_bodies == 1 and topo.volumes[0] > 0
    before = {"faces": int(len(f)), "vertices": int(len(v)), "extents": _extents(v), "components": n_bodies,
              "watertight": bool(topo.consistent), "volume": None}
    huge = len(f) > cfg.max_input_faces  # fusing is faster than checking and simplifying it
    if solid and not huge and _self_intersecting(v, f):
        cleanup["self_intersecting"] = True  # its volume means nothing: fuse it
        solid = False
    if solid:
        before["volume"] = float(topo.volumes[0])
    man = fusion.to_manifold(v, f) if cfg.backend == "auto" and solid and not huge else None
    if man is not None and man.status() == m3d.Error.NoError and man.volume() > 0:
        if len(f) <= cfg.max_pass_faces:
            return "pass", (v, f, {}), before, None
        return "pass", _finish(man, cfg, h), before, None
    if cfg.backend == "auto" and shape.parts:
        weld = _WELD_REL * h * cfg.resolution
        return "union", _finish(_union([_part_manifold(pv, weld) for pv, _ in shape.parts]), cfg, h), before, None
    if cfg.backend == "auto" and topo.consistent and n_bodies > 1 and not huge:
        # sealed cavities (inward bodies) are left out of the union, i.e. filled
        bodies = [fusion.to_manifold(v, f[topo.labels == k]) for k in range(n_bodies) if topo.volumes[k] > 0]
        return "union", _finish(_union(bodies), cfg, h), before, None
    method = "voxel" if cfg.backend == "voxel" else "tsdf"
    man, info, surface = fusion.reconstruct(v, f, h, cfg, method)
    out = _finish(man, cfg, h)
    out[2].update(info)
    return method, out, before, surface


# --------------------------------------------------------------------------- analysis
def _validated(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(shape.vertices, dtype=np.float64)
    f = np.asarray(shape.faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise WatertightError("empty mesh (no vertices or no triangle faces)")
    if f.min() < 0 or f.max() >= len(v):
        raise WatertightError(f"faces index vertices outside 0..{len(v) - 1}")
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    if not np.isfinite(v[used]).all():
        raise WatertightError("NaN/inf vertices")
    if np.ptp(v[used], axis=0).max() <= 0:
        raise WatertightError("empty mesh (all vertices coincide)")
    return v, f.astype(np.int64)


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First index of each distinct row and each row's group, in O(n) hashing.

    ``np.unique(axis=0)`` sorts rows as opaque bytes and takes seconds on a 1M-face scan; a
    64-bit hash of the row's bits is checked for collisions and falls back to it if any.
    """
    bits = np.ascontiguousarray(a).view(np.uint64).reshape(len(a), -1)
    key = np.zeros(len(a), np.uint64)
    for j in range(bits.shape[1]):
        key = _mix(key + _mix(bits[:, j] + np.uint64(j)))
    ordered = np.sort(key)
    if (ordered[1:] != ordered[:-1]).all():  # distinct keys prove distinct rows: the usual case
        return np.arange(len(a)), np.arange(len(a))
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    inv = inv.ravel()
    if not np.array_equal(a[first][inv], a):
        _, first, inv = np.unique(a, axis=0, return_index=True, return_inverse=True)
    return first, inv.ravel()


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser (uint64, wrapping): every input bit reaches every output bit."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _clean(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Lossless clean-up; returns the *same* arrays when nothing needed changing."""
    info: dict = {}
    used = np.flatnonzero(np.bincount(f.ravel(), minlength=len(v)))
    first, inv = _unique_rows(v[used])
    if len(first) < len(v):  # duplicates or unreferenced vertices: renumber in first-seen order
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        remap = np.full(len(v), -1, np.int64)
        remap[used] = rank[inv]
        info["merged_vertices"] = int(len(v) - len(first))
        v, f = v[used][first[order]], remap[f]
    # zero-area faces with distinct corners stay: they can carry a closed mesh's topology, and
    # manifold3d collapses them itself
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    unique = np.zeros(len(f), bool)
    unique[_unique_rows(np.sort(f, axis=1))[0]] = True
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


@dataclass
class _Topology:
    faces: np.ndarray  # (m, 3), re-wound / flipped where that was possible
    closed: bool  # every edge used by exactly two faces
    consistent: bool  # ... in opposite directions
    labels: np.ndarray  # (m,) body of each face
    volumes: np.ndarray  # (bodies,) signed volume of each body, m^3 (0 when not consistent)


def _distinct(keys: np.ndarray) -> bool:
    # sort-based: numpy's hash-based plain np.unique takes seconds on structured edge keys
    s = np.sort(keys)
    return bool((s[1:] != s[:-1]).all())


def _each_twice(keys: np.ndarray) -> bool:
    s = np.sort(keys)
    return len(s) % 2 == 0 and bool((s[0::2] == s[1::2]).all() and (s[1:-1:2] != s[2::2]).all())


def _orient(v: np.ndarray, f: np.ndarray, info: dict) -> _Topology:
    """Edge topology; makes a closed mesh's winding consistent and its bodies outward.

    A body of negative volume is flipped unless it lies inside another body's bounding box:
    then it is a sealed cavity (a hollow shell's inner wall), kept inward and later filled.
    """
    undirected, directed = _edge_keys(f)
    closed = _each_twice(undirected)
    consistent = closed and _distinct(directed)
    if closed and not consistent:  # some flipped faces: a BFS over faces re-orients them
        import trimesh

        mesh = trimesh.Trimesh(v, f, process=False)
        trimesh.repair.fix_winding(mesh)
        f2 = np.asarray(mesh.faces, np.int64)
        if _distinct(_edge_keys(f2)[1]):
            info["rewound_faces"] = int((f2 != f).any(axis=1).sum())
            f, consistent = f2, True
    labels, n = _bodies(v, f)
    vol = np.bincount(labels, weights=_face_volumes(v, f), minlength=n) if consistent else np.zeros(n)
    flip = (vol < 0) & ~_nested(v, f, labels, n)
    if flip.any():
        f = f.copy()
        f[flip[labels]] = f[flip[labels]][:, ::-1]
        vol = np.where(flip, -vol, vol)
        info["flipped_bodies"] = int(flip.sum())
    if (vol < 0).any():
        info["filled_cavities"] = int((vol < 0).sum())
    return _Topology(f, closed, consistent, labels, vol)


def _nested(v: np.ndarray, f: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """(n,) True for bodies whose bounding box lies strictly inside another body's."""
    if n == 1 or n > 2000:  # one body, or too many for the n^2 test (then: none nested)
        return np.zeros(n, bool)
    corners = v[f].reshape(-1, 3)
    lab = np.repeat(labels, 3)
    lo, hi = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
    np.minimum.at(lo, lab, corners)
    np.maximum.at(hi, lab, corners)
    inside = (lo[:, None] > lo[None]).all(-1) & (hi[:, None] < hi[None]).all(-1)  # [b, a]: b in a
    return inside.any(axis=1)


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
    edge (counted twice) cannot raise a false alarm. Huge meshes are probed after vertex
    clustering, which keeps face orientations and so the winding numbers away from the surface.
    """
    import trimesh

    rng = np.random.default_rng(_SEED)
    mesh = trimesh.Trimesh(v, f, process=False)
    near, face = fusion.sample_surface(v, f, n, rng)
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
def _part_manifold(v: np.ndarray, weld: float):
    """A convex source part grown by at least ``weld`` metres (Minkowski sum with an octahedron).

    Convex-decomposition parts touch without overlapping (VHACD parts of pybullet's
    random_urdfs: gaps up to 0.006 mm on 0.1 m objects), so their plain union falls apart into
    bodies; growing each part by ``_WELD_REL`` of the largest extent welds them (about +0.5%
    volume).
    """
    import manifold3d as m3d

    v = np.asarray(v, np.float64).reshape(-1, 3)
    octa = np.concatenate([np.eye(3), -np.eye(3)]) * weld * np.sqrt(3)
    return m3d.Manifold.hull_points(np.ascontiguousarray((v[:, None, :] + octa[None]).reshape(-1, 3)))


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
    everything = man.decompose()
    # bodies under 3x3x3 voxels are grid noise (pockets the conservative carving left)
    bodies = sorted((b for b in everything if b.volume() > 27 * h**3), key=lambda b: -b.volume())
    vols = np.array([b.volume() for b in bodies])
    if not len(vols):
        raise WatertightError("reconstruction is empty: the input encloses no volume (triangle soup or open sheet?)")
    dropped = float(vols[1:].sum() / vols.sum())
    if dropped > cfg.max_dropped_volume_frac:
        raise WatertightError(
            f"{len(vols)} disconnected bodies (volumes {', '.join(f'{x:.3g}' for x in vols[:5])} m^3): the "
            f"smaller ones hold {dropped:.1%} > max_dropped_volume_frac {cfg.max_dropped_volume_frac:.1%}")
    body, tol = fusion.simplify_to_budget(bodies[0], cfg.face_budget, h)
    mesh = body.to_mesh64()
    info = {"components_dropped": len(everything) - 1, "dropped_volume_frac": dropped, "simplify_tol_m": tol}
    return np.asarray(mesh.vert_properties)[:, :3].astype(np.float64), np.asarray(mesh.tri_verts, np.int64), info


# --------------------------------------------------------------------------- QA
def _qa(v, f, out, h: float, cfg: WatertightConfig, before: dict, surface, identical: bool) -> dict:
    """QA numbers: before/after volume (m^3), extents (m), components, watertightness, distances.

    ``surface_dist_mean`` / ``_max``: distance (m) from ``cfg.qa_samples`` points on the result
    to the input surface, also relative to the input's largest extent (``*_rel``).
    ``input_coverage``: fraction of input samples within ``2h`` of the result. ``volume_before``
    is None where the input's volume means nothing (open, several bodies, self-intersecting).
    Inputs above ``cfg.max_input_faces`` are measured against their vertex-clustered proxy
    (within half a voxel of them), which the fusion already sampled.
    """
    ov, of, info = out
    extent = float(np.ptp(v, axis=0).max())
    volume = _signed_volume(ov, of)
    qa = {f"{k}_before": val for k, val in before.items()}
    qa.update(faces_after=int(len(of)), vertices_after=int(len(ov)), extents_after=_extents(ov),
              volume_after=volume, components_after=1, watertight_after=True, voxel_m=h, **info)
    if before["volume"]:
        qa["volume_drift"] = abs(volume - before["volume"]) / before["volume"]
    if identical:  # the output is the input: distances are zero by construction
        qa.update(surface_dist_mean=0.0, surface_dist_max=0.0, input_coverage=1.0)
    else:
        rng = np.random.default_rng(_SEED)
        to_input = surface or fusion.SurfaceDistance(v, f, h / 2, 100_000)
        d_out = to_input(fusion.sample_surface(ov, of, cfg.qa_samples, rng)[0])
        # the tree's own samples are area-weighted input samples already: reuse a subset
        pick = rng.choice(len(to_input.samples), min(cfg.qa_samples, len(to_input.samples)), replace=False)
        d_in = fusion.SurfaceDistance(ov, of, h / 2, 100_000)(to_input.samples[pick])
        qa.update(surface_dist_mean=float(d_out.mean()), surface_dist_max=float(d_out.max()),
                  input_coverage=float((d_in <= 2 * h).mean()))
    qa["surface_dist_mean_rel"] = qa["surface_dist_mean"] / extent
    qa["surface_dist_max_rel"] = qa["surface_dist_max"] / extent
    return qa


def _beyond_tolerance(qa: dict, cfg: WatertightConfig) -> str | None:
    """The rejection reason (with the numbers) when a QA number exceeds its tolerance."""
    if qa.get("volume_drift", 0.0) > cfg.max_volume_drift:
        return (f"volume drift {qa['volume_drift']:.1%} > max_volume_drift {cfg.max_volume_drift:.1%} "
                f"({qa['volume_before']:.4g} -> {qa['volume_after']:.4g} m^3, method {qa['method']})")
    if qa["surface_dist_mean_rel"] > cfg.max_surface_dist_rel:
        return (f"mean surface distance {qa['surface_dist_mean']:.3g} m = {qa['surface_dist_mean_rel']:.1%} of the "
                f"largest extent > max_surface_dist_rel {cfg.max_surface_dist_rel:.1%} (method {qa['method']})")
    if qa["input_coverage"] < cfg.min_input_coverage:
        return (f"only {qa['input_coverage']:.0%} of the input surface lies within 2 voxels of the result "
                f"(< min_input_coverage {cfg.min_input_coverage:.0%}; stray or soup geometry?)")
    return None
