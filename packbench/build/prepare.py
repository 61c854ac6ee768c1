"""The per-mesh preparation pipeline (docs/method/data-preparation.md) and the dataset build around it.

Per object::

    check -> watertight -> rescale -> centre of mass to origin -> stable poses
          -> convex parts -> simulator check of each pose -> dedup (Alg. 2) -> surface points

Each stage's result is cached under ``<data root>/cache/stages/<stage>/`` keyed by a hash of
its inputs and of only the config fields it reads, so changing one tolerance recomputes only
the stages it affects. A finished object leaves a record in ``<out>/.work/objects/``, and so
does a rejected one (``<name>.rejected.json``, same key); a re-run with unchanged inputs and
config reuses both and does no work, and a run killed mid-way resumes from the records (files
are written atomically, the manifest last). A lock (``<out>/.work/prepare.lock``) refuses a
second ``prepare`` into the same folder while one runs.

Objects run in supervised ``spawn`` worker processes (:mod:`packbench._workers`): a crash in a
native library or a time-out rejects that object with the reason and the batch continues.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

import packbench
from packbench._io import atomic_save_npz, atomic_write_json, canonical_json
from packbench._progress import progress_bar
from packbench.build.inputs import safe_name
from packbench.config import PrepareConfig, config_hash, from_dict, to_dict
from packbench.types import PoseEvidence, PreparedObject, Shape, StablePose

__all__ = ["PrepareReport", "prepare_dataset", "prepare_object", "shape_hash", "PrepareError"]


class PrepareError(RuntimeError):
    """Nothing could be prepared (or ``strict`` and something was rejected)."""


@dataclass
class PrepareReport:
    """What a :func:`prepare_dataset` run did."""

    path: Path
    n_shapes: int = 0
    n_raw_poses: int = 0
    n_verified_poses: int = 0
    n_poses: int = 0
    rejected: list[dict] = field(default_factory=list)
    n_reused: int = 0
    n_reused_rejected: int = 0  # rejections read back from a previous run's records
    seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)  # objects built in this run only


def shape_hash(shape: Shape) -> str:
    """Content hash of a shape's geometry (vertices rounded to 1e-9 m, faces, parts, scale, source orientation)."""
    h = hashlib.sha256()
    h.update(np.round(np.asarray(shape.vertices, np.float64), 9).tobytes())
    h.update(np.asarray(shape.faces, np.int64).tobytes())
    for v, f in shape.parts or ():
        h.update(np.round(np.asarray(v, np.float64), 9).tobytes())
        h.update(np.asarray(f, np.int64).tobytes())
    h.update(repr(float(shape.scale)).encode())
    if shape.source_orientation:  # one more pose (absent otherwise, so other hashes keep their values)
        h.update(b"source_orientation")
    return h.hexdigest()


def _key(*parts: Any) -> str:
    return hashlib.sha256(canonical_json(list(parts)).encode()).hexdigest()[:32]


class _StageCache:
    """JSON cache of one stage's results (atomic writes, tolerant of corrupt entries)."""

    def __init__(self, root: Path | None):
        self.root = root

    def get_or_compute(self, stage: str, key: str, compute: Callable[[], Any]) -> tuple[Any, bool]:
        if self.root is None:
            return compute(), False
        path = self.root / stage / f"{key}.json"
        if path.exists():
            try:
                return json.loads(path.read_text()), True
            except json.JSONDecodeError:
                pass  # a torn write from an old version; recompute
        value = compute()
        atomic_write_json(path, value, indent=None)
        return value, False


def _check_shape(shape: Shape) -> None:
    v, f = np.asarray(shape.vertices), np.asarray(shape.faces)
    if v.ndim != 2 or v.shape[1:] != (3,) or len(v) == 0 or f.ndim != 2 or len(f) == 0:
        raise ValueError("empty mesh (no vertices or no faces)")
    if not np.isfinite(v).all():
        raise ValueError("non-finite (NaN or inf) vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("faces index missing vertices")


def _check_size(shape: Shape, cfg: PrepareConfig) -> None:
    """Refuse an object whose largest extent will end below ``cfg.scale.min_extent_m``.

    Checked before any stage runs: a speck of a millimetre cannot settle in the simulator or
    fill a 4 mm voxel, and would otherwise be rejected later with a misleading reason.
    """
    if cfg.target_extent_m > 0:
        extent = cfg.target_extent_m
    else:
        v, f = np.asarray(shape.vertices, np.float64), np.asarray(shape.faces)
        extent = float(np.ptp(v[np.unique(f)], axis=0).max())
    if extent < cfg.scale.min_extent_m:
        scaled = f" after the source scale x{shape.scale:.4g}" if abs(shape.scale - 1.0) > 1e-12 else ""
        raise ValueError(f"below the minimum size: largest extent {extent * 1e3:.3g} mm{scaled} < "
                         f"scale.min_extent_m = {cfg.scale.min_extent_m * 1e3:g} mm")


def _sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator):
    """Area-weighted uniform surface samples: points and face normals, (n, 3) float32 each."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    idx = rng.choice(len(faces), size=n, p=area / area.sum())
    u, w = rng.random((2, n))
    flip = u + w > 1.0
    u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
    t = tri[idx]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + w[:, None] * (t[:, 2] - t[:, 0])
    normals = cross[idx] / np.maximum(area[idx], 1e-300)[:, None]
    return pts.astype(np.float32), normals.astype(np.float32)


def _poses_to_json(poses: list[StablePose]) -> list[dict]:
    from packbench.datasets.store import pose_to_entry

    return [pose_to_entry(p) for p in poses]


def _poses_from_json(data: list[dict]) -> list[StablePose]:
    from packbench.datasets.store import pose_from_entry

    return [pose_from_entry(d) for d in data]


def _source_orientation_pose(verts: np.ndarray) -> StablePose:
    """The object as its source oriented it (rotation identity, FLB corner at the origin).

    Not checked on a plane: it is where the ``cut`` recipes' piece was cut, resting on its
    neighbours in the certificate (:mod:`packbench.build.certificate` replays that).
    """
    T = np.eye(4)
    T[:3, 3] = -np.asarray(verts, np.float64).min(axis=0)
    note = "source orientation (the cut orientation): an arrival of the known-optimum instances, not checked on a plane"
    return StablePose(T, 0.0, PoseEvidence(0.0, 0.0, 0.0, False, note), source_orientation=True)


def prepare_object(shape: Shape, cfg_dict: dict, out_dir: str, cache_dir: str | None) -> dict:
    """Run the whole pipeline on one shape and write its files under ``out_dir``.

    Returns ``{"entry": manifest entry, "n_raw_poses", "n_verified_poses", "times": {stage: s}}``.
    Raises an exception whose message is the rejection reason (the caller records it).
    """
    import trimesh

    from packbench.build.decompose import decompose, decompose_with_timeout, use_source_parts
    from packbench.build.watertight import make_watertight
    from packbench.datasets.meshio import write_mesh_obj, write_parts_obj
    from packbench.poses.dedup import dedup_poses
    from packbench.poses.stable import compute_stable_poses
    from packbench.poses.verify import keep_verified, verify_poses

    cfg: PrepareConfig = from_dict(PrepareConfig, cfg_dict)
    cache = _StageCache(Path(cache_dir) / "stages" if cache_dir else None)
    times: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        times[stage] = times.get(stage, 0.0) + now - clock
        clock = now

    _check_shape(shape)
    _check_size(shape, cfg)
    wt = make_watertight(shape, cfg.watertight)
    lap("watertight")
    mesh = trimesh.Trimesh(wt.vertices, wt.faces, process=False)
    scale = 1.0
    if cfg.target_extent_m > 0:
        scale = cfg.target_extent_m / float(mesh.extents.max())
    com = np.asarray(mesh.center_mass) * scale
    verts = np.asarray(mesh.vertices) * scale - com  # object frame: centre of mass at the origin
    mesh = trimesh.Trimesh(verts, mesh.faces, process=False)
    geo = hashlib.sha256(np.round(verts, 9).tobytes() + np.asarray(mesh.faces, np.int64).tobytes()).hexdigest()

    raw_json, _ = cache.get_or_compute(
        "stable", _key(geo, to_dict(cfg.stable)), lambda: _poses_to_json(compute_stable_poses(mesh, cfg.stable))
    )
    raw = _poses_from_json(raw_json)
    if not raw:
        raise ValueError("no planar-stable pose found")
    lap("stable")

    decomp_notes: list[str] = []
    if shape.parts:
        src_parts = [(np.asarray(v) * scale - com, np.asarray(f)) for v, f in shape.parts]
        parts = use_source_parts(src_parts, cfg.decompose, shape.name, decomp_notes, body=(verts, mesh.faces))
        decomp_method = "source-parts"
    else:
        # Inside a supervised worker (daemonic) the whole object is already isolated and
        # time-limited; in-process runs isolate CoACD in a spawned child of its own.
        run = decompose if mp.current_process().daemon else decompose_with_timeout
        res = run(verts, mesh.faces, cfg.decompose, cache_dir=Path(cache_dir) / "coacd" if cache_dir else None,
                  name=shape.name)
        # A cache hit returns CoACD's own (bit-identical) parts: record how they were made, so
        # identical builds have identical manifests whatever the cache held.
        parts, decomp_method = list(res.parts), "coacd" if res.method == "cache" else res.method
    lap("decompose")

    parts_hash = hashlib.sha256(b"".join(np.round(v, 9).tobytes() + f.tobytes() for v, f in parts)).hexdigest()
    ver_json, _ = cache.get_or_compute(
        "verify",
        _key(parts_hash, raw_json, float(mesh.volume), to_dict(cfg.verify)),
        lambda: _poses_to_json(verify_poses(parts, float(mesh.volume), raw, cfg.verify)),
    )
    verified_all = _poses_from_json(ver_json)
    verified = keep_verified(verified_all) if cfg.verify.enabled else verified_all
    if not verified:
        raise ValueError(f"none of {len(raw)} stable pose(s) survived the simulator check")
    # A pose that topples in the simulator is not a resting state: its quasi-static mass goes to
    # the survivors in proportion (renormalised), so kept probabilities always sum to 1.
    total = sum(p.probability for p in verified)
    verified = [replace(p, probability=p.probability / total) for p in verified]
    lap("verify")

    kept_json, _ = cache.get_or_compute(
        "dedup", _key(geo, ver_json, to_dict(cfg.dedup)),
        lambda: _poses_to_json(dedup_poses(mesh, verified, cfg.dedup)),
    )
    kept = _poses_from_json(kept_json)
    if shape.source_orientation:
        kept.append(_source_orientation_pose(verts))
    lap("dedup")

    name = shape.name
    out = Path(out_dir)
    seed = int.from_bytes(hashlib.sha256(f"{cfg.seed}:{name}".encode()).digest()[:8], "little")
    pts, normals = _sample_surface(verts, np.asarray(mesh.faces), cfg.n_points, np.random.default_rng(seed))
    write_mesh_obj(out / "meshes" / f"{name}.obj", verts, mesh.faces)
    write_parts_obj(out / "parts" / f"{name}.obj", parts)
    atomic_save_npz(out / "points" / f"{name}.npz", points=pts, normals=normals)
    lap("write")

    qa = dict(wt.qa)
    qa.pop("seconds", None)  # timings live in timings.json: the manifest holds content only
    if shape.parts:  # what use_source_parts dropped or merged (e.g. parts outside the watertight body)
        qa["source_parts_notes"] = decomp_notes
    qa.update({"watertight_method": wt.method, "decomposition": decomp_method,
               "parts_volume_ratio": float(sum(trimesh.Trimesh(v, f).volume for v, f in parts) / mesh.volume)})
    obj = PreparedObject(
        name=name, volume=float(mesh.volume), extents=tuple(float(e) for e in mesh.extents), poses=tuple(kept),
        mesh_file=f"meshes/{name}.obj", parts_file=f"parts/{name}.obj", points_file=f"points/{name}.npz",
        n_hulls=len(parts), category=shape.category, source=dict(shape.provenance), licence=shape.licence, qa=qa,
    )
    from packbench.datasets.store import object_to_entry

    entry = object_to_entry(obj, {"scale": float(shape.scale * scale), "n_raw_poses": len(raw),
                                  "n_verified_poses": len(verified)})
    return {"entry": json.loads(canonical_json(entry)), "times": times}




def prepare_dataset(
    shapes: Iterable[Any],
    out_dir: str | Path,
    cfg: PrepareConfig = PrepareConfig(),
    *,
    name: str = "",
    sources: list[dict] | None = None,
    env_hints: dict | None = None,
    sequence_generator: str = "uniform",
    workers: int = 1,
    timeout_s: float = 600.0,
    strict: bool = False,
    progress: bool = True,
    use_cache: bool = True,
    log: Callable[[str], None] | None = None,
) -> PrepareReport:
    """Prepare every shape into a dataset folder and write its manifest (see :mod:`.store`).

    Args:
        shapes: :class:`Shape` objects, or records with ``name``, ``source`` and ``reason``
            attributes for inputs a source could not read (recorded as rejected).
        out_dir: the dataset folder (created).
        cfg: the resolved prepare config (its hash is recorded).
        name: dataset name recorded in the manifest.
        sources: descriptions of the sources the shapes came from.
        env_hints: recipe hints for the environment (e.g. ``{"dtheta": 1.5708}``).
        sequence_generator: the recipe's default sequence generator (``uniform`` or ``category``),
            recorded as ``manifest["sequences"]["generator"]``.
        workers: supervised worker processes (0 = in this process, no isolation).
        timeout_s: per-object time limit, seconds (needs ``workers >= 1``).
        strict: raise :class:`PrepareError` if any input was rejected.
        progress: show a progress bar with ETA on stderr.
        use_cache: reuse stage caches and finished-object records.
        log: called with one line per rejected input (default: print to stderr).

    Returns:
        a :class:`PrepareReport`.

    Raises:
        PrepareError: when nothing could be prepared, ``strict`` and something was rejected,
            the folder cannot be created, or another process is preparing into it.
    """
    out = Path(out_dir).expanduser().resolve()
    with _folder_lock(out):
        return _prepare_locked(shapes, out, cfg, name=name, sources=sources, env_hints=env_hints,
                               sequence_generator=sequence_generator, workers=workers, timeout_s=timeout_s,
                               strict=strict, progress=progress, use_cache=use_cache, log=log)


@contextmanager
def _folder_lock(out: Path) -> Iterator[None]:
    """Hold ``<out>/.work/prepare.lock`` (an OS file lock: a killed run releases it)."""
    from filelock import FileLock, Timeout

    lock_path = out / ".work" / "prepare.lock"
    try:
        lock_path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PrepareError(f"{out}: cannot create the dataset folder: {exc.strerror or exc}") from None
    lock = FileLock(lock_path)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise PrepareError(f"{out}: another prepare is writing this dataset folder (lock {lock_path} is held); "
                           "wait for it to finish or choose another --out") from None
    try:
        yield
    finally:
        lock.release()


def _reusable_rejection(rec: dict | None, okey: str, workers: int, timeout_s: float) -> bool:
    """Whether a cached rejection stands.

    It does unless its key changed or it was a time-out under a shorter limit than this run's (an
    in-process run, ``workers=0``, has no limit).
    """
    if not rec or rec.get("key") != okey or "record" not in rec:
        return False
    if rec.get("kind") != "timeout":
        return True
    return workers > 0 and rec.get("timeout_s") is not None and timeout_s <= float(rec["timeout_s"])


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text()) if path.exists() else None
    except (json.JSONDecodeError, OSError):
        return None  # a torn or unreadable record: recompute


def _prepare_locked(shapes: Iterable[Any], out: Path, cfg: PrepareConfig, *, name: str, sources: list[dict] | None,
                    env_hints: dict | None, sequence_generator: str, workers: int, timeout_s: float, strict: bool,
                    progress: bool, use_cache: bool, log: Callable[[str], None] | None) -> PrepareReport:
    from packbench._workers import TaskFailure, run_tasks
    from packbench.paths import cache_root

    t0 = time.perf_counter()
    log = log or (lambda msg: print(msg, file=sys.stderr))
    work = out / ".work" / "objects"
    cfg_d = to_dict(cfg)
    chash = config_hash(cfg)
    cache_dir = str(cache_root()) if use_cache else None

    order: list[str] = []
    rejected: dict[str, dict] = {}
    records: dict[str, dict] = {}
    todo: list[tuple[str, tuple]] = []
    keys: dict[str, str] = {}
    n_reused_rejected = 0
    seen: set[str] = set()
    for item in shapes:
        if not isinstance(item, Shape):
            nm = safe_name(str(getattr(item, "name", "input")))
            rejected[nm] = {"name": nm, "source": getattr(item, "source", {}), "stage": "read",
                            "reason": str(getattr(item, "reason", "unreadable input"))}
            order.append(nm)
            continue
        nm = safe_name(item.name)
        base, k = nm, 1
        while nm in seen:
            k += 1
            nm = f"{base}_{k}"
        seen.add(nm)
        if nm != item.name:
            item = Shape(nm, item.vertices, item.faces, item.provenance, item.licence, item.parts, item.category,
                         item.scale)
        order.append(nm)
        okey = keys[nm] = _key(shape_hash(item), chash, item.category, item.provenance, item.licence,
                               packbench.__version__)
        if use_cache:
            rec = _read_json(work / f"{nm}.json")
            if rec and rec.get("key") == okey and _files_intact(out, rec, work / f"{nm}.json"):
                records[nm] = rec
                continue
            rej = _read_json(work / f"{nm}.rejected.json")
            if _reusable_rejection(rej, okey, workers, timeout_s):
                rejected[nm] = rej["record"]
                n_reused_rejected += 1
                continue
        todo.append((nm, (item, cfg_d, str(out), cache_dir, okey)))

    report = PrepareReport(path=out, n_reused=len(records), n_reused_rejected=n_reused_rejected)
    bar = progress_bar(len(todo), progress, f"prepare {name}".strip(), "obj")

    def on_result(nm: str, result: Any) -> None:
        if isinstance(result, TaskFailure):
            src = next((a[0].provenance for k, a in todo if k == nm), {})
            rejected[nm] = {"name": nm, "source": src, "stage": "prepare", "reason": result.reason}
            atomic_write_json(work / f"{nm}.rejected.json", {
                "key": keys[nm], "kind": result.kind, "timeout_s": timeout_s if workers > 0 else None,
                "record": rejected[nm]})
            log(f"rejected {nm}: {result.reason}")
        else:
            records[nm] = _with_digests(out, result)
            atomic_write_json(work / f"{nm}.json", result)
        bar.update(1)

    run_tasks("packbench.build.prepare:_prepare_task", todo, on_result, workers=workers,
              timeout_s=timeout_s if workers > 0 else None)
    bar.close()

    entries = [records[n]["entry"] for n in order if n in records]
    rej = [rejected[n] for n in order if n in rejected]
    fresh = {k for k, _ in todo}
    for nm, rec in records.items():
        if nm not in fresh:  # reused: its stage times belong to the run that built it
            continue
        for stage, s in rec.get("times", {}).items():
            report.stage_seconds[stage] = report.stage_seconds.get(stage, 0.0) + s
    report.n_shapes = len(entries)
    report.n_raw_poses = sum(e["n_raw_poses"] for e in entries)
    report.n_verified_poses = sum(e["n_verified_poses"] for e in entries)
    report.n_poses = sum(len(e["poses"]) for e in entries)
    report.rejected = rej
    _write_manifest(out, name, cfg_d, chash, sources or [], env_hints or {}, sequence_generator, entries, rej,
                    report)
    atomic_write_json(out / "timings.json", {n: records[n].get("times", {}) for n in order if n in records})
    report.seconds = time.perf_counter() - t0
    if not entries:
        raise PrepareError(f"{out}: nothing could be prepared ({len(rej)} input(s) rejected)")
    if strict and rej:
        raise PrepareError(f"{out}: {len(rej)} input(s) rejected (--strict): " + "; ".join(
            f"{r['name']}: {r['reason']}" for r in rej[:5]))
    return report


def _prepare_task(shape: Shape, cfg_d: dict, out: str, cache_dir: str | None, okey: str) -> dict:
    result = prepare_object(shape, cfg_d, out, cache_dir)
    result["key"] = okey
    return result


def _with_digests(out: Path, rec: dict) -> dict:
    """``rec`` with its entry's ``files_sha256``: the digests of the files its object just wrote."""
    from packbench.datasets.store import file_digests

    rec["entry"]["files_sha256"] = file_digests(out, rec["entry"])
    return rec


def _files_intact(out: Path, rec: dict, rec_path: Path) -> bool:
    """Whether a finished-object record can be reused: its files exist with the recorded digests.

    A re-run therefore rebuilds an object whose file was truncated or edited.

    A record from before digests were recorded adopts those of the files as they are now and is
    rewritten with them, so upgrading an unchanged build recomputes nothing and a later change to
    its files is caught like any other.
    """
    from packbench.datasets.store import FILE_ROLES, file_digests

    e = rec.get("entry", {})
    if not all(isinstance(e.get(k), str) and (out / e[k]).is_file() for k in FILE_ROLES):
        return False
    recorded = e.get("files_sha256")
    try:
        now = file_digests(out, e)
    except OSError:
        return False
    if recorded is None:
        e["files_sha256"] = now
        atomic_write_json(rec_path, rec)
        return True
    return recorded == now


#: libraries whose version can change a prepared dataset's geometry, poses or physics checks
_GEOMETRY_PACKAGES = ("numpy", "scipy", "trimesh", "manifold3d", "coacd", "pybullet", "scikit-image",
                      "opencv-python-headless")


def _software_versions() -> dict:
    """``{package: version}`` of :data:`_GEOMETRY_PACKAGES` (None when not installed) and Python."""
    import platform
    from importlib import metadata

    def version(name: str):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return {"python": platform.python_version(), **{n: version(n) for n in _GEOMETRY_PACKAGES}}


def _write_manifest(out: Path, name: str, cfg_d: dict, chash: str, sources: list, env_hints: dict,
                    sequence_generator: str, entries: list, rejected: list, report: PrepareReport) -> None:
    """Write ``manifest.json`` with its ``content_hash`` (entries must carry ``files_sha256``)."""
    from packbench.datasets.store import SCHEMA_VERSION, manifest_content_hash

    manifest = {
        "schema_version": SCHEMA_VERSION,
        "packbench_version": packbench.__version__,
        "name": name,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "units": "metres",
        "container_m": cfg_d["container"] if isinstance(cfg_d["container"], list) else
        [cfg_d["container"][k] for k in ("sx", "sy", "sz")],
        "config": cfg_d,
        "config_hash": chash,
        "content_hash": "",  # set below, from the rest
        "sources": sources,
        "env_hints": env_hints,
        "sequences": {"generator": sequence_generator},
        "software": _software_versions(),
        "stats": {"n_shapes": report.n_shapes, "n_raw_poses": report.n_raw_poses,
                  "n_verified_poses": report.n_verified_poses, "n_poses": report.n_poses,
                  "n_rejected": len(rejected)},
        "objects": entries,
        "rejected": rejected,
    }
    # Hashed as the JSON will hold it (a JSON round trip), so load_dataset recomputes the same value.
    manifest["content_hash"] = manifest_content_hash(json.loads(json.dumps(manifest)))
    atomic_write_json(out / "manifest.json", manifest)
