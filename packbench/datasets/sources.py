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
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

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
    "REASON_NAN",
    "REASON_EMPTY",
    "REASON_SHEET",
]

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
REASON_NAN = "NaN/inf vertices"
REASON_EMPTY = "empty mesh"
REASON_SHEET = "zero-volume sheet"
_SHEET_RATIO = 1e-6  # thinnest / widest principal extent below which a mesh is a flat sheet
_SAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


@dataclass(frozen=True)
class Rejected:
    """An input that yields no shape: ``name`` (as the shape would have been called), the
    ``source`` provenance dict and a specific ``reason`` naming the problem."""

    name: str
    source: dict
    reason: str


def __getattr__(name: str) -> Any:
    """``UrdfSource`` and ``RandomUrdfsSource`` live in :mod:`packbench.datasets.urdf` (PEP 562)."""
    if name in ("UrdfSource", "RandomUrdfsSource", "PYBULLET_DATA_LICENCE"):
        from packbench.datasets import urdf

        return getattr(urdf, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --------------------------------------------------------------------------- sanitising
def make_shape(name: str, vertices: Any, faces: Any, provenance: dict, licence: str = "unknown",
               **extra: Any) -> Shape | Rejected:
    """Build a :class:`Shape`, or a :class:`Rejected` when the mesh cannot be used at all.

    Args:
        name: filesystem-safe object id.
        vertices: (n, 3) metres. faces: (m, 3) vertex indices.
        provenance, licence: recorded on the shape.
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


def _safe_name(text: str) -> str:
    return _SAFE.sub("_", text).strip("._") or "object"


class _Names:
    """Unique, filesystem-safe names (compared case-insensitively) in first-come order."""

    def __init__(self) -> None:
        self.used: set[str] = set()

    def __call__(self, wanted: str, suffix: str = "") -> str:
        name = _safe_name(wanted)
        if name.lower() in self.used and suffix:
            name = f"{name}_{_safe_name(suffix)}"
        base, k = name, 2
        while name.lower() in self.used:
            name, k = f"{base}_{k}", k + 1
        self.used.add(name.lower())
        return name


# --------------------------------------------------------------------------- files
def _sniff(path: Path) -> str | None:
    """A reason when the file's bytes cannot be what its suffix says (before trimesh sees it)."""
    size, suffix = path.stat().st_size, path.suffix.lower()
    if size == 0:
        return f"{REASON_EMPTY}: {path} is an empty file"
    with open(path, "rb") as fh:
        head = fh.read(65536)
    if suffix == ".stl":
        if head.lstrip().startswith(b"solid") and b"facet" in head:
            return None
        if size < 84:
            return f"{path} is neither ASCII STL ('solid ... facet') nor binary STL ({size} bytes < 84-byte header)"
        n = int(np.frombuffer(head[80:84], "<u4")[0])
        if size != 84 + 50 * n:
            return (f"{path}: truncated or mislabelled binary STL: header says {n} triangles "
                    f"({84 + 50 * n} bytes), the file has {size}")
    magic = {".glb": b"glTF", ".ply": b"ply"}.get(suffix)
    if magic and not head.startswith(magic):
        return f"{path} is not a {suffix} file (missing the {magic.decode()!r} magic)"
    if suffix == ".off" and b"OFF" not in head.split(b"\n", 1)[0]:
        return f"{path} is not an OFF file (first line lacks 'OFF')"
    if suffix == ".gltf" and not head.lstrip().startswith(b"{"):
        return f"{path} is not a glTF JSON file"
    return None


def _load_groups(path: Path, units: str | None) -> list[tuple[str | None, np.ndarray, np.ndarray]]:
    """Triangle groups of a file, in metres: one per top-level scene node for glTF/GLB (their
    geometry with node transforms applied), one for every other format (all geometry)."""
    import trimesh

    scene = trimesh.load_scene(str(path), process=False)
    factor = 1.0
    hint = units or getattr(scene, "units", None)
    if hint and hint not in ("m", "meter", "meters", "metre", "metres"):
        factor = float(trimesh.units.unit_conversion(hint, "meters"))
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
    """Every mesh file under ``root`` (OBJ, STL, PLY, OFF, GLB/GLTF), sorted by path.

    One object per file, or one per top-level node of a glTF/GLB scene. Names derive from the
    relative path (``a/b/mesh.obj`` -> ``a__b__mesh``; scene nodes append ``__<node>``), made
    filesystem-safe and unique. An unreadable or mislabelled file, or one without triangles,
    yields a :class:`Rejected` naming the file.

    Args:
        root: a folder (or a single mesh file).
        recursive: descend into sub-folders.
        licence: licence string recorded on every shape (SPDX id where one exists).
        units: unit of the files when they carry none (``"mm"``, ``"cm"``, ``"inches"``, ...);
            None means metres unless the file says otherwise.
        name_prefix: prepended to every name (names are unique within one source; give
            several folders of one dataset different prefixes).
    """

    def __init__(self, root: str | Path, recursive: bool = True, licence: str = "unknown", units: str | None = None,
                 name_prefix: str = ""):
        self.root = Path(root).expanduser().resolve()
        self.recursive, self.licence, self.units, self.prefix = recursive, licence, units, name_prefix
        if not self.root.exists():
            raise FileNotFoundError(f"mesh source folder {self.root} does not exist")

    def describe(self) -> dict:
        """The manifest's description of this source."""
        return {"kind": "folder", "path": str(self.root), "recursive": self.recursive, "licence": self.licence,
                "units": self.units or "m"}

    def paths(self) -> list[Path]:
        if self.root.is_file():
            return [self.root]
        pattern = "**/*" if self.recursive else "*"
        return sorted(p for p in self.root.glob(pattern) if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)

    def __iter__(self) -> Iterator[Shape | Rejected]:
        names = _Names()
        for path in self.paths():
            rel = path.relative_to(self.root.parent if self.root.is_file() else self.root)
            stem = self.prefix + "__".join(rel.with_suffix("").parts)
            prov = {"kind": "file", "path": str(path), "format": path.suffix.lower().lstrip(".")}
            reason = _sniff(path)
            try:
                groups = [] if reason else _load_groups(path, self.units)
            except Exception as exc:  # noqa: BLE001 - any loader failure is a reason, not a crash
                reason = f"unreadable {path.suffix} file {path}: {type(exc).__name__}: {exc}"
            if reason or not groups:
                yield Rejected(names(stem, path.suffix.lstrip(".")), prov, reason or f"{REASON_EMPTY}: no triangles in {path}")
                continue
            for node, v, f in groups:
                wanted = stem if len(groups) == 1 or node is None else f"{stem}__{node}"
                p = dict(prov, node=node) if len(groups) > 1 else prov
                yield make_shape(names(wanted, path.suffix.lstrip(".")), v, f, p, self.licence)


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
        return {"kind": "procedural", "generator": self.name, "specs": self.specs, "licence": self.licence}

    def __iter__(self) -> Iterator[Shape | Rejected]:
        for i, spec in enumerate(self.specs):
            prov = {"kind": "procedural", "generator": self.name, "spec": spec}
            try:
                out = self.fn(**spec)
                shapes = [out] if isinstance(out, Shape) else list(out)
            except Exception as exc:  # noqa: BLE001 - generator failures are recorded, not raised
                yield Rejected(f"{self.name}_{i}", prov, f"generator {self.name}({spec}) raised {type(exc).__name__}: {exc}")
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
