"""Tests of convex decomposition: skip, CoACD, cache, caps, source parts, worker time-outs."""

from __future__ import annotations

import ctypes
import dataclasses
import os
import pickle

import manifold3d as m3d
import numpy as np
import pytest
import trimesh

from packbench.build.decompose import (
    DecompositionError,
    _run_in_child,
    content_hash,
    decompose,
    decompose_with_timeout,
    detached_parts,
    use_source_parts,
    validate_convex_parts,
)
from packbench.config import ConfigError, DecomposeConfig
from packbench.datasets.meshio import read_parts_obj

FAST = DecomposeConfig(preset="fast")


def _arrays(solid: m3d.Manifold) -> tuple[np.ndarray, np.ndarray]:
    mesh = solid.to_mesh()
    return np.asarray(mesh.vert_properties, np.float64)[:, :3], np.asarray(mesh.tri_verts, np.int64)


def _l_shape() -> tuple[np.ndarray, np.ndarray]:
    """Two 4 cm thick boxes unioned into an L: 0.12 x 0.12 footprint, volume 3.2e-4 m^3."""
    return _arrays(m3d.Manifold.cube([0.12, 0.04, 0.04]) + m3d.Manifold.cube([0.04, 0.12, 0.04]))


def _torus() -> tuple[np.ndarray, np.ndarray]:
    t = trimesh.creation.torus(0.06, 0.02, major_sections=32, minor_sections=16)
    return np.asarray(t.vertices), np.asarray(t.faces, np.int64)


def _volume(v, f) -> float:
    return float(trimesh.Trimesh(v, f, process=False).volume)


def _assert_convex_hulls(parts, max_vertices: int) -> None:
    for v, f in parts:
        assert v.dtype == np.float64 and f.dtype == np.int64 and v.shape[1] == 3 and f.shape[1] == 3
        assert len(v) <= max_vertices
        mesh = trimesh.Trimesh(v, f, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume == pytest.approx(mesh.convex_hull.volume, rel=1e-6)


def _same(parts_a, parts_b) -> bool:
    return len(parts_a) == len(parts_b) and all(
        np.array_equal(va, vb) and np.array_equal(fa, fb) for (va, fa), (vb, fb) in zip(parts_a, parts_b)
    )


def test_decompose__box_is_one_convex_skip_part_with_box_volume():
    box = trimesh.creation.box([0.1, 0.2, 0.3])
    res = decompose(box.vertices, box.faces, FAST, name="box")
    assert res.method == "convex-skip" and res.n_hulls == 1 == len(res.parts)
    assert _volume(*res.parts[0]) == pytest.approx(0.006, rel=1e-9)
    assert res.hull_volume_ratio == pytest.approx(1.0, abs=1e-9)
    _assert_convex_hulls(res.parts, 8)


def test_decompose__l_shape_gives_convex_parts_summing_to_its_volume():
    v, f = _l_shape()
    res = decompose(v, f, FAST, name="L")
    assert res.method == "coacd" and res.n_hulls >= 2
    total = sum(_volume(*p) for p in res.parts)
    assert total == pytest.approx(3.2e-4, rel=0.03)
    assert res.hull_volume_ratio == pytest.approx(total / 3.2e-4, rel=1e-6)
    _assert_convex_hulls(res.parts, FAST.max_hull_vertices)


def test_decompose__cache_hit_returns_identical_parts_fast(tmp_path):
    v, f = _l_shape()
    first = decompose(v, f, FAST, cache_dir=tmp_path, name="L")
    stored = tmp_path / f"{first.content_hash}.obj"
    assert stored.is_file() and _same(read_parts_obj(stored), first.parts)
    again = decompose(v, f, FAST, cache_dir=tmp_path, name="L")
    assert again.method == "cache" and _same(again.parts, first.parts)
    assert again.seconds < 0.25 and again.content_hash == first.content_hash


def test_decompose__corrupt_cache_entry_is_recomputed(tmp_path):
    v, f = _l_shape()
    key = content_hash(v, f, FAST)
    (tmp_path / f"{key}.obj").write_text("garbage\n")
    res = decompose(v, f, FAST, cache_dir=tmp_path, name="L")
    assert res.method == "coacd" and _same(read_parts_obj(tmp_path / f"{key}.obj"), res.parts)


def test_content_hash__depends_on_geometry_and_coacd_settings_only():
    v, f = _l_shape()
    key = content_hash(v, f, FAST)
    assert key == content_hash(v + 1e-12, f, dataclasses.replace(FAST, timeout_s=1.0, convex_tol=0.2))
    assert key != content_hash(v, f, DecomposeConfig(preset="default"))
    assert key != content_hash(v, f, dataclasses.replace(FAST, max_hulls=3))
    assert key != content_hash(v * 1.01, f, FAST)


def test_decompose__hull_cap_is_respected_by_coacd():
    v, f = _torus()
    res = decompose(v, f, dataclasses.replace(FAST, max_hulls=3), name="torus")
    assert 1 <= res.n_hulls <= 3
    _assert_convex_hulls(res.parts, FAST.max_hull_vertices)


def test_use_source_parts__merges_down_to_hull_cap_and_covers_every_part():
    cubes = [trimesh.creation.box([0.05] * 3).apply_translation([0.06 * i, 0.0, 0.0]) for i in range(6)]
    notes: list[str] = []
    parts = use_source_parts([(c.vertices, c.faces) for c in cubes], dataclasses.replace(FAST, max_hulls=2),
                             notes=notes)
    assert len(parts) == 2 and any("merged 6" in n for n in notes)
    _assert_convex_hulls(parts, FAST.max_hull_vertices)
    hulls = [trimesh.Trimesh(v, fc, process=False) for v, fc in parts]
    corners = np.vstack([c.vertices for c in cubes])
    inside = np.zeros(len(corners), bool)
    for h in hulls:  # every source vertex lies in (or on) some merged hull
        inside |= (corners @ h.face_normals.T - np.sum(h.face_normals * h.triangles[:, 0], axis=1)).max(1) < 1e-9
    assert inside.all()


def test_decompose__vertex_cap_keeps_a_hull_covering_nearly_all_of_a_sphere():
    sphere = trimesh.creation.icosphere(4, 0.1)
    cfg = dataclasses.replace(FAST, max_hull_vertices=32)
    res = decompose(sphere.vertices, sphere.faces, cfg, name="sphere")
    assert res.method == "convex-skip" and len(res.parts[0][0]) <= 32
    _assert_convex_hulls(res.parts, 32)
    ref = m3d.Manifold(m3d.Mesh(vert_properties=np.asarray(sphere.vertices, np.float32),
                                tri_verts=np.asarray(sphere.faces, np.uint32)))
    v, f = res.parts[0]
    cap = m3d.Manifold(m3d.Mesh(vert_properties=v.astype(np.float32), tri_verts=f.astype(np.uint32)))
    assert (ref ^ cap).volume() / ref.volume() > 0.95
    assert res.hull_volume_ratio == pytest.approx(1.0, abs=0.01)


def test_validate_convex_parts__rejects_a_non_convex_part_by_index():
    box = trimesh.creation.box([0.05] * 3)
    with pytest.raises(DecompositionError, match=r"blob: source part 1 is not convex"):
        validate_convex_parts([(box.vertices, box.faces), _l_shape()], 0.01, name="blob")
    inward = (box.vertices, box.faces[:, ::-1])
    with pytest.raises(DecompositionError, match="inward-facing"):
        validate_convex_parts([inward], 0.01, name="blob")


def test_use_source_parts__rejects_nan_and_drops_flat_parts():
    box = trimesh.creation.box([0.05] * 3)
    with pytest.raises(DecompositionError, match="part 0 has NaN"):
        use_source_parts([(np.full((8, 3), np.nan), box.faces)], FAST, name="168")
    flat = (box.vertices * [1.0, 1.0, 0.0], box.faces)
    notes: list[str] = []
    parts = use_source_parts([(box.vertices, box.faces), flat], FAST, notes=notes)
    assert len(parts) == 1 and any("flat" in n for n in notes)


def test_decompose__source_parts_are_used_when_convex_else_coacd_with_reason():
    cells = [trimesh.creation.box([0.06] * 3).apply_translation([0.06 * i + 0.03, 0.03, 0.03]) for i in range(3)]
    union = trimesh.creation.box([0.18, 0.06, 0.06]).apply_translation([0.09, 0.03, 0.03])
    res = decompose(union.vertices, union.faces, FAST, name="I3",
                    source_parts=[(c.vertices, c.faces) for c in cells])
    assert res.method == "source-parts" and res.n_hulls == 3
    assert res.hull_volume_ratio == pytest.approx(1.0, rel=1e-9)
    v, f = _l_shape()
    res = decompose(v, f, FAST, name="L", source_parts=[(v, f)])
    assert res.method == "coacd" and any("source parts rejected" in n and "not convex" in n for n in res.notes)


def test_decompose__bad_meshes_raise_naming_the_object():
    box = trimesh.creation.box([0.1] * 3)
    with pytest.raises(DecompositionError, match="nan-box: mesh has NaN"):
        decompose(np.where(np.arange(8)[:, None] == 0, np.nan, box.vertices), box.faces, FAST, name="nan-box")
    with pytest.raises(DecompositionError, match="open-box: mesh volume"):
        decompose(box.vertices, box.faces[:, ::-1], FAST, name="open-box")
    v, f = _l_shape()
    with pytest.raises(DecompositionError, match="L: mesh is not watertight"):
        decompose(v, f[1:], FAST, name="L")
    with pytest.raises(ConfigError, match="DecomposeConfig.preset: 'turbo' is not one of fast, default, fine"):
        dataclasses.replace(FAST, preset="turbo")


def test_decompose__same_input_twice_gives_identical_parts():
    v, f = _torus()
    a = decompose(v, f, FAST, name="torus")
    b = decompose(v, f, FAST, name="torus")
    assert a.method == b.method == "coacd" and a.n_hulls >= 4 and _same(a.parts, b.parts)


def test_decompose_with_timeout__child_result_equals_inline_result():
    v, f = _l_shape()
    child = decompose_with_timeout(v, f, FAST, name="L", timeout_s=60)
    assert child.method == "coacd" and _same(child.parts, decompose(v, f, FAST, name="L").parts)


def test_decompose_with_timeout__kills_the_running_child_and_raises():
    v, f = _torus()  # the default preset needs ~2 s of CoACD on this torus
    with pytest.raises(DecompositionError, match=r"torus: CoACD exceeded the time limit of 0.2 s") as info:
        decompose_with_timeout(v, f, DecomposeConfig(), name="torus", timeout_s=0.2)
    with pytest.raises(ProcessLookupError):  # killed and reaped, not left running
        os.kill(info.value.worker_pid, 0)


def test_run_in_child__native_crash_is_reported_with_its_signal():
    # ctypes.string_at(0) dereferences NULL: a segfault like a crashing native library's.
    with pytest.raises(DecompositionError, match=r"obj: worker crashed while running CoACD \(signal SIGSEGV\)"):
        _run_in_child(ctypes.string_at, (0,), 30.0, "obj")


def test_decomposition_error__survives_pickling_for_process_pools():
    err = pickle.loads(pickle.dumps(DecompositionError("obj", "CoACD failed", worker_pid=7)))
    assert (str(err), err.name, err.reason, err.worker_pid) == ("obj: CoACD failed", "obj", "CoACD failed", 7)


def test_use_source_parts__drops_parts_outside_the_watertight_body():
    # A random_urdfs-like source: a 6 cm block, and a thin plate 1 cm beside it that the
    # watertight stage drops as a speck. The plate's hull must not become collision geometry.
    block = trimesh.creation.box([0.06, 0.06, 0.04])
    plate = trimesh.creation.box([0.002, 0.05, 0.03]).apply_translation([0.041, 0.0, 0.0])
    source = [(block.vertices, block.faces), (plate.vertices, plate.faces)]
    notes: list[str] = []
    parts = use_source_parts(source, FAST, "speck", notes, body=(block.vertices, block.faces))
    assert len(parts) == 1 and np.ptp(parts[0][0], axis=0) == pytest.approx([0.06, 0.06, 0.04])
    assert any("1 source part(s) outside the watertight body" in n for n in notes)
    kept = use_source_parts(source, dataclasses.replace(FAST, drop_detached_parts=False), "speck",
                            body=(block.vertices, block.faces))
    assert len(kept) == 2  # the comparison setting reproduces the old builds
    with pytest.raises(DecompositionError, match="speck: all 1 source part"):
        use_source_parts(source[1:], FAST, "speck", body=(block.vertices, block.faces))


def test_detached_parts__a_hull_overfilling_a_concavity_still_belongs_to_the_body():
    v, f = _l_shape()  # the hull of the whole L overfills its notch: ~55% of it lies inside the L
    far = trimesh.creation.box([0.02] * 3).apply_translation([0.2, 0.2, 0.02])
    assert detached_parts([(v, f), (far.vertices, far.faces)], (v, f)).tolist() == [False, True]
