"""A procedural stand-in for a folder of third-party meshes: valid files in mixed units and
formats, and broken ones, each with the outcome ``prepare --source`` must reach.

:func:`write_mixed_folder` writes the files and returns ``{object name: (outcome, detail)}``:
``("kept", None)`` for a valid mesh, ``("rejected", substring of the reason)`` for a broken one.
Every valid mesh is convex and small (boxes, prisms, a wedge: no CoACD, a few poses each), at
its own unit: numbers in millimetres, centimetres or metres, all read as metres.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

#: a name that is not UTF-8 (Latin-1 "café"), as the bytes the file system holds
NON_UTF8_NAME = b"caf\xe9.obj"


def prism_off(n: int, radius: float, height: float, comment: bool = True) -> str:
    """A closed ``n``-gon prism as OFF text: two ``n``-gon caps and ``n`` quads (polygon faces
    of mixed sizes), per-face colours after the indices, ``#`` comments before the keyword."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.c_[radius * np.cos(a), radius * np.sin(a)]
    v = np.vstack([np.c_[ring, np.zeros(n)], np.c_[ring, np.full(n, height)]])
    faces = [list(range(n))[::-1], list(range(n, 2 * n))] + [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    lines = ["# written by hand", "#   (the OFF format allows comments anywhere)"] if comment else []
    lines += ["OFF", f"{len(v)} {len(faces)} 0  # vertices faces edges"]
    lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [" ".join(map(str, [len(f), *f])) + " 255 0 0" for f in faces]
    return "\n".join(lines) + "\n"


def cube_quads_off(edge: float) -> str:
    """An axis-aligned cube of six quads, with comments."""
    b = trimesh.creation.box((edge,) * 3)
    v = np.asarray(b.vertices)
    quads = []
    for axis in range(3):
        for sign in (-1, 1):
            idx = np.flatnonzero(np.isclose(v[:, axis], sign * edge / 2))
            c = v[idx].mean(0)
            others = [k for k in range(3) if k != axis]
            ang = np.arctan2(v[idx, others[1]] - c[others[1]], v[idx, others[0]] - c[others[0]])
            ring = idx[np.argsort(ang)]
            quads.append(ring if (sign > 0) == (axis != 1) else ring[::-1])
    lines = ["# cube with quad faces", "OFF", "8 6 12"] + [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += ["4 " + " ".join(map(str, q)) for q in quads]
    return "\n".join(lines) + "\n"


def wedge(size: float) -> trimesh.Trimesh:
    """A triangular prism (a right-angled wedge), ``size`` long."""
    return trimesh.creation.extrude_triangulation([[0, 0], [size, 0], [0, 0.6 * size]], [[0, 1, 2]], 0.5 * size)


_URDF = """<?xml version="1.0"?>
<robot name="{name}">
  <link name="body">
    <visual><geometry><mesh filename="{mesh}" scale="0.001 0.001 0.001"/></geometry></visual>
    <collision><geometry><mesh filename="{mesh}" scale="0.001 0.001 0.001"/></geometry></collision>
  </link>
</robot>
"""


def _obj_text(v: np.ndarray, f: np.ndarray) -> str:
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in np.asarray(v, float)]
    return "\n".join(lines + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]) + "\n"


def write_mixed_folder(root: str | Path) -> dict[str, tuple[str, str | None]]:
    """Write the folder under ``root`` (and one file beside it, which a URDF tries to reach)."""
    root = Path(root)
    for sub in ("mm", "cm", "m", "robot/meshes", "broken"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    exp: dict[str, tuple[str, str | None]] = {}

    # valid: numbers in millimetres (read as metres: a 40 m box), centimetres, metres
    trimesh.creation.box((40.0, 30.0, 20.0)).export(root / "mm" / "box.obj")
    exp["mm__box"] = ("kept", None)
    (root / "mm" / "hex_prism.off").write_text(prism_off(6, 30.0, 45.0))
    exp["mm__hex_prism"] = ("kept", None)
    trimesh.creation.box((9.0, 6.0, 3.0)).export(root / "cm" / "brick.stl")
    exp["cm__brick"] = ("kept", None)
    trimesh.creation.box((7.0, 5.0, 5.0)).export(root / "cm" / os.fsdecode(NON_UTF8_NAME))
    exp["cm__caf"] = ("kept", None)
    wedge(0.12).export(root / "m" / "wedge.ply")
    exp["m__wedge"] = ("kept", None)
    (root / "m" / "cube.off").write_text(cube_quads_off(0.06))
    exp["m__cube"] = ("kept", None)
    # a URDF (metres) scaling a millimetre mesh: its collision mesh becomes the convex part
    trimesh.creation.box((50.0, 40.0, 30.0)).export(root / "robot" / "meshes" / "part.stl")
    (root / "robot" / "gadget.urdf").write_text(_URDF.format(name="gadget", mesh="meshes/part.stl"))
    exp["robot__gadget"] = ("kept", None)

    # broken
    full = trimesh.creation.box((0.1, 0.1, 0.1)).export(file_type="stl")
    (root / "broken" / "truncated.stl").write_bytes(full[: len(full) // 2])
    exp["broken__truncated"] = ("rejected", "truncated or mislabelled binary STL")
    nan = trimesh.creation.box((0.1, 0.1, 0.1))
    v = np.array(nan.vertices)
    v[3] = np.nan
    (root / "broken" / "nan.obj").write_text(_obj_text(v, nan.faces))
    exp["broken__nan"] = ("rejected", "NaN/inf vertices")
    (root / "broken" / "empty.ply").write_bytes(b"")
    exp["broken__empty"] = ("rejected", "empty mesh")
    (root / "broken" / "readme.stl").write_text("These are not the triangles you are looking for.\n")
    exp["broken__readme"] = ("rejected", "neither ASCII STL")
    (root / "broken" / "noise.off").write_bytes(np.random.default_rng(0).bytes(300).replace(b"OFF", b"off"))
    exp["broken__noise"] = ("rejected", "is not an OFF file")
    (root / "broken" / "bad_index.off").write_text("OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 7\n")
    exp["broken__bad_index"] = ("rejected", "outside 0..3")
    trimesh.creation.box((0.05, 0.05, 0.05)).export(root.parent / "outside.stl")
    (root / "broken" / "escape.urdf").write_text(_URDF.format(name="escape", mesh="../../outside.stl"))
    exp["broken__escape"] = ("rejected", "escapes the source folder")
    (root / "broken" / "dangling.obj").symlink_to(root / "broken" / "gone.obj")
    exp["broken__dangling"] = ("rejected", "broken symbolic link")
    return exp
