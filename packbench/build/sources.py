"""Mesh sources: folders of mesh files, URDFs, pybullet_data's random_urdfs, procedural generators.

A source is an iterable that yields, in a deterministic order, either a
:class:`~packbench.types.Shape` (with provenance and licence) or a :class:`Rejected` record
for an input that could not be used; the pipeline writes rejections with their reasons into
the manifest and carries on. Every shape passes :func:`make_shape`, which rejects NaN/inf
vertices, empty meshes and zero-volume (planar) sheets with those exact reasons.

Units: metres. Files carry no units except where the format says so (glTF is metres by
specification; trimesh reports any unit hint it finds, which we convert); a folder of
millimetre scans (KIT) takes ``FolderSource(root, units="mm")``. The recipes rescale every
object anyway (:func:`rescale`, :func:`scale_for_bin`), recording the factor in ``Shape.scale``.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from packbench.build.inputs import (
    MESH_SUFFIXES,
    REASON_EMPTY,
    REASON_NAN,
    REASON_SHEET,
    URDF_SUFFIX,
    Names,
    Rejected,
    SourceFileError,
    check_file_size,
    file_provenance,
    make_shape,
    read_source_bytes,
    readable,
)
from packbench.build.urdf import RandomUrdfsSource, UrdfSource, referenced_meshes, urdf_items
from packbench.types import Container, Shape

__all__ = [
    "Rejected",
    "make_shape",
    "FolderSource",
    "UrdfSource",
    "RandomUrdfsSource",
    "ProceduralSource",
    "is_degenerate",
    "rescale",
    "scale_for_bin",
    "MESH_SUFFIXES",
    "URDF_SUFFIX",
    "readable",
    "file_provenance",
    "SourceFileError",
    "check_file_size",
    "read_source_bytes",
    "REASON_NAN",
    "REASON_EMPTY",
    "REASON_SHEET",
]

def _off_keyword(head: bytes) -> bytes:
    """The first token of an OFF file that is not inside a ``#`` comment (b"" if none)."""
    for line in head.splitlines():
        tokens = line.split(b"#", 1)[0].split()
        if tokens:
            return tokens[0]
    return b""


def _sniff(path: Path, data: bytes) -> str | None:
    """A reason when the file's bytes cannot be what its suffix says (before a parser sees them)."""
    size, suffix, head, shown = len(data), path.suffix.lower(), data[:65536], readable(path)
    if size == 0:
        return f"{REASON_EMPTY}: {shown} is an empty file"
    if suffix == ".stl":
        if head.lstrip().startswith(b"solid") and b"facet" in head:
            return None
        if size < 84:
            return f"{shown} is neither ASCII STL ('solid ... facet') nor binary STL ({size} bytes < 84-byte header)"
        n = int(np.frombuffer(head[80:84], "<u4")[0])
        if size != 84 + 50 * n:
            return (f"{shown}: truncated or mislabelled binary STL: header says {n} triangles "
                    f"({84 + 50 * n} bytes), the file has {size}")
    magic = {".glb": b"glTF", ".ply": b"ply"}.get(suffix)
    if magic and not head.startswith(magic):
        return f"{shown} is not a {suffix} file (missing the {magic.decode()!r} magic)"
    if suffix == ".off" and not _off_keyword(head).endswith(b"OFF"):
        return f"{shown} is not an OFF file (its first keyword outside '#' comments is not OFF)"
    if suffix == ".gltf" and not head.lstrip().startswith(b"{"):
        return f"{shown} is not a glTF JSON file"
    return None


def _to_metres(unit: str) -> float:
    import trimesh

    if unit in ("m", "meter", "meters", "metre", "metres"):
        return 1.0
    return float(trimesh.units.unit_conversion(unit, "meters"))


def _load_groups(path: Path, units: str | None,
                 max_bytes: int | None = None) -> list[tuple[str | None, np.ndarray, np.ndarray]]:
    """Triangle groups of a file, in metres.

    One per top-level scene node for glTF/GLB (their geometry with node transforms applied), one
    for every other format (all geometry).

    OFF goes through :func:`packbench.datasets.meshio.read_off` (trimesh's OFF loader fails on
    polygon faces); the rest through trimesh, fed the bytes and a readable file name (trimesh
    names the geometry after the file and hashes that name as UTF-8, which a non-UTF-8 name
    breaks).

    Raises:
        SourceFileError: too large, or the bytes cannot be what the suffix says.
        OSError: unreadable. Anything a parser raises for a malformed file.
    """
    import trimesh

    data = read_source_bytes(path, max_bytes)
    reason = _sniff(path, data)
    if reason:
        raise SourceFileError(reason)
    if path.suffix.lower() == ".off":  # OFF carries no units
        from packbench.datasets.meshio import read_off

        try:
            v, f = read_off(data, readable(path))
        except ValueError as exc:  # the message names the file and the line
            raise SourceFileError(f"unreadable OFF file {exc}") from None
        factor = _to_metres(units) if units else 1.0
        return [(None, v * factor, f)] if len(f) else []
    resolver = trimesh.resolvers.FilePathResolver(str(path))  # a .gltf's buffers, an .obj's materials
    resolver.file_name = readable(path.name)  # names the geometry, which trimesh hashes as UTF-8
    scene = trimesh.load_scene(file_obj=io.BytesIO(data), file_type=path.suffix.lower().lstrip("."),
                               resolver=resolver, process=False)
    hint = units or getattr(scene, "units", None)
    factor = _to_metres(hint) if hint else 1.0
    graph = scene.graph
    parents = graph.transforms.parents
    groups: dict[str | None, tuple[list, list]] = {}
    split = path.suffix.lower() in (".glb", ".gltf")
    for node in sorted(graph.nodes_geometry):
        transform, geom_name = graph[node]
        geom = scene.geometry[geom_name]
        if not hasattr(geom, "faces") or len(geom.faces) == 0:
            continue  # point clouds and line paths hold no triangles
        top = node
        while parents.get(top, graph.base_frame) != graph.base_frame:
            top = parents[top]
        vs, fs = groups.setdefault(top if split else None, ([], []))
        v = trimesh.transform_points(np.asarray(geom.vertices, np.float64), transform) * factor
        fs.append(np.asarray(geom.faces, np.int64) + sum(len(x) for x in vs))
        vs.append(v)
    return [(key, np.concatenate(vs), np.concatenate(fs)) for key, (vs, fs) in groups.items()]


class FolderSource:
    """Every mesh file (OBJ, STL, PLY, OFF, GLB/GLTF) and URDF under ``root``, sorted by path.

    One object per mesh file, one per top-level node of a glTF/GLB scene, and one per link of
    a URDF (see :class:`~packbench.build.urdf.UrdfSource`: its convex collision meshes
    become the parts). A mesh file that a URDF in the folder references belongs to that URDF
    and is not read on its own, and every path a URDF references must lie inside ``root``.
    Names derive from the relative path (``a/b/mesh.obj`` -> ``a__b__mesh``; scene nodes and
    multi-link URDFs append ``__<node>``), made filesystem-safe and unique. An unreadable,
    oversized or mislabelled file, one without triangles, or a broken symbolic link yields a
    :class:`Rejected` naming the file.

    Args:
        root: a folder (or a single mesh file).
        recursive: descend into sub-folders.
        licence: licence string recorded on every shape (SPDX id where one exists).
        units: unit of the files when they carry none (``"mm"``, ``"cm"``, ``"inches"``, ...);
            None means metres unless the file says otherwise (URDFs are metres by definition).
        name_prefix: prepended to every name (names are unique within one source; give
            several folders of one dataset different prefixes).
        max_file_bytes: files larger than this are rejected before being read (None: no limit).
    """

    def __init__(self, root: str | Path, recursive: bool = True, licence: str = "unknown", units: str | None = None,
                 name_prefix: str = "", max_file_bytes: int | None = None):
        self.root = Path(root).expanduser().resolve()
        self.recursive, self.licence, self.units, self.prefix = recursive, licence, units, name_prefix
        self.max_bytes = max_file_bytes
        if not self.root.exists():
            raise FileNotFoundError(f"mesh source folder {readable(self.root)} does not exist")
        self.base = self.root.parent if self.root.is_file() else self.root  # names and URDF paths are below it

    def describe(self) -> dict:
        """The manifest's description of this source."""
        return {"kind": "folder", "path": readable(self.root), "recursive": self.recursive, "licence": self.licence,
                "units": self.units or "m"}

    def paths(self) -> list[Path]:
        """Mesh files, URDFs and broken links with those suffixes, sorted.

        The mesh files that a URDF here references are left out (the URDF reads them).
        """
        if self.root.is_file():
            return [self.root]

        pattern = "**/*" if self.recursive else "*"
        found = sorted(p for p in self.root.glob(pattern) if p.suffix.lower() in (*MESH_SUFFIXES, URDF_SUFFIX)
                       and (p.is_file() or (p.is_symlink() and not p.exists())))
        claimed: set[Path] = set()
        for urdf in (p for p in found if p.suffix.lower() == URDF_SUFFIX and p.is_file()):
            claimed |= referenced_meshes(urdf, self.base)
        return [p for p in found if p.suffix.lower() == URDF_SUFFIX or not p.exists() or p.resolve() not in claimed]

    def __iter__(self) -> Iterator[Shape | Rejected]:

        names = Names()
        for path in self.paths():
            stem = self.prefix + "__".join(path.relative_to(self.base).with_suffix("").parts)
            suffix = path.suffix.lower()
            if path.is_symlink() and not path.exists():
                prov = file_provenance(path, "urdf" if suffix == URDF_SUFFIX else "file")
                yield Rejected(names(stem, suffix.lstrip(".")), prov, f"broken symbolic link {readable(path)} -> "
                               f"{readable(os.readlink(path))}: its target does not exist")
            elif suffix == URDF_SUFFIX:
                yield from urdf_items(path, stem, names, self.licence, root=self.base, max_bytes=self.max_bytes)
            else:
                yield from self._file_items(path, stem, names)

    def _file_items(self, path: Path, stem: str, names: Names) -> Iterator[Shape | Rejected]:
        prov, shown, suffix = file_provenance(path), readable(path), path.suffix.lower().lstrip(".")
        reason = None
        try:
            groups = _load_groups(path, self.units, self.max_bytes)
        except SourceFileError as exc:
            reason = str(exc)
        except OSError as exc:  # permissions, I/O errors: this file is rejected, the batch goes on
            reason = f"cannot read {shown}: {type(exc).__name__}: {readable(exc.strerror or str(exc))}"
        except Exception as exc:  # noqa: BLE001 - any loader failure is a reason, not a crash
            reason = f"unreadable .{suffix} file {shown}: {type(exc).__name__}: {readable(str(exc))}"
        if reason or not groups:
            yield Rejected(names(stem, suffix), prov, reason or f"{REASON_EMPTY}: no triangles in {shown}")
            return
        for node, v, f in groups:
            wanted = stem if len(groups) == 1 or node is None else f"{stem}__{node}"
            p = dict(prov, node=node) if len(groups) > 1 else prov
            yield make_shape(names(wanted, suffix), v, f, p, self.licence)


class ProceduralSource:
    """Shapes from a procedural generator.

    ``generator_fn(**spec)`` is called for every mapping in ``specs`` (default: once, with no
    arguments) and may return one :class:`Shape` or an iterable of them. Shapes without a
    provenance get ``{"kind": "procedural", "generator": <name>, "spec": spec}``; a generator
    that raises yields a :class:`Rejected` with the exception.
    """

    def __init__(self, generator_fn: Callable[..., Any], specs: Iterable[dict] = ({},), licence: str = "CC0-1.0"):
        self.fn, self.specs, self.licence = generator_fn, list(specs), licence
        self.name = getattr(generator_fn, "__name__", type(generator_fn).__name__)

    def describe(self) -> dict:
        """The source's record for the manifest: generator name, specs and licence."""
        return {"kind": "procedural", "generator": self.name, "specs": self.specs, "licence": self.licence}

    def __iter__(self) -> Iterator[Shape | Rejected]:
        for i, spec in enumerate(self.specs):
            prov = {"kind": "procedural", "generator": self.name, "spec": spec}
            try:
                out = self.fn(**spec)
                shapes = [out] if isinstance(out, Shape) else list(out)
            except Exception as exc:  # noqa: BLE001 - generator failures are recorded, not raised
                why = f"generator {self.name}({spec}) raised {type(exc).__name__}: {exc}"
                yield Rejected(f"{self.name}_{i}", prov, why)
                continue
            for s in shapes:
                licence = self.licence if s.licence == "unknown" else s.licence
                yield make_shape(s.name, s.vertices, s.faces, s.provenance or prov, licence,
                                 parts=s.parts, category=s.category, scale=s.scale)


# --------------------------------------------------------------------------- degenerate / scale
def _volume_estimate(shape: Shape) -> float:
    """m^3: the sum of convex parts, else the mesh volume when closed, else the hull volume."""
    import trimesh

    if shape.parts:
        from packbench.datasets.hulls import convex_hull_of

        # qhull directly: ~50x cheaper than trimesh's convex_hull (which also repairs normals)
        hulls = (convex_hull_of(np.asarray(v, np.float64)) for v, _ in shape.parts)
        return float(sum(h.volume for h in hulls if h is not None))
    mesh = trimesh.Trimesh(shape.vertices, shape.faces)
    return abs(float(mesh.volume)) if mesh.is_watertight else float(mesh.convex_hull.volume)


def is_degenerate(shape: Shape, min_thickness_ratio: float = 0.1, min_fill: float = 0.005) -> str | None:
    """Why a shape is unfit for packing (None when it is fine).

    Extents are taken in the vertices' principal-axes frame (rotation invariant), sorted
    ``e0 <= e1 <= e2``:

    * needle: ``e1 / e2 < min_thickness_ratio``;
    * near-flat sheet: ``e0 / e2 < min_thickness_ratio``;
    * tiny volume: volume / (largest AABB extent)^3 below ``min_fill`` (wire frames, jacks).

    Defaults measured on pybullet's random_urdfs: 5 of 999 are sheets (thickness ratio 1st
    percentile 0.16) and 11 have tiny volume (fill ratio median 0.09, 1st percentile 0.004).
    """
    v = np.asarray(shape.vertices, np.float64)
    axes = np.linalg.svd(v - v.mean(0), full_matrices=False)[2]
    e0, e1, e2 = np.sort(np.ptp(v @ axes.T, axis=0))
    ext = f"principal extents {[round(float(x), 4) for x in (e0, e1, e2)]} m"
    if e2 <= 0 or e1 / e2 < min_thickness_ratio:
        return f"needle: {ext}, e1/e2 = {e1 / max(e2, 1e-300):.3f} < {min_thickness_ratio}"
    if e0 / e2 < min_thickness_ratio:
        return f"near-flat sheet: {ext}, e0/e2 = {e0 / e2:.3f} < {min_thickness_ratio}"
    fill = _volume_estimate(shape) / float(np.ptp(v, axis=0).max()) ** 3
    if fill < min_fill:
        return f"tiny volume: volume / largest extent^3 = {fill:.4f} < {min_fill}"
    return None


def rescale(shape: Shape, target_extent_m: float) -> Shape:
    """Uniformly scale (about the origin) so the largest AABB extent equals ``target_extent_m``.

    Parts scale with the mesh; ``Shape.scale`` is multiplied by the factor, so it keeps the
    total scale from the source file.
    """
    extent = float(np.ptp(np.asarray(shape.vertices), axis=0).max())
    if not target_extent_m > 0 or not extent > 0:
        raise ValueError(f"{shape.name}: cannot rescale extent {extent} m to {target_extent_m} m")
    k = target_extent_m / extent
    parts = None if shape.parts is None else tuple((np.asarray(v) * k, f) for v, f in shape.parts)
    return dataclasses.replace(shape, vertices=np.asarray(shape.vertices) * k, parts=parts, scale=shape.scale * k)


def scale_for_bin(shapes: Iterable[Shape], container: Container | None = None, target_count: int = 30,
                  utility: float = 0.4) -> float:
    """Largest extent (m) that makes ``target_count`` typical objects fill the bin.

    Rule: after scaling object i to largest extent ``e`` its volume is ``r_i e^3`` with the
    shape's fill ratio ``r_i = V_i / L_i^3``. We want ``target_count`` objects of the median
    ratio to occupy ``utility`` of the bin (0.4: roughly what good policies reach on irregular
    objects), so ``e = (utility * V_C / (target_count * median r))^(1/3)``, capped at 90% of the
    bin's smallest side so every object fits in any orientation. The default 0.32 x 0.32 x
    0.30 m bin and ``target_count=30`` then hold on the order of 20-40 objects.
    """
    container = container or Container()
    ratios = [_volume_estimate(s) / float(np.ptp(np.asarray(s.vertices), axis=0).max()) ** 3 for s in shapes]
    ratios = [r for r in ratios if r > 0 and math.isfinite(r)]
    if not ratios:
        raise ValueError("scale_for_bin: no shape with a positive volume")
    e = (utility * container.volume / (target_count * float(np.median(ratios)))) ** (1.0 / 3.0)
    return float(min(e, 0.9 * min(container.size)))
