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
    source {...}, licence, scale, qa {...}, n_raw_poses, n_verified_poses,
    poses: [{transform: 4x4 (mesh frame -> canonical resting frame, FLB at origin),
             probability, merged: [raw pose indices], evidence: {drift_m, rotation_rad,
             settle_time_s, stable}}]

No pickles anywhere: JSON, NPZ (loaded with ``allow_pickle=False``) and OBJ only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from packbench.types import Container, PoseEvidence, PreparedObject, StablePose

__all__ = [
    "SCHEMA_VERSION",
    "DatasetError",
    "PreparedDataset",
    "load_dataset",
    "resolve_dataset_path",
    "object_to_entry",
    "object_from_entry",
]

#: Bump when the manifest layout changes incompatibly.
SCHEMA_VERSION = 1

_REQUIRED = ("schema_version", "packbench_version", "units", "container_m", "config_hash", "objects")


class DatasetError(ValueError):
    """A dataset folder or manifest is missing, malformed or of another schema version."""


def pose_to_entry(p: StablePose) -> dict:
    e = p.evidence
    extra = {"knife_edge": True} if p.knife_edge else {}  # absent (False) for every other pose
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
    ev = d.get("evidence")
    evidence = None if ev is None else PoseEvidence(**ev)
    return StablePose(
        transform=np.asarray(d["transform"], dtype=np.float64).reshape(4, 4),
        probability=float(d["probability"]),
        evidence=evidence,
        merged=tuple(int(i) for i in d.get("merged", ())),
        knife_edge=bool(d.get("knife_edge", False)),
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
        return str(self.manifest.get("name", self.root.name))

    @property
    def container(self) -> Container:
        return Container.from_list(self.manifest["container_m"])

    @property
    def config_hash(self) -> str:
        return str(self.manifest["config_hash"])

    @cached_property
    def content_hash(self) -> str:
        """SHA-256 (16 hex) of what sequences and episodes depend on: every object's name,
        volume, and its kept poses (transform to 1e-6, probability to 1e-9).

        ``config_hash`` only says which settings built the dataset; the same settings under
        other geometry-library versions can keep slightly different poses (seen between two
        General builds here: 4274 vs 4269 kept poses), which would silently re-map a stored
        test set's (object, pose) references. Sequences and run folders record this hash.
        """
        import hashlib

        def pose(p) -> list:  # + 0.0 turns -0.0 into 0.0, so the sign of a zero cannot change the hash
            return [(np.round(np.asarray(p.transform, float), 6) + 0.0).tolist(), round(float(p.probability), 9)]

        rows = [[o.name, round(float(o.volume), 12), [pose(p) for p in o.poses]] for o in self.objects]
        return hashlib.sha256(json.dumps(rows, separators=(",", ":")).encode()).hexdigest()[:16]

    @property
    def software(self) -> dict:
        """Versions of the libraries that built the dataset (absent in manifests before 2026-12-16)."""
        return dict(self.manifest.get("software") or {})

    @property
    def env_hints(self) -> dict:
        """Recipe hints for the environment (e.g. ``{"dtheta": pi/2}`` for BlockOut)."""
        return dict(self.manifest.get("env_hints") or {})

    @cached_property
    def _index(self) -> dict[str, int]:
        return {o.name: i for i, o in enumerate(self.objects)}

    def object(self, name: str) -> PreparedObject:
        try:
            return self.objects[self._index[name]]
        except KeyError:
            raise DatasetError(f"{self.root}: no object named {name!r}") from None

    def index_of(self, name: str) -> int:
        return self._index[name]

    def path(self, relative: str) -> Path:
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
    """A path to a dataset folder, or a dataset name under the data root (highest version)."""
    from packbench.paths import dataset_dir

    p = Path(name_or_path).expanduser()
    if (p / "manifest.json").exists() or p.is_absolute() or str(name_or_path).startswith("."):
        return p
    return dataset_dir(str(name_or_path))


def load_dataset(name_or_path: str | Path) -> PreparedDataset:
    """Load and check a prepared dataset by folder or by name.

    Raises:
        DatasetError: naming the folder and what is wrong (missing manifest, bad JSON, missing
            keys, another schema version, missing object files).
    """
    root = resolve_dataset_path(name_or_path)
    mpath = root / "manifest.json"
    if not mpath.exists():
        hint = ""
        if not Path(name_or_path).exists():
            hint = f"; prepare it first: packbench prepare {name_or_path}"
        raise DatasetError(f"{mpath}: no dataset manifest{hint}")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{mpath}: not valid JSON ({exc})") from exc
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
        for rel in (o.mesh_file, o.parts_file, o.points_file):
            if not (root / rel).exists():
                raise DatasetError(f"{root}: object {o.name!r} lacks its file {rel}")
        if not o.poses:
            raise DatasetError(f"{mpath}: object {o.name!r} has no pose")
    return PreparedDataset(root=root, manifest=manifest, objects=objects)
