"""Reading and writing the mesh files of a prepared dataset.

* ``meshes/<name>.obj``: the visual, watertight mesh (one object).
* ``parts/<name>.obj``: the convex collision parts, one ``o part_<k>`` group per hull — the
  layout PyBullet loads as a compound of convex hulls from a single ``GEOM_MESH`` file.

All coordinates are metres, in the object's own frame (centre of mass at the origin).

It also reads source OFF files (:func:`read_off`): trimesh's OFF loader cannot triangulate a
file that mixes polygons of more than four sides with triangles or quads (it fans the index
*strings*, which fails under numpy 1.26 and 2.x alike), so sources parse OFF here.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from packbench._io import atomic_write_text

__all__ = ["parts_to_obj_text", "write_parts_obj", "read_parts_obj", "write_mesh_obj", "read_mesh_obj",
           "read_off"]

Part = tuple[np.ndarray, np.ndarray]


def _fmt_vertices(v: np.ndarray) -> list[str]:
    return [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(v, dtype=np.float64).reshape(-1, 3).tolist()]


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
    verts: list[str] = []  # the coordinates' text, parsed at once below
    groups: list[tuple[int, list[list[int]]]] = []  # (first vertex index of group, faces)
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            xyz = line.split()[1:4]
            if len(xyz) != 3:
                raise ValueError(f"{path}: a vertex line has {len(xyz)} coordinates, not 3: {line[:80]!r}")
            verts.extend(xyz)
        elif line.startswith("f "):
            if not groups:
                groups.append((0, []))
            groups[-1][1].append([int(t.split("/")[0]) - 1 for t in line.split()[1:4]])
        elif line.startswith("o "):
            groups.append((len(verts) // 3, []))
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


# --------------------------------------------------------------------------- OFF sources
#: OFF keyword prefixes that only add per-vertex columns after x y z (texture, colour, normal)
_OFF_KEYWORD = re.compile(rb"^(ST)?C?N?OFF$")


def read_off(data: bytes, where: str = "OFF data") -> Part:
    """Parse ASCII OFF (and its ``ST``/``C``/``N`` variants) into a triangle mesh.

    The format allows ``#`` comments anywhere (to the end of a line), the counts on the keyword
    line (``OFF 8 6 0``), extra per-vertex columns (texture, colour, normal) and per-face
    colours after the indices; faces are polygons of any size ``k >= 3``. A polygon is split
    into a fan ``(i0, i_j, i_j+1)``, which is exact for the planar convex faces exporters write.

    Args:
        data: the file's bytes.
        where: the file, for messages.

    Returns:
        ``(vertices (n, 3) float64, faces (m, 3) int64)``, in the file's units.

    Raises:
        ValueError: naming ``where`` and the line, for a missing/unsupported keyword (binary,
            ``4OFF``/``nOFF``), bad counts, a short file, a face of fewer than 3 vertices or an
            index outside the vertex list.
    """
    rows: list[tuple[int, list[bytes]]] = []  # (1-based line number, tokens) of non-empty lines
    for no, line in enumerate(data.splitlines(), 1):
        tokens = line.split(b"#", 1)[0].split()
        if tokens:
            rows.append((no, tokens))
    if not rows or not _OFF_KEYWORD.match(rows[0][1][0]):
        got = rows[0][1][0][:20].decode("ascii", "replace") if rows else "nothing"
        raise ValueError(f"{where}: not an ASCII OFF file (first keyword {got!r})")
    head = rows[0][1]
    if len(head) > 1 and head[1].upper() == b"BINARY":
        raise ValueError(f"{where}: binary OFF is not supported")
    # the counts follow the keyword on its own line or on the next one
    counts, body = (head[1:], rows[1:]) if len(head) > 1 else (rows[1][1] if len(rows) > 1 else [], rows[2:])
    try:
        n_v, n_f = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise ValueError(f"{where}: missing or malformed vertex/face count line") from None
    if n_v < 0 or n_f < 0 or len(body) < n_v + n_f:
        raise ValueError(f"{where}: header says {n_v} vertices and {n_f} faces, the file has {len(body)} data lines")
    try:
        vertices = np.array([r[1][:3] for r in body[:n_v]], dtype=np.float64).reshape(n_v, 3)
    except ValueError:
        raise ValueError(f"{where}: a vertex line has fewer than 3 numbers") from None
    tris: list[list[int]] = []
    for no, tokens in body[n_v:n_v + n_f]:
        try:
            k = int(tokens[0])
            idx = [int(t) for t in tokens[1:k + 1]]
        except ValueError:
            raise ValueError(f"{where}, line {no}: face indices are not integers") from None
        if k < 3 or len(idx) != k:
            raise ValueError(f"{where}, line {no}: a face needs at least 3 vertex indices (got {len(idx)} of {k})")
        tris.extend([idx[0], idx[j], idx[j + 1]] for j in range(1, k - 1))
    faces = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if len(faces) and (faces.min() < 0 or faces.max() >= n_v):
        raise ValueError(f"{where}: a face indexes a vertex outside 0..{n_v - 1}")
    return vertices, faces
