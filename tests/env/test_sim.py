"""PackingSim: closed-form boxes in the default 0.32 x 0.32 x 0.30 m bin."""

import itertools
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from packbench.config import SimConfig
from packbench.datasets.meshio import write_parts_obj
from packbench.env.sim import PackingSim, mass_properties
from packbench.types import Container

CUBE = 0.06


def box(size, centre=(0.0, 0.0, 0.0)):
    """One convex part: box of ``size`` metres around ``centre`` (vertices, hull faces)."""
    from scipy.spatial import ConvexHull

    v = np.array(list(itertools.product(*[(-h / 2, h / 2) for h in size]))) + centre
    return v, ConvexHull(v).simplices


def pose(x, y, z, yaw=0.0):
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = (x, y, z)
    return T


def sim_with(mode="full", **kw):
    return PackingSim(Container(), replace(SimConfig(), mode=mode, **kw))


def add_box(sim, size, x, y, z, name=None, **kw):
    return sim.add_object([box(size)], float(np.prod(size)), pose(x, y, z), name or f"box{size}", **kw)


def test_mass_properties__box_and_rotated_box_closed_form():
    a, b, c = 0.1, 0.06, 0.02
    vol, com, inertia = mass_properties([box((a, b, c), (0.01, 0.02, 0.03))])
    assert vol == pytest.approx(a * b * c, rel=1e-12)
    np.testing.assert_allclose(com, (0.01, 0.02, 0.03), atol=1e-15)
    vol, com, inertia = mass_properties([box((a, b, c))])
    expected = vol / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(inertia, expected, rtol=1e-9, atol=1e-16)
    R = pose(0, 0, 0, yaw=0.7)[:3, :3]
    v, f = box((a, b, c))
    _, _, rotated = mass_properties([(v @ R.T, f)])
    np.testing.assert_allclose(rotated, R @ expected @ R.T, rtol=1e-9, atol=1e-16)


def test_mass_properties__pyramid_centroid_is_a_quarter_up_not_the_vertex_mean():
    from scipy.spatial import ConvexHull

    h = 0.09
    v = np.array([[0, 0, 0], [0.06, 0, 0], [0, 0.06, 0], [0.06, 0.06, 0], [0.03, 0.03, h]])
    vol, com, _ = mass_properties([(v, ConvexHull(v).simplices)])
    assert vol == pytest.approx(0.06**2 * h / 3, rel=1e-12)
    np.testing.assert_allclose(com, (0.03, 0.03, h / 4), atol=1e-12)  # vertex mean: h / 5


def test_quaternion_matrices__python_float_paths_give_the_bits_of_the_numpy_one():
    from packbench.env._bullet import matrices_from_quats, matrix_from_one_quat, matrix_from_quat

    rng = np.random.default_rng(3)
    q = rng.normal(size=(200, 4)) * rng.uniform(0.5, 2.0, size=(200, 1))  # not unit: both normalise
    q[:5] = [[0, 0, 0, 1], [1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5], [0, 0, 0.7071067811865476, 0.7071067811865476],
             [1e-9, -1e-9, 1e-9, 1.0]]
    want = matrix_from_quat(q)
    assert np.array_equal(matrices_from_quats([tuple(x) for x in q.tolist()]), want)
    assert all(np.array_equal(matrix_from_one_quat(tuple(x)), m) for x, m in zip(q.tolist(), want))
    assert matrices_from_quats([]).shape == (0, 3, 3)


def test_sim__cube_dropped_on_floor_stays_put():
    with sim_with() as sim:
        body = add_box(sim, (CUBE,) * 3, 0.10, 0.12, CUBE / 2)
        res = sim.settle(body)
        (state,) = sim.object_states()
        assert res.settled and not res.unstable
        assert np.linalg.norm(state.position[:2] - (0.10, 0.12)) < 0.002
        assert abs(state.position[2] - CUBE / 2) < 5e-4  # rests within 0.5 mm of the floor
        assert sim.max_penetration() < 1e-3
        assert sim.out_of_bounds() == []


def test_sim__cube_on_cube_comes_to_rest_without_jitter():
    with sim_with(sleep=False) as sim:  # asleep, nothing would be integrated at all
        a = add_box(sim, (CUBE,) * 3, 0.1, 0.1, CUBE / 2)
        sim.settle(a)
        b = add_box(sim, (CUBE,) * 3, 0.105, 0.1, 1.5 * CUBE)
        res = sim.settle(b)
        assert res.settled and res.sim_time_s < 0.3
        before = [s.transform for s in sim.object_states()]
        sim.step(120)  # half a second more: nothing may creep
        for T0, s in zip(before, sim.object_states()):
            assert np.abs(s.transform - T0).max() < 2e-4
        assert sim.object_states()[1].position[2] == pytest.approx(1.5 * CUBE, abs=1e-3)
        assert sim.max_penetration() < 1e-3


def test_sim__out_of_bounds_flags_overhang_outside_and_above():
    sx = Container().sx
    with sim_with("kinematic") as sim:
        inside = add_box(sim, (CUBE,) * 3, 0.1, 0.1, CUBE / 2)
        flush = add_box(sim, (CUBE,) * 3, sx - CUBE / 2, 0.2, CUBE / 2)  # touching the wall
        overhang = add_box(sim, (CUBE,) * 3, sx - 0.01, 0.1, 0.2)  # 2 cm beyond the wall
        outside = add_box(sim, (CUBE,) * 3, sx + 0.1, 0.1, CUBE / 2)
        above = add_box(sim, (CUBE,) * 3, 0.2, 0.2, 0.29)  # top at 0.32 > 0.30 + 0.01
        assert sim.out_of_bounds(tol=0.01) == [overhang, outside, above]
        assert inside not in sim.out_of_bounds(tol=0.0) and flush not in sim.out_of_bounds(tol=0.005)


def test_sim__tall_box_sticking_out_of_the_bin_is_out_of_bounds_after_settling():
    with sim_with() as sim:
        body = add_box(sim, (0.1, 0.1, 0.35), 0.16, 0.16, 0.175)
        assert sim.settle(body).settled
        assert sim.out_of_bounds() == [body]


def test_sim__heightmap_of_box_is_its_top_over_its_footprint_and_zero_elsewhere():
    with sim_with("kinematic") as sim:
        add_box(sim, (0.10, 0.06, 0.05), 0.05 + 0.05, 0.10 + 0.03, 0.025)  # FLB (0.05, 0.10, 0)
        add_box(sim, (0.04, 0.04, 0.03), 0.22, 0.22, 0.015 + 0.05, name="small")  # floating
        hm = sim.heightmap(0.01)
    assert hm.shape == (32, 32) and hm.dtype == np.float32
    expected = np.zeros((32, 32))
    expected[5:15, 10:16] = 0.05
    expected[20:24, 20:24] = 0.08
    np.testing.assert_allclose(hm, expected, atol=3e-4)  # hull margins are 0.1 mm
    assert np.all(hm[expected == 0] == 0.0)


def test_sim__heightmap_handles_batches_over_16384_rays_and_rect_rescans():
    with sim_with("kinematic") as sim:
        add_box(sim, (0.10, 0.06, 0.05), 0.10, 0.13, 0.025)
        fine = sim.heightmap(0.002)  # 160 x 160 = 25600 rays in chunks
        assert fine.shape == (160, 160)
        assert np.count_nonzero(fine > 0.049) == 50 * 30
        coarse = sim.heightmap(0.01)
        body = add_box(sim, (CUBE,) * 3, 0.25, 0.25, CUBE / 2, name="cube")
        rect = sim.cell_rect(body, 0.01)
        assert rect == (22, 28, 22, 28)
        updated = sim.heightmap(0.01, rect, coarse)
        np.testing.assert_array_equal(updated, sim.heightmap(0.01))
        assert np.all(coarse[22:28, 22:28] == 0)  # the base map is not modified


def test_sim__partial_mode_leaves_settled_objects_exactly_unmoved():
    with sim_with("partial") as sim:
        a = add_box(sim, (CUBE,) * 3, 0.1, 0.1, CUBE / 2)
        sim.settle(a)
        before = sim.object_states()[0]
        # Lands overhanging a's edge by half its width: it would shove a in full simulation.
        b = add_box(sim, (CUBE,) * 3, 0.1 + 0.045, 0.1, 1.5 * CUBE)
        res = sim.settle(b)
        after = sim.object_states()
        assert res.steps > 0
        np.testing.assert_array_equal(after[0].transform, before.transform)
        assert after[1].position[2] < 1.5 * CUBE - 0.005  # the new one did tip off the edge


def test_sim__kinematic_mode_leaves_the_object_where_put():
    with sim_with("kinematic") as sim:
        T = pose(0.12, 0.2, 0.1, yaw=0.3)  # in mid-air: nothing is simulated
        body = sim.add_object([box((0.05, 0.08, 0.03))], 0.05 * 0.08 * 0.03, T, "b")
        res = sim.settle(body)
        assert (res.steps, res.settled, res.unstable) == (0, True, False)
        np.testing.assert_allclose(sim.object_transform(body), T, atol=1e-12)


def test_sim__principal_frame_round_trip_of_a_rotated_off_axis_object():
    # An L made of two boxes, COM at the origin: its inertia axes are not the mesh axes.
    parts = [box((0.12, 0.06, 0.06), (0.06, 0.03, 0.03)), box((0.06, 0.06, 0.06), (0.03, 0.09, 0.03))]
    com = (0.12 * np.array([0.06, 0.03, 0.03]) + 0.06 * np.array([0.03, 0.09, 0.03])) / 0.18
    parts = [(v - com, f) for v, f in parts]
    with sim_with("kinematic") as sim:
        T = pose(0.15, 0.15, 0.05, yaw=1.1)
        body = sim.add_object(parts, 0.18 * 0.06 * 0.06, T, "L")
        np.testing.assert_allclose(sim.object_transform(body), T, atol=1e-12)


def test_sim__compound_parts_collide_as_separate_hulls(tmp_path):
    # A cube dropped into the notch of an L must reach the floor, not rest on the L's hull.
    parts = [box((0.12, 0.06, 0.06), (0.06, 0.03, 0.03)), box((0.06, 0.06, 0.06), (0.03, 0.09, 0.03))]
    path = write_parts_obj(tmp_path / "L.obj", parts)
    with sim_with("partial") as sim:
        L = sim.add_object(path, 0.18 * 0.06 * 0.06, np.eye(4) @ pose(0.05, 0.05, 0.0), "L")
        sim.freeze(L)
        cube = add_box(sim, (0.05,) * 3, 0.05 + 0.09, 0.05 + 0.09, 0.025)
        assert sim.settle(cube).settled
        assert sim.object_states()[1].position[2] == pytest.approx(0.025, abs=1e-3)


def test_sim__a_parts_file_shape_is_built_once_and_read_back_bit_for_bit(tmp_path):
    from packbench.env._bullet import import_pybullet
    from packbench.env.sim import build_shape

    parts = [box((0.12, 0.06, 0.06), (0.06, 0.03, 0.03)), box((0.06, 0.06, 0.06), (0.03, 0.09, 0.03))]
    path = write_parts_obj(tmp_path / "L.obj", parts)
    p = import_pybullet()
    cid = p.connect(p.DIRECT)
    try:
        def build(cache, planes=True):
            return build_shape(p, cid, path, 0.18 * 0.06 * 0.06, 500.0, 10.0, "L", planes=planes, cache_dir=cache)

        computed, written = build(None), build(tmp_path / "shapes")
        (file,) = (tmp_path / "shapes").glob("*.npz")
        read = build(tmp_path / "shapes")
        for shape in (written, read):
            for f in ("inertia", "rot", "points", "faces", "hull"):
                a, b = getattr(computed, f), getattr(shape, f)
                assert a.dtype == b.dtype and np.array_equal(a, b), f
            for f in ("normals", "offsets", "corners"):
                assert np.array_equal(getattr(computed.planes, f), getattr(shape.planes, f)), f
                assert getattr(shape.planes, f).flags.c_contiguous
            assert (shape.mass, shape.volume, shape.obj_text) == (computed.mass, computed.volume, computed.obj_text)
        assert build(tmp_path / "shapes", planes=False).planes is None
        file.write_bytes(file.read_bytes()[:100])  # a torn file is computed and written again
        assert np.array_equal(build(tmp_path / "shapes").rot, computed.rot)
        assert np.array_equal(build(tmp_path / "shapes").points, computed.points)
        # another volume or density is another file
        build_shape(p, cid, path, 0.18 * 0.06 * 0.06, 600.0, 10.0, "L", cache_dir=tmp_path / "shapes")
        assert len(list((tmp_path / "shapes").glob("*.npz"))) == 2
    finally:
        p.disconnect(cid)


def test_sim__a_shape_loaded_in_many_worlds_is_one_file_named_by_its_text(tmp_path):
    # PyBullet keeps every file it parses, by name, for the life of the process: one name per
    # text keeps that to one parse per shape and never gives a name two texts
    from packbench.datasets.meshio import parts_to_obj_text
    from packbench.env._bullet import import_pybullet, load_shape

    texts = [parts_to_obj_text([box((0.06, 0.06, 0.06))]), parts_to_obj_text([box((0.02, 0.06, 0.06))])]
    p = import_pybullet()
    cid = p.connect(p.DIRECT)
    try:
        boxes = []
        for _ in range(3):
            p.resetSimulation(physicsClientId=cid)
            ids = [p.createMultiBody(0, load_shape(p, cid, t, 10.0, "b", tmp_path), physicsClientId=cid) for t in texts]
            boxes.append([p.getAABB(b, physicsClientId=cid) for b in ids])
        assert len(list(tmp_path.glob("*.obj"))) == 2
        assert boxes[0] == boxes[1] == boxes[2]
        (lo0, hi0), (lo1, hi1) = boxes[0]
        # Bullet units (10 per metre), with the default margins
        assert hi0[0] - lo0[0] == pytest.approx(0.6, abs=0.01) and hi1[0] - lo1[0] == pytest.approx(0.2, abs=0.01)
    finally:
        p.disconnect(cid)


def test_sim__coincident_bodies_are_reported_unstable():
    with sim_with() as sim:
        add_box(sim, (CUBE,) * 3, 0.16, 0.16, CUBE / 2, clearance_m=0.0)
        b = add_box(sim, (CUBE,) * 3, 0.16, 0.16, CUBE / 2 + 0.001, clearance_m=0.0)
        res = sim.settle(b)
        assert res.unstable and not res.settled and res.reason in ("energy", "speed")


def test_sim__same_inputs_give_identical_states():
    def run():
        with sim_with() as sim:
            for k in range(4):
                body = add_box(sim, (0.05, 0.07, 0.04), 0.05 + 0.03 * k, 0.1 + 0.02 * k, 0.02 + 0.05 * k)
                sim.settle(body)
            return np.stack([s.transform for s in sim.object_states()])

    np.testing.assert_array_equal(run(), run())


def test_sim__render_returns_an_rgb_image_showing_the_objects():
    with sim_with("kinematic") as sim:
        empty = sim.render(64, 48)
        add_box(sim, (0.1, 0.1, 0.1), 0.16, 0.16, 0.05)
        img = sim.render(64, 48)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert np.abs(img.astype(int) - empty.astype(int)).sum() > 0


def test_sim__rejects_bad_inputs():
    with pytest.raises(ValueError, match="mode"):
        PackingSim(Container(), replace(SimConfig(), mode="fast"))
    with sim_with() as sim:
        with pytest.raises(ValueError, match="volume"):
            sim.add_object([box((0.05,) * 3)], 0.0, np.eye(4), "zero")
        with pytest.raises(ValueError, match="4x4"):
            sim.add_object([box((0.05,) * 3)], 1e-4, np.eye(3), "bad")
        with pytest.raises(KeyError):
            sim.remove_object(12345)


def test_sim__import_prints_nothing():
    code = "from packbench.env.sim import PackingSim; PackingSim().close()"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == "" and out.stderr == ""


def test_sim__leaves_no_scratch_files_even_when_its_process_is_killed(tmp_path):
    # shapes are loaded from OBJ files in the data root's cache, named by their text, so a worker
    # killed mid-evaluation (a time limit, SIGKILL) leaves nothing in the temporary directory
    code = (
        "import itertools, os, signal, numpy as np\n"
        "from scipy.spatial import ConvexHull\n"
        "from packbench.env.sim import PackingSim\n"
        "v = np.array(list(itertools.product((-0.03, 0.03), repeat=3)))\n"
        "sim = PackingSim()\n"
        "T = np.eye(4); T[:3, 3] = (0.1, 0.1, 0.03)\n"
        "sim.add_object([(v, ConvexHull(v).simplices)], 0.06 ** 3, T, 'cube')\n"
        "sim.reset(); sim.add_object([(v, None)], 0.06 ** 3, T, 'cube')\n"
        "assert len(sim.bodies) == 1\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == -9, out.stderr
    assert list(tmp.iterdir()) == []
    assert len(list((Path(os.environ["PACKBENCH_HOME"]) / "cache" / "shapes").glob("*.obj"))) == 1


def _speck_block(tmp_path, drop_detached: bool):
    """Prepare a random_urdfs-like object: a 6 x 6 x 4 cm block whose source also ships a 2 mm
    plate 2 cm off its +x face (2% of the volume, so the watertight stage drops it as a speck)."""
    import trimesh

    from packbench.build.prepare import prepare_dataset
    from packbench.config import PrepareConfig, with_overrides
    from packbench.datasets.store import load_dataset
    from packbench.types import Shape

    block = trimesh.creation.box([0.06, 0.06, 0.04])
    plate = trimesh.creation.box([0.002, 0.05, 0.03]).apply_translation([0.051, 0.0, 0.0])
    soup = trimesh.util.concatenate([block, plate])
    shape = Shape("speck", np.asarray(soup.vertices), np.asarray(soup.faces), {"kind": "test"}, "CC0-1.0",
                  parts=((block.vertices, block.faces), (plate.vertices, plate.faces)))
    cfg = with_overrides(PrepareConfig(), {"decompose": {"drop_detached_parts": drop_detached}})
    out = tmp_path / f"ds-{drop_detached}"
    prepare_dataset([shape], out, cfg, name="speck", workers=0, progress=False)
    ds = load_dataset(out)
    return ds, ds.object("speck")


@pytest.mark.parametrize("drop_detached", [True, False])
def test_sim__prepared_object_flush_against_a_wall_explodes_only_with_its_detached_part(tmp_path, drop_detached):
    # The mesh (and so every heightmap and candidate) is the block alone. Released with its +x
    # face flush against the wall, the block settles where it was put; a kept plate hull is
    # released 2 cm deep inside the wall, and Bullet's push-out blows the scene up.
    ds, obj = _speck_block(tmp_path, drop_detached)
    v, _ = ds.load_mesh("speck")
    np.testing.assert_allclose(np.ptp(v, axis=0), (0.06, 0.06, 0.04), atol=1e-4)  # + the union's weld
    assert obj.n_hulls == (1 if drop_detached else 2)
    with sim_with() as sim:
        T = pose(sim.container.sx - v[:, 0].max(), 0.1, -v[:, 2].min())  # +x face on the wall, on the floor
        body = sim.add_object(ds.path(obj.parts_file), obj.volume, T, "speck")
        res = sim.settle(body)
        assert res.unstable is not drop_detached
        if drop_detached:
            assert res.settled and sim.out_of_bounds() == []
            np.testing.assert_allclose(sim.object_transform(body)[:3, 3], T[:3, 3], atol=1e-3)


def test_merge_convex_parts__polycubes_fuse_to_their_boxes():
    from packbench.datasets.hulls import merge_convex_parts

    def cubes(cells):
        return [box((CUBE,) * 3, (CUBE * i, CUBE * j, 0.0)) for i, j in cells]

    i3, square = cubes([(0, 0), (1, 0), (2, 0)]), cubes([(0, 0), (1, 0), (0, 1), (1, 1)])
    l4 = cubes([(0, 0), (1, 0), (2, 0), (0, 1)])
    assert [len(merge_convex_parts(p)) for p in (i3, square, l4)] == [1, 1, 2]
    (fused,) = merge_convex_parts(i3)
    assert len(fused[0]) == 8  # the 3-cube bar's eight corners, no interior face points
    np.testing.assert_allclose(np.ptp(fused[0], axis=0), (3 * CUBE, CUBE, CUBE))
    for parts in (i3, square, l4):  # the same solid: mass properties unchanged
        for a, b in zip(mass_properties(parts), mass_properties(merge_convex_parts(parts))):
            np.testing.assert_allclose(a, b, atol=1e-15)


def test_merge_convex_parts__keeps_non_convex_overlapping_and_edge_touching_parts_apart():
    from packbench.datasets.hulls import merge_convex_parts

    ell = [box((0.12, 0.06, 0.06), (0.06, 0.03, 0.03)), box((0.06, 0.06, 0.06), (0.03, 0.09, 0.03))]
    overlapping = [box((0.06,) * 3), box((0.06,) * 3, (0.03, 0.0, 0.0))]  # hull 0.09 wide < 2 cubes
    diagonal = [box((0.06,) * 3), box((0.06,) * 3, (0.06, 0.06, 0.0))]  # touch along an edge only
    apart = [box((0.06,) * 3), box((0.06,) * 3, (0.07, 0.0, 0.0))]
    for parts in (ell, overlapping, diagonal, apart):
        assert len(merge_convex_parts(parts)) == 2


def test_sim__fused_parts_collide_like_the_separate_cubes():
    # A cube dropped into the notch of an L of three cubes reaches the floor with or without fusion.
    cells = [(0, 0), (1, 0), (0, 1)]
    parts = [box((CUBE,) * 3, (CUBE * i, CUBE * j, 0.0)) for i, j in cells]
    com = np.mean([(CUBE * i, CUBE * j, 0.0) for i, j in cells], axis=0)
    parts = [(v - com, f) for v, f in parts]
    for merge in (False, True):
        with sim_with("partial", merge_parts=merge) as sim:
            v3 = sim.add_object(parts, 3 * CUBE**3, pose(0.1 + com[0], 0.1 + com[1], CUBE / 2), "v3")
            sim.settle(v3)
            cube = add_box(sim, (0.05,) * 3, 0.1 + CUBE, 0.1 + CUBE, 0.025)
            assert sim.settle(cube).settled
            assert sim.object_states()[1].position[2] == pytest.approx(0.025, abs=1e-3)


def _pile(sim, n=8):
    """Drop ``n`` boxes of assorted sizes one by one, settling each; yields after each settle."""
    rng = np.random.default_rng(3)
    for k in range(n):
        size = tuple(rng.uniform(0.04, 0.09, 3))
        x, y = rng.uniform(0.06, 0.26, 2)
        add_box(sim, size, x, y, 0.1 + size[2] / 2 + 0.08 * (k // 4), name=f"b{k}")
        yield sim.settle(sim.bodies[-1])


@pytest.mark.parametrize("sleep", [False, True])
def test_sim__rescan_at_zero_tolerance_equals_a_full_rescan_after_settles_and_removals(sleep):
    with sim_with(sleep=sleep) as sim:
        hm = sim.heightmap(0.01)
        for _ in _pile(sim):
            hm, cast = sim.rescan(0.01, hm, 0.0)
            np.testing.assert_array_equal(hm, sim.heightmap(0.01))
            hm, cast = sim.rescan(0.01, hm, 0.0)  # nothing moved since: nothing to re-cast
            assert cast == 0
        sim.remove_object(sim.bodies[2])
        hm, cast = sim.rescan(0.01, hm, 0.0)
        assert 0 < cast < hm.size
        np.testing.assert_array_equal(hm, sim.heightmap(0.01))


def test_sim__rescan_recasts_only_new_objects_when_nothing_else_moved():
    with sim_with("partial") as sim:  # frozen objects never move
        hm = sim.heightmap(0.01)
        for _ in _pile(sim, 5):
            hm, cast = sim.rescan(0.01, hm, 0.0)
            i0, i1, j0, j1 = sim.cell_rect(sim.bodies[-1], 0.01)
            assert cast == (i1 - i0) * (j1 - j0)
            np.testing.assert_array_equal(hm, sim.heightmap(0.01))


def test_sim__rescan_with_a_tolerance_sees_each_object_within_it():
    tol = 1e-3
    with sim_with(sleep=False) as sim:  # awake piles creep by micrometres at every settle
        p, cid = sim._p, sim._cid
        hm = sim.heightmap(0.01)
        total, stale = 0, 0
        for _ in _pile(sim):
            hm, cast = sim.rescan(0.01, hm, tol, full_fraction=1.0)
            total += cast
            # Each object is seen where it was last scanned, less than tol from where it is now:
            # the map equals a full scan of the scene with every object put back there.
            state = p.saveState(physicsClientId=cid)
            for b, ((x, q), pts) in sim._scanned.items():
                stale += int(not np.array_equal(pts, sim._poses()[b][1]))
                assert np.abs(pts - sim._poses()[b][1]).max() <= tol
                p.resetBasePositionAndOrientation(b, x, q, physicsClientId=cid)
            # (Bullet's reported and set poses agree to ~1e-6 m, far inside tol)
            np.testing.assert_allclose(hm, sim.heightmap(0.01), atol=1e-5)
            p.restoreState(state, physicsClientId=cid)  # (the full scan's reference poses stay the same)
        assert stale > 0  # some objects did move a little and were not re-cast
        assert total < 8 * hm.size / 2  # far fewer rays than a full rescan per placement


def test_sim__settle_ends_after_rest_checks_calm_checks_at_its_cadence():
    for checks in (2, 4):
        with sim_with(rest_checks=checks) as sim:
            body = add_box(sim, (CUBE,) * 3, 0.16, 0.16, CUBE / 2 + 0.03)  # 3 cm fall
            res = sim.settle(body)
            cfg = sim.cfg
            assert res.settled and not res.unstable
            assert res.steps % cfg.check_every == 0 and res.sim_time_s >= cfg.min_sim_time_s
            # the calm streak: rest_checks checks, check_every steps apart, ending at the last step
            streak = res.sim_time_s - res.rest_time_s
            assert streak == pytest.approx((checks - 1) * cfg.check_every * cfg.time_step_s)
            lin, ang = sim.velocities(body)
            assert np.linalg.norm(lin) < cfg.linear_speed_tol and np.linalg.norm(ang) < cfg.angular_speed_tol
            if checks == 2:
                steps2 = res.steps
    assert res.steps == steps2 + 2 * sim.cfg.check_every  # two more calm checks, no other change


def test_sim__settle_caps_at_max_sim_time_and_reports_unsettled():
    with sim_with(max_sim_time_s=0.05, min_sim_time_s=0.0) as sim:
        body = add_box(sim, (CUBE,) * 3, 0.16, 0.16, 0.25)  # still falling after 0.05 s
        res = sim.settle(body)
        assert not res.settled and not res.unstable
        assert res.sim_time_s == pytest.approx(0.05, abs=sim.cfg.time_step_s * sim.cfg.check_every)


# --------------------------------------------------------------------------- the heightmap's cover
def test_sim__centre_rays_miss_a_thin_wall_between_cell_centres_and_the_cover_sees_it():
    # a 4 mm plate standing between the centres of cells 1 and 2 (x in [16.5, 20.5] mm)
    for read, seen in (("rays", False), ("cover", True)):
        with sim_with("kinematic", heightmap=read) as sim:
            add_box(sim, (0.004, 0.1, 0.08), 0.0185, 0.15, 0.04)
            hm = sim.heightmap(0.01)
            assert bool(np.all(np.abs(hm[1, 11:19] - 0.08) < 2e-4)) is seen
            assert hm[:, :10].max() == 0.0 and hm[2:].max() == 0.0  # 0.5 mm into cell 2: not claimed


def test_sim__cover_ignores_an_edge_reaching_under_2_mm_into_a_cell_and_claims_one_reaching_more():
    # a 6 cm cube from x = 20 mm: its far face 1.5 mm (first) or 3 mm (second) into cell 8
    for far, claimed in ((0.0815, False), (0.083, True)):
        with sim_with("kinematic", heightmap="cover") as sim:
            add_box(sim, (far - 0.02, CUBE, CUBE), (far + 0.02) / 2, 0.15, CUBE / 2)
            hm = sim.heightmap(0.01)
            np.testing.assert_allclose(hm[2:8, 13:18], CUBE, atol=2e-4)  # centres covered: the rays
            assert bool(np.all(hm[8, 13:18] > 0)) is claimed


def test_sim__rescan_with_the_cover_equals_a_full_scan_after_settles_and_removals():
    with sim_with(heightmap="cover") as sim:
        hm = sim.heightmap(0.01)
        for _ in _pile(sim, 8):
            hm, _ = sim.rescan(0.01, hm, 0.0)
            np.testing.assert_array_equal(hm, sim.heightmap(0.01))
        sim.remove_object(sim.bodies[2])
        hm, _ = sim.rescan(0.01, hm, 0.0)
        np.testing.assert_array_equal(hm, sim.heightmap(0.01))
        assert set(sim._cover) == set(sim.bodies)


def test_sim__cover_follows_an_object_that_moved():
    with sim_with("kinematic", heightmap="cover") as sim:
        body = add_box(sim, (0.004, 0.1, 0.08), 0.0185, 0.15, 0.04)
        hm = sim.heightmap(0.01)
        assert hm[1].max() > 0.07
        # moved 5 mm: its wall now meets shrunk cell 2 only; re-rasterised, cell 1 cleared
        (x, y, z), q = sim._p.getBasePositionAndOrientation(body, physicsClientId=sim._cid)
        sim._p.resetBasePositionAndOrientation(body, [x + 0.05, y, z], q, physicsClientId=sim._cid)
        hm, _ = sim.rescan(0.01, hm, 0.0)
        assert hm[1].max() == 0.0 and (hm[2, 11:19] > 0.07).all()


def _tilted(x, y, z, angle):
    """Pose rotated by ``angle`` about the world y axis (the top leans towards +x)."""
    T = pose(x, y, z)
    c, s = math.cos(angle), math.sin(angle)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    return T


ASLEEP_AT_ANY_SPEED = dict(sleep=True, sleep_speed=1.0, sleep_spin=10.0)  # every body sleeps after a settle


def test_sim__resting_bodies_sleep_and_stay_exactly_put_while_a_far_object_settles():
    with sim_with(**ASLEEP_AT_ANY_SPEED) as sim:
        a = add_box(sim, (CUBE,) * 3, 0.05, 0.05, CUBE / 2)
        sim.settle(a)
        assert sim.sleeping == [a]
        T0 = sim.object_states()[0].transform
        b = add_box(sim, (CUBE,) * 3, 0.26, 0.26, CUBE / 2 + 0.02)
        assert sim.settle(b).settled
        assert sim.sleeping == [a, b]
        np.testing.assert_array_equal(sim.object_states()[0].transform, T0)
    with sim_with(sleep=False) as sim:
        sim.settle(add_box(sim, (CUBE,) * 3, 0.05, 0.05, CUBE / 2))
        assert sim.sleeping == []


def test_sim__removing_a_support_wakes_what_rested_on_it():
    with sim_with(**ASLEEP_AT_ANY_SPEED) as sim:
        a = add_box(sim, (CUBE,) * 3, 0.1, 0.1, CUBE / 2)
        sim.settle(a)
        sim.settle(add_box(sim, (CUBE,) * 3, 0.1, 0.1, 1.5 * CUBE))
        sim.remove_object(a)
        res = sim.settle()
        (state,) = sim.object_states()
        assert res.settled and state.position[2] == pytest.approx(CUBE / 2, abs=5e-4)


@pytest.mark.parametrize("sleep_kw", [ASLEEP_AT_ANY_SPEED, {**ASLEEP_AT_ANY_SPEED, "wake_move_m": 10.0}],
                         ids=["wake-on-move", "no-wake-on-move"])
def test_sim__a_moving_body_wakes_what_it_reaches_so_dominoes_fall_as_when_awake(sleep_kw):
    """Two planks stand asleep; a third released leaning falls on the first, which falls on the second.

    Only the first moved body's own neighbours are woken at the start (none here): the chain
    needs the wake-on-move rule, and without it (``wake_move_m`` huge) both planks stay put.
    """
    size = (0.02, 0.08, 0.20)

    def play(**kw):
        with sim_with(**kw) as sim:
            for x in (0.15, 0.24):
                sim.settle(add_box(sim, size, x, 0.16, 0.10, name="plank"))
            before = [s.position for s in sim.object_states()]
            body = sim.add_object([box(size)], float(np.prod(size)), _tilted(0.06, 0.16, 0.101, 0.25), "plank")
            assert sim.settle(body).settled
            after = [s.position for s in sim.object_states()]
            return np.array(after), [float(np.linalg.norm(q - p)) for p, q in zip(before, after)]

    pos, moved = play(**sleep_kw)
    if "wake_move_m" in sleep_kw:
        assert moved == [0.0, 0.0]
    else:
        awake, _ = play(sleep=False)
        assert min(moved) > 0.02  # both planks knocked over ...
        np.testing.assert_allclose(pos, awake, atol=5e-3)  # ... where they fall when every body is awake


@pytest.mark.parametrize("sleep", [True, False])
def test_sim__reset_gives_the_episode_a_fresh_world_identical_to_a_new_sim(sleep):
    def episode(sim):
        states = []
        for _ in _pile(sim, 6):
            states.append(np.stack([s.transform for s in sim.object_states()]))
        sim.remove_object(sim.bodies[1])
        sim.settle()
        return states + [np.stack([s.transform for s in sim.object_states()])]

    with sim_with(sleep=sleep) as sim:
        first = episode(sim)
        sim.reset()
        assert sim.bodies == [] and sim.sleeping == []
        again = episode(sim)
    with sim_with(sleep=sleep) as fresh:
        new = episode(fresh)
    for a, b, c in zip(first, again, new):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_sim__a_body_still_moving_after_the_settle_stays_awake_and_keeps_falling():
    """A settle capped mid-fall: the body stays awake (above ``sleep_speed``) and falls at the next settle."""
    kw = dict(sleep=True, max_sim_time_s=0.05, min_sim_time_s=0.0)
    with sim_with(**kw) as sim:
        body = add_box(sim, (CUBE,) * 3, 0.1, 0.1, 0.2)
        assert not sim.settle(body).settled
        assert sim.sleeping == []
        for _ in range(40):
            sim.settle()
        assert sim.object_states()[0].position[2] == pytest.approx(CUBE / 2, abs=5e-4)
        assert sim.sleeping == [body]


@pytest.mark.parametrize("kw", [{}, ASLEEP_AT_ANY_SPEED], ids=["defaults", "all-asleep"])
def test_sim__neighbour_queries_with_a_clearance_wake_what_a_query_at_every_step_wakes(kw, monkeypatch):
    """The clearance kept by each neighbour query (``_Watch._REACH_M``) skips queries, never a wake.

    With the reach at 0 every moved body asks Bullet at every step, which is the rule itself;
    the piles, with their sleepers, wakes and pushes, must come out bit-identical.
    """
    import packbench.env.sim as sim_module

    def pile():
        with sim_with(**kw) as sim:
            states = [np.stack([s.transform for s in sim.object_states()]) for _ in _pile(sim, 10)]
            sim.remove_object(sim.bodies[3])
            sim.settle()
            return states + [np.stack([s.transform for s in sim.object_states()])]

    calls = []
    near = sim_module.PackingSim._near
    monkeypatch.setattr(sim_module.PackingSim, "_near", lambda self, *a: calls.append(a) or near(self, *a))
    cached = pile()
    n_cached = len(calls)
    monkeypatch.setattr(sim_module._Watch, "_REACH_M", 0.0)
    calls.clear()
    every_step = pile()
    assert len(calls) > 2 * n_cached  # the clearance did skip queries
    assert len(cached) == len(every_step)
    for a, b in zip(cached, every_step):
        np.testing.assert_array_equal(a, b)


def test_sim__hull_vertices_follow_every_pose_change_and_reused_body_ids():
    with sim_with("kinematic") as sim:
        a = add_box(sim, (CUBE,) * 3, 0.1, 0.1, CUBE / 2)
        lo, hi = sim.aabb(a)
        np.testing.assert_allclose(lo, (0.07, 0.07, 0.0), atol=1e-12)
        np.testing.assert_allclose(hi, (0.13, 0.13, CUBE), atol=1e-12)
        p, cid, s = sim._p, sim._cid, sim._scale
        p.resetBasePositionAndOrientation(a, [0.2 * s, 0.1 * s, CUBE / 2 * s], [0, 0, 0, 1], physicsClientId=cid)
        np.testing.assert_allclose(sim.aabb(a)[0], (0.17, 0.07, 0.0), atol=1e-12)
        sim.remove_object(a)
        b = add_box(sim, (0.02, 0.02, 0.02), 0.2, 0.1, 0.01)  # Bullet reuses the freed id
        assert b == a
        np.testing.assert_allclose(sim.aabb(b)[0], (0.19, 0.09, 0.0), atol=1e-12)
