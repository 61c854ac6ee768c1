"""The "mixed broken folder": good meshes and every kind of broken one, written procedurally.

:func:`write_broken_folder` writes the files into a directory and returns :data:`EXPECTED`-style
expectations: for each object name the outcome the source + watertight stages must reach:

* ``("pass" | "union" | "tsdf", None)``: a watertight result by that route;
* ``("source", prefix)``: the source yields :class:`Rejected` whose reason starts with / contains
  ``prefix``;
* ``("watertight", substring)``: :func:`make_watertight` raises with ``substring`` in the reason.

Every mesh is built in closed form (boxes, spheres, a bowl from manifold3d), sizes 4-12 cm.
"""

from __future__ import annotations

from pathlib import Path

import manifold3d as m3d
import numpy as np
import trimesh

BOX = (0.10, 0.08, 0.06)


def box(size=BOX, at=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """A closed, outward box (12 triangles) centred at ``at``."""
    m = trimesh.creation.box(size)
    m.apply_translation(at)
    return m


def bowl_arrays(r: float = 0.05, cut: float = 0.06, lift: float = 0.045) -> tuple[np.ndarray, np.ndarray]:
    """A concave bowl: sphere of radius ``r`` minus a larger sphere lifted by ``lift``."""
    solid = m3d.Manifold.sphere(r, 96) - m3d.Manifold.sphere(cut, 96).translate([0, 0, lift])
    mesh = solid.to_mesh64()
    return np.array(mesh.vert_properties)[:, :3], np.array(mesh.tri_verts, np.int64)


def l_shape() -> trimesh.Trimesh:
    """An L-shaped prism (union of two boxes), 0.08 x 0.06 x 0.03 m."""
    solid = m3d.Manifold.cube([0.08, 0.02, 0.03]) + m3d.Manifold.cube([0.02, 0.06, 0.03])
    mesh = solid.to_mesh64()
    return trimesh.Trimesh(np.array(mesh.vert_properties)[:, :3], np.array(mesh.tri_verts), process=False)


def open_box() -> trimesh.Trimesh:
    """The box without its top face (both +z triangles)."""
    b = box()
    return trimesh.Trimesh(b.vertices, b.faces[b.face_normals[:, 2] < 0.9], process=False)


def open_sphere_scan(n_lat: int = 500, n_lon: int = 1000, r: float = 0.05, noise: float = 0.002,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A lat-long "scan" of a sphere with radial noise and no bottom cap (below -1.2 rad).

    ``2 * n_lat * n_lon - n_lon`` triangles (999,000 by default), built vectorised in ~0.2 s.
    """
    lats = np.linspace(-1.2, np.pi / 2, n_lat + 1)[:-1]
    lons = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lats, lons, indexing="ij")
    rr = r * (1 + noise * np.random.default_rng(seed).standard_normal(la.shape))
    v = np.stack([rr * np.cos(la) * np.cos(lo), rr * np.cos(la) * np.sin(lo), rr * np.sin(la)], -1).reshape(-1, 3)
    v = np.vstack([v, [0.0, 0.0, r]])
    i, j = np.meshgrid(np.arange(n_lat - 1), np.arange(n_lon), indexing="ij")
    a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
    c, d = a + n_lon, b + n_lon
    top = (n_lat - 1) * n_lon + np.arange(n_lon)
    cap = np.stack([top, np.roll(top, -1), np.full(n_lon, len(v) - 1)], -1)
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3), cap])
    return v, faces


def soup(n: int = 150, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random small disconnected triangles scattered in a 0.1 m cube: encloses nothing."""
    rng = np.random.default_rng(seed)
    tri = rng.uniform(0, 0.1, (n, 1, 3)) + rng.normal(0, 0.005, (n, 3, 3))
    return tri.reshape(-1, 3), np.arange(3 * n).reshape(-1, 3)


def _fin_box() -> trimesh.Trimesh:
    """Non-manifold: a box with a one-triangle fin on a top edge (that edge has 3 faces)."""
    b = box()
    v = np.vstack([b.vertices, [[0.0, 0.0, 0.09]]])
    top = b.vertices[:, 2] > 0
    e = np.flatnonzero(top & (b.vertices[:, 1] < 0))[:2]  # the two top-front corners
    return trimesh.Trimesh(v, np.vstack([b.faces, [[e[0], e[1], len(v) - 1]]]), process=False)


def _self_intersecting() -> trimesh.Trimesh:
    """One connected closed mesh that overlaps itself: two cubes sharing one corner vertex, the
    second turned 30 degrees about an axis through that corner (and through no other vertex)."""
    a = box((0.06, 0.06, 0.06), at=(0.03, 0.03, 0.03))
    b = a.copy()
    b.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 6, [1, 2, 3]))
    corner = int(np.argmin(np.linalg.norm(a.vertices, axis=1)))
    fb = b.faces + len(a.vertices)
    fb[fb == corner + len(a.vertices)] = corner  # weld the shared corner: one body
    return trimesh.Trimesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, fb]), process=False)


def _degenerate_box() -> trimesh.Trimesh:
    """The box plus repeated-index faces and duplicated faces."""
    b = box()
    extra = np.array([[0, 0, 1], [2, 3, 3], [4, 4, 4]])
    return trimesh.Trimesh(b.vertices, np.vstack([b.faces, extra, b.faces[:3]]), process=False)


def _two_bodies(gap: float = 0.05) -> trimesh.Trimesh:
    return trimesh.util.concatenate([box(), box(at=(BOX[0] + gap, 0, 0))])


def _speck() -> trimesh.Trimesh:
    """The box plus a tiny separate tetrahedron (a scanning speck, < 0.1% of the volume)."""
    tet = trimesh.creation.icosphere(subdivisions=0, radius=0.003)
    tet.apply_translation([0.09, 0, 0])
    return trimesh.util.concatenate([box(), tet])


def write_broken_folder(root: str | Path, with_scan: bool = True) -> dict[str, tuple[str, str | None]]:
    """Write the mixed folder under ``root``; returns ``{object name: (stage, detail)}``."""
    root = Path(root)
    (root / "good").mkdir(parents=True, exist_ok=True)
    (root / "broken").mkdir(parents=True, exist_ok=True)
    expected: dict[str, tuple[str, str | None]] = {}

    def put(rel: str, mesh: trimesh.Trimesh, outcome: tuple[str, str | None], name: str | None = None):
        mesh.export(root / rel)
        expected[name or rel.rsplit(".", 1)[0].replace("/", "__")] = outcome

    bv, bf = bowl_arrays()
    put("good/box.obj", box(), ("pass", None))
    put("good/bowl.stl", trimesh.Trimesh(bv, bf, process=False), ("pass", None))
    put("good/l_shape.ply", l_shape(), ("pass", None))
    # 80 faces: every hull face is a raw stable pose that the simulator checks (3 drops each), so a
    # finer sphere only adds minutes of verification, not coverage
    put("good/sphere.off", trimesh.creation.icosphere(subdivisions=1, radius=0.04), ("pass", None))
    scene = trimesh.Scene()
    scene.add_geometry(l_shape(), node_name="lpart", geom_name="l")
    scene.add_geometry(trimesh.Trimesh(bv, bf, process=False), node_name="bowlpart", geom_name="bowl",
                       transform=trimesh.transformations.translation_matrix([0.2, 0, 0]))
    scene.export(root / "good" / "scene.glb")
    expected["good__scene__bowlpart"] = ("pass", None)
    expected["good__scene__lpart"] = ("pass", None)

    put("broken/open_box.obj", open_box(), ("tsdf", None))
    put("broken/fin_nonmanifold.obj", _fin_box(), ("tsdf", None))
    flipped = box()
    flipped.faces = flipped.faces[:, ::-1]
    put("broken/flipped.stl", flipped, ("pass", None))
    part = box()
    part.faces[::3] = part.faces[::3, ::-1]
    put("broken/partly_flipped.ply", part, ("pass", None))
    put("broken/self_intersecting.obj", _self_intersecting(), ("tsdf", None))
    put("broken/degenerate_duplicate.obj", _degenerate_box(), ("pass", None))
    put("broken/two_bodies.obj", _two_bodies(), ("watertight", "disconnected bodies"))
    put("broken/speck.obj", _speck(), ("union", None))
    put("broken/soup.stl", trimesh.Trimesh(*soup(), process=False), ("watertight", "encloses no volume"))
    nan = box()
    nan.vertices[3] = np.nan
    (root / "broken" / "nan.obj").write_text(_obj_text(nan.vertices, nan.faces))
    expected["broken__nan"] = ("source", "NaN/inf vertices")
    sheet = trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], [[0, 1, 2], [0, 2, 3]])
    put("broken/sheet.obj", sheet, ("source", "zero-volume sheet"))
    (root / "broken" / "mislabelled.stl").write_text("this is a README, not a mesh\n")
    expected["broken__mislabelled"] = ("source", "neither ASCII STL")
    full = box().export(file_type="stl")
    (root / "broken" / "truncated.stl").write_bytes(full[: len(full) // 2])
    expected["broken__truncated"] = ("source", "truncated or mislabelled binary STL")
    (root / "broken" / "noise.glb").write_bytes(np.random.default_rng(0).bytes(256))
    expected["broken__noise"] = ("source", "not a .glb file")
    if with_scan:
        sv, sf = open_sphere_scan()
        trimesh.Trimesh(sv, sf, process=False).export(root / "broken" / "scan_1m.ply")
        expected["broken__scan_1m"] = ("tsdf", None)
    return expected


def _obj_text(v: np.ndarray, f: np.ndarray) -> str:
    """OBJ text written by hand (exporters refuse NaN)."""
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in np.asarray(v, float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    return "\n".join(lines) + "\n"
