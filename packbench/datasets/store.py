"""The on-disk format of a prepared dataset, and loading it back with checks.

A prepared dataset is a folder::

    manifest.json        schema + packbench version, creation time, units, container, the
                         resolved prepare config and its hash, sources, per-object entries,
                         rejected inputs with reasons, summary counts
    meshes/<name>.obj    visual, watertight mesh (metres, object frame: centre of mass at 0)
    parts/<name>.obj     convex collision parts, one ``o`` group per hull (PyBullet compound)
    points/<name>.npz    ``points`` (n, 3) float32 and ``normals`` (n, 3) float32 surface samples
    timings.json         per-object, per-stage seconds of the last run (not part of the content)

Per-object entry (``manifest["objects"][k]``)::

    name, category, volume_m3, extents_m [3], n_hulls, mesh, parts, points (relative paths),
    files_sha256 {mesh, parts, points: SHA-256 hex of the file's bytes},
    source {...}, licence, scale, qa {...}, n_raw_poses, n_verified_poses,
    poses: [{transform: 4x4 (mesh frame -> canonical resting frame, FLB at origin),
             probability, merged: [raw pose indices], evidence: {drift_m, rotation_rad,
             settle_time_s, stable}}]

Integrity: ``manifest["content_hash"]`` (see :func:`manifest_content_hash`) covers everything
episodes depend on: the container, the environment hints, a non-uniform default sequence
generator and every object's name, category,
volume, kept poses and file paths with their digests. :func:`load_dataset` recomputes it and
every file digest, and refuses a dataset whose manifest entries or files changed after
``packbench prepare`` (an accidental edit, a truncated copy), naming the file. This guards
against accidents, not against someone who rewrites the recorded hashes too.
``packbench datasets verify`` (:mod:`packbench.datasets.verify`) checks a build in depth.

No pickles anywhere: JSON, NPZ (loaded with ``allow_pickle=False``) and OBJ only.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from packbench._io import canonical_json
from packbench.types import Container, PoseEvidence, PreparedObject, StablePose

__all__ = [
    "SCHEMA_VERSION",
    "DatasetError",
    "PreparedDataset",
    "load_dataset",
    "resolve_dataset_path",
    "object_to_entry",
    "object_from_entry",
    "check_integrity",
    "FILE_ROLES",
    "file_digests",
    "manifest_content_hash",
    "read_manifest",
    "rebuild_hint",
]

#: Bump when the manifest layout changes incompatibly.
SCHEMA_VERSION = 1

_REQUIRED = ("schema_version", "packbench_version", "units", "container_m", "config_hash", "objects")


#: The per-object files whose digests the manifest records (entry keys, relative paths).
FILE_ROLES = ("mesh", "parts", "points")


class DatasetError(ValueError):
    """A dataset folder or manifest is missing, malformed, or differs from what was prepared.

    Raised for another schema version too, and when manifest entries or files differ from what
    ``packbench prepare`` recorded.
    """


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_digests(root: Path, entry: dict) -> dict[str, str]:
    """``{role: SHA-256 hex}`` of an object's mesh, parts and points files (raw bytes).

    Args:
        root: the dataset folder.
        entry: the object's manifest entry (its ``mesh``/``parts``/``points`` relative paths).

    Raises:
        OSError: when a file cannot be read.
    """
    return {role: _sha256_file(Path(root) / entry[role]) for role in FILE_ROLES}


def manifest_content_hash(manifest: dict) -> str:
    """SHA-256 (16 hex) of what sequences and episodes depend on.

    Covers the container, the environment hints, the ``sequences`` section when its generator is
    not ``uniform`` (Kitchen's ``category``), and per object (in manifest order) its name,
    category, ``volume_m3``, kept poses (transform, probability, and the ``source_orientation``
    flag where it is set) and its files' relative paths
    with their digests (``files_sha256``). Values are hashed exactly as stored in the JSON
    manifest, so the hash recomputed at load equals the one written at prepare time unless an
    entry changed. ``config_hash`` only says which settings built a dataset: the same settings
    under other geometry-library versions can keep slightly different poses or hulls, which would
    silently re-map a stored test set's (object, pose) references; sequence files and run folders
    record this hash instead.

    Raises:
        KeyError, TypeError, ValueError: a malformed manifest (missing keys, NaN values).
    """
    rows = [[o["name"], o.get("category"), o["volume_m3"],
             [[p["transform"], p["probability"], *([True] if p.get("source_orientation") else [])]
              for p in o["poses"]],
             [[o[r], o["files_sha256"][r]] for r in FILE_ROLES]] for o in manifest["objects"]]
    body = {"container_m": manifest["container_m"], "env_hints": manifest.get("env_hints") or {}, "objects": rows}
    # The default sequence generator decides which sequences a build yields, so it is hashed, but
    # only when it is not the uniform default: builds whose recipe keeps uniform hash as they did
    # before manifests recorded a generator.
    seq = manifest.get("sequences") or {}
    if seq.get("generator", "uniform") != "uniform":
        body["sequences"] = seq
    return hashlib.sha256(canonical_json(body).encode()).hexdigest()[:16]


def rebuild_hint(root: Path, manifest: dict) -> str:
    """The ``packbench prepare`` command that rebuilds the dataset in ``root``.

    Unchanged objects are reused from its work folder, so an intact build only gets a new manifest.
    """
    name = manifest.get("name") or Path(root).name.rsplit("-v", 1)[0]
    src = "".join(f" --source {s['path']}" for s in manifest.get("sources") or []
                  if isinstance(s, dict) and s.get("kind") == "folder" and s.get("path"))
    return f"`packbench prepare {name}{src} --out {root}` (with any --limit/--set options it was built with)"


def pose_to_entry(p: StablePose) -> dict:
    """Serialise a :class:`StablePose` to its manifest entry (plain JSON data).

    The transform and probability are rounded to 12 decimals, the evidence's distances and
    angles to 9 and its settle time to 6; ``knife_edge`` and ``source_orientation`` are written
    only when true (so manifests without such poses keep their bytes and hashes).
    """
    e = p.evidence
    extra = {"knife_edge": True} if p.knife_edge else {}  # absent (False) for every other pose
    if p.source_orientation:
        extra["source_orientation"] = True
    return extra | {
        "transform": np.round(np.asarray(p.transform, dtype=np.float64), 12).tolist(),
        "probability": round(float(p.probability), 12),
        "merged": [int(i) for i in p.merged],
        "evidence": None
        if e is None
        else {
            "drift_m": round(float(e.drift_m), 9),
            "rotation_rad": round(float(e.rotation_rad), 9),
            "settle_time_s": round(float(e.settle_time_s), 6),
            "stable": bool(e.stable),
            **({"note": e.note} if e.note else {}),
        },
    }


def pose_from_entry(d: dict) -> StablePose:
    """Parse a manifest pose entry (see :func:`pose_to_entry`); ``transform`` is (4, 4), metres."""
    ev = d.get("evidence")
    evidence = None if ev is None else PoseEvidence(**ev)
    return StablePose(
        transform=np.asarray(d["transform"], dtype=np.float64).reshape(4, 4),
        probability=float(d["probability"]),
        evidence=evidence,
        merged=tuple(int(i) for i in d.get("merged", ())),
        knife_edge=bool(d.get("knife_edge", False)),
        source_orientation=bool(d.get("source_orientation", False)),
    )


def object_to_entry(obj: PreparedObject, extra: dict | None = None) -> dict:
    """Serialise a :class:`PreparedObject` to its manifest entry (plain JSON data)."""
    entry = {
        "name": obj.name,
        "category": obj.category,
        "volume_m3": float(obj.volume),
        "extents_m": [float(v) for v in obj.extents],
        "n_hulls": int(obj.n_hulls),
        "mesh": obj.mesh_file,
        "parts": obj.parts_file,
        "points": obj.points_file,
        "source": obj.source,
        "licence": obj.licence,
        "qa": obj.qa,
        "poses": [pose_to_entry(p) for p in obj.poses],
    }
    entry.update(extra or {})
    return entry


def object_from_entry(d: dict) -> PreparedObject:
    """Inverse of :func:`object_to_entry`."""
    return PreparedObject(
        name=str(d["name"]),
        volume=float(d["volume_m3"]),
        extents=tuple(float(v) for v in d["extents_m"]),
        poses=tuple(pose_from_entry(p) for p in d["poses"]),
        mesh_file=str(d["mesh"]),
        parts_file=str(d["parts"]),
        points_file=str(d["points"]),
        n_hulls=int(d["n_hulls"]),
        category=d.get("category"),
        source=dict(d.get("source") or {}),
        licence=str(d.get("licence", "unknown")),
        qa=dict(d.get("qa") or {}),
    )


@dataclass(frozen=True, eq=False)
class PreparedDataset:
    """A loaded, checked prepared dataset.

    Attributes:
        root: the dataset folder.
        manifest: the parsed ``manifest.json``.
        objects: the prepared objects in manifest order.
    """

    root: Path
    manifest: dict
    objects: tuple[PreparedObject, ...]

    @property
    def name(self) -> str:
        """The dataset's name from the manifest (the folder name when the manifest has none)."""
        return str(self.manifest.get("name", self.root.name))

    @property
    def container(self) -> Container:
        """The bin the dataset was prepared for (inner size, metres)."""
        return Container.from_list(self.manifest["container_m"])

    @property
    def config_hash(self) -> str:
        """SHA-256 (16 hex) of the resolved prepare config the dataset was built with, as recorded."""
        return str(self.manifest["config_hash"])

    @property
    def content_hash(self) -> str:
        """The recorded SHA-256 (16 hex) of what sequences and episodes depend on.

        See :func:`manifest_content_hash`; :func:`load_dataset` checked it against the entries.
        """
        return str(self.manifest["content_hash"])

    @property
    def software(self) -> dict:
        """Versions of the libraries that built the dataset (absent in manifests before 2026-12-16)."""
        return dict(self.manifest.get("software") or {})

    @property
    def env_hints(self) -> dict:
        """Recipe hints for the environment (e.g. ``{"dtheta": pi/2}`` for BlockOut)."""
        return dict(self.manifest.get("env_hints") or {})

    @property
    def sequence_generator(self) -> str:
        """The default sequence generator, ``uniform`` or ``category`` (docs/method/protocol.md).

        Recorded by the recipe in ``manifest["sequences"]["generator"]``. Manifests written
        before that field existed keep the rule they were built under: ``category`` when every
        object has a category (their Kitchen builds), ``uniform`` otherwise.
        """
        seq = self.manifest.get("sequences")
        if seq is None:  # legacy manifest (no "sequences" section): the old rule
            return "category" if self.objects and all(o.category for o in self.objects) else "uniform"
        gen = seq.get("generator", "uniform")
        if gen not in ("uniform", "category"):
            raise DatasetError(f"{self.root / 'manifest.json'}: sequences.generator: {gen!r} is not uniform or "
                               f"category")
        return gen

    @cached_property
    def _index(self) -> dict[str, int]:
        return {o.name: i for i, o in enumerate(self.objects)}

    def object(self, name: str) -> PreparedObject:
        """The object called ``name``; an unknown name raises :class:`DatasetError`."""
        try:
            return self.objects[self._index[name]]
        except KeyError:
            raise DatasetError(f"{self.root}: no object named {name!r}") from None

    def index_of(self, name: str) -> int:
        """Position of the object ``name`` in :attr:`objects` (manifest order); ``KeyError`` if unknown."""
        return self._index[name]

    def path(self, relative: str) -> Path:
        """A file of the dataset: ``relative`` (as the manifest records it) under :attr:`root`."""
        return self.root / relative

    def load_points(self, name: str) -> np.ndarray:
        """Surface samples of an object: (n, 3) float32, metres, object frame."""
        with np.load(self.path(self.object(name).points_file), allow_pickle=False) as z:
            return z["points"]

    def load_mesh(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The visual mesh ``(vertices (n,3) float64, faces (m,3) int64)``."""
        from packbench.datasets.meshio import read_mesh_obj

        return read_mesh_obj(self.path(self.object(name).mesh_file))

    def load_parts(self, name: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """The convex collision parts ``[(vertices, faces), ...]``."""
        from packbench.datasets.meshio import read_parts_obj

        return read_parts_obj(self.path(self.object(name).parts_file))

    @property
    def n_poses(self) -> int:
        """Total number of stable poses over all objects."""
        return sum(len(o.poses) for o in self.objects)

    def summary(self) -> dict:
        """Machine-readable facts for ``packbench datasets info --json``."""
        stats = dict(self.manifest.get("stats") or {})
        return {
            "name": self.name,
            "path": str(self.root),
            "schema_version": self.manifest["schema_version"],
            "packbench_version": self.manifest["packbench_version"],
            "created": self.manifest.get("created"),
            "units": self.manifest["units"],
            "container_m": self.manifest["container_m"],
            "config_hash": self.config_hash,
            "content_hash": self.content_hash,
            "env_hints": self.env_hints,
            "sequence_generator": self.sequence_generator,
            "software": self.software,
            "sources": self.manifest.get("sources", []),
            "n_shapes": len(self.objects),
            "n_poses": self.n_poses,
            "n_raw_poses": stats.get("n_raw_poses"),
            "n_verified_poses": stats.get("n_verified_poses"),
            "n_rejected": len(self.manifest.get("rejected", [])),
            "total_volume_m3": float(sum(o.volume for o in self.objects)),
            "categories": sorted({o.category for o in self.objects if o.category}),
        }


def resolve_dataset_path(name_or_path: str | Path) -> Path:
    """A path to a dataset folder, or a dataset name under the data root.

    A built-in recipe's name (``blockout``) or id (``blockout-v2``) resolves to the folder of
    that recipe version (a bare name: the current one), never to a build of an earlier version
    left under the data root, whose data differ; any other name resolves to its highest
    version present (a user's ``--source`` dataset).
    """
    from packbench.paths import dataset_dir
    from packbench.registry import RegistryError, datasets, parse_id

    p = Path(name_or_path).expanduser()
    if (p / "manifest.json").exists() or p.is_absolute() or str(name_or_path).startswith("."):
        return p
    try:
        name, version = parse_id(str(name_or_path))
        if version is None and str(name_or_path) in datasets:
            version = datasets.spec(name).version
    except RegistryError:  # not a well-formed id: a folder name, reported by the loader
        return dataset_dir(str(name_or_path))
    return dataset_dir(name, version) if version is not None else dataset_dir(name)


def read_manifest(root: Path, name_or_path: str | Path | None = None) -> tuple[Path, dict, tuple[PreparedObject, ...]]:
    """Parse and structurally check ``root/manifest.json`` (no file digests are checked).

    Args:
        root: the dataset folder.
        name_or_path: what the user asked for, used only for the hint when there is no manifest.

    Returns:
        ``(manifest path, manifest, objects)``.

    Raises:
        DatasetError: naming the manifest and what is wrong (missing, bad JSON, missing keys,
            another schema version or units, a malformed object entry, an object without poses).
    """
    mpath = root / "manifest.json"
    if not mpath.exists():
        raise DatasetError(f"{mpath}: no dataset manifest{_missing_hint(name_or_path)}")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{mpath}: not valid JSON ({exc})") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{mpath}: cannot read ({exc})") from exc
    if not isinstance(manifest, dict):
        raise DatasetError(f"{mpath}: not a dataset manifest (a JSON object)")
    missing = [k for k in _REQUIRED if k not in manifest]
    if missing:
        raise DatasetError(f"{mpath}: manifest lacks {', '.join(missing)}")
    if manifest["schema_version"] != SCHEMA_VERSION:
        raise DatasetError(
            f"{mpath}: schema version {manifest['schema_version']} but this packbench reads "
            f"version {SCHEMA_VERSION}; re-run packbench prepare"
        )
    if manifest["units"] != "metres":
        raise DatasetError(f"{mpath}: units {manifest['units']!r}, expected 'metres'")
    try:
        objects = tuple(object_from_entry(d) for d in manifest["objects"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{mpath}: malformed object entry ({exc!r})") from exc
    for o in objects:
        if not o.poses:
            raise DatasetError(f"{mpath}: object {o.name!r} has no pose")
    return mpath, manifest, objects


def _missing_hint(name_or_path: str | Path | None) -> str:
    """What to do about a missing manifest: prepare a recipe, or look at what is known."""
    if name_or_path is None or Path(name_or_path).exists():
        return ""  # a folder without a manifest: the message says so
    from packbench.registry import datasets

    if str(name_or_path) in datasets:
        from packbench.paths import dataset_dir

        spec = datasets.spec(str(name_or_path))
        older = [f"{spec.name}-v{v}" for v in range(spec.version - 1, 0, -1) if dataset_dir(spec.name, v).is_dir()]
        note = (f" ({', '.join(older)} under the data root was built by an earlier version of this recipe and "
                f"is not used)") if older else ""
        return f"; prepare it first: packbench prepare {spec.name}{note}"
    return (f"; {str(name_or_path)!r} is neither a dataset folder nor a dataset recipe (recipes and prepared "
            f"datasets: packbench datasets list)")


def check_integrity(root: Path, mpath: Path, manifest: dict) -> None:
    """Refuse a build whose manifest entries or files differ from what prepare recorded.

    Raises:
        DatasetError: naming manifest.json (no recorded digests: a build from before they were
            recorded; or entries that no longer match the recorded content hash), or naming the
            object file that is missing or whose SHA-256 differs from its recorded digest.
    """
    objs = manifest["objects"]
    if "content_hash" not in manifest or any("files_sha256" not in o for o in objs):
        raise DatasetError(f"{mpath}: records no file digests (a build from an older packbench), so its files "
                           f"cannot be checked; re-run {rebuild_hint(root, manifest)} to record them")
    try:
        now = manifest_content_hash(manifest)
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{mpath}: malformed object entry ({exc!r})") from exc
    if now != manifest["content_hash"]:
        raise DatasetError(f"{mpath}: its entries no longer match the content hash recorded by prepare "
                           f"({manifest['content_hash']}, now {now}): volumes, poses or file digests were "
                           f"edited; re-run {rebuild_hint(root, manifest)}")
    for o in objs:
        for role in FILE_ROLES:
            path = root / o[role]
            try:
                digest = _sha256_file(path)
            except FileNotFoundError:
                raise DatasetError(f"{path}: missing (the {role} file of object {o['name']!r}); "
                                   f"re-run {rebuild_hint(root, manifest)}") from None
            except OSError as exc:
                raise DatasetError(f"{path}: cannot read ({exc})") from exc
            if digest != o["files_sha256"][role]:
                raise DatasetError(f"{path}: its SHA-256 differs from the one {mpath.name} recorded (the "
                                   f"{role} file of object {o['name']!r} changed after prepare); re-run "
                                   f"{rebuild_hint(root, manifest)} to rebuild it")


def load_dataset(name_or_path: str | Path) -> PreparedDataset:
    """Load and check a prepared dataset by folder or by name.

    Besides the manifest's structure it recomputes the content hash and every object file's
    SHA-256 (:func:`check_integrity`); that reads every file once (about as long as copying
    the folder from the page cache).

    Raises:
        DatasetError: naming the file and what is wrong (missing manifest, bad JSON, missing
            keys, another schema version, a manifest from before digests were recorded, edited
            entries, a missing or changed object file).
    """
    root = resolve_dataset_path(name_or_path)
    mpath, manifest, objects = read_manifest(root, name_or_path)
    check_integrity(root, mpath, manifest)
    return PreparedDataset(root=root, manifest=manifest, objects=objects)
