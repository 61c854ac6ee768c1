"""Depth-fusion and voxel-fill reconstruction behind :mod:`packbench.build.watertight`.

:func:`reconstruct` turns any triangle set (open, non-manifold, self-intersecting) into a
closed manifold on a grid of pitch ``h``:

1. inputs above ``cfg.max_input_faces`` are vertex-clustered at ``h/2``;
2. every connected set of boundary edges is capped by a fan from its centroid (only for
   rendering: a scan missing its bottom must not let cameras look inside);
3. ``tsdf``: orthographic depth maps are ray cast (embree) from ``cfg.n_views`` directions on a
   Fibonacci sphere; a grid point is *outside* when any view sees it in free space (space
   carving: cavities no camera sees are filled; a bowl's concavity is seen from above and
   kept). ``voxel``: cells holding surface samples plus what they enclose are inside;
4. ``tsdf`` field: ± the unsigned distance to the capped input (KD-tree on dense samples) with
   the carving's sign, exact distances only where the sign changes; ``voxel`` field: the
   smoothed ±1 occupancy (outward bias of about half a voxel);
5. marching cubes (scikit-image, Lewiner) and manifold3d. To meet the face budget, manifold3d's
   ``simplify`` is tried at tolerances up to one pitch; when that is not enough the surface is
   re-extracted from every k-th grid point (k = 2, 3, 4) — manifold3d's simplify is no quadric
   decimator and produces junk at larger tolerances, so we never push it beyond a pitch.

Orthographic cameras are our choice (Stutz & Geiger used perspective renders): they cover the
grid uniformly and need no near plane. All lengths are metres.
"""

from __future__ import annotations

import numpy as np

from packbench import _libm as libm

__all__ = ["reconstruct", "simplify_to_budget", "sample_surface", "cluster", "areas", "to_manifold",
           "SurfaceDistance", "FusionError", "EmptyReconstruction"]

_PAD = 2  # empty grid layers around the object, so marching cubes always closes the surface
_SEED = 0  # sampling is seeded: the same mesh always gives the same field and QA numbers


class FusionError(ValueError):
    """The reconstruction failed; the message is the reason."""


class EmptyReconstruction(FusionError):
    """No grid point ended inside: the input encloses no volume."""


def areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) triangle areas in m^2 of vertices (V, 3) and faces (F, 3)."""
    t = v[f]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def sample_surface(v: np.ndarray, f: np.ndarray, n: int, rng: np.random.Generator,
                   area: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform surface samples.

    Args:
        v: (V, 3) float64 vertices, metres.
        f: (F, 3) int faces.
        n: number of samples.
        rng: the generator (the only randomness used).
        area: (F,) face areas when already known (saves a pass over a big mesh).

    Returns:
        points (n, 3) float64 and the index (n,) of the face each lies on.
    """
    area = areas(v, f) if area is None else area
    idx = np.searchsorted(np.cumsum(area), rng.random(n) * area.sum()).clip(0, len(f) - 1)
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = v[f[idx]]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0]), idx


class SurfaceDistance:
    """Unsigned distance (metres) to a surface, from a KD-tree on area-weighted samples.

    Samples are spaced about ``spacing`` apart (at most ``max_samples``); the distance
    overestimates the true one by well under ``spacing`` near the surface.
    """

    def __init__(self, v: np.ndarray, f: np.ndarray, spacing: float, max_samples: int = 300_000):
        from scipy.spatial import cKDTree

        area = areas(v, f)
        n = int(np.clip(area.sum() / spacing**2, 10_000, max_samples))
        self.samples, _ = sample_surface(v, f, n, np.random.default_rng(_SEED), area)
        self.tree = cKDTree(self.samples)

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """(n,) distances in metres of the (n, 3) points ``pts`` to the nearest sample."""
        return self.tree.query(pts, workers=1)[0]


class _MinDistance:
    """Distance to the union of two sampled surfaces (the input and its hole caps)."""

    def __init__(self, *parts: SurfaceDistance):
        self.parts = parts

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        return np.minimum.reduce([p(pts) for p in self.parts])


def to_manifold(v: np.ndarray, f: np.ndarray):
    """A manifold3d.Manifold of a mesh (status is not checked here)."""
    import manifold3d as m3d

    # copies: nanobind refuses read-only arrays (and manifold3d returns read-only ones)
    return m3d.Manifold(m3d.Mesh64(np.array(v, np.float64, order="C"), np.array(f, np.uint64, order="C")))


def simplify_to_budget(man, budget: int, pitch: float):
    """manifold3d ``simplify`` at 0.25, 0.5, 1 pitch; the first result within ``budget``.

    Returns ``(manifold, tolerance_m)``; the last try when none fits (never beyond a pitch).
    """
    if man.num_tri() <= budget:
        return man, 0.0
    for tol in (0.25 * pitch, 0.5 * pitch, pitch):
        out = man.simplify(tol)
        if out.num_tri() <= budget:
            break
    return out, tol


def reconstruct(v: np.ndarray, f: np.ndarray, h: float, cfg, method: str):
    """Closed manifold of the input's enclosed volume (module docstring).

    Args:
        v: (V, 3) float64 vertices, metres.
        f: (F, 3) int64 faces.
        h: grid pitch, metres.
        cfg: :class:`packbench.config.WatertightConfig` (n_views, face_budget, max_input_faces).
        method: ``tsdf`` or ``voxel``.

    Returns:
        ``(manifold3d.Manifold, info, distance)``: info ``{"holes_capped", "clustered_faces",
        "pitch_m", "simplify_tol_m"}``; ``distance`` a :class:`SurfaceDistance` to the
        (clustered) input without its caps, for QA.

    Raises:
        EmptyReconstruction: nothing is enclosed (a soup of stray triangles, an open sheet).
    """
    info = {}
    if len(f) > cfg.max_input_faces:
        v, f = cluster(v, f, 0.5 * h)
        info["clustered_faces"] = int(len(f))
    cv, cf = _caps(v, f)
    info["holes_capped"] = int(len(cv) - len(v))
    lo = v.min(0) - _PAD * h
    dims = tuple(int(x) for x in np.ceil(np.ptp(v, axis=0) / h) + 2 * _PAD + 1)
    to_input = SurfaceDistance(v, f, h / 2)
    caps = SurfaceDistance(cv, cf[len(f):], h / 2) if len(cf) > len(f) else None
    if method == "tsdf":
        inside = _carve(cv, cf, lo, h, dims, cfg.n_views)
    else:
        samples = [to_input.samples] + ([caps.samples] if caps else [])
        inside = _fill(np.concatenate(samples), lo, h, dims)
    if not inside.any():
        raise EmptyReconstruction(
            "reconstruction is empty: the input encloses no volume (triangle soup or open sheet?)")
    dist = None if method == "voxel" else (to_input if caps is None else _MinDistance(to_input, caps))
    man = None
    for k in (1, 2, 3, 4):  # coarser re-extraction when simplify cannot meet the budget
        try:
            man, tol = simplify_to_budget(_extract(inside[::k, ::k, ::k], lo, k * h, dist), cfg.face_budget, k * h)
        except FusionError as exc:  # an odd marching-cubes configuration: a coarser grid avoids it
            info.setdefault("extraction_retries", []).append(f"pitch {k * h:.3g} m: {exc}")
            continue
        if man.num_tri() <= cfg.face_budget:
            break
    if man is None:
        raise FusionError(f"no manifold surface at any pitch: {info['extraction_retries']}")
    info.update(pitch_m=k * h, simplify_tol_m=tol)
    return man, info, to_input


def cluster(v: np.ndarray, f: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: one vertex (the mean) per cell of side ``pitch``; drops collapsed faces.

    Duplicate faces are kept on purpose: a face collapsing onto an edge removes two uses of
    it, so every edge of a closed input keeps an even use count and no false boundary (which
    :func:`_caps` would fan over) appears; de-duplicating folds would break that parity.
    """
    key = np.floor((v - v.min(0)) / pitch).astype(np.int64)
    key = (key[:, 0] * (key[:, 1].max() + 1) + key[:, 1]) * (key[:, 2].max() + 1) + key[:, 2]
    _, inv = np.unique(key, return_inverse=True)
    inv = inv.ravel()
    counts = np.bincount(inv)
    nv = np.stack([np.bincount(inv, weights=v[:, i]) for i in range(3)], 1) / counts[:, None]
    nf = inv[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    return nv, nf


def _caps(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Append a fan from its centroid over every connected set of boundary edges.

    Only used for rendering and distances, so fan orientation and overlaps do not matter; a
    hole's fan occludes the hole, so cameras cannot see (and carve) through it. Boundary means
    an *odd* number of uses (the mod-2 boundary): after vertex clustering a rim edge can merge
    with an interior edge (3 uses), and counting only single uses would break the rim into
    open chains whose fans leave the hole half open. Mod-2 boundaries are closed loops.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, first, counts = np.unique(e[:, 0] * len(v) + e[:, 1], return_index=True, return_counts=True)
    border = e[first[counts % 2 == 1]]
    if not len(border):
        return v, f
    graph = coo_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(len(v), len(v)))
    _, lab = connected_components(graph, directed=False)
    loops, loop_of_edge = np.unique(lab[border[:, 0]], return_inverse=True)
    ends = np.concatenate([border[:, 0], border[:, 1]])
    owner = np.tile(loop_of_edge.ravel(), 2)
    centroid = np.stack([np.bincount(owner, weights=v[ends, i]) for i in range(3)], 1)
    centroid /= np.bincount(owner, minlength=len(loops))[:, None]
    fan = np.column_stack([border, len(v) + loop_of_edge.ravel()])
    return np.concatenate([v, centroid]), np.concatenate([f, fan])


def _fibonacci(n: int) -> np.ndarray:
    """(n, 3) unit directions spread evenly over the sphere."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * libm.cos(phi), r * libm.sin(phi), z])


def _grid_axes(lo: np.ndarray, h: float, dims: tuple[int, ...]) -> list[np.ndarray]:
    return [lo[i] + h * np.arange(dims[i]) for i in range(3)]


def _carve(v: np.ndarray, f: np.ndarray, lo: np.ndarray, h: float, dims: tuple[int, ...], n_views: int) -> np.ndarray:
    """Space carving: (dims) bool, True where no view sees the grid point in free space.

    A point is free for a view when it lies in front of the *nearest* of the four depth pixels
    around its projection: conservative near silhouettes and steep slopes, so interior points
    next to the surface are not carved by pixel aliasing. Pixels have the grid pitch ``h``.
    """
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    centre = 0.5 * (v.min(0) + v.max(0))
    radius = 0.5 * h * float(np.linalg.norm(np.array(dims) - 1)) + h
    npx = int(np.ceil(2 * radius / h)) + 2
    half = (npx - 1) / 2
    gu, gv = ((a.reshape(-1, 1) - half) * h for a in np.meshgrid(np.arange(npx), np.arange(npx), indexing="ij"))
    # one contiguous float32 column per axis: three axpy's beat an (n,3)@(3,3) BLAS call here
    axes = [(a - c).astype(np.float32) for a, c in zip(_grid_axes(lo, h, dims), centre)]
    xyz = [np.broadcast_to(a.reshape([-1 if i == j else 1 for j in range(3)]), dims).ravel()
           for i, a in enumerate(axes)]
    alive = np.arange(xyz[0].size)
    corners = np.array(np.meshgrid(*zip(v.min(0), v.max(0)), indexing="ij")).reshape(3, -1).T - centre
    for d in _fibonacci(n_views):
        e1 = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        # rays only where the object's bounding box projects (about half of the square)
        cu, cw = corners @ e1 / h + half, corners @ e2 / h + half
        ray = ((gu >= (np.floor(cu.min()) - 1 - half) * h) & (gu <= (np.ceil(cu.max()) + 1 - half) * h)
               & (gv >= (np.floor(cw.min()) - 1 - half) * h) & (gv <= (np.ceil(cw.max()) + 1 - half) * h)).ravel()
        origins = centre + radius * d + gu[ray] * e1 + gv[ray] * e2
        depth = np.full(npx * npx, np.inf, np.float32)
        loc, ir, _ = mesh.ray.intersects_location(origins, np.tile(-d, (len(origins), 1)), multiple_hits=False)
        depth[np.flatnonzero(ray)[ir]] = np.einsum("ij,j->i", origins[ir] - loc, d)
        depth = depth.reshape(npx, npx)
        near = np.full_like(depth, -np.inf)  # min over each pixel's 2x2 block, once per view
        near[:-1, :-1] = np.minimum(np.minimum(depth[:-1, :-1], depth[1:, :-1]),
                                    np.minimum(depth[:-1, 1:], depth[1:, 1:]))
        u, w, z = (_dot(xyz, a) for a in (e1 / h, e2 / h, d))
        cell = (u + half).astype(np.int32) * npx + (w + half).astype(np.int32)
        free = radius - z < near.ravel()[cell] - 0.05 * h  # 0.05 h: points on the surface stay in
        if free.any():
            keep = ~free
            alive, xyz = alive[keep], [c[keep] for c in xyz]
    inside = np.zeros(int(np.prod(dims)), bool)
    inside[alive] = True
    return _clear_border(inside.reshape(dims))


def _dot(xyz: list[np.ndarray], a: np.ndarray) -> np.ndarray:
    return xyz[0] * np.float32(a[0]) + xyz[1] * np.float32(a[1]) + xyz[2] * np.float32(a[2])


def _clear_border(mask: np.ndarray) -> np.ndarray:
    mask[[0, -1]] = False
    mask[:, [0, -1]] = False
    mask[:, :, [0, -1]] = False
    return mask


def _fill(samples: np.ndarray, lo: np.ndarray, h: float, dims: tuple[int, ...]) -> np.ndarray:
    """Voxel backend: grid points whose cell holds a surface sample, plus what they enclose.

    Random samples leave the odd empty cell, through which a flood fill would leak; filling the
    one-voxel dilation and eroding it back closes such pinholes.
    """
    from scipy.ndimage import binary_dilation, binary_erosion, binary_fill_holes

    idx = np.clip(np.rint((samples - lo) / h).astype(np.int64), 0, np.array(dims) - 1)
    occ = np.zeros(dims, bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return _clear_border(binary_erosion(binary_fill_holes(binary_dilation(occ)), border_value=0) | occ)


def _field(inside: np.ndarray, lo: np.ndarray, h: float, dist) -> np.ndarray:
    """Signed field, negative inside.

    ± ``dist(points)`` (metres) with the sign of ``inside`` where the sign changes, or, with
    ``dist=None``, the smoothed ±1 occupancy.
    """
    if dist is None:
        from scipy.ndimage import gaussian_filter

        return gaussian_filter(np.where(inside, -1.0, 1.0).astype(np.float32), 0.75)
    field = np.where(inside, -3.0 * h, 3.0 * h).astype(np.float32)
    band = np.zeros_like(inside)
    for ax in range(3):  # both ends of every grid edge whose sign changes
        change = np.diff(inside, axis=ax)
        lower, upper = [slice(None)] * 3, [slice(None)] * 3
        lower[ax], upper[ax] = slice(None, -1), slice(1, None)
        band[tuple(lower)] |= change
        band[tuple(upper)] |= change
    idx = np.nonzero(band)
    d = np.clip(dist(lo + h * np.column_stack(idx)), 1e-3 * h, 3.0 * h)  # the floor keeps the sign
    field[idx] = np.where(inside[idx], -d, d)
    return field


def _extract(inside: np.ndarray, lo: np.ndarray, h: float, dist):
    """Marching cubes of the field on a grid with origin ``lo`` and pitch ``h``; a Manifold."""
    import manifold3d as m3d
    from skimage.measure import marching_cubes

    if not inside.any():  # a subsampled grid can miss a thin object entirely
        raise EmptyReconstruction(f"no grid point inside at pitch {h:.3g} m")
    inside = np.pad(inside, 1)  # a subsampled grid may end inside the object: re-pad
    lo = lo - h
    mv, mf, _, _ = marching_cubes(_field(inside, lo, h, dist), 0.0, spacing=(h, h, h), allow_degenerate=False)
    mv = mv.astype(np.float64) + lo
    mf = mf.astype(np.int64)
    t = mv[mf]
    if np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() < 0:
        mf = mf[:, ::-1]  # scikit-image's winding depends on the field's sign convention
    man = to_manifold(mv, mf)
    if man.status() != m3d.Error.NoError:
        raise FusionError(f"marching cubes gave a non-manifold surface ({man.status()})")
    return man
