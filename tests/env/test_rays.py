"""Exact rays (packbench.env.rays, SimConfig.rays = "exact") against closed forms and Bullet's rays."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from packbench.config import SimConfig
from packbench.env.rays import part_planes, ray_tops, ray_tops_many
from packbench.env.sim import PackingSim
from packbench.types import Container

MARGIN = SimConfig().collision_margin_m


def box(size, centre=(0.0, 0.0, 0.0)):
    from scipy.spatial import ConvexHull

    v = np.array(list(itertools.product(*[(-h / 2, h / 2) for h in size]))) + centre
    return v, ConvexHull(v).simplices


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def dense(i0, j0, block, shape=(32, 32)):
    out = np.full(shape, -np.inf)
    if block.size:
        out[i0:i0 + block.shape[0], j0:j0 + block.shape[1]] = block
    return out


def test_ray_tops__a_box_reads_its_top_plus_the_margin_over_its_footprint_and_nothing_beside_it():
    planes = part_planes([box((0.10, 0.06, 0.05))])
    tops = dense(*ray_tops(planes, np.eye(3), np.array([0.10, 0.13, 0.025]), MARGIN, 0.01, (32, 32)))
    expected = np.full((32, 32), -np.inf)
    expected[5:15, 10:16] = 0.05 + MARGIN  # x in [0.05, 0.15], y in [0.10, 0.16]
    np.testing.assert_allclose(tops, expected, rtol=0, atol=1e-15)


def test_ray_tops__a_tilted_box_reads_its_slanted_top_face_and_a_tetrahedron_its_upper_planes():
    a = 0.3  # a box tilted about x: its top face rises along y with slope tan(a)
    size, centre = np.array([0.08, 0.08, 0.02]), np.array([0.16, 0.16, 0.08])
    planes = part_planes([box(size)])
    i0, j0, block = ray_tops(planes, rot_x(a), centre, 0.0, 0.01, (32, 32))
    n = rot_x(a) @ [0, 0, 1]  # the top face: n . (p - centre) = size_z / 2
    for (i, j), z in np.ndenumerate(block):
        x, y = (i0 + i + 0.5) * 0.01, (j0 + j + 0.5) * 0.01
        if abs(x - centre[0]) < 0.035 and abs(y - centre[1]) < 0.03:  # well inside the top face
            on_top = centre[2] + (size[2] / 2 - n[0] * (x - centre[0]) - n[1] * (y - centre[1])) / n[2]
            assert z == pytest.approx(on_top, abs=1e-12)
    # a tetrahedron on the floor: the height over (x, y) is the lowest of its three upper planes
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    i0, j0, block = ray_tops(part_planes([(v, None)]), np.eye(3), np.zeros(3), 0.0, 0.01, (32, 32))
    got = dense(i0, j0, block)
    for i, j in itertools.product(range(12), range(12)):
        if i + j == 9:  # the centre lies on the slanted face's edge on the floor
            continue
        x, y = (i + 0.5) * 0.01, (j + 0.5) * 0.01
        want = 0.1 - x - y if x + y <= 0.1 else -np.inf
        assert got[i, j] == pytest.approx(want, abs=1e-12)


def test_ray_tops__a_compound_reads_its_highest_part_and_a_rotation_moves_the_footprint():
    parts = [box((0.06, 0.06, 0.06), (-0.03, 0, 0)), box((0.06, 0.06, 0.12), (0.03, 0, 0.03))]
    planes = part_planes(parts)
    got = dense(*ray_tops(planes, np.eye(3), np.array([0.16, 0.16, 0.03]), 0.0, 0.01, (32, 32)))
    np.testing.assert_allclose(got[10:16, 13:19], 0.06, atol=1e-15)
    np.testing.assert_allclose(got[16:22, 13:19], 0.12, atol=1e-15)
    assert np.isinf(got[:10]).all() and np.isinf(got[22:]).all()
    # a quarter turn about the bin's centre takes cell (i, j) to (31 - j, i)
    turned = dense(*ray_tops(planes, rot_z(math.pi / 2), np.array([0.16, 0.16, 0.03]), 0.0, 0.01, (32, 32)))
    np.testing.assert_allclose(turned, got.T[::-1, :], atol=1e-12)


def _plate_map(gap_mm, **sim_cfg):
    """The 1 cm map of a 15 mm plate, 8 cm tall, whose collision surface (face + margin) lies
    ``gap_mm`` beside the centres of cells 2 (its top covers the centres of cells 3)."""
    with PackingSim(Container(), replace(SimConfig(), mode="kinematic", **sim_cfg)) as sim:
        face = 0.025 + MARGIN + gap_mm * 1e-3
        T = np.eye(4)
        T[:3, 3] = (face + 0.0075, 0.15, 0.04)
        sim.add_object([box((0.015, 0.1, 0.08))], 0.015 * 0.1 * 0.08, T, "plate")
        return sim.heightmap(0.01)


@pytest.mark.parametrize("gap_mm, bullet_hits", [(0.02, True), (0.05, True), (0.15, False), (0.3, False)])
def test_rays__bullet_hits_a_wall_a_ray_passes_within_0_1_mm_of_and_exact_rays_do_not(gap_mm, bullet_hits):
    for rays in ("bullet", "exact"):
        hm = _plate_map(gap_mm, rays=rays, ray_radius_m=0.0)
        assert bool(np.all(hm[2, 11:19] > 0.07)) is (bullet_hits and rays == "bullet")
        np.testing.assert_allclose(hm[3, 11:19], 0.08 + MARGIN, atol=2e-7)  # both read the top


def _scene(sim, rng, n=10):
    """Boxes and an L at assorted yaws, some tilted onto a support, placed without dynamics."""
    for k in range(n):
        size = rng.uniform(0.03, 0.08, 3)
        R = rot_z(rng.uniform(0, 2 * math.pi)) @ (rot_x(rng.uniform(-0.4, 0.4)) if k % 3 == 0 else np.eye(3))
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = (*rng.uniform(0.05, 0.27, 2), rng.uniform(0.03, 0.2))
        parts = [box(size)] if k % 4 else [box(size, (-size[0] / 2, 0, 0)), box(size / 2, (size[0] / 4, 0, 0))]
        sim.add_object(parts, float(np.prod(size)), T, f"o{k}")


def _violations(sim, point):
    """Per object, how far ``point`` lies outside its nearest part's margin-pushed planes (<= 0: inside)."""
    from packbench.env._bullet import matrix_from_one_quat

    out = []
    for b, ((x, q), _) in sim._poses().items():
        planes, rot, pos = sim._bodies[b].shape.planes, matrix_from_one_quat(q), np.asarray(x) / sim._scale
        normals = planes.normals @ rot.T
        offsets = planes.offsets + MARGIN * (np.abs(planes.normals).sum(axis=2) > 0) + normals @ pos
        out.append(float((normals @ point - offsets).max(axis=1).min()))
    return np.array(out)


def test_rays__exact_and_bullet_rays_agree_on_tops_and_bullet_reads_higher_only_beside_a_surface():
    with PackingSim(Container(), replace(SimConfig(), mode="kinematic", rays="exact", ray_radius_m=0.0)) as sim:
        _scene(sim, np.random.default_rng(5))
        exact = sim.heightmap(0.005).astype(np.float64)  # 64 x 64 rays
        sim.cfg = replace(sim.cfg, rays="bullet", ray_radius_m=0.0)
        bullet = sim.heightmap(0.005).astype(np.float64)
        assert np.count_nonzero(exact) > 1000
        diff = exact - bullet
        agree = np.abs(diff) <= 2e-5
        assert agree.mean() > 0.99 and not agree.all()
        # Bullet's GJK cast stops once within 0.001 units (0.1 mm) of a surface: where it reads
        # higher, its hit lies outside every object's collision surface and within 0.1 mm of one
        for i, j in zip(*np.nonzero(~agree)):
            assert diff[i, j] < 0
            gaps = _violations(sim, np.array([(i + 0.5) * 0.005, (j + 0.5) * 0.005, bullet[i, j]]))
            assert gaps.min() > 0 and gaps.min() <= 1.01e-4


@pytest.mark.parametrize("mode, radius", [("full", 0.0), ("partial", 0.0), ("full", 1e-3)])
def test_rays__exact_rescan_equals_a_full_exact_scan_after_settles_and_removals(mode, radius):
    rng = np.random.default_rng(3)
    with PackingSim(Container(), replace(SimConfig(), mode=mode, rays="exact", ray_radius_m=radius)) as sim:
        hm = sim.heightmap(0.01)
        for k in range(8):
            size = tuple(rng.uniform(0.04, 0.09, 3))
            T = np.eye(4)
            T[:3, 3] = (*rng.uniform(0.06, 0.26, 2), 0.1 + size[2] / 2 + 0.08 * (k // 4))
            body = sim.add_object([box(size)], float(np.prod(size)), T, f"b{k}")
            sim.settle(body)
            hm, _ = sim.rescan(0.01, hm, 0.0)
            np.testing.assert_array_equal(hm, sim.heightmap(0.01))
        sim.remove_object(sim.bodies[2])
        hm, cast = sim.rescan(0.01, hm, 0.0)
        assert 0 < cast < hm.size
        np.testing.assert_array_equal(hm, sim.heightmap(0.01))
        assert set(sim._tops) == set(sim.bodies)
        sim.reset()
        assert sim._tops == {} and not sim.heightmap(0.01).any()


def test_part_planes__a_flat_part_still_has_planes_and_an_empty_list_is_refused():
    flat = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0.05, 0.05, 0]], float)
    planes = part_planes([(flat, None)])
    assert planes.normals.shape[0] == 1 and planes.normals.shape[1] >= 4
    with pytest.raises(ValueError, match="no parts"):
        part_planes([])


@pytest.mark.parametrize("gap_mm, hit", [(0.05, True), (0.09, True), (0.11, False)])
def test_rays__a_ray_radius_hits_a_wall_that_close_across_and_reads_flat_tops_the_same(gap_mm, hit):
    hm = _plate_map(gap_mm, rays="exact", ray_radius_m=1e-4)
    assert bool(np.all(hm[2, 11:19] > 0.07)) is hit and bool(np.any(hm[2, 11:19] > 0)) is hit
    np.testing.assert_allclose(hm[3, 11:19], 0.08 + MARGIN, atol=2e-7)
    # a tilted face rises by radius x tan(tilt); a flat one not at all
    planes = part_planes([box((0.08, 0.08, 0.02))])
    a, centre = 0.3, np.array([0.16, 0.16, 0.08])
    _, _, line = ray_tops(planes, rot_x(a), centre, 0.0, 0.01, (32, 32))
    _, _, thick = ray_tops(planes, rot_x(a), centre, 0.0, 0.01, (32, 32), radius=1e-4)
    inner = (slice(4, -4), slice(4, -4))
    np.testing.assert_allclose(thick[inner] - line[inner], 1e-4 * math.tan(a), atol=1e-12)
    _, _, flat = ray_tops(planes, np.eye(3), centre, 0.0, 0.01, (32, 32), radius=1e-4)
    assert np.all(flat[np.isfinite(flat)] == pytest.approx(0.09, abs=1e-15))


def test_rays__the_default_radius_is_bullets_tolerance_and_bullets_rays_take_none():
    from packbench.config import ConfigError

    cfg = SimConfig()
    assert cfg.rays == "exact" and cfg.ray_radius_m == pytest.approx(1e-3 / cfg.world_scale)
    with pytest.raises(ConfigError, match="needs rays=exact.*set ray_radius_m=0"):
        SimConfig(rays="bullet")
    assert SimConfig(rays="bullet", ray_radius_m=0.0).rays == "bullet"
    with pytest.raises(ConfigError, match="ray_radius_m"):
        SimConfig(rays="exact", ray_radius_m=2e-3)


def test_ray_tops_many__each_compound_of_a_batch_reads_what_it_reads_alone_bit_for_bit():
    # compounds of 1, 2 and 3 parts with 6 to 8+ planes, one tilted, one partly and one wholly off the grid
    rng = np.random.default_rng(3)
    wedge = np.array([[0, 0, 0], [0.04, 0, 0], [0, 0.05, 0], [0.04, 0.05, 0], [0, 0, 0.03], [0.02, 0, 0.03]], float)
    compounds = [
        part_planes([box((0.06, 0.04, 0.03))]),
        part_planes([box((0.05, 0.05, 0.02)), (wedge, None)]),
        part_planes([box((0.03, 0.03, 0.03), (0.02, 0, 0)), box((0.02, 0.06, 0.01)),
                     (rng.random((12, 3)) * 0.04, None)]),
    ]
    posed = [(compounds[0], np.eye(3), np.array([0.10, 0.13, 0.015])),
             (compounds[1], rot_x(0.4) @ rot_z(0.7), np.array([0.21, 0.08, 0.05])),
             (compounds[2], rot_z(1.1), np.array([0.30, 0.31, 0.04])),  # over the +x/+y edge
             (compounds[0], np.eye(3), np.array([0.9, 0.9, 0.1])),  # beside the grid: no cell
             (compounds[2], rot_x(-0.3), np.array([0.05, 0.25, 0.06]))]
    for radius in (0.0, 1e-4):
        batch = ray_tops_many(posed, MARGIN, 0.01, (32, 32), radius=radius)
        assert len(batch) == len(posed)
        for (planes, rot, pos), (i0, j0, block) in zip(posed, batch):
            a0, b0, alone = ray_tops(planes, rot, pos, MARGIN, 0.01, (32, 32), radius=radius)
            assert (i0, j0) == (a0, b0) and block.shape == alone.shape
            assert block.tobytes() == alone.tobytes()
        assert batch[3][2].size == 0 and np.isfinite(batch[2][2]).any()
