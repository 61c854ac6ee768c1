"""Mesh sources: folders, URDFs, random_urdfs, procedural wrappers, degenerate checks, scale rules."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from packbench.build.sources import (
    FolderSource,
    ProceduralSource,
    RandomUrdfsSource,
    Rejected,
    UrdfSource,
    is_degenerate,
    make_shape,
    rescale,
    scale_for_bin,
)
from packbench.build.watertight import make_watertight
from packbench.types import Container, Shape

from fixtures_broken import BOX, box, l_shape


def _shapes(source) -> dict:
    return {s.name: s for s in source}


def test_folder_source__every_format_sorted_with_safe_unique_names(tmp_path):
    (tmp_path / "a b").mkdir()
    (tmp_path / "z").mkdir()
    for rel in ("a b/box.obj", "a b/box.stl", "z/box.ply", "z/box.off", "z/l.glb", "top.gltf"):
        (box() if "box" in rel else l_shape()).export(tmp_path / rel)
    items = list(FolderSource(tmp_path))
    assert [s.name for s in items] == ["a_b__box", "a_b__box_stl", "top", "z__box", "z__box_ply", "z__l"]
    assert all(isinstance(s, Shape) for s in items)
    for s in items:
        ext = np.ptp(s.vertices, axis=0)
        assert np.allclose(np.sort(ext), np.sort(BOX if "box" in s.name else (0.08, 0.06, 0.03)), atol=1e-6)
        assert s.provenance["kind"] == "file" and s.provenance["path"].startswith(str(tmp_path))
    assert [s.name for s in FolderSource(tmp_path, recursive=False, name_prefix="ycb_")] == ["ycb_top"]
    assert [s.name for s in FolderSource(tmp_path)] == [s.name for s in items]  # deterministic


def test_folder_source__scene_gives_one_object_per_top_level_node(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(box(), node_name="crate", geom_name="crate",
                       transform=trimesh.transformations.translation_matrix([1.0, 0, 0]))
    scene.add_geometry(box((0.02, 0.02, 0.02)), node_name="lid", geom_name="lid", parent_node_name="crate",
                       transform=trimesh.transformations.translation_matrix([0, 0, 0.04]))
    scene.add_geometry(l_shape(), node_name="bracket", geom_name="bracket")
    scene.export(tmp_path / "kit.glb")
    got = _shapes(FolderSource(tmp_path, licence="CC-BY-4.0"))
    assert sorted(got) == ["kit__bracket", "kit__crate"]
    crate = got["kit__crate"]
    assert len(crate.faces) == 24 and crate.licence == "CC-BY-4.0" and crate.provenance["node"] == "crate"
    # the lid (a child node) sits on the crate, both moved by the crate's transform
    assert crate.vertices[:, 0].mean() == pytest.approx(1.0) and crate.vertices[:, 2].max() == pytest.approx(0.05)


def test_folder_source__units_hint_converts_to_metres(tmp_path):
    m = box((100.0, 80.0, 60.0))  # a KIT-style scan in millimetres
    m.export(tmp_path / "mm.stl")
    (s,) = FolderSource(tmp_path, units="mm")
    np.testing.assert_allclose(np.ptp(s.vertices, axis=0), BOX, rtol=1e-6)


def test_folder_source__unreadable_files_rejected_with_reasons(tmp_path):
    (tmp_path / "readme.stl").write_text("not a mesh\n")
    full = box().export(file_type="stl")
    (tmp_path / "cut.stl").write_bytes(full[:200])
    (tmp_path / "empty.obj").write_text("")
    cloud = trimesh.PointCloud(np.random.default_rng(0).random((10, 3)))
    (tmp_path / "cloud.ply").write_bytes(cloud.export(file_type="ply"))
    (tmp_path / "fake.ply").write_text("solid fake\n")
    got = _shapes(FolderSource(tmp_path))
    assert all(isinstance(r, Rejected) for r in got.values()), got
    assert "neither ASCII STL" in got["readme"].reason and "readme.stl" in got["readme"].reason
    assert "truncated or mislabelled binary STL: header says 12 triangles" in got["cut"].reason
    assert got["empty"].reason.startswith("empty mesh") and got["cloud"].reason.startswith("empty mesh")
    assert "missing the 'ply' magic" in got["fake"].reason


def test_make_shape__nan_empty_and_sheet_have_exact_reasons():
    b = box()
    v = np.array(b.vertices)
    v[2] = np.nan
    assert make_shape("n", v, b.faces, {}).reason.startswith("NaN/inf vertices")
    assert make_shape("e", b.vertices, np.zeros((0, 3)), {}).reason.startswith("empty mesh")
    flat = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    assert make_shape("s", flat, [[0, 1, 2], [0, 2, 3]], {}).reason.startswith("zero-volume sheet")
    ok = make_shape("b", b.vertices, b.faces, {"kind": "test"}, "MIT", category="fruit")
    assert isinstance(ok, Shape) and ok.category == "fruit" and ok.licence == "MIT"


_URDF = """<?xml version="1.0"?>
<robot name="gadget">
  <link name="body">
    <visual><origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="meshes/visual.obj" scale="2 2 2"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="meshes/cube.stl" scale="2 2 2"/></geometry></collision>
    <collision><origin xyz="0.1 0 0" rpy="0 0 1.5707963267948966"/>
      <geometry><mesh filename="package://gadget/meshes/cube.stl" scale="2 1 1"/></geometry></collision>
  </link>
  <link name="empty_link"/>
</robot>
"""


def test_urdf_source__two_collision_meshes_scale_and_origin(tmp_path):
    (tmp_path / "gadget" / "meshes").mkdir(parents=True)
    box((0.02, 0.02, 0.02)).export(tmp_path / "gadget" / "meshes" / "cube.stl")
    l_shape().export(tmp_path / "gadget" / "meshes" / "visual.obj")
    (tmp_path / "gadget" / "gadget.urdf").write_text(_URDF)
    (shape,) = UrdfSource(tmp_path, licence="BSD-3-Clause")
    assert shape.name == "gadget" and shape.licence == "BSD-3-Clause" and shape.provenance["link"] == "body"
    np.testing.assert_allclose(np.ptp(shape.vertices, axis=0), (0.16, 0.12, 0.06), atol=1e-9)  # visual x2
    assert len(shape.parts) == 2
    (v0, _), (v1, _) = shape.parts
    np.testing.assert_allclose(np.ptp(v0, axis=0), (0.04, 0.04, 0.04), atol=1e-9)
    # scale (2, 1, 1) first, then the 90 degree yaw swaps x and y, then the 0.1 m offset
    np.testing.assert_allclose(np.ptp(v1, axis=0), (0.02, 0.04, 0.02), atol=1e-9)
    np.testing.assert_allclose(v1.mean(0), (0.1, 0, 0), atol=1e-9)
    assert [r["scale"] for r in shape.provenance["collision"]] == [[2.0, 2.0, 2.0], [2.0, 1.0, 1.0]]


def test_urdf_source__nonconvex_collision_gives_no_parts_and_missing_mesh_rejected(tmp_path):
    l_shape().export(tmp_path / "l.obj")
    (tmp_path / "l.urdf").write_text('<robot name="l"><link name="a"><collision><geometry>'
                                     '<mesh filename="l.obj"/></geometry></collision></link></robot>')
    (tmp_path / "m.urdf").write_text('<robot name="m"><link name="a"><visual><geometry>'
                                     '<mesh filename="nowhere.obj"/></geometry></visual></link></robot>')
    (tmp_path / "p.urdf").write_text('<robot name="p"><link name="a"><visual><geometry>'
                                     '<box size="0.1 0.2 0.3"/></geometry></visual></link></robot>')
    got = _shapes(UrdfSource(tmp_path))
    assert got["l"].parts is None and len(got["l"].faces) == len(l_shape().faces)
    assert isinstance(got["m"], Rejected) and "nowhere.obj not found" in got["m"].reason
    np.testing.assert_allclose(np.ptp(got["p"].vertices, axis=0), (0.1, 0.2, 0.3))


def test_random_urdfs_source__first_objects_have_convex_parts_and_licence():
    shapes = list(RandomUrdfsSource(limit=3))
    assert [s.name for s in shapes] == ["random_urdfs_000", "random_urdfs_001", "random_urdfs_002"]
    for s in shapes:
        assert s.licence == "Zlib" and "zlib" in s.provenance["licence_note"]
        assert len(s.parts) >= 2 and 0.05 < np.ptp(s.vertices, axis=0).max() < 0.3
        assert sum(len(v) for v, _ in s.parts) == len(s.vertices)  # the visual mesh is the parts
    r = make_watertight(shapes[0])
    assert r.method == "union" and r.qa["components_dropped"] == 0


def test_is_degenerate__sheets_and_needles_flagged_blobs_kept():
    assert is_degenerate(Shape("cube", box().vertices, box().faces)) is None
    plate = box((0.2, 0.2, 0.005))
    plate.apply_transform(trimesh.transformations.random_rotation_matrix(np.random.default_rng(0).random(3)))
    assert is_degenerate(Shape("plate", plate.vertices, plate.faces)).startswith("near-flat sheet")
    needle = trimesh.creation.cylinder(radius=0.002, height=0.1)
    assert is_degenerate(Shape("needle", needle.vertices, needle.faces)).startswith("needle")
    star = trimesh.util.concatenate([box((0.1, 0.004, 0.004)), box((0.004, 0.1, 0.004)), box((0.004, 0.004, 0.1))])
    assert is_degenerate(Shape("jack", star.vertices, star.faces)).startswith("tiny volume")


def test_rescale__largest_extent_hits_target_and_scale_composes():
    b = box()
    s = Shape("b", b.vertices, b.faces, parts=((b.vertices, b.faces),), scale=0.5)
    r = rescale(s, 0.2)
    assert np.ptp(r.vertices, axis=0).max() == pytest.approx(0.2)
    assert r.scale == pytest.approx(0.5 * 2.0) and np.ptp(r.parts[0][0], axis=0).max() == pytest.approx(0.2)
    with pytest.raises(ValueError, match="cannot rescale"):
        rescale(s, 0.0)


def test_scale_for_bin__closed_form_for_cubes_and_capped():
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    shapes = [Shape(f"c{i}", cube.vertices, cube.faces) for i in range(3)]
    c = Container()
    e = scale_for_bin(shapes, c, target_count=30)
    assert e == pytest.approx((0.4 * c.volume / 30) ** (1 / 3))  # a cube fills its bounding cube
    assert 30 * e**3 == pytest.approx(0.4 * c.volume)
    assert scale_for_bin(shapes, c, target_count=1, utility=1.0) == pytest.approx(0.9 * 0.30)


def test_procedural_source__wraps_generators_and_records_failures():
    def cubes(n: int, size: float):
        if n < 0:
            raise ValueError("negative count")
        return [Shape(f"cube{i}", box((size,) * 3).vertices, box((size,) * 3).faces) for i in range(n)]

    items = list(ProceduralSource(cubes, [{"n": 2, "size": 0.05}, {"n": -1, "size": 0.05}]))
    assert [type(i).__name__ for i in items] == ["Shape", "Shape", "Rejected"]
    assert items[0].provenance == {"kind": "procedural", "generator": "cubes", "spec": {"n": 2, "size": 0.05}}
    assert "negative count" in items[2].reason and items[0].licence == "CC0-1.0"


# --------------------------------------------------------------------------- third-party folders
def test_folder_source__off_with_comments_and_polygon_faces_is_read(tmp_path):
    from fixtures_mixed import cube_quads_off, prism_off

    (tmp_path / "hex.off").write_text(prism_off(6, 0.03, 0.045))  # '#' lines first; hexagons + quads
    (tmp_path / "cube.off").write_text(cube_quads_off(0.06))
    (tmp_path / "inline.off").write_text("OFF 4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")
    got = _shapes(FolderSource(tmp_path))
    assert all(isinstance(s, Shape) for s in got.values()), got
    hexagon = trimesh.Trimesh(got["hex"].vertices, got["hex"].faces, process=False)
    assert len(hexagon.faces) == 2 * 4 + 6 * 2 and hexagon.is_watertight
    assert hexagon.volume == pytest.approx(1.5 * np.sqrt(3) * 0.03**2 * 0.045)  # regular hexagon area x height
    assert trimesh.Trimesh(got["cube"].vertices, got["cube"].faces).volume == pytest.approx(0.06**3)
    assert len(got["inline"].faces) == 4


def test_folder_source__unreadable_file_is_rejected_and_the_rest_read(tmp_path, monkeypatch):
    import builtins

    box().export(tmp_path / "good.obj")
    box().export(tmp_path / "locked.obj")
    real_open = builtins.open

    def fake_open(file, *args, **kwargs):  # what mode 000 gives a non-root user
        if str(file).endswith("locked.obj"):
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    got = _shapes(FolderSource(tmp_path))
    assert isinstance(got["good"], Shape)
    assert got["locked"].reason == f"cannot read {tmp_path / 'locked.obj'}: PermissionError: Permission denied"


def test_folder_source__non_utf8_name_is_read_with_a_readable_faithful_path(tmp_path):
    import json
    import os

    from fixtures_mixed import NON_UTF8_NAME

    box().export(tmp_path / os.fsdecode(NON_UTF8_NAME))
    (s,) = FolderSource(tmp_path)
    assert isinstance(s, Shape) and s.name == "caf"
    assert s.provenance["path"] == f"{tmp_path}/caf\\xe9.obj"
    assert bytes.fromhex(s.provenance["path_bytes_hex"]) == os.fsencode(tmp_path) + b"/" + NON_UTF8_NAME
    json.dumps(s.provenance, ensure_ascii=False).encode("utf-8")  # no lone surrogates left


def test_folder_source__broken_symlink_and_oversized_file_are_rejected_with_reasons(tmp_path):
    import time

    box().export(tmp_path / "good.stl")
    (tmp_path / "dangling.obj").symlink_to(tmp_path / "moved_away.obj")
    with open(tmp_path / "huge.obj", "wb") as fh:  # 2 GB, sparse: nothing is written or read
        fh.truncate(2_000_000_000)
    t0 = time.perf_counter()
    got = _shapes(FolderSource(tmp_path, max_file_bytes=256_000_000))
    assert time.perf_counter() - t0 < 5
    assert isinstance(got["good"], Shape)
    assert got["dangling"].reason.startswith(f"broken symbolic link {tmp_path / 'dangling.obj'} -> ")
    assert "2000.0 MB, above the source file limit source.max_file_mb = 256" in got["huge"].reason


_GADGET = ('<robot name="g"><link name="a"><visual><geometry><mesh filename="{0}"/></geometry></visual>'
           '<collision><geometry><mesh filename="{0}"/></geometry></collision></link></robot>')


def test_folder_source__reads_urdfs_and_leaves_their_meshes_to_them(tmp_path):
    (tmp_path / "gadget" / "meshes").mkdir(parents=True)
    box().export(tmp_path / "gadget" / "meshes" / "body.stl")
    (tmp_path / "gadget" / "gadget.urdf").write_text(_GADGET.format("meshes/body.stl"))
    l_shape().export(tmp_path / "bracket.obj")
    got = _shapes(FolderSource(tmp_path))
    assert sorted(got) == ["bracket", "gadget__gadget"]  # body.stl is the URDF's, not an object of its own
    g = got["gadget__gadget"]
    assert g.provenance["kind"] == "urdf" and len(g.parts) == 1  # the convex collision mesh is the part
    np.testing.assert_allclose(np.ptp(g.parts[0][0], axis=0), BOX, atol=1e-9)


def test_urdf_source__paths_outside_the_source_folder_are_rejected(tmp_path):
    root = tmp_path / "src"
    (root / "pkg" / "urdf").mkdir(parents=True)
    (root / "pkg" / "meshes").mkdir()
    box().export(tmp_path / "secret.stl")
    box().export(root / "pkg" / "meshes" / "body.stl")
    (root / "pkg" / "meshes" / "link.stl").symlink_to(tmp_path / "secret.stl")
    (root / "up.urdf").write_text(_GADGET.format("../secret.stl"))
    (root / "absolute.urdf").write_text(_GADGET.format(tmp_path / "secret.stl"))
    (root / "linked.urdf").write_text(_GADGET.format("pkg/meshes/link.stl"))
    (root / "pkg" / "urdf" / "ros.urdf").write_text(_GADGET.format("../meshes/body.stl"))
    got = _shapes(FolderSource(root))
    for name, filename in (("up", "../secret.stl"), ("absolute", str(tmp_path / "secret.stl")),
                           ("linked", "pkg/meshes/link.stl")):
        assert isinstance(got[name], Rejected)
        assert got[name].reason == (f"{root / (name + '.urdf')}: mesh path {filename!r} escapes the source folder "
                                    f"{root} (it resolves to {tmp_path / 'secret.stl'})")
    assert isinstance(got["pkg__urdf__ros"], Shape)  # ../meshes stays inside the source folder
    # the Python API confines a URDF to its own folder unless told the package root
    (ros,) = UrdfSource(root / "pkg" / "urdf" / "ros.urdf")
    assert isinstance(ros, Rejected) and "escapes the source folder" in ros.reason
    (ros,) = UrdfSource(root / "pkg" / "urdf" / "ros.urdf", root=root / "pkg")
    assert isinstance(ros, Shape)
