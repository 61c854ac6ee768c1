"""Candidate actions (docs/method/candidates.md): landing heights, regions, convex vertices, sorting, masking."""

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from packbench.config import EnvConfig
from packbench.env.candidates import (
    generate_candidates,
    grid_positions,
    landing_heights,
    landing_heights_at,
    resolution_complete,
)
from packbench.env.heightmap import object_maps, rotation_grid
from packbench.types import Container

DH = 0.01


def _cfg(nx, ny, sz=0.30, **kw):
    return EnvConfig(container=Container(nx * DH, ny * DH, sz), **kw)


def _box_maps(w, l, h, theta=0.0):
    box = trimesh.creation.box(extents=[w * DH, l * DH, h])
    return object_maps(box.vertices, box.faces, None, theta, DH)


def _brute_lz(H, bottom):
    nx, ny = H.shape
    w, l = bottom.shape
    out = np.zeros((nx - w + 1, ny - l + 1), dtype=np.float64)
    for x in range(nx - w + 1):
        for y in range(ny - l + 1):
            best = 0.0
            for i in range(w):
                for j in range(l):
                    if np.isfinite(bottom[i, j]):
                        best = max(best, float(H[x + i, y + j]) - float(bottom[i, j]))
            out[x, y] = best
    return out


def _cells(c):
    return sorted(map(tuple, c.cell[: c.n_valid].tolist()))


@st.composite
def _map_and_bottom(draw):
    nx, ny = draw(st.integers(3, 12)), draw(st.integers(3, 12))
    w, l = draw(st.integers(1, nx)), draw(st.integers(1, ny))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    H = (rng.random((nx, ny)) * 0.2).astype(np.float32)
    H[rng.random((nx, ny)) < 0.3] = 0.0
    bottom = (rng.random((w, l)) * 0.05).astype(np.float32)
    bottom[rng.random((w, l)) < 0.3] = np.inf
    bottom.flat[rng.integers(w * l)] = 0.0
    return H, bottom


@settings(max_examples=80, deadline=None)
@given(_map_and_bottom())
def test_landing_heights__matches_brute_force(case):
    H, bottom = case
    lz = landing_heights(H, bottom)
    assert lz.dtype == np.float32
    assert np.allclose(lz, _brute_lz(H, bottom), atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(_map_and_bottom())
def test_landing_heights__never_below_heightfield_and_tight(case):
    H, bottom = case
    lz = landing_heights(H, bottom)
    w, l = bottom.shape
    fin = np.isfinite(bottom)
    for x in range(lz.shape[0]):
        for y in range(lz.shape[1]):
            gap = lz[x, y] + bottom[fin] - H[x : x + w, y : y + l][fin]
            assert lz[x, y] >= 0 and gap.min() >= -1e-6
            assert lz[x, y] == 0 or gap.min() <= 1e-6  # lowest such height: it touches


def test_landing_heights_at__equals_full_map_on_subgrid():
    rng = np.random.default_rng(0)
    H = rng.random((20, 17)).astype(np.float32)
    bottom = rng.random((4, 6)).astype(np.float32)
    xs, ys = grid_positions(20, 4, 3), grid_positions(17, 6, 3)
    assert np.array_equal(landing_heights_at(H, bottom, xs, ys), landing_heights(H, bottom)[np.ix_(xs, ys)])


def test_grid_positions__includes_far_boundary():
    assert grid_positions(10, 3, 2).tolist() == [0, 2, 4, 6, 7]
    assert grid_positions(10, 2, 2).tolist() == [0, 2, 4, 6, 8]
    assert grid_positions(5, 5, 2).tolist() == [0]
    assert len(grid_positions(4, 5, 2)) == 0


def test_generate_candidates__rectangle_region_gives_its_four_corners():
    cfg = _cfg(10, 8, dg=1)
    c = generate_candidates(np.zeros((10, 8), np.float32), [_box_maps(1, 1, 0.01)], np.zeros(1), cfg)
    assert _cells(c) == [(0, 0), (0, 7), (9, 0), (9, 7)]
    assert np.all(c.actions[:4, 3] == 0) and np.all(c.rot_index[:4] == 0)


def test_generate_candidates__l_shaped_region_gives_five_convex_corners():
    H = np.zeros((10, 8), np.float32)
    H[:3, :4] = 0.05  # a block in one corner: the floor region is an L
    c = generate_candidates(H, [_box_maps(1, 1, 0.01)], np.zeros(1), _cfg(10, 8, dg=1))
    floor = sorted(map(tuple, c.cell[: c.n_valid][c.actions[: c.n_valid, 3] == 0].tolist()))
    assert floor == [(0, 4), (0, 7), (3, 0), (9, 0), (9, 7)]  # not the concave (3, 4)
    top = sorted(map(tuple, c.cell[: c.n_valid][c.actions[: c.n_valid, 3] > 0].tolist()))
    assert top == [(0, 0), (0, 3), (2, 0), (2, 3)]


def test_generate_candidates__hole_contour_keeps_the_inner_corner_of_an_l_obstacle():
    H = np.zeros((14, 14), np.float32)
    H[4:10, 4:7] = 0.1
    H[7:10, 7:10] = 0.1  # L-shaped obstacle; its inner corner is at (6, 7)
    c = generate_candidates(H, [_box_maps(1, 1, 0.01)], np.zeros(1), _cfg(14, 14, dg=1))
    floor = set(map(tuple, c.cell[: c.n_valid][c.actions[: c.n_valid, 3] == 0].tolist()))
    assert floor == {(0, 0), (0, 13), (13, 0), (13, 13), (6, 7)}


def test_generate_candidates__single_cell_and_line_regions():
    H = np.zeros((12, 12), np.float32)
    H[5, 5] = 0.05  # a lone pillar: a one-position region
    H[2, 3:9] = 0.08  # a wall one cell thick: a line region
    c = generate_candidates(H, [_box_maps(1, 1, 0.01)], np.zeros(1), _cfg(12, 12, dg=1))
    got = {tuple(cell): float(z) for cell, z in zip(c.cell[: c.n_valid].tolist(), c.actions[: c.n_valid, 3])}
    assert got[(5, 5)] == pytest.approx(0.05)
    assert {k for k, z in got.items() if z == pytest.approx(0.08)} == {(2, 3), (2, 8)}


def test_generate_candidates__regions_join_by_graph_connectivity_not_quantisation():
    H = np.repeat((np.arange(10) * 0.006)[:, None], 8, 1).astype(np.float32)  # 6 mm steps < dz
    box = _box_maps(1, 1, 0.01)
    c = generate_candidates(H, [box], np.zeros(1), _cfg(10, 8, dg=1))
    assert _cells(c) == [(0, 0), (0, 7), (9, 0), (9, 7)]
    H = np.repeat((np.arange(10) * 0.012)[:, None], 8, 1).astype(np.float32)  # 12 mm > dz: rows split
    c = generate_candidates(H, [box], np.zeros(1), _cfg(10, 8, dg=1))
    assert _cells(c) == sorted((x, y) for x in range(10) for y in (0, 7))


def test_generate_candidates__far_boundary_positions_reach_the_walls():
    c = generate_candidates(np.zeros((10, 10), np.float32), [_box_maps(3, 4, 0.02)], np.zeros(1), _cfg(10, 10))
    assert _cells(c) == [(0, 0), (0, 6), (7, 0), (7, 6)]
    assert np.allclose(c.actions[:4, 1:3].max(0), [0.07, 0.06])


def _scene(rng, n=32):
    H = np.zeros((n, n), np.float32)
    for _ in range(40):
        w, l = rng.integers(2, 9, size=2)
        x, y = rng.integers(0, n - w + 1), rng.integers(0, n - l + 1)
        H[x : x + w, y : y + l] = H[x : x + w, y : y + l].max() + rng.uniform(0.01, 0.05)
    return np.minimum(H, 0.25)


def _mesh_maps(rng, thetas):
    mesh = trimesh.creation.capsule(radius=0.03, height=0.04, count=[10, 10])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 3), [1, 0, 0]))
    mesh.apply_scale(rng.uniform(0.6, 1.4, size=3))
    return [object_maps(mesh.vertices, mesh.faces, None, t, DH) for t in thetas]


def test_generate_candidates__sorted_masked_padded_and_never_penetrating():
    rng = np.random.default_rng(7)
    thetas = rotation_grid(math.pi / 4)
    cfg = EnvConfig()
    for _ in range(4):
        H, maps = _scene(rng), _mesh_maps(rng, thetas)
        c = generate_candidates(H, maps, thetas, cfg)
        n = c.n_valid
        assert c.actions.shape == (500, 4) and c.actions.dtype == np.float32 and 0 < n < 500
        assert c.mask[:n].all() and not c.mask[n:].any()
        assert np.all(c.actions[n:] == 0) and np.all(c.rot_index[n:] == -1) and np.all(c.cell[n:] == -1)
        key = np.lexsort((c.cell[:n, 1], c.cell[:n, 0], c.rot_index[:n], c.actions[:n, 3]))
        assert np.array_equal(key, np.arange(n))  # by lz, then rotation, x, y
        assert len({(r, x, y) for r, (x, y) in zip(c.rot_index[:n], c.cell[:n].tolist())}) == n
        for (theta, lx, ly, lz), r, (x, y) in zip(c.actions[:n], c.rot_index[:n], c.cell[:n]):
            m = maps[r]
            assert theta == np.float32(thetas[r]) and lx == np.float32(x * DH) and ly == np.float32(y * DH)
            w, l = m.shape
            under = H[x : x + w, y : y + l][m.covered]
            assert under.shape == m.bottom[m.covered].shape  # footprint inside the bin
            assert np.all(lz + m.bottom[m.covered] >= under - 1e-6)
            assert lz + m.height <= cfg.container.sz + cfg.bounds_tol_m + 1e-6


def test_generate_candidates__truncation_keeps_the_lowest_prefix():
    rng = np.random.default_rng(1)
    thetas = rotation_grid(math.pi / 4)
    H, maps = _scene(rng), _mesh_maps(rng, thetas)
    full = generate_candidates(H, maps, thetas, EnvConfig(n_candidates=10_000))
    few = generate_candidates(H, maps, thetas, EnvConfig(n_candidates=7))
    assert few.n_valid == 7 and few.actions.shape == (7, 4) and full.n_valid > 7
    assert np.array_equal(few.actions, full.actions[:7]) and np.array_equal(few.cell, full.cell[:7])


def test_generate_candidates__excludes_placements_above_the_container_top():
    H = np.zeros((10, 10), np.float32)
    H[:5] = 0.25
    cfg = _cfg(10, 10, sz=0.30, dg=1)
    c = generate_candidates(H, [_box_maps(2, 2, 0.08)], np.zeros(1), cfg)
    assert c.n_valid > 0 and np.all(c.cell[: c.n_valid, 0] >= 5) and np.all(c.actions[: c.n_valid, 3] == 0)
    c = generate_candidates(H, [_box_maps(2, 2, 0.31)], np.zeros(1), cfg)  # taller than the bin
    assert c.n_valid == 0 and not c.mask.any() and np.all(c.actions == 0)
    c = generate_candidates(H, [_box_maps(11, 2, 0.01)], np.zeros(1), cfg)  # wider than the bin
    assert c.n_valid == 0


def test_resolution_complete__every_feasible_position_in_order():
    rng = np.random.default_rng(2)
    thetas = rotation_grid(math.pi / 2)
    cfg = EnvConfig()
    H, maps = _scene(rng), _mesh_maps(rng, thetas)
    rc = resolution_complete(H, maps, thetas, cfg)
    expect = set()
    for r, m in enumerate(maps):
        lz = landing_heights(H, m.bottom)
        for x, y in zip(*np.nonzero(lz + m.height <= cfg.container.sz + cfg.bounds_tol_m + 1e-6)):
            expect.add((r, int(x), int(y), float(lz[x, y])))
    got = {(int(r), x, y, float(z)) for r, (x, y), z in zip(rc.rot_index, rc.cell.tolist(), rc.actions[:, 3])}
    assert got == expect and rc.n_valid == len(rc.actions) == len(expect) and rc.mask.all()
    assert np.all(np.diff(rc.actions[:, 3]) >= 0)
    sub = generate_candidates(H, maps, thetas, EnvConfig(n_candidates=10_000))
    pool = {(int(r), x, y) for r, (x, y) in zip(rc.rot_index, rc.cell.tolist())}
    assert {(int(r), x, y) for r, (x, y) in zip(sub.rot_index[: sub.n_valid], sub.cell[: sub.n_valid].tolist())} <= pool


def test_generate_candidates__rejects_mismatched_inputs():
    box = _box_maps(1, 1, 0.01)
    with pytest.raises(ValueError, match="container grid"):
        generate_candidates(np.zeros((9, 8), np.float32), [box], np.zeros(1), _cfg(10, 8))
    with pytest.raises(ValueError, match="one ObjectMaps per rotation"):
        generate_candidates(np.zeros((10, 8), np.float32), [box], np.zeros(2), _cfg(10, 8))
    with pytest.raises(ValueError, match="theta"):
        generate_candidates(np.zeros((10, 8), np.float32), [box], np.ones(1), _cfg(10, 8))
    with pytest.raises(ValueError, match="dh"):
        cfg = EnvConfig(container=Container(0.1, 0.08, 0.3), dh=0.02)
        generate_candidates(np.zeros((5, 4), np.float32), [box], np.zeros(1), cfg)


def _reference_vertices(L, dz, eps):
    """Slow per-region reference: union-find labels, one findContours per region mask."""
    import cv2
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    R, gx, gy = L.shape
    idx = np.arange(L.size).reshape(L.shape)
    fin = np.isfinite(L)
    edges = []
    for a, b in ((idx[:, 1:], idx[:, :-1]), (idx[:, :, 1:], idx[:, :, :-1])):
        la, lb = L.ravel()[a], L.ravel()[b]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(la) & np.isfinite(lb) & (np.abs(la - lb) <= dz + 1e-6)
        edges.append((a[ok], b[ok]))
    rows = np.concatenate([e[0] for e in edges])
    cols = np.concatenate([e[1] for e in edges])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(L.size, L.size))
    _, lab = connected_components(graph, directed=False)
    out = set()
    for k in np.unique(lab[fin.ravel()]):
        cells = np.flatnonzero(lab == k)
        r = cells[0] // (gx * gy)
        mask = np.zeros((gx + 2, gy + 2), np.uint8)
        _, ci, cj = np.unravel_index(cells, L.shape)
        mask[ci + 1, cj + 1] = 255
        contours, _ = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        for c in contours:
            p = cv2.approxPolyDP(c, eps, True).reshape(-1, 2)
            for q in range(len(p)):
                d1, d2 = p[q] - p[q - 1], p[(q + 1) % len(p)] - p[q]
                cross = d1[0] * d2[1] - d1[1] * d2[0]
                if len(p) <= 2 or cross < 0 or (cross == 0 and d1 @ d2 < 0):
                    out.add((int(r), int(p[q][1] - 1), int(p[q][0] - 1)))
    return out


def test_generate_candidates__mosaic_tracing_equals_per_region_reference():
    from packbench.env import candidates as C

    rng = np.random.default_rng(11)
    thetas = rotation_grid(math.pi / 4)
    cfg = EnvConfig(n_candidates=100_000)
    for _ in range(3):
        H, maps = _scene(rng), _mesh_maps(rng, thetas)
        L, XS, YS = C._rotation_grids(H, maps, cfg)
        expect = {(r, int(XS[r, i]), int(YS[r, j])) for r, i, j in _reference_vertices(L, cfg.dz, C.RDP_EPSILON)}
        c = generate_candidates(H, maps, thetas, cfg)
        got = {(int(r), x, y) for r, (x, y) in zip(c.rot_index[: c.n_valid], c.cell[: c.n_valid].tolist())}
        assert len(expect) > 20 and got == expect


def test_generate_candidates__counts_the_rows_before_truncation():
    rng = np.random.default_rng(1)
    thetas = rotation_grid(math.pi / 4)
    H, maps = _scene(rng), _mesh_maps(rng, thetas)
    full = generate_candidates(H, maps, thetas, EnvConfig(n_candidates=10_000))
    few = generate_candidates(H, maps, thetas, EnvConfig(n_candidates=7))
    assert full.n_generated == full.n_valid > 7
    assert few.n_valid == 7 and few.n_generated == full.n_valid
