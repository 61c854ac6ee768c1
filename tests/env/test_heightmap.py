"""Object heightmaps: closed-form shapes, rotations, conservativeness, the cache."""

import math

import numpy as np
import pytest
import trimesh

from packbench.env.heightmap import ObjectMapCache, object_maps, rotation_grid

DH = 0.01


def _box(extents, centred=True):
    m = trimesh.creation.box(extents=extents)
    if not centred:
        m.apply_translation(-m.bounds[0])
    return m


def _wedge(length, width, height):
    """A ramp: z rises linearly from 0 at x = 0 to ``height`` at x = ``length``."""
    v = np.array(
        [[0, 0, 0], [length, 0, 0], [length, width, 0], [0, width, 0], [length, 0, height], [length, width, height]],
        dtype=float,
    )
    f = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [3, 5, 2], [1, 2, 5], [1, 5, 4], [0, 4, 5], [0, 5, 3]])
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.volume > 0
    return m


def _flb_pose(mesh):
    t = np.eye(4)
    t[:3, 3] = -mesh.bounds[0]
    return t


def test_object_maps__box_constant_bottom_and_top_over_exact_cells():
    box = _box([0.06, 0.04, 0.05])
    m = object_maps(box.vertices, box.faces, _flb_pose(box), 0.0, DH)
    assert m.shape == (6, 4)  # exactly 6 cm -> 6 cells, not 7
    assert np.all(m.bottom == 0.0)
    assert np.allclose(m.top, 0.05, atol=1e-7)
    assert m.height == pytest.approx(0.05)
    box = _box([0.061, 0.04, 0.05])
    m = object_maps(box.vertices, box.faces, _flb_pose(box), 0.0, DH)
    assert m.shape == (7, 4)


def test_object_maps__transform_puts_rotated_flb_corner_at_origin():
    box = _box([0.05, 0.03, 0.02])
    pose = np.eye(4)
    pose[:3, 3] = [0.2, -0.1, 0.01]  # a pose that does not rest on z = 0: re-based on its bottom
    for theta in (0.0, 0.3, math.pi / 2, 2.0):
        m = object_maps(box.vertices, box.faces, pose, theta, DH)
        q = box.vertices @ m.transform[:3, :3].T + m.transform[:3, 3]
        assert np.allclose(q.min(0), 0.0, atol=1e-12)
        assert np.allclose(q.max(0), m.size, atol=1e-12)
        c, s = abs(math.cos(theta)), abs(math.sin(theta))
        assert m.size[0] == pytest.approx(0.05 * c + 0.03 * s)


def test_object_maps__quarter_turn_transposes_rectangle_and_rotates_wedge():
    box = _box([0.03, 0.05, 0.04])
    m0 = object_maps(box.vertices, box.faces, None, 0.0, DH)
    m1 = object_maps(box.vertices, box.faces, None, math.pi / 2, DH)
    assert m0.shape == (3, 5) and m1.shape == (5, 3)
    assert np.array_equal(m1.bottom, m0.bottom.T) and np.array_equal(m1.top, m0.top.T)
    wedge = _wedge(0.05, 0.03, 0.04)
    w0 = object_maps(wedge.vertices, wedge.faces, None, 0.0, DH)
    w1 = object_maps(wedge.vertices, wedge.faces, None, math.pi / 2, DH)
    # +90° about z sends +x to +y: the ramp now rises along y, i.e. map[i, j] = old[j, ::-1][...].
    assert np.allclose(w1.top, np.rot90(w0.top, k=1), atol=1e-6)
    assert np.array_equal(w1.bottom, np.rot90(w0.bottom, k=1))
    assert np.all(w1.top[:, -1] > w1.top[:, 0])


def test_object_maps__wedge_top_is_exact_cell_maximum():
    wedge = _wedge(0.05, 0.03, 0.04)
    m = object_maps(wedge.vertices, wedge.faces, None, 0.0, DH)
    i = np.arange(5)[:, None]
    assert np.allclose(m.top, np.broadcast_to(0.04 * (i + 1) / 5, (5, 3)), atol=1e-6)
    assert np.all(m.bottom == 0.0)


def test_object_maps__45_degree_square_covers_the_diamond():
    box = _box([0.06, 0.06, 0.02])
    m = object_maps(box.vertices, box.faces, None, math.pi / 4, DH)
    r = 0.03 * math.sqrt(2.0)
    n = math.ceil(2 * r / DH)
    assert m.shape == (n, n)
    lo = np.arange(n) * DH
    # a cell meets the open diamond |x - r| + |y - r| < r iff its nearest point to the centre does
    nearest = np.clip(r, lo, lo + DH)
    dist = np.abs(nearest - r)[:, None] + np.abs(nearest - r)[None, :]
    expect = dist < r - 1e-6
    assert np.array_equal(m.covered, expect)
    assert np.all(m.bottom[expect] == 0.0) and np.allclose(m.top[expect], 0.02, atol=1e-7)
    assert np.all(np.isneginf(m.top[~expect]))


@pytest.mark.parametrize("theta", [0.0, 0.7, math.pi / 4, 2.9])
def test_object_maps__conservative_against_dense_surface_samples(theta):
    mesh = trimesh.creation.capsule(radius=0.025, height=0.05, count=[12, 12])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1, 0.3, 0]))
    m = object_maps(mesh.vertices, mesh.faces, None, theta, DH)
    posed = trimesh.Trimesh(mesh.vertices @ m.transform[:3, :3].T + m.transform[:3, 3], mesh.faces)
    pts, _ = trimesh.sample.sample_surface(posed, 100_000, seed=3)
    cell = np.floor(pts[:, :2] / DH).astype(int)
    ok = (cell >= 0).all(1) & (cell < m.shape).all(1)
    lo = np.full(m.shape, np.inf)
    hi = np.full(m.shape, -np.inf)
    np.minimum.at(lo, tuple(cell[ok].T), pts[ok, 2])
    np.maximum.at(hi, tuple(cell[ok].T), pts[ok, 2])
    seen = np.isfinite(lo)
    assert np.all(m.covered[seen])
    assert np.all(m.bottom[seen] <= lo[seen] + 1e-6)
    assert np.all(m.top[seen] >= hi[seen] - 1e-6)
    # and tight: sampling at this density lands within 1.5 mm of the exact extremes
    assert np.max(lo[seen] - m.bottom[seen]) < 1.5e-3
    assert float(m.bottom.min()) == 0.0 and m.top.max() == pytest.approx(m.height, abs=1e-6)


def test_object_maps__deterministic():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    a = object_maps(mesh.vertices, mesh.faces, None, 1.1, DH)
    b = object_maps(mesh.vertices, mesh.faces, None, 1.1, DH)
    assert a.bottom.tobytes() == b.bottom.tobytes() and a.top.tobytes() == b.top.tobytes()


def test_object_maps__rejects_bad_input():
    with pytest.raises(ValueError, match="object_maps"):
        object_maps(np.zeros((0, 3)), np.zeros((0, 3), int), None, 0.0, DH)
    box = _box([0.02, 0.02, 0.02])
    with pytest.raises(ValueError, match="dh"):
        object_maps(box.vertices, box.faces, None, 0.0, 0.0)


def test_rotation_grid__angle_counts():
    assert len(rotation_grid(math.pi / 4)) == 8
    g = rotation_grid(math.pi / 2)
    assert np.allclose(g, [0, math.pi / 2, math.pi, 3 * math.pi / 2])
    g = rotation_grid(1.0)
    assert len(g) == 7 and g.max() < 2 * math.pi
    with pytest.raises(ValueError):
        rotation_grid(0.0)


def test_object_map_cache__computes_once_and_evicts_lru():
    box = _box([0.04, 0.02, 0.03])
    calls = []

    def provider(name, pose):
        calls.append((name, pose))
        return box.vertices, box.faces, np.eye(4)

    thetas = rotation_grid(math.pi / 4)
    cache = ObjectMapCache(provider, DH, maxsize=10)
    maps = cache.precompute("a", 0, thetas)
    assert len(maps) == 8 and len(calls) == 1 and cache.misses == 8
    again = cache.get_all("a", 0, thetas)
    assert all(x is y for x, y in zip(maps, again)) and len(calls) == 1 and cache.hits == 8
    assert cache.get("a", 0, 2, thetas[2]) is maps[2]
    with pytest.raises(ValueError, match="theta"):
        cache.get("a", 0, 2, 0.123)
    cache.get("b", 1, 0, 0.0)
    cache.get("b", 1, 1, thetas[1])
    cache.get("b", 1, 2, thetas[2])  # 11 entries > 10: the least recently used goes
    assert len(cache) == 10 and len(calls) == 4
    assert cache.get("a", 0, 2, thetas[2]) is maps[2]  # recently used: kept
    cache.get("a", 0, 0, 0.0)  # evicted first -> recomputed
    assert len(calls) == 5
