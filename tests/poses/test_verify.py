"""verify_poses / keep_verified on boxes whose stable and unstable poses are known."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from packbench.config import VerifyConfig
from packbench.datasets.meshio import write_parts_obj
from packbench.poses.verify import keep_verified, rotation_angle, verify_poses
from packbench.types import PoseEvidence, StablePose


def box(size):
    from scipy.spatial import ConvexHull

    v = np.array(list(itertools.product(*[(-h / 2, h / 2) for h in size])))
    return [(v, ConvexHull(v).simplices)]


def rot(axis, angle):
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def resting(T, size):
    """``T`` lifted so the box of ``size`` rests on z = 0 (as stable.py's poses do)."""
    T = T.copy()
    corners = np.array(list(itertools.product(*[(-h / 2, h / 2) for h in size])))
    T[2, 3] = -(corners @ T[:3, :3].T)[:, 2].min()
    return T


def poses_of(size, transforms):
    return [StablePose(resting(T, size), 1.0 / len(transforms)) for T in transforms]


def test_verify_poses__box_lying_on_each_face_is_stable_and_stays_put():
    size = (0.10, 0.05, 0.04)
    faces = [np.eye(4), rot(0, math.pi / 2), rot(1, math.pi / 2), rot(0, math.pi)]
    out = verify_poses(box(size), float(np.prod(size)), poses_of(size, faces))
    assert [p.evidence.stable for p in out] == [True] * 4
    assert max(p.evidence.drift_m for p in out) < 0.002
    assert max(p.evidence.rotation_rad for p in out) < math.radians(1.0)
    assert all(0 < p.evidence.settle_time_s < 1.5 for p in out)


def test_verify_poses__tall_box_on_its_small_end_passes_when_really_stable():
    size = (0.02, 0.02, 0.20)  # COM 10 cm above a 2 cm square: tips only beyond 5.7 degrees
    (pose,) = verify_poses(box(size), float(np.prod(size)), poses_of(size, [np.eye(4)]))
    assert pose.evidence.stable and pose.evidence.drift_m < 0.005


def test_verify_poses__poses_balanced_on_an_edge_fail():
    size = (0.10, 0.04, 0.08)  # 45 degrees onto a long edge: the COM is off the edge, it falls
    cube = (0.06, 0.06, 0.06)  # 45 degrees onto an edge: balanced, only the tilted drops fall
    (a,) = verify_poses(box(size), float(np.prod(size)), poses_of(size, [rot(0, math.pi / 4)]))
    (b,) = verify_poses(box(cube), 0.06**3, poses_of(cube, [rot(1, math.pi / 4)]))
    assert not a.evidence.stable and a.evidence.rotation_rad > math.radians(30)
    assert not b.evidence.stable and b.evidence.rotation_rad > math.radians(30)
    (c,) = verify_poses(box(cube), 0.06**3, poses_of(cube, [rot(1, math.pi / 4)]),
                        replace(VerifyConfig(), tilt_rad=0.0))
    assert c.evidence.rotation_rad < math.radians(1.0)  # why the tilted drops exist


def test_verify_poses__is_deterministic_and_order_independent(tmp_path):
    size = (0.08, 0.05, 0.03)
    poses = poses_of(size, [np.eye(4), rot(0, math.pi / 4), rot(1, math.pi / 2)])
    first = verify_poses(box(size), float(np.prod(size)), poses)
    again = verify_poses(write_parts_obj(tmp_path / "b.obj", box(size)), float(np.prod(size)), poses)
    alone = verify_poses(box(size), float(np.prod(size)), poses[2:])
    assert [p.evidence for p in first] == [p.evidence for p in again]
    assert alone[0].evidence == first[2].evidence
    np.testing.assert_array_equal(first[1].transform, poses[1].transform)  # poses are not moved


def test_verify_poses__disabled_or_empty_returns_the_input():
    size = (0.05, 0.05, 0.05)
    poses = poses_of(size, [np.eye(4)])
    assert verify_poses(box(size), 1e-4, poses, replace(VerifyConfig(), enabled=False)) == poses
    assert verify_poses(box(size), 1e-4, []) == []


def test_keep_verified__keeps_stable_poses_and_requires_evidence():
    good = StablePose(np.eye(4), 0.5, PoseEvidence(0.0, 0.0, 0.1, True))
    bad = StablePose(np.eye(4), 0.5, PoseEvidence(0.05, 1.0, 0.5, False))
    assert keep_verified([bad, good]) == [good]
    with pytest.raises(ValueError, match="pose 1"):
        keep_verified([good, StablePose(np.eye(4), 0.5)])


def test_rotation_angle__matches_the_constructed_angle():
    assert rotation_angle(np.eye(3), rot(2, 0.3)[:3, :3]) == pytest.approx(0.3)
    assert rotation_angle(rot(0, 1.0)[:3, :3], rot(0, 1.0)[:3, :3]) == pytest.approx(0.0, abs=1e-7)
