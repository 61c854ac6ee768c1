"""URDF sources: rigid objects from URDF files, and pybullet_data's ~1000 ``random_urdfs``.

Parsed with :mod:`xml.etree`: every link's ``<visual>`` and ``<collision>`` elements, each with
its ``<origin xyz rpy>`` and a mesh (``filename`` relative to the URDF, absolute, ``file://`` or
``package://``; per-axis ``scale``) or a box / cylinder / sphere primitive. Re-exported by
:mod:`packbench.build.sources`.

Every referenced mesh must lie inside a confinement folder (the source folder; by default
each URDF's own folder): a path that escapes it (``../../x.obj``, an absolute path elsewhere,
a symbolic link out) rejects the URDF with the path named, so a URDF cannot make packbench
read arbitrary files. (``yourdfpy`` was considered: it parses 1000 URDFs in 0.43 s against
0.09 s here, adds ``lxml`` and ``trimesh[easy]``, and resolves no confinement.)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from packbench.build.inputs import REASON_EMPTY, Names, Rejected, SourceFileError, file_provenance, make_shape, readable
from packbench.datasets.hulls import concat_parts
from packbench.types import Shape

__all__ = ["UrdfSource", "RandomUrdfsSource", "PYBULLET_DATA_LICENCE", "UrdfPathError", "referenced_meshes",
           "urdf_items"]

#: pybullet_data ships inside the pybullet wheel, under Bullet Physics' zlib licence.
PYBULLET_DATA_LICENCE = "Zlib"


def _origin(element) -> np.ndarray:
    """(4, 4) transform of a URDF ``<origin xyz rpy>`` (fixed-axis roll, pitch, yaw)."""
    import trimesh

    origin = element.find("origin")
    xyz = [float(x) for x in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
    rpy = [float(x) for x in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
    m = trimesh.transformations.euler_matrix(*rpy, axes="sxyz")
    m[:3, 3] = xyz
    return m


class UrdfPathError(SourceFileError):
    """A URDF references a path outside its confinement folder (the message names both)."""


def _confined(path: Path, filename: str, urdf: Path, root: Path | None) -> Path:
    """``path`` itself, refused when it (links followed) lies outside ``root``."""
    real = path.resolve()
    if root is not None and not real.is_relative_to(root.resolve()):
        raise UrdfPathError(f"{readable(urdf)}: mesh path {readable(filename)!r} escapes the source folder "
                            f"{readable(root)} (it resolves to {readable(real)})")
    return path


def _resolve(filename: str, urdf: Path, root: Path | None = None) -> Path:
    """A URDF mesh filename as a path whose target lies inside ``root`` (None: anywhere).

    The filename may be relative, absolute, ``file://`` or ``package://pkg/...``.

    Raises:
        UrdfPathError: the path escapes ``root``. FileNotFoundError: no such file.
    """
    name = filename.removeprefix("file://")
    if name.startswith("package://"):
        rest = name.removeprefix("package://")
        tails = [rest, rest.split("/", 1)[-1]]  # the package folder may or may not be kept
        for folder in [urdf.parent, *urdf.parent.parents][:4]:
            for tail in tails:
                if (folder / tail).is_file():
                    return _confined(folder / tail, filename, urdf, root)
        raise FileNotFoundError(f"{readable(urdf)}: cannot resolve {filename!r} near the URDF")
    path = _confined(Path(name) if Path(name).is_absolute() else urdf.parent / name, filename, urdf, root)
    if not path.is_file():
        raise FileNotFoundError(f"{readable(urdf)}: mesh file {readable(path)} not found")
    return path


def _mesh_filenames(urdf: Path) -> list[str]:
    import xml.etree.ElementTree as ET

    return [m.get("filename", "") for m in ET.parse(urdf).getroot().iter("mesh")]


def referenced_meshes(urdf: Path, root: Path | None) -> set[Path]:
    """Resolved paths of the mesh files a URDF references inside ``root``.

    Only those that resolve; an unreadable URDF references none. A folder source leaves these
    files to the URDF.
    """
    out: set[Path] = set()
    try:
        filenames = _mesh_filenames(urdf)
    except Exception:  # noqa: BLE001 - the URDF itself is rejected, with its reason, when read
        return out
    for filename in filenames:
        try:
            out.add(_resolve(filename, urdf, root).resolve())
        except (OSError, SourceFileError):
            pass
    return out


def _load_mesh(path: Path, max_bytes: int | None):
    """A referenced mesh file as one trimesh; refused above ``max_bytes``.

    OFF goes through packbench's reader: trimesh's fails on polygon faces.
    """
    import trimesh

    from packbench.build.inputs import check_file_size, read_source_bytes

    if path.suffix.lower() == ".off":
        from packbench.datasets.meshio import read_off

        return trimesh.Trimesh(*read_off(read_source_bytes(path, max_bytes), readable(path)), process=False)
    check_file_size(path, max_bytes)
    return trimesh.load_mesh(str(path), process=False)


def _geometry(element, urdf: Path, split: bool, cache: dict, root: Path | None = None,
              max_bytes: int | None = None) -> tuple[list[tuple[np.ndarray, np.ndarray]], dict]:
    """Triangle pieces (link frame, metres) of one ``<visual>``/``<collision>`` and its record.

    ``split=True`` splits a mesh into connected components, after merging coincident
    vertices (a VHACD collision OBJ holds one convex hull per component). ``cache`` maps mesh
    paths to loaded meshes (visual and collision often share a file). Mesh paths must lie in
    ``root`` (see :func:`_resolve`); files above ``max_bytes`` are refused.
    """
    import trimesh

    geo = element.find("geometry")
    if geo is None or not len(geo):
        raise ValueError(f"{urdf}: a <{element.tag}> without <geometry>")
    g = geo[0]
    if g.tag == "mesh":
        path = _resolve(g.get("filename", ""), urdf, root)
        scale = [float(x) for x in g.get("scale", "1 1 1").split()]
        scale = scale * 3 if len(scale) == 1 else scale  # some exporters write one factor
        if path not in cache:
            cache[path] = _load_mesh(path, max_bytes)
        mesh = cache[path]
        pieces = trimesh.Trimesh(mesh.vertices, mesh.faces).split(only_watertight=False) if split else [mesh]
        record = {"mesh": readable(path), "scale": scale}
    elif g.tag in ("box", "cylinder", "sphere"):
        pieces = [_primitive(g)]
        scale, record = [1.0, 1.0, 1.0], {g.tag: dict(g.attrib)}
    else:
        raise ValueError(f"{urdf}: unsupported geometry <{g.tag}>")
    t = _origin(element) @ np.diag([*scale, 1.0])
    out = [(trimesh.transform_points(np.asarray(p.vertices, np.float64), t), np.asarray(p.faces, np.int64))
           for p in pieces if len(p.faces)]
    return out, record


def _primitive(g):
    import trimesh

    if g.tag == "box":
        return trimesh.creation.box([float(x) for x in g.get("size").split()])
    if g.tag == "cylinder":
        return trimesh.creation.cylinder(radius=float(g.get("radius")), height=float(g.get("length")), sections=32)
    return trimesh.creation.icosphere(subdivisions=3, radius=float(g.get("radius")))


def _is_convex(v: np.ndarray, f: np.ndarray, tol: float = 0.01) -> bool:
    """Closed (every edge used twice) and within ``tol`` (relative) of its convex hull's volume."""
    from scipy.spatial import ConvexHull, QhullError

    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    if len(v) < 4 or not (counts == 2).all() or not np.isfinite(v).all():
        return False
    t = v[f]
    volume = abs(float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum())) / 6.0
    try:
        hull = ConvexHull(v).volume
    except QhullError:  # flat or degenerate point set
        return False
    return hull > 0 and abs(volume - hull) <= tol * hull


def _urdf_links(urdf: Path, root: Path | None = None,
                max_bytes: int | None = None) -> list[tuple[str, list, list, dict]]:
    """(link name, visual pieces, collision pieces, record) of every link that has geometry."""
    import xml.etree.ElementTree as ET

    out, cache = [], {}
    for link in ET.parse(urdf).getroot().iter("link"):
        visual, collision, record = [], [], {"visual": [], "collision": []}
        for tag, pieces, split in (("visual", visual, False), ("collision", collision, True)):
            for el in link.findall(tag):
                got, rec = _geometry(el, urdf, split, cache, root, max_bytes)
                pieces.extend(got)
                record[tag].append(rec)
        if visual or collision:
            out.append((link.get("name", "link"), visual, collision, record))
    return out


def _links_key(urdf: Path, root: Path | None, max_bytes: int | None) -> str:
    """Cache key of a URDF's parsed links.

    Its path and bytes, the confinement folder and size limit, and the size/mtime of every file
    beside it and of every mesh it references.
    """
    import hashlib

    h = hashlib.sha256(f"{_LINKS_CACHE_FORMAT}:{urdf.resolve()}:{root}:{max_bytes}".encode())
    h.update(urdf.read_bytes())
    files = [f for f in sorted(urdf.parent.iterdir()) if f.is_file()]
    try:
        files += sorted(referenced_meshes(urdf, root))
    except OSError:
        pass
    for f in files:
        st = f.stat()
        h.update(f"{os.fsencode(f).hex()}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:32]


def _cached_links(urdf: Path, root: Path | None = None,
                  max_bytes: int | None = None) -> list[tuple[str, list, list, dict, bool]]:
    """:func:`_urdf_links` plus each link's "collision pieces are all convex" flag, cached.

    The cache is NPZ files under ``<data root>/cache/urdf``.

    Parsing and splitting the meshes of pybullet's 1000 random_urdfs with trimesh costs ~13 s;
    reading them back from the cache ~1 s, which is what keeps a cached ``prepare`` re-run fast.
    """
    import json

    from packbench._io import atomic_save_npz
    from packbench.build.inputs import check_file_size
    from packbench.paths import cache_root

    check_file_size(urdf, max_bytes)
    path = cache_root() / "urdf" / f"{_links_key(urdf, root, max_bytes)}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                return [(m["link"], [(z[f"v{k}_{i}"], z[f"f{k}_{i}"]) for i in range(m["n_visual"])],
                         [(z[f"cv{k}_{i}"], z[f"cf{k}_{i}"]) for i in range(m["n_collision"])], m["record"],
                         bool(m["convex"])) for k, m in enumerate(meta)]
        except (OSError, KeyError, ValueError):
            pass  # unreadable cache entry: parse again and overwrite it
    links = [(*lk, bool(lk[2]) and all(_is_convex(pv, pf) for pv, pf in lk[2]))
             for lk in _urdf_links(urdf, root, max_bytes)]
    arrays, meta = {}, []
    for k, (link, visual, collision, record, convex) in enumerate(links):
        meta.append({"link": link, "n_visual": len(visual), "n_collision": len(collision), "record": record,
                     "convex": convex})
        for i, (v, f) in enumerate(visual):
            arrays[f"v{k}_{i}"], arrays[f"f{k}_{i}"] = np.asarray(v, np.float64), np.asarray(f, np.int64)
        for i, (v, f) in enumerate(collision):
            arrays[f"cv{k}_{i}"], arrays[f"cf{k}_{i}"] = np.asarray(v, np.float64), np.asarray(f, np.int64)
    atomic_save_npz(path, meta=np.array(json.dumps(meta)), **arrays)
    return links


#: bump when _urdf_links changes what it returns
_LINKS_CACHE_FORMAT = 3


def urdf_items(urdf: Path, stem: str, names: Names, licence: str, root: Path | None,
               extra: dict | None = None, max_bytes: int | None = None) -> Iterator[Shape | Rejected]:
    """The shapes (one per link with geometry) of one URDF, or a :class:`Rejected` for it.

    Args:
        urdf: the file.
        stem: its object name (links append ``__<link>``).
        names: the source's name allocator.
        licence: recorded on every shape.
        root: every referenced mesh must lie inside this folder (None: anywhere).
        extra: further provenance keys.
        max_bytes: size limit of each referenced mesh file (None: no limit).
    """
    prov = {**file_provenance(urdf, "urdf"), **(extra or {})}
    try:
        links = _cached_links(urdf, root, max_bytes)
    except SourceFileError as exc:  # an escaping path or an oversized mesh: the message says it all
        yield Rejected(names(stem, "urdf"), prov, str(exc))
        return
    except Exception as exc:  # noqa: BLE001 - a broken URDF is a reason, not a crash
        yield Rejected(names(stem, "urdf"), prov,
                       f"unreadable URDF {readable(urdf)}: {type(exc).__name__}: {readable(str(exc))}")
        return
    if not links:
        yield Rejected(names(stem, "urdf"), prov, f"{REASON_EMPTY}: {readable(urdf)} has no link with geometry")
    for link, visual, collision, record, convex in links:
        v, f = concat_parts(visual or collision)
        p = {**prov, "link": link, **record, "parts": "collision" if convex else None}
        name = names(stem if len(links) == 1 else f"{stem}__{link}", "urdf")
        yield make_shape(name, v, f, p, licence, parts=tuple(collision) if convex else None)


class UrdfSource:
    """Rigid objects from URDF files: one :class:`Shape` per link that has geometry.

    The shape's mesh is the link's visual geometry (all ``<visual>`` elements, each with its
    ``<origin>`` and mesh ``scale``), or its collision geometry when it has no visual. The
    collision geometry (every ``<collision>``, each mesh split into connected components)
    becomes ``Shape.parts`` when every piece is convex (closed, within 1% of its hull). Joints
    are ignored: a multi-link URDF gives one shape per link, in the link's own frame.

    Args:
        paths_or_root: a ``.urdf`` file, a folder (searched recursively, sorted) or a list.
        licence: licence string recorded on every shape.
        name_prefix: prepended to the URDF's file stem to form names.
        provenance: extra keys recorded in every shape's provenance.
        root: the folder every referenced mesh must lie in (a URDF referencing a path outside
            it is rejected, naming the path). Default: the folder given as ``paths_or_root``,
            else each URDF's own folder (pass the package root for the ROS layout
            ``urdf/x.urdf`` + ``meshes/``).
    """

    def __init__(self, paths_or_root: str | Path | Iterable[str | Path], licence: str = "unknown",
                 name_prefix: str = "", provenance: dict | None = None, root: str | Path | None = None):
        folder = None
        if isinstance(paths_or_root, (str, Path)):
            given = Path(paths_or_root).expanduser()
            folder = given if given.is_dir() else None
            self.paths = sorted(given.rglob("*.urdf")) if folder else [given]
        else:
            self.paths = [Path(p).expanduser() for p in paths_or_root]
        self.root = Path(root).expanduser().resolve() if root is not None else folder.resolve() if folder else None
        self.licence, self.prefix, self.extra = licence, name_prefix, dict(provenance or {})

    def describe(self) -> dict:
        """The source's record for the manifest: the URDF paths (readable), licence and extra provenance."""
        return {"kind": "urdf", "paths": [readable(p) for p in self.paths], "licence": self.licence, **self.extra}

    def __iter__(self) -> Iterator[Shape | Rejected]:
        names = Names()
        for urdf in self.paths:
            root = self.root or urdf.parent.resolve()
            yield from urdf_items(urdf, self.prefix + urdf.stem, names, self.licence, root, self.extra)


class RandomUrdfsSource(UrdfSource):
    """The ~1000 ``random_urdfs`` objects shipped in ``pybullet_data`` (offline, zlib licence).

    Each ``random_urdfs/NNN/NNN.urdf`` references one OBJ (scaled by the URDF, about 0.1 m
    across) holding the object as a few VHACD convex hulls: it is the visual mesh, and its
    components are the collision parts. Names: ``random_urdfs_NNN``.

    Args:
        limit: only the first ``limit`` objects (sorted by number).
    """

    def __init__(self, limit: int | None = None):
        import pybullet_data

        root = Path(pybullet_data.getDataPath()) / "random_urdfs"
        if not root.is_dir():
            raise FileNotFoundError(f"{root} not found: this pybullet wheel ships no random_urdfs")
        paths = sorted(root.glob("[0-9][0-9][0-9]/[0-9][0-9][0-9].urdf"))[:limit]
        super().__init__(paths, licence=PYBULLET_DATA_LICENCE, name_prefix="random_urdfs_", provenance={
            "dataset": "pybullet_data/random_urdfs",
            "licence_note": "pybullet_data ships with Bullet Physics under the zlib licence"})
