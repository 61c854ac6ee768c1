"""Algorithm 2 duplicate removal and canonical frames (packbench.poses.dedup)."""

import math
import time

import numpy as np
import pytest
import trimesh

from packbench.config import DedupConfig
from packbench.poses.dedup import canonical_transforms, canonicalize, dedup_poses, voxelize_solid
from packbench.poses.stable import compute_stable_poses
from packbench.types import StablePose

from pose_shapes import A, polycube, random_rigid  # noqa: E402


def posed(mesh, tf):
    return np.asarray(mesh.vertices) @ tf[:3, :3].T + tf[:3, 3]


def same_point_set(a, b, tol=1e-6):
    """Symmetric nearest-neighbour distance below tol (vertex sets of posed meshes)."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return d.min(axis=1).max() < tol and d.min(axis=0).max() < tol


def kept(mesh):
    return dedup_poses(mesh, compute_stable_poses(mesh))


def test_dedup_poses__cube_six_faces_are_one():
    out = kept(trimesh.creation.box([0.1, 0.1, 0.1]))
    assert len(out) == 1
    assert out[0].merged == (0, 1, 2, 3, 4, 5)
    assert out[0].probability == pytest.approx(1.0, abs=1e-12)


def test_dedup_poses__box_two_by_one_by_one_gives_two():
    box = trimesh.creation.box([0.2, 0.1, 0.1])
    raw = compute_stable_poses(box)
    out = dedup_poses(box, raw)
    assert [len(p.merged) for p in out] == [4, 2]  # lying on a long face, standing on an end
    for p in out:
        assert p.probability == pytest.approx(sum(raw[i].probability for i in p.merged), abs=1e-12)
    heights = [posed(box, p.transform)[:, 2].max() for p in out]
    np.testing.assert_allclose(heights, [0.1, 0.2], atol=1e-9)


def test_dedup_poses__cylinder_standing_and_lying():
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32)
    raw = compute_stable_poses(cyl)
    out = dedup_poses(cyl, raw)
    assert len(raw) == 34 and len(out) == 2
    lying_h = round(0.08 * math.cos(math.pi / 32), 6)  # the 32-gon's width across flats
    by_height = {round(float(posed(cyl, p.transform)[:, 2].max()), 6): p for p in out}
    assert set(by_height) == {lying_h, 0.1}
    assert len(by_height[lying_h].merged) == 32 and len(by_height[0.1].merged) == 2


def test_dedup_poses__torus_either_side_is_one():
    out = kept(trimesh.creation.torus(0.06, 0.02))
    assert len(out) == 1 and out[0].merged == (0, 1)


def test_dedup_poses__icosahedron_faces_are_one():
    # its outline on a face is a hexagon but the solid is only 3-fold symmetric about the
    # vertical: the min-AABB yaw is ambiguous, and all tied canonical frames must be compared
    out = kept(trimesh.creation.icosahedron().apply_scale(0.05))
    assert len(out) == 1 and len(out[0].merged) == 20


# Hand counts for docs/method/datasets.md's BlockOut pieces (cells in cube units, one layer, COM = mean of the
# cube centres). Raw = stable hull faces; kept = classes under rotations of the object.
BLOCKOUT = [
    # monocube: 6 faces, all the same
    ("monocube", [(0, 0)], 6, 1),
    # domino: 4 long 2x1 faces (flat/on edge are the same) + 2 square ends
    ("domino", [(0, 0), (1, 0)], 6, 2),
    # I3: as the domino, 4 long faces + 2 ends
    ("I3", [(0, 0), (1, 0), (2, 0)], 6, 2),
    # square 2x2x1: 2 big faces (flat) + 4 2x1 sides (on edge)
    ("square", [(0, 0), (1, 0), (0, 1), (1, 1)], 6, 2),
    # V3: hull = pentagon prism; COM (5/6, 5/6). Top/bottom (one pose: the 180° turn about the
    # diagonal maps one onto the other), outer long sides y=0 / x=0 (one pose), short ends x=2 /
    # y=2 (COM 1/6 inside: stable, one pose), the diagonal x+y=3 resting on both arm tips.
    ("V3", [(0, 0), (1, 0), (0, 1)], 7, 4),
    # L4: COM (5/4, 3/4). Top and bottom are mirror images (L vs J): 2 poses. Long side y=0,
    # side x=0 (bar vertical on the foot), bar end x=3 (COM 1/4 inside) and the diagonal
    # x+2y=5 are stable and all different; the foot's end y=2 (x in [0,1], COM x=5/4) topples.
    ("L4", [(0, 0), (1, 0), (2, 0), (0, 1)], 6, 6),
    # T4: COM (3/2, 3/4); mirror-symmetric, so top = bottom. Long side y=0; bar ends x=0 / x=3
    # (one pose); stem end y=2 (COM centred); two diagonals (one pose). 8 raw, 5 kept.
    ("T4", [(0, 0), (1, 0), (2, 0), (1, 1)], 8, 5),
    # Z4: COM (3/2, 1). Top and bottom are mirror images (Z vs S): 2 poses. Long sides y=0 / y=2
    # (one pose, by the 180° turn about z); diagonals (one pose). The ends x=0 / x=3 have the
    # COM exactly above an edge: knife edges, not stable. 6 raw, 4 kept.
    ("Z4", [(0, 0), (1, 0), (1, 1), (2, 1)], 6, 4),
]


@pytest.mark.parametrize("name,cells,n_raw,n_kept", BLOCKOUT, ids=[b[0] for b in BLOCKOUT])
def test_dedup_poses__blockout_hand_counts(name, cells, n_raw, n_kept):
    piece = polycube(cells)
    raw = compute_stable_poses(piece)
    out = dedup_poses(piece, raw)
    assert (len(raw), len(out)) == (n_raw, n_kept)
    assert sorted(i for p in out for i in p.merged) == list(range(n_raw))
    assert sum(p.probability for p in out) == pytest.approx(1.0, abs=1e-12)


def test_dedup_poses__l_piece_mirror_flat_poses_stay_distinct():
    l4 = polycube([(0, 0), (1, 0), (2, 0), (0, 1)])
    raw = compute_stable_poses(l4)
    flat = [i for i, p in enumerate(raw) if posed(l4, p.transform)[:, 2].max() < A + 1e-6]
    assert len(flat) == 2
    out = dedup_poses(l4, raw)
    assert [p.merged for p in out if set(p.merged) & set(flat)] == [(flat[0],), (flat[1],)]
    # their best overlap is 3 of 4 cubes: XOR / own = 2/4, far above c
    pitch = DedupConfig().voxel_pitch_m
    shape = (int(round(2 * A / pitch)), int(round(3 * A / pitch)), int(round(A / pitch)))
    occ = [voxelize_solid(posed(l4, tf), l4.faces, shape, pitch)
           for i in flat for tf in canonical_transforms(l4, raw[i].transform)]
    ratio = min(np.count_nonzero(occ[0] ^ o) for o in occ[1:]) / np.count_nonzero(occ[0])
    assert ratio == pytest.approx(0.5, abs=0.02)


def test_canonicalize__aabb_is_minimal_and_anchored():
    polytope = trimesh.convex.convex_hull(np.random.default_rng(7).normal(size=(30, 3)) * [0.05, 0.08, 0.03])
    for mesh in (polycube([(0, 0), (1, 0), (2, 0), (0, 1)]), polytope):
        for p in compute_stable_poses(mesh):
            tf = canonicalize(mesh, p.transform)
            v = posed(mesh, tf)
            np.testing.assert_allclose(v.min(axis=0), 0.0, atol=1e-12)
            s = v.max(axis=0)
            assert s[0] <= s[1] + 1e-9
            # brute force over yaws: no rotation about z gives a smaller footprint rectangle
            yaws = np.linspace(0, math.pi / 2, 721)
            x = np.cos(yaws)[:, None] * v[:, 0] - np.sin(yaws)[:, None] * v[:, 1]
            y = np.sin(yaws)[:, None] * v[:, 0] + np.cos(yaws)[:, None] * v[:, 1]
            assert s[0] * s[1] <= (np.ptp(x, axis=1) * np.ptp(y, axis=1)).min() + 1e-12
            assert abs(posed(mesh, p.transform)[:, 2].max() - s[2]) < 1e-9  # yaw only: same height


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dedup_poses__invariant_under_rigid_motion(seed):
    rng = np.random.default_rng(seed)
    polytope = trimesh.convex.convex_hull(np.random.default_rng(50 + seed).normal(size=(30, 3)) * [0.05, 0.08, 0.03])
    for mesh in (polycube([(0, 0), (1, 0), (2, 0), (0, 1)]), polytope):
        moved = mesh.copy().apply_transform(random_rigid(rng))
        a, b = kept(mesh), kept(moved)
        assert len(a) == len(b)
        for p in a:  # match as sets: equal-probability poses may come in either order
            va = posed(mesh, p.transform)
            assert any(abs(p.probability - q.probability) < 1e-9 and same_point_set(va, posed(moved, q.transform))
                       for q in b)


def test_voxelize_solid__grid_aligned_solids_are_exact():
    pitch = 0.004
    cube = trimesh.creation.box([A] * 3).apply_translation([A / 2] * 3)
    occ = voxelize_solid(cube.vertices, cube.faces, (20, 20, 20), pitch)
    assert occ.sum() == 15**3 and occ[:15, :15, :15].all()
    l4 = polycube([(0, 0), (1, 0), (2, 0), (0, 1)])
    occ = voxelize_solid(l4.vertices, l4.faces, (45, 30, 15), pitch)
    assert occ.sum() == 4 * 15**3
    assert occ[:45, :15].all() and occ[:15, 15:].all() and not occ[15:, 15:].any()


def test_voxelize_solid__faces_through_voxel_centres_keep_parity():
    # every face of this box passes exactly through a plane of voxel centres: shared edges and
    # vertices are hit by the column rays, and each column must still enter and leave once
    pitch = 0.004
    box = trimesh.creation.box([0.056] * 3).apply_translation([0.03] * 3)
    occ = voxelize_solid(box.vertices, box.faces, (16, 16, 16), pitch)
    count = occ.sum(axis=2)
    footprint = count > 0
    rows, cols = footprint.any(axis=1), footprint.any(axis=0)
    assert np.array_equal(footprint, rows[:, None] & cols[None, :])  # a rectangle, no lost column
    assert rows.sum() in (14, 15) and cols.sum() in (14, 15)
    # a centre exactly on the top face may fall either side; every column is one run from z = 0
    assert set(np.unique(count[footprint])) <= {14, 15}
    assert np.all(occ.argmin(axis=2)[footprint] == count[footprint])


def test_voxelize_solid__matches_containment_on_concave_mesh():
    torus = trimesh.creation.torus(0.05, 0.02).apply_translation([0.07, 0.07, 0.02])
    pitch = 0.004
    shape = (35, 35, 10)
    occ = voxelize_solid(torus.vertices, torus.faces, shape, pitch)
    centres = (np.argwhere(np.ones(shape, dtype=bool)) + 0.5) * pitch
    assert np.array_equal(occ.ravel(), torus.contains(centres))
    assert occ.sum() * pitch**3 == pytest.approx(torus.volume, rel=0.03)


def test_dedup_poses__keeps_evidence_and_handles_empty():
    assert dedup_poses(trimesh.creation.box([0.1] * 3), []) == []
    box = trimesh.creation.box([0.2, 0.1, 0.1])
    raw = compute_stable_poses(box)
    out = dedup_poses(box, [StablePose(p.transform, p.probability, evidence=f"e{i}") for i, p in enumerate(raw)])
    assert len(out) == 2
    assert all(p.evidence in {f"e{i}" for i in p.merged} for p in out)


def test_dedup_poses__object_smaller_than_a_voxel_raises():
    tiny = trimesh.creation.box([0.001] * 3)
    with pytest.raises(ValueError, match="occupies no voxel"):
        dedup_poses(tiny, compute_stable_poses(tiny), DedupConfig(voxel_pitch_m=0.01))


def test_dedup_poses__twenty_centimetre_object_is_fast():
    # a concave, irregular 20 cm object with ~10 poses must dedup in about a second
    t4 = polycube([(0, 0), (1, 0), (2, 0), (1, 1)]).apply_scale(0.2 / (3 * A))
    raw = compute_stable_poses(t4)
    start = time.perf_counter()
    out = dedup_poses(t4, raw)
    assert time.perf_counter() - start < 2.0
    assert len(out) == 5
