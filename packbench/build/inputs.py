"""Input files to shapes: sanitising, unique names, provenance, bounded reads, rejections.

Shared by every mesh source (:mod:`packbench.build.sources`, :mod:`packbench.build.urdf`): a
source yields either a :class:`~packbench.types.Shape` that passed :func:`make_shape` or a
:class:`Rejected` record with a specific reason, and reads files through
:func:`read_source_bytes`, which refuses one over the size limit before reading it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from packbench.types import Shape

__all__ = ["MESH_SUFFIXES", "URDF_SUFFIX", "REASON_NAN", "REASON_EMPTY", "REASON_SHEET", "Rejected", "make_shape",
           "Names", "readable", "file_provenance", "SourceFileError", "check_file_size", "read_source_bytes",
           "safe_name"]

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
URDF_SUFFIX = ".urdf"
REASON_NAN = "NaN/inf vertices"
REASON_EMPTY = "empty mesh"
REASON_SHEET = "zero-volume sheet"
_SHEET_RATIO = 1e-6  # thinnest / widest principal extent below which a mesh is a flat sheet
_SAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


@dataclass(frozen=True)
class Rejected:
    """An input that yields no shape, and why.

    Attributes:
        name: what the shape would have been called.
        source: the provenance dict.
        reason: the specific problem, one line.
    """

    name: str
    source: dict
    reason: str


# --------------------------------------------------------------------------- sanitising
def make_shape(name: str, vertices: Any, faces: Any, provenance: dict, licence: str = "unknown",
               **extra: Any) -> Shape | Rejected:
    """Build a :class:`Shape`, or a :class:`Rejected` when the mesh cannot be used at all.

    Args:
        name: filesystem-safe object id.
        vertices: (n, 3) metres.
        faces: (m, 3) vertex indices.
        provenance: where the mesh came from (recorded on the shape and on a rejection).
        licence: recorded on the shape.
        **extra: further :class:`Shape` fields (``parts``, ``category``, ``scale``).

    Returns:
        the shape, or ``Rejected`` with reason starting ``NaN/inf vertices``, ``empty mesh`` or
        ``zero-volume sheet`` (other geometric faults are left to the watertight stage).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    where = provenance.get("path", name)
    if len(f) == 0 or len(v) == 0:
        return Rejected(name, provenance, f"{REASON_EMPTY}: no triangles in {where}")
    if f.min() < 0 or f.max() >= len(v):
        return Rejected(name, provenance, f"{REASON_EMPTY}: faces of {where} index missing vertices")
    used = v[np.bincount(f.ravel(), minlength=len(v)) > 0]  # (plain np.unique hashes slowly)
    bad = ~np.isfinite(used).all(axis=1)
    if bad.any():
        return Rejected(name, provenance, f"{REASON_NAN}: {int(bad.sum())} of {len(used)} used vertices in {where}")
    sv = np.linalg.svd(used - used.mean(0), compute_uv=False) if len(used) >= 3 else np.zeros(3)
    if sv[0] <= 0 or sv[-1] <= _SHEET_RATIO * sv[0]:
        return Rejected(name, provenance, f"{REASON_SHEET}: {where} is flat (or a line/point), it encloses nothing")
    return Shape(name, v, f, provenance=provenance, licence=licence, **extra)


def safe_name(text: str) -> str:
    """``text`` as a file name: runs of characters outside ``[A-Za-z0-9_.-]`` become ``_``.

    Leading/trailing dots and underscores are dropped (no hidden files); an empty result is
    ``"object"``.
    """
    return _SAFE.sub("_", text).strip("._") or "object"


class Names:
    """Unique, filesystem-safe names (compared case-insensitively) in first-come order."""

    def __init__(self) -> None:
        self.used: set[str] = set()

    def __call__(self, wanted: str, suffix: str = "") -> str:
        """A new name for ``wanted``, made safe with :func:`safe_name` and reserved.

        When it is taken, ``_<suffix>`` is tried first (e.g. the file type: ``mug`` and
        ``mug_obj``), then ``_2``, ``_3``, ...
        """
        name = safe_name(wanted)
        if name.lower() in self.used and suffix:
            name = f"{name}_{safe_name(suffix)}"
        base, k = name, 2
        while name.lower() in self.used:
            name, k = f"{base}_{k}", k + 1
        self.used.add(name.lower())
        return name


# --------------------------------------------------------------------------- files
def readable(text: str | os.PathLike) -> str:
    r"""``text`` as valid UTF-8, so JSON and terminals get a readable form.

    The bytes of a non-UTF-8 file name (which Python carries as lone surrogates, PEP 383) become
    ``\xNN`` escapes.
    """
    text = os.fspath(text)
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:  # a surrogate that no file name produced
        return text.encode("utf-8", "backslashreplace").decode("utf-8")


def file_provenance(path: Path, kind: str = "file") -> dict:
    """Provenance of a source file: its path in readable form.

    Adds ``path_bytes_hex`` (the exact name bytes) when the name is not valid UTF-8, so the
    record stays faithful.
    """
    prov = {"kind": kind, "path": readable(path)}
    if prov["path"] != str(path):
        prov["path_bytes_hex"] = os.fsencode(path).hex()
    if kind == "file":
        prov["format"] = path.suffix.lower().lstrip(".")
    return prov


class SourceFileError(ValueError):
    """A source file that cannot be used; the message is the whole rejection reason."""


def check_file_size(path: Path, max_bytes: int | None) -> None:
    """Refuse a source file larger than ``max_bytes`` (None: any size), before it is read.

    Raises:
        SourceFileError: naming the file, its size and the config field that sets the limit.
    """
    size = path.stat().st_size
    if max_bytes is not None and size > max_bytes:
        raise SourceFileError(f"{readable(path)} is {size / 1e6:.1f} MB, above the source file limit "
                              f"source.max_file_mb = {max_bytes / 1e6:g} (raise it with --set source.max_file_mb=N)")


def read_source_bytes(path: Path, max_bytes: int | None) -> bytes:
    """The bytes of a source file, after :func:`check_file_size`.

    Raises:
        SourceFileError: the file is too large. OSError: it cannot be read (permissions, I/O).
    """
    check_file_size(path, max_bytes)
    with open(path, "rb") as fh:
        return fh.read()
