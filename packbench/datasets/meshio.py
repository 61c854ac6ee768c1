"""Reading and writing the mesh files of a prepared dataset.

* ``meshes/<name>.obj``: the visual, watertight mesh (one object).
* ``parts/<name>.obj``: the convex collision parts, one ``o part_<k>`` group per hull — the
  layout PyBullet loads as a compound of convex hulls from a single ``GEOM_MESH`` file.

All coordinates are metres, in the object's own frame (centre of mass at the origin).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from packbench._io import atomic_write_text

__all__ = ["parts_to_obj_text", "write_parts_obj", "read_parts_obj", "write_mesh_obj", "read_mesh_obj"]

Part = tuple[np.ndarray, np.ndarray]


def _fmt_vertices(v: np.ndarray) -> list[str]:
    return [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(v, dtype=np.float64)]


def parts_to_obj_text(parts: list[Part] | tuple[Part, ...]) -> str:
    """OBJ text with one ``o`` group per part; faces use global 1-based indices."""
    lines = ["# packbench convex parts (metres); one 'o' group per convex hull"]
    offset = 1
    for k, (v, f) in enumerate(parts):
        v = np.asarray(v, dtype=np.float64)
        f = np.asarray(f, dtype=np.int64)
        lines.append(f"o part_{k}")
        lines.extend(_fmt_vertices(v))
        lines.extend(f"f {a + offset} {b + offset} {c + offset}" for a, b, c in f)
        offset += len(v)
    return "\n".join(lines) + "\n"


def write_parts_obj(path: str | Path, parts: list[Part] | tuple[Part, ...]) -> Path:
    """Write convex parts atomically (see module docstring for the layout)."""
    return atomic_write_text(path, parts_to_obj_text(parts))


def read_parts_obj(path: str | Path) -> list[Part]:
    """Read a parts OBJ back into ``[(vertices (n,3) float64, faces (m,3) int64), ...]``.

    Raises:
        ValueError: naming the file, when it holds no part or a face indexes a missing vertex.
    """
    path = Path(path)
    verts: list[list[float]] = []
    groups: list[tuple[int, list[list[int]]]] = []  # (first vertex index of group, faces)
    for line in path.read_text().splitlines():
        if line.startswith("o "):
            groups.append((len(verts), []))
        elif line.startswith("v "):
            verts.append([float(t) for t in line.split()[1:4]])
        elif line.startswith("f "):
            if not groups:
                groups.append((0, []))
            groups[-1][1].append([int(t.split("/")[0]) - 1 for t in line.split()[1:4]])
    all_v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    parts: list[Part] = []
    for gi, (start, faces) in enumerate(groups):
        end = groups[gi + 1][0] if gi + 1 < len(groups) else len(all_v)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(f) == 0:
            continue
        if f.min() < start or f.max() >= end:
            raise ValueError(f"{path}: part {gi} has faces indexing vertices outside its group")
        parts.append((all_v[start:end].copy(), f - start))
    if not parts:
        raise ValueError(f"{path}: no convex part found")
    return parts


def write_mesh_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a single triangle mesh as OBJ, atomically."""
    return write_parts_obj(path, [(vertices, faces)])


def read_mesh_obj(path: str | Path) -> Part:
    """Read a single-mesh OBJ written by :func:`write_mesh_obj` (all groups concatenated)."""
    parts = read_parts_obj(path)
    if len(parts) == 1:
        return parts[0]
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)
