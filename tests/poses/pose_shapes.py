"""Closed-form test shapes shared by the pose tests."""

import numpy as np
import trimesh

A = 0.06  # BlockOut cube side, metres


def polycube(cells):
    """Flat polycube of A-sized cubes at integer cells (x, y), union by manifold3d."""
    boxes = [trimesh.creation.box([A] * 3).apply_translation([A * (x + 0.5), A * (y + 0.5), A / 2]) for x, y in cells]
    return boxes[0] if len(boxes) == 1 else trimesh.boolean.union(boxes, engine="manifold")


def random_rigid(rng):
    """A random rotation (uniform quaternion) and a translation in [-1, 1]^3 m, as 4x4."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    tf = np.eye(4)
    tf[:3, :3] = trimesh.transformations.quaternion_matrix(q)[:3, :3]
    tf[:3, 3] = rng.uniform(-1.0, 1.0, size=3)
    return tf
