"""Watertight reconstruction on closed-form fixtures (boxes, a bowl, spheres, soups)."""

from __future__ import annotations

import time

import manifold3d as m3d
import numpy as np
import pytest
import trimesh

from packbench.build.sources import FolderSource, Rejected
from packbench.build.watertight import WatertightError, make_watertight
from packbench.config import WatertightConfig
from packbench.types import Shape

from fixtures_broken import BOX, bowl_arrays, box, open_box, open_sphere_scan, soup, write_broken_folder

BOX_VOLUME = float(np.prod(BOX))
QA_KEYS = {"volume_before", "volume_after", "extents_before", "extents_after", "watertight_before",
           "watertight_after", "components_before", "components_after", "surface_dist_mean", "surface_dist_max",
           "surface_dist_mean_rel", "input_coverage", "method", "seconds", "cleanup"}


def _shape(name, mesh, **kw) -> Shape:
    return Shape(name, np.asarray(mesh.vertices, float), np.asarray(mesh.faces), **kw)


def _assert_solid(result) -> trimesh.Trimesh:
    mesh = trimesh.Trimesh(result.vertices, result.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert m3d.Manifold(m3d.Mesh64(np.array(result.vertices), np.array(result.faces, np.uint64))).status() \
        == m3d.Error.NoError
    assert mesh.body_count == 1
    return mesh


def test_make_watertight__closed_box_passes_unchanged():
    b = box()
    r = make_watertight(_shape("box", b))
    assert r.method == "pass"
    np.testing.assert_array_equal(r.vertices, b.vertices)
    np.testing.assert_array_equal(r.faces, b.faces)
    assert r.qa["volume_after"] == pytest.approx(BOX_VOLUME) and r.qa["surface_dist_max"] == 0.0
    assert QA_KEYS <= set(r.qa)


def test_make_watertight__open_box_repaired_within_few_percent():
    r = make_watertight(_shape("open", open_box()))
    assert r.method == "tsdf"
    mesh = _assert_solid(r)
    assert mesh.volume == pytest.approx(BOX_VOLUME, rel=0.03)
    np.testing.assert_allclose(r.qa["extents_after"], BOX, rtol=0.03)
    assert r.qa["volume_before"] is None and r.qa["watertight_before"] is False
    assert r.qa["holes_capped"] == 1 and len(r.faces) <= WatertightConfig().face_budget


@pytest.mark.parametrize("seed", [1, 2])
def test_make_watertight__open_box_invariant_to_rigid_motion(seed):
    rng = np.random.default_rng(seed)
    rot = trimesh.transformations.random_rotation_matrix(rng.random(3))
    rot[:3, 3] = rng.uniform(-1, 1, 3)
    m = open_box()
    m.apply_transform(rot)
    r = make_watertight(_shape("moved", m))
    assert trimesh.Trimesh(r.vertices, r.faces).volume == pytest.approx(BOX_VOLUME, rel=0.04)


def test_make_watertight__triangle_soup_rejected():
    v, f = soup()
    with pytest.raises(WatertightError, match="soup: reconstruction is empty"):
        make_watertight(Shape("soup", v, f))


def test_make_watertight__overlapping_boxes_become_one_solid():
    a, b = box(), box(at=(0.05, 0.03, 0.02))
    r = make_watertight(_shape("two", trimesh.util.concatenate([a, b])))
    assert r.method == "union"
    mesh = _assert_solid(r)
    overlap = (BOX[0] - 0.05) * (BOX[1] - 0.03) * (BOX[2] - 0.02)
    assert mesh.volume == pytest.approx(2 * BOX_VOLUME - overlap, rel=1e-6)


def test_make_watertight__bowl_keeps_concavity_through_tsdf():
    v, f = bowl_arrays()
    exact = trimesh.Trimesh(v, f)
    r = make_watertight(Shape("bowl", v, f), WatertightConfig(backend="tsdf"))
    assert r.method == "tsdf"
    mesh = _assert_solid(r)
    assert mesh.volume == pytest.approx(exact.volume, rel=0.03)
    assert mesh.volume < 0.8 * mesh.convex_hull.volume  # the hollow is still there
    assert r.qa["volume_drift"] < 0.03


def test_make_watertight__voxel_backend_closes_open_box():
    r = make_watertight(_shape("open", open_box()), WatertightConfig(backend="voxel"))
    assert r.method == "voxel"
    assert _assert_solid(r).volume == pytest.approx(BOX_VOLUME, rel=0.08)  # biased out by ~h/2


def test_make_watertight__flipped_normals_fixed():
    inverted = box()
    inverted.faces = inverted.faces[:, ::-1]
    partly = box()
    partly.faces[::3] = partly.faces[::3, ::-1]
    for name, mesh, key in (("inverted", inverted, "flipped_bodies"), ("partly", partly, "rewound_faces")):
        r = make_watertight(_shape(name, mesh))
        assert r.method == "pass" and key in r.qa["cleanup"]
        assert _assert_solid(r).volume == pytest.approx(BOX_VOLUME)


def test_make_watertight__degenerate_and_duplicate_faces_dropped():
    b = box()
    faces = np.vstack([b.faces, [[0, 0, 1], [2, 3, 3]], b.faces[:4]])
    r = make_watertight(Shape("dirty", b.vertices, faces))
    assert r.method == "pass"
    assert r.qa["cleanup"] == {"degenerate_faces": 2, "duplicate_faces": 4}
    assert len(r.faces) == 12


def test_make_watertight__sealed_cavity_filled():
    outer, inner = box(), box((0.05, 0.04, 0.03))
    inner.faces = inner.faces[:, ::-1]  # a hollow shell's inner wall faces inwards
    r = make_watertight(_shape("hollow", trimesh.util.concatenate([outer, inner])))
    assert r.qa["cleanup"]["filled_cavities"] == 1
    assert _assert_solid(r).volume == pytest.approx(BOX_VOLUME)


def test_make_watertight__disjoint_bodies_rejected_specks_dropped():
    with pytest.raises(WatertightError, match="2 disconnected bodies"):
        make_watertight(_shape("pair", trimesh.util.concatenate([box(), box(at=(0.2, 0, 0))])))
    speck = trimesh.creation.icosphere(subdivisions=0, radius=0.003)
    speck.apply_translation([0.1, 0, 0])
    r = make_watertight(_shape("specked", trimesh.util.concatenate([box(), speck])))
    assert r.qa["components_before"] == 2 and r.qa["components_dropped"] == 1
    assert _assert_solid(r).volume == pytest.approx(BOX_VOLUME)


def test_make_watertight__touching_convex_parts_welded():
    a, b = box((0.05, 0.05, 0.05), at=(0.025, 0, 0)), box((0.05, 0.05, 0.05), at=(-0.025, 0, 0))
    both = trimesh.util.concatenate([a, b])
    parts = tuple((np.asarray(m.vertices), np.asarray(m.faces)) for m in (a, b))
    r = make_watertight(_shape("parts", both, parts=parts))
    assert r.method == "union"
    assert _assert_solid(r).volume == pytest.approx(2 * 0.05**3, rel=0.01)  # welded, ~0.1% grown


def test_make_watertight__self_intersecting_mesh_fused():
    a = box((0.06, 0.06, 0.06), at=(0.03, 0.03, 0.03))
    b = a.copy()
    b.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 6, [1, 2, 3]))
    fb = b.faces + len(a.vertices)
    fb[fb == len(a.vertices)] = 0  # vertex 0 of the box is the corner at the origin: weld it
    r = make_watertight(Shape("folded", np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, fb])))
    assert r.method == "tsdf" and r.qa["cleanup"]["self_intersecting"]
    to_m = [m3d.Manifold(m3d.Mesh64(np.array(m.vertices), np.array(m.faces, np.uint64))) for m in (a, b)]
    assert _assert_solid(r).volume == pytest.approx((to_m[0] + to_m[1]).volume(), rel=0.03)


def test_make_watertight__nan_and_empty_rejected():
    b = box()
    v = np.array(b.vertices)
    v[0, 1] = np.inf
    with pytest.raises(WatertightError, match="NaN/inf vertices"):
        make_watertight(Shape("nan", v, b.faces))
    with pytest.raises(WatertightError, match="empty mesh"):
        make_watertight(Shape("none", b.vertices, np.zeros((0, 3), int)))


def test_make_watertight__tolerances_reject_with_numbers():
    v, f = bowl_arrays()
    with pytest.raises(WatertightError, match=r"volume drift \d+\.\d% > max_volume_drift"):
        make_watertight(Shape("bowl", v, f), WatertightConfig(backend="tsdf", resolution=48, max_volume_drift=1e-6))
    with pytest.raises(WatertightError, match="mean surface distance .* > max_surface_dist_rel"):
        make_watertight(_shape("open", open_box()), WatertightConfig(resolution=48, max_surface_dist_rel=1e-4))


def test_make_watertight__unknown_backend_rejected():
    from packbench.config import ConfigError

    with pytest.raises(ConfigError, match="WatertightConfig.backend: 'marching' is not one of auto, tsdf, voxel"):
        WatertightConfig(backend="marching")


def test_broken_folder__every_input_repaired_or_rejected(tmp_path):
    expected = write_broken_folder(tmp_path, with_scan=False)
    seen = {}
    for item in FolderSource(tmp_path):
        stage, detail = expected[item.name]
        if isinstance(item, Rejected):
            assert stage == "source" and detail in item.reason, (item.name, item.reason)
            seen[item.name] = "source"
            continue
        try:
            r = make_watertight(item)
        except WatertightError as exc:
            assert stage == "watertight" and detail in str(exc) and str(exc).startswith(item.name), str(exc)
            seen[item.name] = "watertight"
            continue
        assert r.method == stage, (item.name, r.method, r.qa)
        _assert_solid(r)
        assert QA_KEYS <= set(r.qa) and r.qa["surface_dist_mean_rel"] < 0.05
        seen[item.name] = r.method
    assert set(seen) == set(expected)


@pytest.mark.slow
def test_make_watertight__1m_face_scan_is_fast_and_faithful():
    v, f = open_sphere_scan()
    assert len(f) == 999_000
    cpu = time.process_time()
    r = make_watertight(Shape("scan", v, f))
    cpu = time.process_time() - cpu
    assert r.method == "tsdf" and r.qa["clustered_faces"] < len(f) / 2
    # the sphere of radius 5 cm, closed flat across its cut-off bottom (below -1.2 rad)
    cut = 0.05 * (1 - np.sin(1.2))
    expected = 4 / 3 * np.pi * 0.05**3 - np.pi * cut**2 * (3 * 0.05 - cut) / 3
    assert _assert_solid(r).volume == pytest.approx(expected, rel=0.03)
    # A hang guard, not a speed target (that is benchmarks/watertight.py: ~3.5 s measured).
    assert cpu < 60.0, f"1M-face reconstruction took {cpu:.1f} s of CPU"


@pytest.mark.slow
def test_broken_folder__with_1m_face_scan(tmp_path):
    expected = write_broken_folder(tmp_path / "f", with_scan=True)
    scan = [s for s in FolderSource(tmp_path / "f" / "broken") if s.name == "scan_1m"]
    assert len(scan) == 1 and len(scan[0].faces) == 999_000 and "broken__scan_1m" in expected
    assert make_watertight(scan[0]).method == "tsdf"
