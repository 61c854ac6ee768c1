"""Tests of the procedural generators (BlockOut, Kitchen bowls/boards, mechanical parts)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from packbench.build.procedural import BLOCKOUT_CELLS, blockout_pieces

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
    json.dumps(shape.provenance)  # plain JSON types only (manifests are JSON)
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


# --------------------------------------------------------------------------- shared fixtures
@pytest.fixture(scope="module")
def all_bowls():
    from packbench.build.procedural_kitchen import bowls

    return bowls(54, 0)


@pytest.fixture(scope="module")
def all_parts():
    from packbench.build.procedural_mech import mechanical_parts

    return mechanical_parts(120, 0)


def _n_distinct(shapes, rel: float = 1e-6) -> int:
    """Number of shapes whose (volume, sorted extents) differ from every earlier one."""
    keys = []
    for s in shapes:
        m = _mesh(s)
        key = np.r_[m.volume, np.sort(m.extents)]
        if all(np.any(np.abs(key - k) > rel * np.abs(k)) for k in keys):
            keys.append(key)
    return len(keys)


def test_as_generator__accepts_generator_or_int_and_refuses_none():
    from packbench.build.procedural import as_generator

    g = np.random.default_rng(3)
    assert as_generator(g) is g
    assert as_generator(5).integers(1 << 30) == np.random.default_rng(5).integers(1 << 30)
    with pytest.raises(TypeError, match="rng"):
        as_generator(None)


# --------------------------------------------------------------------------- bowls
def test_bowls__watertight_concave_and_distinct(all_bowls):
    assert len(all_bowls) == 54
    assert len({b.name for b in all_bowls}) == 54
    profiles = set()
    for b in all_bowls:
        mesh = _assert_solid(b)
        assert b.category == "bowl"
        assert mesh.volume / mesh.convex_hull.volume < 0.6, b.name
        assert abs(mesh.bounds[0, 2]) < 1e-12  # rests on z = 0
        p = b.provenance["params"]
        assert 0.04 <= p["radius"] <= 0.09 and 0.003 <= p["wall"] <= 0.008
        assert mesh.extents[0] <= 2 * (p["radius"] + p["lip_width"]) + 1e-7
        assert len(b.faces) <= 5000
        profiles.add(p["profile"])
    assert profiles == {"hemispherical", "conical", "flat", "flared"}
    assert _n_distinct(all_bowls) >= 50


def test_build_bowl__volume_matches_pappus_of_its_profile(all_bowls):
    from packbench.build.procedural_kitchen import _SEGMENTS, _bowl_section, build_bowl

    for b in all_bowls[:6]:
        params = b.provenance["params"]
        moment = 0.0  # integral of x over the profile area (polygon first moment)
        for poly in _bowl_section(params).to_polygons():
            x, y = poly[:, 0], poly[:, 1]
            xn, yn = np.roll(x, -1), np.roll(y, -1)
            cross = x * yn - xn * y
            moment += np.sum((x + xn) * cross) / 6.0
        # A revolve with n segments sweeps each radius x into a regular n-gon of area
        # (n/2) x^2 sin(2 pi/n), so V = n sin(2 pi / n) * integral(x dA).
        expected = _SEGMENTS * np.sin(2 * np.pi / _SEGMENTS) * abs(moment)
        assert abs(build_bowl(params).volume() - expected) < 1e-6 * expected, b.name


def test_bowls__deterministic_and_seed_dependent():
    from packbench.build.procedural_kitchen import bowls

    a, b, c = bowls(4, 11), bowls(4, np.random.default_rng(11)), bowls(4, 12)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.vertices, y.vertices)
        np.testing.assert_array_equal(x.faces, y.faces)
        assert x.provenance == y.provenance
    assert all(x.provenance["params"] != z.provenance["params"] for x, z in zip(a, c))


def test_bowls__provenance_rebuilds_the_mesh(all_bowls):
    from packbench.build.procedural import manifold_to_arrays
    from packbench.build.procedural_kitchen import build_bowl

    for b in all_bowls[:5]:
        assert b.provenance["generator"] == "kitchen.bowl" and isinstance(b.provenance["seed"], int)
        v, f = manifold_to_arrays(build_bowl(b.provenance["params"]))
        np.testing.assert_array_equal(v, b.vertices)
        np.testing.assert_array_equal(f, b.faces)


# --------------------------------------------------------------------------- boards
def test_boards__twenty_flat_boxes_in_range():
    from packbench.build.procedural_kitchen import boards

    shapes = boards(20, 0)
    assert len(shapes) == 20 and all(s.category == "board" for s in shapes)
    rounded = 0
    for s in shapes:
        mesh = _assert_solid(s)
        p = s.provenance["params"]
        length, width, t = mesh.extents
        assert 0.10 <= length <= 0.28 and 0.06 <= width <= 0.18 and 0.008 <= t <= 0.025
        assert t < 0.5 * width  # flat
        r = p["corner_radius"]
        rounded += r > 0
        # Rounded corners are the four quarters of a 32-gon of circumradius r (the Round join).
        corner_area = _ngon_area(r, 32) if r > 0 else 4 * r * r
        expected = (length * width - 4 * r * r + corner_area) * t
        assert abs(mesh.volume - expected) < 1e-6 * expected, s.name  # Clipper2 rounds to ~1e-8 m
        assert s.parts is not None and len(s.parts) == 1
        part = trimesh.Trimesh(*s.parts[0], process=False)
        assert abs(part.convex_hull.volume - part.volume) < 1e-9 * part.volume  # exactly convex
    assert 0 < rounded < 20
    assert _n_distinct(shapes) == 20


# --------------------------------------------------------------------------- mechanical parts
def test_mechanical_parts__at_least_100_distinct_single_solids(all_parts):
    from packbench.build.procedural_mech import FAMILIES

    assert len(all_parts) == 120
    assert len({p.name for p in all_parts}) == 120
    assert {p.category for p in all_parts} == set(FAMILIES)
    for p in all_parts:
        mesh = _assert_solid(p)
        assert p.provenance["generator"] == f"mechanical.{p.category}"
        assert 0.03 <= max(mesh.extents) <= 0.15, p.name
        assert len(p.faces) <= 5000, p.name
    assert _n_distinct(all_parts) >= 100


def test_mechanical_parts__deterministic_and_seed_dependent():
    from packbench.build.procedural_mech import mechanical_parts

    a, b, c = mechanical_parts(18, 5), mechanical_parts(18, 5), mechanical_parts(18, 6)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.vertices, y.vertices)
        assert x.name == y.name and x.provenance == y.provenance
    assert [x.category for x in a] == [z.category for z in c]
    assert all(x.provenance["params"] != z.provenance["params"] for x, z in zip(a, c))


def test_build_part__provenance_rebuilds_every_family(all_parts):
    from packbench.build.procedural import manifold_to_arrays
    from packbench.build.procedural_mech import FAMILIES, build_part

    for p in all_parts[: len(FAMILIES)]:
        v, _ = manifold_to_arrays(build_part(p.category, p.provenance["params"]))
        np.testing.assert_array_equal(v, p.vertices)
    with pytest.raises(KeyError, match="known"):
        build_part("sprocket", {})


def _ngon_area(r: float, n: int) -> float:
    return 0.5 * n * r * r * np.sin(2 * np.pi / n)


def test_build_part__closed_form_volumes():
    from packbench.build.procedural_mech import _segs, build_part

    # Cross-sections go through Clipper2's fixed-point arithmetic: ~1e-7 relative, hence 1e-6.
    l_prof = {"a": 0.04, "b": 0.03, "t": 0.004, "t2": 0.005, "lip": 0.006, "length": 0.1}
    expected = 0.1 * (0.04 * 0.004 + 0.005 * 0.03 - 0.004 * 0.005)
    assert abs(build_part("l_profile", l_prof).volume() - expected) < 1e-6 * expected
    expected = 0.1 * (2 * 0.04 * 0.004 + 0.005 * (0.03 - 0.008))
    assert abs(build_part("i_beam", l_prof).volume() - expected) < 1e-6 * expected
    washer = {"r_out": 0.03, "r_in": 0.012, "t": 0.004}
    expected = 0.004 * (_ngon_area(0.03, _segs(0.03)) - _ngon_area(0.012, _segs(0.012)))
    assert abs(build_part("washer", washer).volume() - expected) < 1e-6 * expected
    nut = {"across_flats": 0.04, "height": 0.03, "bore_r": 0.012, "chamfer": False}
    rc = 0.04 / np.sqrt(3.0)
    expected = 0.03 * (_ngon_area(rc, 6) - _ngon_area(0.012, _segs(0.012)))
    solid = build_part("hex_nut", nut)
    assert abs(solid.volume() - expected) < 1e-6 * expected
    bb = solid.bounding_box()
    assert abs((bb[4] - bb[1]) - 0.04) < 1e-7  # across flats along y
    nut["chamfer"] = True
    assert build_part("hex_nut", nut).volume() < expected


def test_shape_from_manifold__rejects_two_bodies():
    import manifold3d as m3d

    from packbench.build.procedural import shape_from_manifold

    two = m3d.Manifold.cube((0.01, 0.01, 0.01)) + m3d.Manifold.cube((0.01, 0.01, 0.01)).translate((0.05, 0, 0))
    with pytest.raises(ValueError, match="'pair'.*2 disconnected bodies"):
        shape_from_manifold("pair", two, generator="test", params={}, seed=None, category=None)
