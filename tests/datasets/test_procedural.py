"""Tests of the procedural generators (BlockOut, Kitchen bowls/boards, mechanical parts)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from packbench.datasets.procedural import BLOCKOUT_CELLS, blockout_pieces

CUBE = 0.06


def _mesh(shape) -> trimesh.Trimesh:
    return trimesh.Trimesh(shape.vertices, shape.faces, process=False)


def _assert_solid(shape) -> trimesh.Trimesh:
    mesh = _mesh(shape)
    assert shape.vertices.dtype == np.float64 and shape.vertices.shape[1] == 3
    assert shape.faces.dtype == np.int64 and shape.faces.shape[1] == 3
    assert mesh.is_watertight, shape.name
    assert mesh.is_winding_consistent, shape.name
    assert mesh.is_volume, shape.name
    assert mesh.volume > 0.0, shape.name
    assert len(mesh.split(only_watertight=False)) == 1, shape.name
    assert shape.licence == "CC0-1.0"
    assert shape.provenance["kind"] == "procedural"
    return mesh


def _t_junctions(vertices: np.ndarray, faces: np.ndarray, tol: float = 1e-9) -> int:
    """Count (edge, vertex) pairs where a vertex lies strictly inside a mesh edge."""
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    count = 0
    for a, b in edges:
        pa, pb = vertices[a], vertices[b]
        d = pb - pa
        t = (vertices - pa) @ d / (d @ d)
        closest = pa + np.clip(t, 0.0, 1.0)[:, None] * d
        dist = np.linalg.norm(vertices - closest, axis=1)
        inside = (t > 1e-9) & (t < 1 - 1e-9) & (dist < tol)
        count += int(inside.sum())
    return count


# --------------------------------------------------------------------------- BlockOut
def test_blockout_pieces__names_and_order_follow_spec():
    pieces = blockout_pieces()
    assert [p.name for p in pieces] == ["monocube", "domino", "i3", "square", "v3", "l4", "t4", "z4"]
    assert all(p.category is None for p in pieces)


def test_blockout_pieces__exact_volume_extents_and_watertight():
    expected_cells = {"monocube": (1, 1), "domino": (2, 1), "i3": (3, 1), "square": (2, 2),
                      "v3": (2, 2), "l4": (3, 2), "t4": (3, 2), "z4": (3, 2)}
    for piece in blockout_pieces(CUBE):
        mesh = _assert_solid(piece)
        k = len(BLOCKOUT_CELLS[piece.name])
        assert abs(mesh.volume - k * CUBE**3) < 1e-9
        nx, ny = expected_cells[piece.name]
        np.testing.assert_allclose(mesh.extents, [nx * CUBE, ny * CUBE, CUBE], atol=1e-12)
        np.testing.assert_allclose(mesh.bounds[0], [0.0, 0.0, 0.0], atol=1e-12)


def test_blockout_pieces__no_internal_faces_or_t_junctions():
    for piece in blockout_pieces(CUBE):
        assert _t_junctions(piece.vertices, piece.faces) == 0, piece.name
        # An internal face would lie on a cell boundary strictly inside the piece's footprint;
        # every face centroid must sit on the outer surface (signed distance ~ 0, not inside).
        mesh = _mesh(piece)
        centroids = mesh.triangles_center
        cells = np.array(BLOCKOUT_CELLS[piece.name], dtype=float)
        for c in centroids:
            # A point on the surface touches at least one cell that has no neighbour across it.
            on_z_face = abs(c[2]) < 1e-12 or abs(c[2] - CUBE) < 1e-12
            if on_z_face:
                continue
            ix, iy = c[0] / CUBE, c[1] / CUBE
            if abs(ix - round(ix)) < 1e-9:  # face normal along x: exactly one side occupied
                left = any((cells == [round(ix) - 1, np.floor(iy)]).all(1))
                right = any((cells == [round(ix), np.floor(iy)]).all(1))
                assert left != right, (piece.name, c)
            else:
                below = any((cells == [np.floor(ix), round(iy) - 1]).all(1))
                above = any((cells == [np.floor(ix), round(iy)]).all(1))
                assert below != above, (piece.name, c)


def test_blockout_pieces__parts_are_the_cubes():
    for piece in blockout_pieces(CUBE):
        cells = BLOCKOUT_CELLS[piece.name]
        assert piece.parts is not None and len(piece.parts) == len(cells)
        mins = set()
        for v, f in piece.parts:
            part = trimesh.Trimesh(v, f, process=False)
            assert part.is_watertight and part.is_volume
            assert abs(part.volume - CUBE**3) < 1e-12
            assert abs(part.convex_hull.volume - part.volume) < 1e-12  # exactly convex
            np.testing.assert_allclose(part.extents, [CUBE] * 3, atol=1e-12)
            mins.add(tuple(np.round(part.bounds[0] / CUBE).astype(int)))
        assert mins == {(x, y, 0) for x, y in cells}


def test_blockout_pieces__cube_size_scales_and_rejects_nonpositive():
    small = {p.name: p for p in blockout_pieces(0.01)}
    assert abs(_mesh(small["t4"]).volume - 4e-6) < 1e-12
    with pytest.raises(ValueError, match="cube edge"):
        blockout_pieces(0.0)
