"""PyBullet plumbing shared by :mod:`packbench.env.sim` and :mod:`packbench.poses.verify`.

A quiet, once-only ``import pybullet``; the mass properties of a union of convex parts; quaternion
conversions; render colours. Imported only by modules that are themselves imported lazily.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import sys
import tempfile
import zipfile
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:
    from packbench.env.rays import PartPlanes

__all__ = ["import_pybullet", "quiet_fds", "mass_properties", "CollisionShape", "build_shape", "load_shape",
           "matrix_from_quat", "matrix_from_one_quat", "matrices_from_quats", "quat_from_matrix", "colour"]

Part = tuple[np.ndarray, np.ndarray]
_pybullet = None


def import_pybullet():
    """Import pybullet once, keeping its "pybullet build time" banner out of stdout and stderr.

    The banner is printed by C code (to fd 1 or fd 2 depending on the build), so redirecting
    ``sys.stdout`` is not enough: the file descriptors themselves are pointed at /dev/null.
    An import failure still raises normally.
    """
    global _pybullet
    if _pybullet is None:
        with quiet_fds(1, 2):
            import pybullet

        _pybullet = pybullet
    return _pybullet


@contextlib.contextmanager
def quiet_fds(*fds: int):
    """Point the given file descriptors at /dev/null for the duration of the block."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        with contextlib.suppress(Exception):  # C stdio may buffer the text: flush it to nowhere
            import ctypes

            ctypes.CDLL(None).fflush(None)
        for fd, old in zip(fds, saved):
            os.dup2(old, fd)
            os.close(old)
        os.close(devnull)


def mass_properties(parts: Sequence[Part]) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume, centroid and inertia of a union of convex parts of unit density.

    Each part is replaced by the convex hull of its vertices (the shape Bullet simulates);
    overlaps between parts are counted twice, as CoACD parts barely overlap.

    Args:
        parts: ``[(vertices (n, 3) metres, faces (m, 3)), ...]``.

    Returns:
        ``(volume m^3, centroid (3,) m, inertia (3, 3) m^5 about the origin)``; multiply the
        inertia by a density for kg m^2.
    """
    from scipy.spatial import ConvexHull, QhullError

    volume, first, second = 0.0, np.zeros(3), np.zeros((3, 3))
    for v, _ in parts:
        v = np.asarray(v, dtype=np.float64)
        try:
            hull = ConvexHull(v)
        except (QhullError, ValueError):
            continue  # a flat or degenerate part has no volume to contribute
        c = v[hull.vertices].mean(axis=0)
        tri = v[hull.simplices]  # (t, 3, 3); tetrahedra (c, a, b, d) cover the hull
        a, b, d = tri[:, 0] - c, tri[:, 1] - c, tri[:, 2] - c
        vol = np.abs(np.einsum("ij,ij->i", a, np.cross(b, d))) / 6.0
        corners = np.stack([np.broadcast_to(c, a.shape), tri[:, 0], tri[:, 1], tri[:, 2]], axis=1)
        s = corners.sum(axis=1)
        # integral of x x^T over a tetrahedron = V/20 (sum_i v_i v_i^T + (sum_i v_i)(sum_i v_i)^T)
        cov = np.einsum("tki,tkj->tij", corners, corners) + np.einsum("ti,tj->tij", s, s)
        second += np.einsum("t,tij->ij", vol / 20.0, cov)
        first += (vol / 4.0) @ s
        volume += float(vol.sum())
    inertia = np.trace(second) * np.eye(3) - second
    return volume, first / volume if volume > 0 else first, inertia


@dataclass(frozen=True, eq=False)
class CollisionShape:
    """A Bullet collision shape and the mass properties of its body frame (see :func:`build_shape`).

    Attributes:
        shape_id: PyBullet collision shape id.
        mass: kg.
        inertia: (3,) principal moments of inertia, kg m^2 (real units, not world-scaled).
        rot: (3, 3) body axes in the mesh frame: ``x_mesh = rot @ x_body`` (same origin).
        points: (n, 3) hull vertices in the body frame, metres (for exact AABBs).
        volume: m^3.
        faces: (k, 3) hull triangles, indices into ``points`` (for the heightmap's cover).
        planes: the parts' face planes in the body frame, for exact rays
            (:mod:`packbench.env.rays`); None unless asked for.
        obj_text: the parts OBJ PyBullet loaded the shape from (see :func:`load_shape`).
        hull: sorted indices into ``points`` of the vertices of their convex hull.
    """

    shape_id: int
    mass: float
    inertia: np.ndarray
    rot: np.ndarray
    points: np.ndarray
    volume: float
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    planes: PartPlanes | None = None
    obj_text: str = ""
    hull: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


#: The layout of the shape files :func:`build_shape` keeps under its ``cache_dir``; in their names.
_SHAPE_FORMAT = "s2"


def build_shape(p, cid: int, parts, volume: float, density: float, scale: float,
                name: str, merge_parts: bool = False, planes: bool = False,
                cache_dir: str | os.PathLike | None = None) -> CollisionShape:
    """Build a compound collision shape whose frame is the object's principal inertia frame.

    The parts are rotated into the principal axes of their uniform-density inertia about the
    origin (the object's centre of mass) and written as one OBJ with an ``o`` group per hull,
    which PyBullet loads as a compound of convex hulls (scaled by ``scale``; see :func:`load_shape`).

    Everything but the PyBullet shape is a function of the parts file's bytes, ``volume``,
    ``density`` and ``merge_parts``; with ``cache_dir`` and a parts file, it is computed once
    (about 6 ms for a General object: its hulls, inertia and face planes, the OBJ text) and kept
    there in a file named by those inputs, from which later builds, in any process, read the
    same bits (about 0.5 ms).

    Args:
        p: the pybullet module.
        cid: its client id.
        parts: ``[(vertices (n, 3) metres, faces), ...]`` in the mesh frame, or a parts OBJ path.
        volume: object volume, m^3; mass = density * volume (the parts only shape the inertia).
        density: kg/m^3.
        scale: world scale, Bullet units per metre.
        name: object id, for error messages.
        merge_parts: fuse parts whose union is convex first
            (:func:`packbench.datasets.hulls.merge_convex_parts`).
        planes: also keep the parts' face planes (:func:`packbench.env.rays.part_planes`).
        cache_dir: the folder of the shape files (None: compute every time).
    """
    where = f"PackingSim.add_object({name!r})"
    if not volume > 0:
        raise ValueError(f"{where}: volume must be > 0 m^3, got {volume}")
    if cache_dir is not None and isinstance(parts, (str, os.PathLike)):
        fields = _cached_fields(parts, volume, density, where, merge_parts, cache_dir)
        if not planes:
            fields["planes"] = None
    else:
        fields = _shape_fields(parts, volume, density, where, merge_parts, planes)
    shape_id = load_shape(p, cid, fields["obj_text"], scale, name, cache_dir)
    return CollisionShape(shape_id, volume=float(volume), **fields)


def _shape_fields(parts, volume: float, density: float, where: str, merge_parts: bool, planes: bool) -> dict:
    """:class:`CollisionShape`'s fields but ``shape_id`` and ``volume``, computed (see :func:`build_shape`)."""
    from scipy.spatial import ConvexHull

    from packbench.datasets.hulls import concat_parts, merge_convex_parts
    from packbench.datasets.meshio import parts_to_obj_text, read_parts_obj
    from packbench.env.rays import part_planes

    if isinstance(parts, (str, os.PathLike)):
        parts = read_parts_obj(parts)
    if len(parts) == 0:
        raise ValueError(f"{where}: no convex parts given")
    if merge_parts:
        parts = merge_convex_parts(parts)
    part_volume, _, inertia = mass_properties(parts)  # the origin is the centre of mass by contract
    if part_volume <= 0:
        raise ValueError(f"{where}: the convex parts enclose no volume")
    mass = density * volume
    moments, rot = np.linalg.eigh(inertia * (mass / part_volume))
    if np.linalg.det(rot) < 0:
        rot[:, 2] *= -1.0
    body_parts = [(np.asarray(v, dtype=np.float64) @ rot, np.asarray(f)) for v, f in parts]
    points, faces = concat_parts(body_parts)
    return dict(mass=mass, inertia=np.maximum(moments, 1e-12), rot=rot, points=points, faces=faces,
                planes=part_planes(body_parts) if planes else None, obj_text=parts_to_obj_text(body_parts),
                hull=np.sort(ConvexHull(points).vertices).astype(np.int64))


def _cached_fields(path, volume: float, density: float, where: str, merge_parts: bool, cache_dir) -> dict:
    """:func:`_shape_fields` with ``planes``, read from ``cache_dir`` or computed and written there.

    Seven uncompressed arrays per file: an ``.npz`` costs mostly per array and decompression
    (1.6 ms compressed with a field per array, 0.44 ms so, for General's objects).
    """
    import hashlib
    from pathlib import Path

    from packbench._io import atomic_save_npz
    from packbench.env.rays import PartPlanes

    key = hashlib.sha256(Path(path).read_bytes())
    key.update(repr((float(volume), float(density), bool(merge_parts))).encode())
    file = Path(cache_dir) / f"{key.hexdigest()[:24]}.{_SHAPE_FORMAT}.npz"
    try:
        with np.load(file, allow_pickle=False) as z:
            frame, planes, obj = z["frame"], z["planes"], z["obj"]
            fields = dict(mass=float(frame[0]), inertia=frame[1:4], rot=frame[4:13].reshape(3, 3),
                          points=z["points"], faces=z["faces"], hull=z["hull"], obj_text=obj.tobytes().decode(),
                          planes=PartPlanes(np.ascontiguousarray(planes[..., :3]),
                                            np.ascontiguousarray(planes[..., 3]), z["corners"]))
        if len(frame) == 13 and planes.shape[-1] == 4:
            return fields
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        pass  # absent, torn or from another layout: computed and written again below
    fields = _shape_fields(path, volume, density, where, merge_parts, True)
    pl = fields["planes"]
    atomic_save_npz(file, compress=False,
                    frame=np.concatenate([[fields["mass"]], fields["inertia"], fields["rot"].ravel()]),
                    points=fields["points"], faces=fields["faces"], hull=fields["hull"],
                    planes=np.concatenate([pl.normals, pl.offsets[..., None]], axis=2), corners=pl.corners,
                    obj=np.frombuffer(fields["obj_text"].encode(), np.uint8))
    return fields


_loads = itertools.count()


def load_shape(p, cid: int, obj_text: str, scale: float, name: str,
               folder: str | os.PathLike | None = None) -> int:
    """PyBullet's compound collision shape of a parts OBJ (one ``o`` group per convex hull).

    PyBullet reads meshes only from files, and keeps every file it has parsed for the rest of the
    process, keyed by the file's name. With ``folder`` the text is written there once, named by
    its hash, so a name always means the same text: later loads, in any world of this process,
    reuse PyBullet's parse (about half the cost of a load) and the kept parses are one per text.
    Without it the text goes to a scratch file that is removed as soon as PyBullet has read it,
    so nothing is left behind however the process ends; its name is new at every load (so a
    name never means two texts), and PyBullet keeps a parse per load (about 20 kB for a General
    object): for a few shapes only.
    """
    def create(file: str) -> int:
        with quiet_fds(1):  # Bullet's OBJ loader may chatter on stdout
            return p.createCollisionShape(p.GEOM_MESH, fileName=file, meshScale=[scale] * 3, physicsClientId=cid)

    if folder is not None:
        import hashlib
        from pathlib import Path

        from packbench._io import atomic_write_bytes

        data = obj_text.encode()
        path = Path(folder) / f"{hashlib.sha256(data).hexdigest()[:24]}.obj"
        if not path.exists():
            atomic_write_bytes(path, data)
        shape_id = create(str(path))
    else:
        fd, tmp = tempfile.mkstemp(prefix=f"packbench_{os.getpid()}_{next(_loads)}_", suffix=".obj")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(obj_text)
            shape_id = create(tmp)
        finally:
            os.unlink(tmp)
    if shape_id < 0:
        raise RuntimeError(f"PackingSim.add_object({name!r}): PyBullet rejected its convex parts")
    return shape_id


def colour(name: str) -> list[float]:
    """A stable, saturated colour per object name (for renders)."""
    import colorsys
    import zlib

    hue = (zlib.crc32(name.encode()) % 997) / 997.0
    return [*colorsys.hsv_to_rgb(hue, 0.65, 0.9), 1.0]


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions ``(x, y, z, w)`` -> (n, 3, 3) rotation matrices (normalised first).

    Plain numpy: the settle loop converts every body's orientation at each rest check, and
    scipy's ``Rotation`` costs ~0.1 ms per call in object construction alone.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    xx, yy, zz, xy, xz, yz, xw, yw, zw = x * x, y * y, z * z, x * y, x * z, y * z, x * w, y * w, z * w
    m = np.empty((len(q), 3, 3))
    m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = 1 - 2 * (yy + zz), 2 * (xy - zw), 2 * (xz + yw)
    m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = 2 * (xy + zw), 1 - 2 * (xx + zz), 2 * (yz - xw)
    m[:, 2, 0], m[:, 2, 1], m[:, 2, 2] = 2 * (xz - yw), 2 * (yz + xw), 1 - 2 * (xx + yy)
    return m


def _rows_from_quat(q: Sequence[float]) -> list[list[float]]:
    """The rows of :func:`matrix_from_quat` for one quaternion, in Python floats (same operations, same order)."""
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    xx, yy, zz, xy, xz, yz, xw, yw, zw = x * x, y * y, z * z, x * y, x * z, y * z, x * w, y * w, z * w
    return [[1 - 2 * (yy + zz), 2 * (xy - zw), 2 * (xz + yw)],
            [2 * (xy + zw), 1 - 2 * (xx + zz), 2 * (yz - xw)],
            [2 * (xz - yw), 2 * (yz + xw), 1 - 2 * (xx + yy)]]


def matrix_from_one_quat(q: Sequence[float]) -> np.ndarray:
    """One quaternion ``(x, y, z, w)`` -> (3, 3) rotation matrix, in Python floats.

    The same operations in the same order as :func:`matrix_from_quat`, hence the same bits, at a
    sixth of its cost for one quaternion (the settle loop's per-step test converts one or two).
    """
    return np.array(_rows_from_quat(q))


def matrices_from_quats(quats: Sequence[Sequence[float]]) -> np.ndarray:
    """A few quaternions -> (n, 3, 3), the bits of :func:`matrix_from_quat` at about a third of its cost for ten."""
    return np.array([_rows_from_quat(q) for q in quats], dtype=np.float64).reshape(-1, 3, 3)


_QUATS: dict[bytes, np.ndarray] = {}  # quat_from_matrix's answers by the bytes of the matrix
_QUATS_MAX = 4096


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """(3, 3) rotation (nearest one, if not exactly orthonormal) -> quaternion ``(x, y, z, w)``.

    Answers are kept by the matrix's bits (up to a few thousand): placements reuse a few
    rotations (a pose times a yaw of the grid), and scipy's conversion costs ~50 µs a call.
    """
    m = np.ascontiguousarray(m, dtype=np.float64)
    if m.shape != (3, 3):  # before the lookup: the key is the bytes alone
        raise ValueError(f"PackingSim: a pose's rotation block must be 3x3, got shape {m.shape}")
    key = m.tobytes()
    got = _QUATS.get(key)
    if got is None:
        from scipy.spatial.transform import Rotation

        if np.linalg.det(m) <= 0:
            raise ValueError("PackingSim: a pose's rotation block is singular or a reflection (det <= 0)")
        if len(_QUATS) >= _QUATS_MAX:
            _QUATS.clear()
        got = _QUATS[key] = Rotation.from_matrix(m).as_quat()
    return got.copy()
