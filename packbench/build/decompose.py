"""Convex decomposition of watertight meshes into collision hulls.

The method is docs/method/data-preparation.md#convex-decomposition.

One entry point, :func:`decompose`, picks the cheapest route that is right for a mesh:

1. ``source-parts``: the source ships convex parts (pybullet ``random_urdfs``, BlockOut cubes);
   they are validated convex and used as they are (each replaced by its own hull), except the
   parts lying outside the watertight mesh (:func:`detached_parts`).
2. ``convex-skip``: the mesh is already convex (volume within ``convex_tol`` of its hull's);
   the single part is the hull.
3. ``cache``: a decomposition of the same geometry with the same settings is on disk.
4. ``coacd``: CoACD (Wei et al. 2022) with a preset, a fixed seed and ``max_convex_hull``.

Whatever the route, every part is a convex hull with at most ``max_hull_vertices`` vertices and
there are at most ``max_hulls`` parts. Part coordinates are rounded to the 9 significant digits of
the parts OBJ format, so a fresh result and a cache hit are bit-identical.

CoACD costs seconds per object and is native code that can crash or run away on odd input, so
:func:`decompose_with_timeout` runs it in a ``spawn``-started child process (a ``fork``-started
worker hangs forever once its parent has run CoACD, whose OpenMP pool does not survive a fork)
and kills the child at the time limit. The child cannot be started from a daemonic process
(``multiprocessing.Pool`` workers); use ``concurrent.futures.ProcessPoolExecutor``.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import multiprocessing
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from packbench._io import canonical_json
from packbench.config import DecomposeConfig
from packbench.datasets.hulls import cap_vertices, convex_hull_of, hull_mesh, merge_to_cap, signed_volume
from packbench.datasets.meshio import read_parts_obj, write_parts_obj

__all__ = ["PRESETS", "DecompositionError", "DecompositionResult", "decompose", "decompose_with_timeout",
           "validate_convex_parts", "use_source_parts", "detached_parts", "content_hash"]

Part = tuple[np.ndarray, np.ndarray]

# CoACD effort per preset. ``default`` is CoACD's own default; ``fast`` halves the search and
# accepts twice the concavity (about 3x faster on our fixtures), ``fine`` the opposite.
PRESETS: dict[str, dict] = {
    "fast": dict(threshold=0.10, resolution=1000, mcts_nodes=10, mcts_iterations=60, mcts_max_depth=2),
    "default": dict(threshold=0.05, resolution=2000, mcts_nodes=20, mcts_iterations=150, mcts_max_depth=3),
    "fine": dict(threshold=0.03, resolution=3000, mcts_nodes=25, mcts_iterations=250, mcts_max_depth=4),
}
# Bump when post-processing changes, so stale cache files are not reused.
_CACHE_FORMAT = 1
# Start-up (interpreter + numpy + coacd import) is not CoACD time; it gets its own, generous cap
# so a loaded machine does not turn a slow start into a spurious CoACD timeout.
_STARTUP_TIMEOUT_S = 120.0
# A part whose hull is smaller than this fraction of the largest part is a sliver: dropped.
_SLIVER_REL = 1e-6
# A source part with less than this fraction of its hull volume inside the watertight body lies
# outside it: it belongs to a disconnected body the watertight stage dropped.
_DETACHED_FRAC = 0.01


class DecompositionError(RuntimeError):
    """Decomposition of one object failed; the message names the object and the reason.

    Attributes:
        name: the object's name ("" when the caller gave none).
        reason: what went wrong.
        worker_pid: pid of the child process that ran CoACD, when there was one.
    """

    def __init__(self, name: str, reason: str, worker_pid: int | None = None):
        super().__init__(f"{name or '<unnamed mesh>'}: {reason}")
        self.name, self.reason, self.worker_pid = name, reason, worker_pid

    def __reduce__(self):  # picklable, so a process pool can hand it back to its parent
        return type(self), (self.name, self.reason, self.worker_pid)


@dataclass(frozen=True, eq=False)
class DecompositionResult:
    """Convex collision parts of one object.

    Attributes:
        parts: each ``(vertices (n, 3) float64 metres, faces (m, 3) int64)``, a closed convex
            hull with outward faces, in the mesh's frame.
        method: ``convex-skip``, ``coacd``, ``source-parts`` or ``cache``.
        seconds: wall-clock time of the call.
        hull_volume_ratio: sum of part volumes / mesh volume (>= ~1; overlaps count twice).
        n_hulls: ``len(parts)``.
        content_hash: cache key of the mesh and the decomposition settings (:func:`content_hash`).
        notes: what happened on the way (dropped slivers, merged hulls, rejected source parts).
    """

    parts: tuple[Part, ...]
    method: str
    seconds: float
    hull_volume_ratio: float
    n_hulls: int
    content_hash: str
    notes: tuple[str, ...] = ()


# --------------------------------------------------------------------------- geometry helpers
def _quantize(v: np.ndarray) -> np.ndarray:
    """Round to the parts OBJ format's 9 significant digits (so cache hits are bit-identical)."""
    return np.array([float(f"{x:.9g}") for x in np.asarray(v, np.float64).ravel()]).reshape(-1, 3)


def _finish_parts(raw: list[Part], cfg: DecomposeConfig, notes: list[str]) -> tuple[Part, ...]:
    """Hull every part, drop slivers, merge down to ``max_hulls``, cap vertices per hull."""
    clouds, vols = [], []
    for v, _ in raw:
        h = convex_hull_of(np.asarray(v, np.float64))
        if h is not None:
            clouds.append(np.asarray(v, np.float64)[h.vertices])
            vols.append(h.volume)
    if not clouds:
        raise ValueError(f"none of {len(raw)} part(s) spans a volume")
    big = max(vols)
    kept = [c for c, vol in zip(clouds, vols) if vol >= _SLIVER_REL * big]
    if len(kept) < len(raw):
        notes.append(f"dropped {len(raw) - len(kept)} flat or sliver part(s)")
    if len(kept) > cfg.max_hulls:
        notes.append(f"merged {len(kept)} hulls down to max_hulls={cfg.max_hulls}")
        kept = merge_to_cap(kept, cfg.max_hulls)
    capped = (cap_vertices(c, cfg.max_hull_vertices) if len(c) > cfg.max_hull_vertices else c for c in kept)
    return tuple(hull_mesh(_quantize(c)) for c in capped)


# --------------------------------------------------------------------------- validation
def _as_arrays(v, f, what: str, name: str) -> Part:
    """``(float64, int64)`` arrays of a mesh (``what`` says which), or an error naming the flaw."""
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    if v.ndim != 2 or v.shape[1:] != (3,) or f.ndim != 2 or f.shape[1:] != (3,) or len(f) == 0:
        raise DecompositionError(name, f"{what}: expected (n,3) vertices and (m,3) faces, got {v.shape}, {f.shape}")
    if not np.isfinite(v).all():
        raise DecompositionError(name, f"{what} has NaN or infinite vertices")
    if f.min() < 0 or f.max() >= len(v):
        raise DecompositionError(name, f"{what} has a face indexing a missing vertex")
    return v, f


def validate_convex_parts(parts, tol: float, name: str = "") -> tuple[Part, ...]:
    """Check that every part is a closed convex solid (its volume equals its hull's).

    Args:
        parts: sequence of ``(vertices (n, 3) float, faces (m, 3) int)``, metres.
        tol: allowed relative gap ``(V_hull - V_part) / V_hull``.
        name: object name for error messages.

    Returns:
        The parts as ``(float64, int64)`` arrays, unchanged otherwise.

    Raises:
        DecompositionError: naming the first part that is malformed, flat or not convex.
    """
    out = []
    for k, (v, f) in enumerate(parts):
        v, f = _as_arrays(v, f, f"source part {k}", name)
        hull = convex_hull_of(v)
        if hull is None:
            raise DecompositionError(name, f"source part {k} is flat (zero hull volume)")
        vol = signed_volume(v, f)
        gap = (hull.volume - vol) / hull.volume
        if abs(gap) > tol:
            hint = " (open or inward-facing surface?)" if vol <= 0 else ""
            raise DecompositionError(
                name,
                f"source part {k} is not convex: volume {vol:.4g} m^3 vs hull {hull.volume:.4g} m^3 "
                f"(gap {gap:.1%} > tol {tol:.1%}){hint}",
            )
        out.append((v, f))
    return tuple(out)


def use_source_parts(shape_parts, cfg: DecomposeConfig, name: str = "",
                     notes: list[str] | None = None, body: Part | None = None) -> tuple[Part, ...]:
    """Take a source's own convex parts as collision geometry.

    Flat or sliver parts (hull volume under 1e-6 of the largest part; e.g. a degenerate hull in
    ``random_urdfs/168``) are dropped first; the rest must pass :func:`validate_convex_parts` with
    ``cfg.convex_tol``. With ``body`` and ``cfg.drop_detached_parts``, the parts lying outside the
    body (:func:`detached_parts`) are dropped next, before any merging can fuse them into a kept
    hull. The rest are replaced by their hulls, merged down to ``cfg.max_hulls`` and capped to
    ``cfg.max_hull_vertices`` like CoACD output.

    Args:
        shape_parts: sequence of ``(vertices (n, 3), faces (m, 3))`` in the mesh's frame, metres.
        cfg: decomposition settings.
        name: object name for error messages.
        notes: when given, receives what was dropped or merged.
        body: the object's watertight mesh ``(vertices (n, 3), faces (m, 3))`` in the same frame,
            the solid its volume, poses and heightmaps come from; None skips the test.

    Raises:
        DecompositionError: no usable part, a part that is not convex (named), or every part
            outside ``body``.
    """
    notes = [] if notes is None else notes
    if not shape_parts:
        raise DecompositionError(name, "the source gave an empty list of parts")
    shape_parts = [_as_arrays(v, f, f"source part {k}", name) for k, (v, f) in enumerate(shape_parts)]
    hulls = [convex_hull_of(v) for v, _ in shape_parts]
    sizes = [h.volume if h is not None else 0.0 for h in hulls]
    if max(sizes) <= 0:
        raise DecompositionError(name, "every source part is flat (zero hull volume)")
    solid = [p for p, s in zip(shape_parts, sizes) if s >= _SLIVER_REL * max(sizes)]
    if len(solid) < len(shape_parts):
        notes.append(f"dropped {len(shape_parts) - len(solid)} flat source part(s)")
    valid = list(validate_convex_parts(solid, cfg.convex_tol, name))
    if body is not None and cfg.drop_detached_parts:
        outside = detached_parts(valid, body, name)
        if outside.all():
            raise DecompositionError(name, f"all {len(valid)} source part(s) lie outside the watertight body")
        if outside.any():
            notes.append(f"dropped {int(outside.sum())} source part(s) outside the watertight body")
            valid = [p for p, out in zip(valid, outside) if not out]
    return _finish_parts(valid, cfg, notes)


def detached_parts(parts, body: Part, name: str = "") -> np.ndarray:
    """Which convex parts lie outside a solid: less than 1% of their hull volume inside it.

    The watertight stage keeps an object's largest body and drops the disconnected rest when it
    is small (``WatertightConfig.max_dropped_volume_frac``); the source parts of a dropped body
    share no volume with the kept one. Parts of the kept body lie inside it up to the
    reconstruction's simplification, and even hulls that overfill a concavity share volume with
    it, so 1% separates the two.

    Args:
        parts: sequence of ``(vertices (n, 3), faces)``, metres; each stands for its convex hull.
        body: ``(vertices (n, 3), faces (m, 3))`` of a closed, outward-facing mesh, same frame.
        name: object name for error messages.

    Returns:
        (len(parts),) bool, True for a part outside ``body``.

    Raises:
        DecompositionError: ``body`` is not a valid manifold.
    """
    import manifold3d as m3d

    from packbench.build.fusion import to_manifold

    solid = to_manifold(*body)
    if solid.status() != m3d.Error.NoError or solid.volume() <= 0:
        raise DecompositionError(name, f"the watertight mesh is not a closed manifold ({solid.status()})")
    out = np.zeros(len(parts), bool)
    for k, (v, _) in enumerate(parts):
        hull = m3d.Manifold.hull_points(np.ascontiguousarray(np.asarray(v, np.float64).reshape(-1, 3)))
        out[k] = (hull ^ solid).volume() < _DETACHED_FRAC * hull.volume()
    return out


def _check_mesh(vertices, faces, cfg: DecomposeConfig, name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Validate settings and input arrays; return (vertices, faces, volume m^3) ready for CoACD."""
    if cfg.max_hulls < 1 or cfg.max_hull_vertices < 4:
        raise DecompositionError(name, "max_hulls must be >= 1 and max_hull_vertices >= 4")
    v, f = _as_arrays(vertices, faces, "mesh", name)
    volume = signed_volume(v, f)
    if volume <= 0:
        raise DecompositionError(name, f"mesh volume is {volume:.3g} m^3; need a closed, outward-facing mesh")
    if cfg.preprocess == "off":
        import trimesh

        mesh = trimesh.Trimesh(v, f, process=False)
        if not mesh.is_watertight:  # duplicated vertices (STL-style) are fine once merged
            mesh = trimesh.Trimesh(v, f, process=True)
            if not mesh.is_watertight:
                raise DecompositionError(
                    name, "mesh is not watertight; run the watertight stage or set preprocess='on'")
            v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    return v, f, volume


# --------------------------------------------------------------------------- cache
def content_hash(vertices: np.ndarray, faces: np.ndarray, cfg: DecomposeConfig) -> str:
    """Cache key: sha256 (hex) of geometry rounded to 1e-9 m, CoACD-relevant settings, versions.

    ``convex_tol`` and ``timeout_s`` are left out: they decide *whether* CoACD runs or how long
    it may take, never what it returns.
    """
    v = np.round(np.asarray(vertices, np.float64), 9) + 0.0  # + 0.0 turns -0.0 into 0.0
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(v, "<f8").tobytes())
    h.update(np.ascontiguousarray(faces, "<i8").tobytes())
    settings = {k: getattr(cfg, k) for k in ("preset", "max_hulls", "max_hull_vertices", "preprocess", "seed")}
    settings.update(coacd=importlib.metadata.version("coacd"), format=_CACHE_FORMAT)
    h.update(canonical_json(settings).encode())
    return h.hexdigest()


def _read_cache(path: Path | None) -> tuple[Part, ...] | None:
    try:
        return tuple(read_parts_obj(path)) if path is not None and path.is_file() else None
    except (OSError, ValueError):  # unreadable cache entry: recompute and overwrite it
        return None


# --------------------------------------------------------------------------- CoACD
def _coacd_kwargs(cfg: DecomposeConfig) -> dict:
    return dict(PRESETS[cfg.preset], max_convex_hull=cfg.max_hulls, preprocess_mode=cfg.preprocess,
                max_ch_vertex=cfg.max_hull_vertices, decimate=True, seed=cfg.seed)


def _coacd_raw(vertices: np.ndarray, faces: np.ndarray, kwargs: dict) -> list[Part]:
    """Run CoACD in this process (module-level so a spawned child can unpickle it)."""
    import coacd

    coacd.set_log_level("error")
    out = coacd.run_coacd(coacd.Mesh(vertices, faces.astype(np.int32)), **kwargs)
    return [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in out]


def _child_main(conn, fn, args) -> None:
    try:
        conn.send(("started", os.getpid()))
        conn.send(("ok", fn(*args)))
    except BaseException as exc:  # report, don't die silently: the parent names the reason
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


def _recv(conn, timeout_s: float):
    """Next message, ``"eof"`` when the child died, or None at the time limit."""
    try:
        return conn.recv() if conn.poll(max(timeout_s, 0.0)) else None
    except EOFError:
        return "eof"


def _run_in_child(fn, args: tuple, timeout_s: float, name: str, what: str = "CoACD"):
    """Run ``fn(*args)`` in a spawn-started child; kill it after ``timeout_s`` of running ``fn``.

    Raises:
        DecompositionError: on time-out, crash (with the signal) or an exception in the child.
    """
    if multiprocessing.current_process().daemon:
        raise DecompositionError(name, "cannot start a worker from a daemonic process "
                                       "(use concurrent.futures.ProcessPoolExecutor, not multiprocessing.Pool)")
    ctx = multiprocessing.get_context("spawn")
    reader, writer = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(writer, fn, args), name=f"packbench-decompose:{name}", daemon=True)
    proc.start()
    writer.close()  # so the reader sees EOF when the child dies
    try:
        msg = _recv(reader, _STARTUP_TIMEOUT_S)
        started = msg not in (None, "eof")
        reason = f"worker did not start within {_STARTUP_TIMEOUT_S:.0f} s; killed"
        if started:
            msg = _recv(reader, timeout_s)
            reason = f"{what} exceeded the time limit of {timeout_s:g} s; worker killed"
        if msg == "eof":
            proc.join(10.0)
            code = proc.exitcode
            how = f"signal {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
            stage = f"while running {what}" if started else "during start-up (does the calling script lack an " \
                "`if __name__ == '__main__':` guard?)"
            reason = f"worker crashed {stage} ({how})"
        elif msg is not None and msg[0] == "error":
            reason = f"{what} failed: {msg[1]}"
        elif msg is not None:
            return msg[1]
        raise DecompositionError(name, reason, worker_pid=proc.pid)
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(10.0)
        reader.close()


# --------------------------------------------------------------------------- public API
def decompose(vertices: np.ndarray, faces: np.ndarray, cfg: DecomposeConfig, cache_dir: Path | None = None,
              name: str = "", source_parts=None) -> DecompositionResult:
    """Convex collision parts of a watertight mesh (see the module docstring for the routes).

    Args:
        vertices: (n, 3) float64, metres; closed, outward-facing surface.
        faces: (m, 3) int64.
        cfg: preset, caps and tolerances.
        cache_dir: folder of ``<content_hash>.obj`` files; None disables the cache. Only CoACD
            results are cached (the other routes cost milliseconds).
        name: object name for error messages.
        source_parts: the source's own convex parts, if any; tried first. When they fail
            validation the mesh is decomposed with CoACD and the reason is kept in ``notes``.

    Returns:
        A :class:`DecompositionResult`.

    Raises:
        DecompositionError: invalid mesh or settings, or CoACD failure (naming the object).
    """
    return _decompose(vertices, faces, cfg, cache_dir, name, source_parts, None)


def _decompose(vertices, faces, cfg: DecomposeConfig, cache_dir, name: str, source_parts,
               timeout_s: float | None) -> DecompositionResult:
    """:func:`decompose`; CoACD runs in this process when ``timeout_s`` is None, else in a child."""
    t0 = time.perf_counter()
    v, f, volume = _check_mesh(vertices, faces, cfg, name)
    key = content_hash(vertices, faces, cfg)
    notes: list[str] = []

    def result(parts: tuple[Part, ...], method: str) -> DecompositionResult:
        ratio = sum(signed_volume(pv, pf) for pv, pf in parts) / volume
        return DecompositionResult(parts, method, time.perf_counter() - t0, ratio, len(parts), key, tuple(notes))

    if source_parts is not None:
        try:
            return result(use_source_parts(source_parts, cfg, name, notes, body=(v, f)), "source-parts")
        except DecompositionError as exc:
            notes.append(f"source parts rejected: {exc.reason}")
    hull = convex_hull_of(v)  # not None: the mesh encloses a positive volume
    if (hull.volume - volume) / hull.volume <= cfg.convex_tol:
        return result(_finish_parts([(v[hull.vertices], None)], cfg, notes), "convex-skip")
    path = Path(cache_dir) / f"{key}.obj" if cache_dir is not None else None
    cached = _read_cache(path)
    if cached is not None:
        return result(cached, "cache")
    args = (v, f, _coacd_kwargs(cfg))
    raw = _coacd_raw(*args) if timeout_s is None else _run_in_child(_coacd_raw, args, timeout_s, name)
    try:
        parts = _finish_parts(raw, cfg, notes)
    except ValueError as exc:
        raise DecompositionError(name, f"CoACD output unusable: {exc}") from exc
    if path is not None:
        write_parts_obj(path, parts)
    return result(parts, "coacd")


def decompose_with_timeout(vertices: np.ndarray, faces: np.ndarray, cfg: DecomposeConfig,
                           cache_dir: Path | None = None, name: str = "", timeout_s: float | None = None,
                           source_parts=None) -> DecompositionResult:
    """:func:`decompose`, with CoACD run in a ``spawn``-started child killed after ``timeout_s``.

    The routes that need no CoACD (source parts, convex skip, cache hit) run in this process.
    ``timeout_s`` (default ``cfg.timeout_s``) counts CoACD's run time only; interpreter start-up
    of the child has its own cap of 120 s.

    Raises:
        DecompositionError: on time-out, worker crash or CoACD error, naming the object; its
            ``worker_pid`` is the (already killed and reaped) child.
    """
    limit = cfg.timeout_s if timeout_s is None else float(timeout_s)
    return _decompose(vertices, faces, cfg, cache_dir, name, source_parts, limit)
