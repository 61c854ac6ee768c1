"""Planar-stable poses on closed-form shapes (packbench.poses.stable)."""

import math
import random

import numpy as np
import pytest
import trimesh

from packbench.config import StableConfig
from packbench.poses.stable import (
    compute_stable_poses,
    convex_hull_2d,
    pose_height,
    resting_faces,
    support_polygon_margin,
)

from pose_shapes import A, polycube, random_rigid  # noqa: E402


def rest_normal(pose):
    """The mesh-frame direction that the transform sends to -z (the resting face's normal)."""
    return pose.transform[:3, :3].T @ np.array([0.0, 0.0, -1.0])


def rect_solid_angle(a, b, d):
    """Solid angle of an a x b rectangle seen from distance d above its centre."""
    return 4.0 * math.asin(a * b / math.sqrt((a * a + 4 * d * d) * (b * b + 4 * d * d)))


def test_compute_stable_poses__cube_has_six_equal_poses():
    poses = compute_stable_poses(trimesh.creation.box([0.1, 0.1, 0.1]))
    assert len(poses) == 6
    np.testing.assert_allclose([p.probability for p in poses], 1 / 6, atol=1e-12)
    normals = np.round([rest_normal(p) for p in poses], 9)
    axes = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]
    assert sorted(map(tuple, np.abs(normals).tolist())) == sorted(axes * 2)


def test_compute_stable_poses__box_probabilities_match_solid_angles():
    poses = compute_stable_poses(trimesh.creation.box([0.2, 0.1, 0.1]))
    assert len(poses) == 6
    # long 0.2 x 0.1 faces at distance 0.05; square ends 0.1 x 0.1 at distance 0.1
    p_long = rect_solid_angle(0.2, 0.1, 0.05) / (4 * math.pi)
    p_end = rect_solid_angle(0.1, 0.1, 0.1) / (4 * math.pi)
    assert 4 * p_long + 2 * p_end == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose([p.probability for p in poses], [p_long] * 4 + [p_end] * 2, atol=1e-12)
    assert [round(abs(rest_normal(p)[0])) for p in poses] == [0, 0, 0, 0, 1, 1]


@pytest.mark.parametrize("sections", [9, 32])
def test_compute_stable_poses__prism_coplanar_triangles_merge(sections):
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=sections)
    poses = compute_stable_poses(cyl)
    # 2 caps + one pose per lateral quad (each quad is 2 coplanar hull triangles)
    assert len(poses) == 2 + sections
    caps = [p for p in poses if abs(rest_normal(p)[2]) > 0.999]
    sides = [p for p in poses if abs(rest_normal(p)[2]) < 1e-9]
    assert len(caps) == 2 and len(sides) == sections
    assert caps[0].probability == pytest.approx(caps[1].probability, abs=1e-12)
    np.testing.assert_allclose([p.probability for p in sides], sides[0].probability, atol=1e-12)
    assert sum(p.probability for p in poses) == pytest.approx(1.0, abs=1e-12)


def test_compute_stable_poses__icosahedron_twenty_poses_of_one_twentieth():
    poses = compute_stable_poses(trimesh.creation.icosahedron())
    assert len(poses) == 20
    np.testing.assert_allclose([p.probability for p in poses], 0.05, atol=1e-12)


def test_compute_stable_poses__torus_rests_on_either_side():
    poses = compute_stable_poses(trimesh.creation.torus(0.06, 0.02))
    assert len(poses) == 2
    np.testing.assert_allclose([p.probability for p in poses], 0.5, atol=1e-9)
    np.testing.assert_allclose(sorted(rest_normal(p)[2] for p in poses), [-1.0, 1.0], atol=1e-9)


def test_compute_stable_poses__transform_rests_object_on_plane():
    for mesh in (polycube([(0, 0), (1, 0), (2, 0), (0, 1)]), trimesh.creation.torus(0.06, 0.02)):
        com = mesh.center_mass
        for p in compute_stable_poses(mesh):
            tf = p.transform
            assert np.allclose(tf[:3, :3] @ tf[:3, :3].T, np.eye(3), atol=1e-12)
            assert np.linalg.det(tf[:3, :3]) == pytest.approx(1.0)
            v = mesh.vertices @ tf[:3, :3].T + tf[:3, 3]
            assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)
            np.testing.assert_allclose((tf[:3, :3] @ com + tf[:3, 3])[:2], 0.0, atol=1e-9)
            # the resting face is flat on the plane: at least 3 non-collinear vertices touch it
            touching = v[np.abs(v[:, 2]) < 1e-7, :2]
            assert len(convex_hull_2d(touching)) >= 3


def test_resting_faces__z_tetromino_end_is_a_knife_edge():
    # Z4 cells (0,0),(1,0),(1,1),(2,1): COM at (1.5, 1.0) cube units, exactly above the y=1 edge
    # of each 1-cube end face x=0 and x=3, across which it rolls onto the lower diagonal face.
    z4 = polycube([(0, 0), (1, 0), (1, 1), (2, 1)])
    faces = resting_faces(z4)
    ends = [f for f in range(len(faces.normals)) if abs(abs(faces.normals[f][0]) - 1) < 1e-9]
    assert len(ends) == 2
    for f in ends:
        assert abs(faces.margins[f]) < 1e-6  # manifold3d round-off is ~1e-9 m
        assert not faces.stable[f]
        target = faces.topples_to[f]
        assert faces.heights[target] < faces.heights[f]
    assert len(compute_stable_poses(z4)) == 6


def test_compute_stable_poses__knife_edge_tolerance_removes_marginal_pose():
    # L4 standing on the end of its long bar (face x=3): COM 0.25 cube = 15 mm inside the edge
    # towards the foot, and rolling over it lands on the lower diagonal face.
    l4 = polycube([(0, 0), (1, 0), (2, 0), (0, 1)])
    on_bar_end = lambda poses: [p for p in poses if rest_normal(p)[0] > 1 - 1e-9]  # face x = 3
    default = compute_stable_poses(l4)
    assert len(default) == 6 and len(on_bar_end(default)) == 1
    assert pose_height(l4, on_bar_end(default)[0].transform) == pytest.approx(3 * A)
    strict = compute_stable_poses(l4, StableConfig(knife_edge_m=0.02))
    assert len(strict) == 5 and not on_bar_end(strict)
    assert sum(p.probability for p in strict) == pytest.approx(1.0, abs=1e-12)


def test_compute_stable_poses__tessellated_ellipsoid_rests_on_its_flat_side():
    # every hull facet is narrower than the knife-edge band; the ones at the poles of the short
    # axis are still stable because every neighbour rolls back onto them
    e = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    e.vertices *= [1.5, 1.0, 0.6]
    poses = compute_stable_poses(e)
    assert poses
    assert all(abs(rest_normal(p)[2]) > math.cos(math.radians(10)) for p in poses)
    assert sum(p.probability for p in poses) == pytest.approx(1.0, abs=1e-12)


def test_compute_stable_poses__min_probability_drops_and_renormalises():
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32)
    poses = compute_stable_poses(cyl, StableConfig(min_probability=0.05))
    assert len(poses) == 2
    np.testing.assert_allclose([p.probability for p in poses], 0.5, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compute_stable_poses__invariant_under_rigid_motion(seed):
    rng = np.random.default_rng(seed)
    polytope = trimesh.convex.convex_hull(np.random.default_rng(100 + seed).normal(size=(40, 3)) * [0.05, 0.08, 0.03])
    for mesh in (polycube([(0, 0), (1, 0), (2, 0), (0, 1)]), polytope):
        moved_mesh = mesh.copy().apply_transform(random_rigid(rng))
        base, moved = compute_stable_poses(mesh), compute_stable_poses(moved_mesh)
        assert len(moved) == len(base)
        key = lambda m, ps: sorted((p.probability, pose_height(m, p.transform)) for p in ps)
        np.testing.assert_allclose(key(mesh, base), key(moved_mesh, moved), atol=1e-9)


def test_compute_stable_poses__deterministic_and_no_global_rng():
    mesh = polycube([(0, 0), (1, 0), (2, 0), (1, 1)])
    np.random.seed(123)
    random.seed(123)
    np_state, py_state = np.random.get_state()[1].copy(), random.getstate()
    a = compute_stable_poses(mesh)
    b = compute_stable_poses(mesh)
    assert np.array_equal(np.random.get_state()[1], np_state) and random.getstate() == py_state
    assert [p.probability for p in a] == [p.probability for p in b]
    assert all(np.array_equal(p.transform, q.transform) for p, q in zip(a, b))


def test_compute_stable_poses__rejects_invalid_meshes():
    open_box = trimesh.creation.box([0.1, 0.1, 0.1])
    open_box = trimesh.Trimesh(open_box.vertices, open_box.faces[:-1], process=False)
    with pytest.raises(ValueError, match="not watertight"):
        compute_stable_poses(open_box)
    nan_box = trimesh.creation.box([0.1, 0.1, 0.1])
    nan_vertices = np.where(np.arange(8)[:, None] == 0, np.nan, nan_box.vertices)
    nan_box = trimesh.Trimesh(nan_vertices, nan_box.faces, process=False)
    with pytest.raises(ValueError, match="non-finite"):
        compute_stable_poses(nan_box)
    with pytest.raises(ValueError, match="empty"):
        compute_stable_poses(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)))


def test_support_polygon_margin__unit_square():
    # four query points against the same unit square in the z=0 plane (one polygon each)
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    pts = np.array([[0.5, 0.5, 0], [0.9, 0.5, 0], [2.0, 0.5, 0], [2.0, 2.0, 0], [1.0, 0.3, 0]])
    n = len(pts)
    edge_face = np.repeat(np.arange(n), 4)
    p0 = np.tile(sq, (n, 1))
    p1 = np.tile(np.roll(sq, -1, axis=0), (n, 1))
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    centroids = np.tile([0.5, 0.5, 0.0], (n, 1))
    m = support_polygon_margin(pts, normals, centroids, edge_face, p0, p1)
    np.testing.assert_allclose(m, [0.5, 0.1, -1.0, -math.sqrt(2), 0.0], atol=1e-12)


def test_convex_hull_2d__ccw_without_collinear_points():
    pts = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [1, 1], [0, 1], [1, 0.5]], dtype=float)
    hull = convex_hull_2d(pts)
    assert {tuple(p) for p in hull.tolist()} == {(0, 0), (2, 0), (2, 1), (0, 1)}
    x, y = hull[:, 0], hull[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(2.0)  # CCW: positive


def test_pose_height__box_heights_are_its_extents():
    box = trimesh.creation.box([0.2, 0.1, 0.05])
    heights = sorted(round(pose_height(box, p.transform), 9) for p in compute_stable_poses(box))
    assert heights == [0.05, 0.05, 0.1, 0.1, 0.2, 0.2]


def test_compute_stable_poses__axis_aligned_keeps_signed_permutations_and_admits_knife_edges():
    import trimesh

    from packbench.build.procedural import blockout_pieces

    pieces = {s.name: trimesh.Trimesh(s.vertices, s.faces) for s in blockout_pieces(0.059)}
    loose = compute_stable_poses(pieces["t4"], StableConfig())
    aligned = compute_stable_poses(pieces["t4"], StableConfig(axis_aligned=True))
    assert len(loose) == 8 and len(aligned) == 6  # two tilted hull faces of the T are left out
    for p in aligned:
        r = p.transform[:3, :3]
        assert np.allclose(np.abs(r), np.round(np.abs(r))) and np.allclose(np.abs(r).sum(0), 1)
    assert sum(p.probability for p in aligned) == pytest.approx(1.0)
    z = compute_stable_poses(pieces["z4"], StableConfig(axis_aligned=True, keep_knife_edges=True))
    ends = [p for p in z if p.knife_edge]
    assert len(z) == 6 and len(ends) == 2  # the Z standing on either end: its COM over the edge
    for p in ends:  # standing: the piece's long axis (x) is vertical
        assert abs(p.transform[2, 0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="needs stable.axis_aligned"):
        compute_stable_poses(pieces["z4"], StableConfig(keep_knife_edges=True))
