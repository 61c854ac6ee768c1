"""Pieces cut from a solid, for instances whose optimum is known (the ``cut`` recipe).

The solid is a box of the bin's footprint, ``[g, Sx - g] x [g, Sy - g] x [0, H]`` with
``H = CutConfig.fill * Sz`` and ``g = CutConfig.gap_m``; it is cut into ``n_pieces`` pieces with
manifold3d, whose volumes sum to the solid's. Each piece is then shrunk about its centroid by the
same small gap, so that the pieces put back where they were cut from rest without touching
(PyBullet's contact margins would push touching pieces apart). Packing all of them is the best
any method can do with these pieces, and the arrangement they were cut from does it, so
``u* = (sum of the pieces' volumes) / (bin volume)`` is the known optimum (slightly below
``fill`` by the gaps). Modes:

* ``planar``: recursive random planar cuts. The piece split next is drawn with probability
  proportional to its volume (``spread = 0``: always the largest); the plane passes through the
  piece's centroid shifted along the plane's normal by up to ``spread`` times half its extent.
* ``voronoi``: the Voronoi cells of ``n_pieces`` seeded points, each cell the box trimmed by the
  bisector half-spaces towards every other point. ``spread`` blends the points from a jittered
  grid (0: cells of similar size) to uniform random points (1: sizes spread widely).
* ``jigsaw``: Voronoi cells, then for a fraction ``tabs`` of the neighbouring pairs a vertical
  box tab centred on their shared face moves the neighbour's material inside it to the other
  piece (one gains a knob, the other a matching notch). Volume moves, it is never created or
  lost, so the pieces still fill the solid exactly, and the pieces are non-convex. Their exact
  convex parts are kept (see :func:`_jigsaw`).

A cut that would leave a piece below ``min_extent_m`` or below ``min_volume_ratio`` of the mean
piece volume, or split one into several bodies, is redrawn (a bounded number of times).
All randomness comes from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from packbench import _libm as libm

__all__ = ["CutPiece", "cut_solid", "CutError"]

#: redraws of one cut before the instance is refused
_MAX_TRIES = 200


class CutError(ValueError):
    """The solid could not be cut as asked (e.g. too many pieces for the minimum piece size)."""


@dataclass(frozen=True, eq=False)
class CutPiece:
    """One piece in the place it was cut from.

    Attributes:
        vertices: (n, 3) float64, metres, in the bin frame (the solid's own coordinates).
        faces: (m, 3) int64.
        volume: m^3.
        convex: whether the piece is convex (planar and Voronoi pieces are; jigsaw ones need not be).
        cut_volume: m^3, the piece as cut, before the gap (see :func:`cut_solid`).
        parts: its exact convex decomposition, ``((vertices (n, 3), faces (m, 3)), ...)`` in the
            same frame (the piece itself when convex).
    """

    vertices: np.ndarray
    faces: np.ndarray
    volume: float
    convex: bool
    cut_volume: float
    parts: tuple = ()


def _box(size: tuple[float, float, float]):
    import manifold3d as m3d

    return m3d.Manifold.cube(tuple(float(s) for s in size))


def _extent_ok(piece, min_extent_m: float) -> bool:
    lo = np.array(piece.bounding_box()[:3])
    hi = np.array(piece.bounding_box()[3:])
    return bool(np.min(hi - lo) >= min_extent_m)


def _one_body(piece) -> bool:
    return (not piece.is_empty()) and len(piece.decompose()) == 1


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _planar(size, n: int, spread: float, min_extent_m: float, min_volume: float, rng: np.random.Generator) -> list:
    """Recursive planar splits of the box into ``n`` pieces (see the module docstring)."""
    pieces = [_box(size)]
    while len(pieces) < n:
        vols = np.array([p.volume() for p in pieces])
        for _ in range(_MAX_TRIES):
            k = int(np.argmax(vols)) if spread <= 0 else int(rng.choice(len(pieces), p=vols / vols.sum()))
            piece = pieces[k]
            bb = np.array(piece.bounding_box())
            centre = np.asarray(_centroid(piece))
            normal = _unit(rng)
            half = 0.5 * float(np.abs(normal) @ (bb[3:] - bb[:3]))
            offset = float(normal @ centre) + spread * half * float(rng.uniform(-1.0, 1.0))
            a, b = piece.split_by_plane(tuple(normal), offset)
            if all(_one_body(x) and x.volume() >= min_volume and _extent_ok(x, min_extent_m) for x in (a, b)):
                pieces[k:k + 1] = [a, b]
                break
        else:
            raise CutError(f"planar: no admissible cut of a {vols[k]:.3g} m^3 piece in {_MAX_TRIES} tries "
                           f"(n_pieces {n} too many for min_extent_m {min_extent_m:g}?)")
    return pieces


def _centroid(piece) -> np.ndarray:
    """Volume centroid (m) of a manifold3d solid: the signed-tetrahedron sum over its triangles."""
    mesh = piece.to_mesh64()
    v = np.asarray(mesh.vert_properties, np.float64)[:, :3]
    t = v[np.asarray(mesh.tri_verts, np.int64).reshape(-1, 3)]
    vol6 = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2]))
    return (vol6[:, None] * t.sum(axis=1)).sum(axis=0) / (4.0 * vol6.sum())


def _seed_points(size, n: int, spread: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` points in the box: a jittered grid blended towards uniform points by ``spread``."""
    size = np.asarray(size, np.float64)
    # grid of about n cells, proportioned like the box
    per = np.maximum(1, np.round(size / math.cbrt(float(np.prod(size)) / n))).astype(int)
    while np.prod(per) < n:
        per[int(np.argmax(size / per))] += 1
    cells = np.stack(np.meshgrid(*[np.arange(k) for k in per], indexing="ij"), -1).reshape(-1, 3)
    cells = cells[rng.choice(len(cells), size=n, replace=False)]
    grid = (cells + rng.uniform(0.25, 0.75, size=(n, 3))) * (size / per)
    free = rng.uniform(0.0, 1.0, size=(n, 3)) * size
    return (1.0 - spread) * grid + spread * free


def _voronoi_cells(size, points: np.ndarray) -> list:
    """The box trimmed to each point's Voronoi cell (bisector half-spaces towards every other point)."""
    cells = []
    for i, p in enumerate(points):
        cell = _box(size)
        for j, q in enumerate(points):
            if i == j:
                continue
            normal = (p - q) / np.linalg.norm(p - q)  # keep the side nearer p (manifold3d wants a unit normal)
            cell = cell.trim_by_plane(tuple(normal), float(normal @ (0.5 * (p + q))))
        cells.append(cell)
    return cells


def _voronoi(size, n, spread, min_extent_m, min_volume, rng) -> tuple[list, np.ndarray]:
    for _ in range(_MAX_TRIES):
        points = _seed_points(size, n, spread, rng)
        cells = _voronoi_cells(size, points)
        if all(_one_body(c) and c.volume() >= min_volume and _extent_ok(c, min_extent_m) for c in cells):
            return cells, points
    raise CutError(f"voronoi: no admissible set of {n} cells in {_MAX_TRIES} draws "
                   f"(n_pieces too many for min_extent_m {min_extent_m:g}?)")


def _shared_face(a, normal: np.ndarray, offset: float, eps: float = 1e-4) -> tuple[np.ndarray, float] | None:
    """Centroid (m) and area (m^2) of cell ``a``'s facet on the plane ``normal . x = offset``.

    ``a`` lies on the side ``normal . x <= offset``; the facet is measured as the sliver of ``a``
    within ``eps`` of the plane (for a Voronoi cell, that facet is the one shared with the
    neighbour across the bisector).
    """
    sliver = a.trim_by_plane(tuple(normal), offset - eps)
    if sliver.is_empty() or sliver.volume() <= 0:
        return None
    return _centroid(sliver), sliver.volume() / eps


def _minus_box(part, c: np.ndarray, u: np.ndarray, v: np.ndarray, d: float, w: float) -> list:
    """Convex ``part`` minus the vertical box ``|u.(x-c)| <= d, |v.(x-c)| <= w`` as disjoint convex slabs.

    ``u`` and ``v`` are horizontal unit vectors, perpendicular; the box spans every height.
    """
    uc, vc = float(u @ c), float(v @ c)
    mid = part.trim_by_plane(tuple(u), uc - d).trim_by_plane(tuple(-u), -(uc + d))
    slabs = [part.trim_by_plane(tuple(-u), -(uc - d)), part.trim_by_plane(tuple(u), uc + d),
             mid.trim_by_plane(tuple(-v), -(vc - w)), mid.trim_by_plane(tuple(v), vc + w)]
    return [x for x in slabs if not x.is_empty() and x.volume() > 0]


def _in_box(part, c: np.ndarray, u: np.ndarray, v: np.ndarray, d: float, w: float):
    uc, vc = float(u @ c), float(v @ c)
    return (part.trim_by_plane(tuple(u), uc - d).trim_by_plane(tuple(-u), -(uc + d))
            .trim_by_plane(tuple(v), vc - w).trim_by_plane(tuple(-v), -(vc + w)))


def _union(parts: list):
    import manifold3d as m3d

    return m3d.Manifold.batch_boolean(parts, m3d.OpType.Add) if len(parts) > 1 else parts[0]


def _jigsaw(size, n, spread, tabs, tab_size, min_extent_m, min_volume, rng, max_parts) -> tuple[list, list]:
    """Voronoi cells exchanging vertical box tabs across a fraction ``tabs`` of their shared faces.

    Each piece is kept as a list of disjoint convex parts (a notch splits a part into slabs, a
    knob is the neighbour's parts inside the box), so its exact convex decomposition is known:
    an approximate one (CoACD's hulls bulge into the notches) would make neighbours overlap.
    Only faces steeper than 60 degrees from horizontal carry a tab (a vertical box through a
    near-horizontal face would cut a hole, not a knob). A tab that would leave a piece with more
    than ``max_parts`` parts is not made: the pipeline merges parts beyond ``decompose.max_hulls``
    into hulls, which would fill the notches.

    Returns:
        ``(pieces, parts)``: the solids and, per piece, its convex parts.
    """
    cells, points = _voronoi(size, n, spread, min_extent_m, min_volume, rng)
    parts = [[c] for c in cells]
    for i in range(n):
        for j in range(i + 1, n):
            if rng.random() >= tabs:
                continue
            normal = points[j] - points[i]
            normal = normal / np.linalg.norm(normal)
            if libm.hypot(normal[0], normal[1]) < math.cos(math.pi / 6):
                continue
            face = _shared_face(cells[i], normal, float(normal @ (0.5 * (points[i] + points[j]))))
            if face is None or face[1] < (4.0 * min_extent_m) ** 2:
                continue  # not neighbours, or a face too small to carry a tab
            centre, area = face
            u = np.array([normal[0], normal[1], 0.0]) / libm.hypot(normal[0], normal[1])
            v = np.array([-u[1], u[0], 0.0])
            half = tab_size * np.sqrt(area)  # half-width along the face; as deep on either side
            gain, lose = (i, j) if rng.random() < 0.5 else (j, i)
            moved = [x for x in (_in_box(p, centre, u, v, half, half) for p in parts[lose])
                     if not x.is_empty() and x.volume() > 0]
            if not moved:
                continue
            left = [q for p in parts[lose] for q in _minus_box(p, centre, u, v, half, half)]
            got = parts[gain] + moved
            if not left or len(left) > max_parts or len(got) > max_parts:
                continue
            a, b = _union(got), _union(left)
            if all(_one_body(x) and x.volume() >= min_volume and _extent_ok(x, min_extent_m) for x in (a, b)) \
                    and a.genus() == 0 and b.genus() == 0:
                cells[gain], cells[lose], parts[gain], parts[lose] = a, b, got, left
    return cells, parts


def cut_solid(size: tuple[float, float, float], mode: str, n_pieces: int, rng: np.random.Generator, *,
              spread: float = 0.5, tabs: float = 0.5, tab_size: float = 0.2, min_extent_m: float = 0.01,
              min_volume_ratio: float = 0.1, gap_m: float = 0.0, max_parts: int = 16) -> list[CutPiece]:
    """Cut the box ``[0, size]`` into ``n_pieces`` pieces (see the module docstring for the modes).

    Args:
        size: (Sx, Sy, H) of the solid, metres.
        mode: ``planar``, ``voronoi`` or ``jigsaw``.
        n_pieces: number of pieces (>= 1).
        rng: the only source of randomness.
        spread: size spread in [0, 1] (0: similar sizes).
        tabs: jigsaw only: probability that a neighbouring pair exchanges a tab (how non-convex).
        tab_size: jigsaw only: tab half-width (and half-depth) over the square root of the shared face's area.
        min_extent_m: smallest admissible AABB side of a piece, metres.
        min_volume_ratio: smallest admissible piece volume over the mean piece volume.
        gap_m: each piece is then scaled about its centroid so that its smallest AABB side loses
            ``gap_m`` metres: pieces put back no longer touch, so the simulator's contact margins
            do not push them apart. 0 keeps the exact cut.
        max_parts: jigsaw only: most convex parts per piece (``decompose.max_hulls``).

    Returns:
        the pieces in the bin frame. ``cut_volume`` sums to ``prod(size)`` (up to float rounding);
        ``volume`` is the piece as returned (smaller by the gap).

    Raises:
        CutError: an unknown mode, or no admissible cut within the redraw budget.
    """
    from packbench.build.procedural import manifold_to_arrays

    if mode not in ("planar", "voronoi", "jigsaw"):
        raise CutError(f"cut mode {mode!r} is not one of planar, voronoi, jigsaw")
    if int(n_pieces) < 1:
        raise CutError(f"n_pieces must be >= 1, got {n_pieces}")
    min_volume = min_volume_ratio * float(np.prod(size)) / n_pieces
    if mode == "planar":
        solids = _planar(size, n_pieces, spread, min_extent_m, min_volume, rng)
        parts = [[x] for x in solids]
    elif mode == "voronoi":
        solids = _voronoi(size, n_pieces, spread, min_extent_m, min_volume, rng)[0]
        parts = [[x] for x in solids]
    else:
        solids, parts = _jigsaw(size, n_pieces, spread, tabs, tab_size, min_extent_m, min_volume, rng, max_parts)
    out = []
    for s, ps in zip(solids, parts):
        hull = s.hull()
        convex = bool(hull.volume() - s.volume() <= 1e-9 * hull.volume())
        cut_volume = float(s.volume())
        if gap_m > 0:
            bb = np.asarray(s.bounding_box())
            k = 1.0 - gap_m / float(np.min(bb[3:] - bb[:3]))
            c = tuple(_centroid(s))
            neg = tuple(-x for x in c)
            s = s.translate(neg).scale((k, k, k)).translate(c)
            ps = [p.translate(neg).scale((k, k, k)).translate(c) for p in ps]
        v, f = manifold_to_arrays(s)
        out.append(CutPiece(v, f, float(s.volume()), convex, cut_volume, tuple(manifold_to_arrays(p) for p in ps)))
    return out


def piece_name(instance: int, piece: int) -> str:
    """Object id of piece ``piece`` of instance ``instance``: ``cut0003_07``."""
    return f"cut{instance:04d}_{piece:02d}"


def instance_rng(seed: int, instance: int) -> np.random.Generator:
    """The generator of instance ``instance``'s cut: it depends only on (seed, instance)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(3, int(instance))))


def cut_shapes(cfg, limit: int | None = None) -> list:
    """Every instance's pieces as :class:`~packbench.types.Shape` objects, for the prepare pipeline.

    Args:
        cfg: the resolved :class:`~packbench.config.PrepareConfig` (``cut``, ``container``,
            ``scale.min_extent_m``, ``decompose.max_hulls``, ``seed``).
        limit: at most this many instances (None: ``cfg.cut.n_instances``).

    Returns:
        shapes in the solid's coordinates (bin frame, metres), each with its exact convex parts
        (the piece itself when convex), which the pipeline takes as a source's own parts instead
        of approximating them with CoACD; with ``cut.arrival: cut`` each also keeps its cut
        orientation as a pose (:attr:`~packbench.types.Shape.source_orientation`). Each provenance records the instance,
        the piece, its volume and AABB in the solid, which place it back
        (:mod:`packbench.build.certificate`).

    Raises:
        CutError: an instance could not be cut (see :func:`cut_solid`).
    """
    from packbench.build.procedural import PROCEDURAL_LICENCE
    from packbench.types import Shape

    c = cfg.cut
    # inset by the gap from the walls, for the same reason as between pieces
    size = (cfg.container.sx - 2 * c.gap_m, cfg.container.sy - 2 * c.gap_m, c.fill * cfg.container.sz)
    shift = np.array([c.gap_m, c.gap_m, 0.0])
    n_inst = c.n_instances if limit is None else min(c.n_instances, int(limit))
    out = []
    for i in range(n_inst):
        pieces = cut_solid(size, c.mode, c.n_pieces, instance_rng(cfg.seed, i), spread=c.spread, tabs=c.tabs,
                           tab_size=c.tab_size, min_extent_m=cfg.scale.min_extent_m,
                           min_volume_ratio=c.min_volume_ratio, gap_m=c.gap_m, max_parts=cfg.decompose.max_hulls)
        for k, p in enumerate(pieces):
            v = p.vertices + shift
            prov = {"kind": "procedural", "generator": f"cut.{c.mode}", "seed": int(cfg.seed),
                    "params": {"instance": i, "piece": k, "n_pieces": len(pieces), "volume_m3": p.volume,
                               "cut_volume_m3": p.cut_volume, "solid_m": list(size), "convex": p.convex,
                               "aabb_min_m": v.min(axis=0).tolist(), "aabb_max_m": v.max(axis=0).tolist()}}
            out.append(Shape(piece_name(i, k), v, p.faces, prov, PROCEDURAL_LICENCE,
                             tuple((pv + shift, pf) for pv, pf in p.parts),
                             source_orientation=c.arrival == "cut"))
    return out
