"""Candidate placements: landing heights and convex vertices of feasible regions (docs/method/candidates.md).

For every in-plane rotation ``theta_r`` (with the object's :class:`~packbench.env.heightmap.ObjectMaps`
for it) the pipeline is:

1. FLB positions on the heightmap grid every ``dg`` cells. **The far boundary positions**
   ``nx - w`` and ``ny - l`` **are always added** when the stride misses them: without them an
   object could never be pushed flush against the +x / +y walls, and up to ``dg - 1`` cells of
   every row would be unreachable — the wasted space would depend on the object's width modulo
   ``dg``. The subsampled grid is then uniform except for that last step, and connectivity
   treats the boundary position as the next grid neighbour.
2. Landing heights ``lz`` (see :func:`landing_heights`); infeasible positions (``lz + height``
   above the container top) are ``inf``. Footprints never leave the bin by construction.
3. 4-connected regions on the subsampled grid, two neighbours joined when
   ``|lz - lz'| <= dz`` (+1 µm, so exact 1 cm steps of a box scene join deterministically despite
   float32 rounding). This is graph connectivity, not a height quantisation.
4. Each region's contours, outer and holes (Suzuki-Abe via ``cv2.findContours``), simplified by
   Ramer-Douglas-Peucker with ``RDP_EPSILON`` grid steps, keeping the vertices that are convex
   *as seen from the region*: on the outer contour the convex corners, on a hole contour the
   corners where the region pokes into the hole (a reflex corner of the hole, e.g. the inner
   corner of an L-shaped obstacle, is a place the object is pushed tight in two directions);
   spur tips (the contour reverses) count as convex, so a single cell gives itself and a line
   its endpoints. Polygons of at most 2 vertices keep both. As with any RDP at ~1 step, a
   notch only one grid step deep (a 1-step nook of an obstacle) is simplified away.
5. Pool over rotations, dedupe ``(rotation, x, y)``, sort by ``lz`` ascending with ties broken
   by rotation index, then x, then y; keep the first ``N``; pad with zero rows, masked out.

Speed: every stage is vectorised over rotations and regions; all regions are traced in one
``findContours`` call on a mosaic of per-region tiles, so there is no per-region Python work
except one ``approxPolyDP`` per contour. See ``benchmarks/candidates.py`` for measurements.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from packbench.config import EnvConfig
from packbench.env.heightmap import ObjectMaps
from packbench.types import Candidates

__all__ = [
    "RDP_EPSILON",
    "grid_positions",
    "landing_heights",
    "landing_heights_at",
    "generate_candidates",
    "resolution_complete",
]

#: RDP tolerance in subsampled-grid steps. Just under 1/√2: a 2 x n block of positions keeps
#: its 4 corners (with 1.0 it collapses to a diagonal), while single-step staircase jaggies of
#: slopes up to 1:2 (deviation 0.45) are still smoothed away.
RDP_EPSILON = 0.7
#: Slack added to ``dz``, metres (float32 rounding of cm steps). The container-top test uses the
#: environment's ``bounds_tol_m`` instead: one tolerance for the candidate filter and the
#: out-of-bin test.
HEIGHT_TOL_M = 1e-6


def grid_positions(n: int, w: int, dg: int) -> np.ndarray:
    """FLB positions ``0, dg, 2dg, ... <= n - w`` plus ``n - w`` itself (see module docstring).

    Args:
        n: heightmap cells along the axis.
        w: object footprint cells along the axis.
        dg: stride in cells (>= 1).

    Returns:
        (g,) int64 ascending positions; empty when the object is wider than the bin.
    """
    if dg < 1:
        raise ValueError(f"grid_positions: stride dg must be >= 1, got {dg}")
    last = n - w
    if last < 0:
        return np.zeros(0, dtype=np.int64)
    xs = np.arange(0, last + 1, dg, dtype=np.int64)
    if xs[-1] != last:
        xs = np.append(xs, last)
    return xs


def landing_heights(H: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """Landing height of every FLB position: a max-plus correlation.

    ``lz[x, y] = max(0, max_{(i, j): bottom finite} H[x + i, y + j] - bottom[i, j])`` — the
    lowest height at which the object's bottom surface clears the height field.

    Args:
        H: (nx, ny) float32 container heightmap, metres.
        bottom: (w, l) float32 object bottom map, metres, ``+inf`` outside the footprint.

    Returns:
        (nx - w + 1, ny - l + 1) float32 metres (empty along an axis where the object is wider).
    """
    nx, ny = H.shape
    w, l = bottom.shape
    return landing_heights_at(H, bottom, np.arange(max(nx - w + 1, 0)), np.arange(max(ny - l + 1, 0)))


def landing_heights_at(H: np.ndarray, bottom: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Landing heights at the grid of FLB positions ``xs x ys`` (cells); see :func:`landing_heights`.

    Returns:
        (len(xs), len(ys)) float32 metres.

    Raises:
        ValueError: when a footprint at one of the positions would leave the map.
    """
    xs, ys = np.asarray(xs, dtype=np.int64), np.asarray(ys, dtype=np.int64)
    (nx, ny), (w, l) = H.shape, bottom.shape
    if (len(xs) and (xs.min() < 0 or xs.max() + w > nx)) or (len(ys) and (ys.min() < 0 or ys.max() + l > ny)):
        raise ValueError(f"landing heights: a {w}x{l} footprint at the given positions leaves the {nx}x{ny} map")
    idx, bv = _gather_indices(bottom, xs, ys, ny)
    return _max_plus(H, idx, bv).reshape(len(xs), len(ys))


def _gather_indices(bottom: np.ndarray, xs: np.ndarray, ys: np.ndarray, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """K-major flat indices (K, G) of footprint cells at each position, and (K, 1) bottoms."""
    fi, fj = np.nonzero(np.isfinite(bottom))
    if len(fi) == 0:
        raise ValueError("landing heights: the object's bottom map covers no cell")
    base = (xs[:, None] * ny + ys[None, :]).reshape(-1)
    return (fi * ny + fj)[:, None] + base[None, :], bottom[fi, fj].astype(np.float32)[:, None]


def _max_plus(H: np.ndarray, idx: np.ndarray, bv: np.ndarray) -> np.ndarray:
    # K-major layout so the reduction runs over contiguous rows (measured 1.5-2x faster than a
    # strided sliding-window max, 10-20x faster than a per-cell slice loop at 15x15 cells, and
    # 2x faster than scipy's grey_dilation). Index plans are not cached: building them costs
    # about as much as the gather itself, and they would take ~0.7 MB per pose.
    if idx.shape[1] == 0:
        return np.zeros(0, dtype=np.float32)
    v = np.ascontiguousarray(H, dtype=np.float32).ravel().take(idx)
    v -= bv
    return np.maximum(v.max(0), 0.0)


def _check_inputs(H: np.ndarray, maps: list[ObjectMaps], thetas: np.ndarray, cfg: EnvConfig) -> None:
    if H.ndim != 2:
        raise ValueError(f"candidates: heightmap must be (nx, ny), got shape {H.shape}")
    expect = cfg.container.grid_shape(cfg.dh)
    if tuple(H.shape) != tuple(expect):
        raise ValueError(
            f"candidates: heightmap shape {H.shape} does not match the container grid {expect} at dh={cfg.dh}")
    if len(maps) != len(thetas) or len(maps) == 0:
        raise ValueError(f"candidates: need one ObjectMaps per rotation, got {len(maps)} maps for {len(thetas)} angles")
    for r, m in enumerate(maps):
        if abs(m.dh - cfg.dh) > 1e-12:
            raise ValueError(f"candidates: maps of rotation {r} were made at dh={m.dh}, config has dh={cfg.dh}")
        if abs(m.theta - float(thetas[r])) > 1e-9:
            raise ValueError(
                f"candidates: maps of rotation {r} were made at theta={m.theta:.6f}, not {float(thetas[r]):.6f}")


def _rotation_grids(H: np.ndarray, maps: list[ObjectMaps], cfg: EnvConfig):
    """Per rotation: grid positions and lz on the subsampled grid, padded into (R, GX, GY)."""
    nx, ny = H.shape
    grids = [(grid_positions(nx, m.shape[0], cfg.dg), grid_positions(ny, m.shape[1], cfg.dg)) for m in maps]
    gx = max(1, max(len(xs) for xs, _ in grids))
    gy = max(1, max(len(ys) for _, ys in grids))
    R = len(maps)
    L = np.full((R, gx, gy), np.inf, dtype=np.float32)
    XS = np.full((R, gx), -1, dtype=np.int64)
    YS = np.full((R, gy), -1, dtype=np.int64)
    top = cfg.container.sz + cfg.bounds_tol_m
    for r, (m, (xs, ys)) in enumerate(zip(maps, grids)):
        if len(xs) == 0 or len(ys) == 0:
            continue
        lz = landing_heights_at(H, m.bottom, xs, ys)
        lz[lz + np.float32(m.height) > top] = np.inf
        L[r, : len(xs), : len(ys)] = lz
        XS[r, : len(xs)] = xs
        YS[r, : len(ys)] = ys
    return L, XS, YS


def _label_regions(L: np.ndarray, dz: float):
    """4-connected regions of finite cells joined when |Δlz| <= dz, for all rotations at once.

    The grid is upsampled 2x: cells at even pixels, a joining edge as the odd pixel between two
    cells, so one ``cv2.connectedComponentsWithStats`` call on a binary image labels the graph.
    The last row/column of each rotation's block stays 0 and separates the blocks.

    Returns:
        ``(labels (R, GX, GY) int32, 0 = infeasible; stats (n, 5) in upsampled pixels)``.
    """
    import cv2

    R, gx, gy = L.shape
    fin = np.isfinite(L)
    tol = dz + HEIGHT_TOL_M
    U = np.zeros((R, 2 * gx, 2 * gy), dtype=np.uint8)
    U[:, ::2, ::2] = fin
    with np.errstate(invalid="ignore"):
        U[:, 1:-1:2, ::2] = fin[:, 1:] & fin[:, :-1] & (np.abs(L[:, 1:] - L[:, :-1]) <= tol)
        U[:, ::2, 1:-1:2] = fin[:, :, 1:] & fin[:, :, :-1] & (np.abs(L[:, :, 1:] - L[:, :, :-1]) <= tol)
    _, lab, stats, _ = cv2.connectedComponentsWithStats(U.reshape(R * 2 * gx, 2 * gy), connectivity=4, ltype=cv2.CV_32S)
    return lab.reshape(R, 2 * gx, 2 * gy)[:, ::2, ::2], stats


def _region_vertices(labels: np.ndarray, stats: np.ndarray, eps: float) -> np.ndarray:
    """Flat indices into (R, GX, GY) of every region's kept contour vertices (see module doc)."""
    import cv2

    R, gx, gy = labels.shape
    n = len(stats)
    count = np.bincount(labels.ravel(), minlength=n)
    count[0] = 0
    flat_lab = labels.ravel()
    # Single-cell regions are their own (only) candidate; no tracing needed.
    single = count == 1
    out = [np.flatnonzero(single[flat_lab] & (flat_lab > 0))]
    multi = np.flatnonzero(count > 1)
    if len(multi):
        top, left = stats[multi, cv2.CC_STAT_TOP], stats[multi, cv2.CC_STAT_LEFT]
        ni = (stats[multi, cv2.CC_STAT_HEIGHT] + 1) // 2
        nj = (stats[multi, cv2.CC_STAT_WIDTH] + 1) // 2
        rr, i0, j0 = top // (2 * gx), (top % (2 * gx)) // 2, left // 2
        # Mosaic: one tile per region, side by side, separated by a zero column.
        off = 1 + np.concatenate([[0], np.cumsum(nj + 1)[:-1]])
        slot = np.full(n, -1, dtype=np.int64)
        slot[multi] = np.arange(len(multi))
        cells = np.flatnonzero(slot[flat_lab] >= 0)
        k = slot[flat_lab[cells]]
        _, ci, cj = np.unravel_index(cells, labels.shape)
        canvas = np.zeros((int(ni.max()) + 2, int(off[-1] + nj[-1] + 1)), dtype=np.uint8)
        canvas[1 + ci - i0[k], off[k] + cj - j0[k]] = 255
        contours, _ = cv2.findContours(canvas, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        polys = [cv2.approxPolyDP(c, eps, True).reshape(-1, 2) for c in contours]
        pts = _convex_points(polys)
        if len(pts):
            kk = np.searchsorted(off, pts[:, 0], side="right") - 1
            i = pts[:, 1] - 1 + i0[kk]
            j = pts[:, 0] - off[kk] + j0[kk]
            out.append((rr[kk] * gx + i) * gy + j)
    return np.concatenate(out)


def _convex_points(polys: list[np.ndarray]) -> np.ndarray:
    """Vertices convex from the foreground side, over all polygons at once.

    OpenCV traces every border (outer and hole) with the foreground on the same side, so in
    (col, row) image coordinates a corner convex from the region has a negative turn cross
    product, on outer and hole contours alike. A reversal (cross 0, backwards) is a spur tip.
    """
    if not polys:
        return np.zeros((0, 2), dtype=np.int64)
    lens = np.array([len(p) for p in polys])
    P = np.concatenate(polys).astype(np.int64)
    start = np.repeat(np.cumsum(lens) - lens, lens)
    ln = np.repeat(lens, lens)
    pos = np.arange(len(P)) - start
    prev = P[start + (pos - 1) % ln]
    nxt = P[start + (pos + 1) % ln]
    d1, d2 = P - prev, nxt - P
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    dot = (d1 * d2).sum(1)
    keep = (ln <= 2) | (cross < 0) | ((cross == 0) & (dot < 0))
    return P[keep]


def _pack(rows: np.ndarray, rot: np.ndarray, cell: np.ndarray, n_rows: int | None) -> Candidates:
    """Build :class:`Candidates` from sorted (k, 4) rows, padding to ``n_rows`` (None: k)."""
    k = len(rows) if n_rows is None else min(len(rows), n_rows)
    n = k if n_rows is None else n_rows
    actions = np.zeros((n, 4), dtype=np.float32)
    actions[:k] = rows[:k]
    mask = np.zeros(n, dtype=bool)
    mask[:k] = True
    rot_index = np.full(n, -1, dtype=np.int16)
    rot_index[:k] = rot[:k]
    cells = np.full((n, 2), -1, dtype=np.int16)
    cells[:k] = cell[:k]
    return Candidates(actions=actions, mask=mask, rot_index=rot_index, cell=cells, n_valid=int(k),
                      n_generated=len(rows))


def _rows(keys: np.ndarray, L: np.ndarray, XS: np.ndarray, YS: np.ndarray, thetas: np.ndarray, dh: float,
          distinct: bool = False):
    """Sort unique flat (r, i, j) keys by lz (ties: r, x, y) and build action rows.

    ``distinct``: the keys are already unique and ascending (else they are made so).
    """
    if not distinct:
        keys = np.unique(keys)  # ascending key = ascending (r, i, j) = ascending (r, x, y)
    lz = L.ravel()[keys]
    keys = keys[np.argsort(lz, kind="stable")]
    r, i, j = np.unravel_index(keys, L.shape)
    x, y = XS[r, i], YS[r, j]
    rows = np.stack([np.asarray(thetas, dtype=np.float64)[r], x * dh, y * dh, L.ravel()[keys]], 1)
    return rows.astype(np.float32), r, np.stack([x, y], 1)


def generate_candidates(
    H: np.ndarray,
    maps: list[ObjectMaps],
    thetas: np.ndarray,
    cfg: EnvConfig,
    *,
    rdp_epsilon: float = RDP_EPSILON,
    timings: dict | None = None,
) -> Candidates:
    """The docs/method/candidates.md candidate set of one object (see the module docstring for each step).

    Args:
        H: (nx, ny) float32 container heightmap, metres; must match ``cfg.container`` at ``cfg.dh``.
        maps: one :class:`ObjectMaps` per rotation, made at ``cfg.dh``.
        thetas: (R,) rotation angles of ``maps``, radians (written into the action rows).
        cfg: uses ``dh``, ``dg``, ``dz``, ``n_candidates`` and ``container.sz``.
        rdp_epsilon: Ramer-Douglas-Peucker tolerance, subsampled-grid steps.
        timings: if given, ``"landing_s"`` and ``"regions_s"`` are added to it (seconds).

    Returns:
        :class:`Candidates` with exactly ``cfg.n_candidates`` rows, real ones first by ``lz``.
    """
    H = np.asarray(H, dtype=np.float32)
    _check_inputs(H, maps, thetas, cfg)
    t0 = time.perf_counter()
    L, XS, YS = _rotation_grids(H, maps, cfg)
    t1 = time.perf_counter()
    labels, stats = _label_regions(L, cfg.dz)
    keys = _region_vertices(labels, stats, rdp_epsilon)
    rows, rot, cell = _rows(keys, L, XS, YS, thetas, cfg.dh)
    out = _pack(rows, rot, cell, cfg.n_candidates)
    if timings is not None:
        timings["landing_s"] = timings.get("landing_s", 0.0) + (t1 - t0)
        timings["regions_s"] = timings.get("regions_s", 0.0) + (time.perf_counter() - t1)
    return out


def resolution_complete(H: np.ndarray, maps: list[ObjectMaps], thetas: np.ndarray, cfg: EnvConfig) -> Candidates:
    """Every feasible ``(theta, x, y)`` at stride 1 (docs/method/heuristics.md Random baseline and ablations).

    Same row layout and order as :func:`generate_candidates` (by ``lz``, ties by rotation, x,
    y), but not truncated and not padded: ``len(actions) == n_valid``.
    """
    H = np.asarray(H, dtype=np.float32)
    _check_inputs(H, maps, thetas, cfg)
    fine = dataclasses.replace(cfg, dg=1)
    L, XS, YS = _rotation_grids(H, maps, fine)
    keys = np.flatnonzero(np.isfinite(L.ravel()))  # unique and ascending
    rows, rot, cell = _rows(keys, L, XS, YS, thetas, cfg.dh, distinct=True)
    return _pack(rows, rot, cell, None)
