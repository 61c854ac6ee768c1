"""Checkpoints: ``<path>.pt`` plus ``<path>.json``, both written atomically.

The ``.pt`` holds a ``state_dict`` (tensors and plain numbers only), the ``.json`` the config, step
counters, versions and the weights' SHA-256.

Loading uses ``torch.load(weights_only=True)``, so a checkpoint can never execute code, and the
saved config is compared with the config of the environment it is about to be used in: a
mismatch (container, Δh, Δθ set, N, points, dataset schema, ...) is an error that names every
differing key — never a silent 1% loss of utility.

The ``.pt`` file is written first and the JSON, which carries its hash, last; a crash in between
leaves a pair whose hash disagrees, which :func:`load_checkpoint` refuses.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from pathlib import Path
from typing import Any

from packbench._io import _json_default, atomic_write_bytes, atomic_write_json
from packbench.config import to_dict

__all__ = [
    "CheckpointError",
    "CheckpointMismatchError",
    "checkpoint_paths",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint_meta",
    "config_differences",
]

FORMAT = "packbench-checkpoint"
FORMAT_VERSION = 1
#: environment keys (``config["env"]``) recorded only from some version on, with the value every
#: checkpoint saved before then was trained with: it acted on the candidates, the one action space
#: that existed. Filled in on reading, so an old checkpoint is compared by what it was trained in.
ENV_BEFORE_KEY = {"action_space": "candidates"}


class CheckpointError(ValueError):
    """A checkpoint is missing, malformed or inconsistent."""


class CheckpointMismatchError(CheckpointError):
    """The checkpoint's saved config differs from the expected (environment) config."""


def checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(<path>.pt, <path>.json)``; a given ``.pt`` / ``.json`` suffix is stripped first."""
    path = Path(path)
    if path.suffix in (".pt", ".json"):
        path = path.with_suffix("")
    return path.with_name(path.name + ".pt"), path.with_name(path.name + ".json")


def _check_plain(obj: Any, where: str = "state") -> None:
    """Refuse anything ``weights_only`` loading could not read back (custom classes)."""
    import torch

    if isinstance(obj, torch.Tensor) or obj is None or isinstance(obj, (bool, int, float, str)):
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise CheckpointError(f"{where}: key {k!r} is not a str or int")
            _check_plain(v, f"{where}.{k}")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
        return
    raise CheckpointError(f"{where}: {type(obj).__name__} is not a tensor, number, string or container")


def _plain_json(obj: Any) -> Any:
    """Config data as plain JSON values (dataclasses, tuples and numpy become dicts/lists)."""
    return json.loads(json.dumps(to_dict(obj), default=_json_default))


def save_checkpoint(path: str | os.PathLike, obj: Any, config: dict, extra: dict | None = None) -> tuple[Path, Path]:
    """Save ``obj.state_dict()`` and its config atomically.

    Args:
        path: checkpoint stem; files ``<path>.pt`` and ``<path>.json`` are written.
        obj: a :class:`~packbench.learned.rainbow.Learner` (full training state: both nets,
            optimizer, counters) or a ``torch.nn.Module`` (weights only, e.g. shipped policies).
        config: JSON-able description of everything the weights depend on (environment,
            network, dataset schema, ...); compared at load time.
        extra: JSON-able run facts (env steps, wall time, replay position, ...).

    Returns:
        The two paths written.
    """
    import torch

    from packbench import __version__

    pt_path, json_path = checkpoint_paths(path)
    state = obj.state_dict()
    _check_plain(state, type(obj).__name__)
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    counters = state.get("counters", {}) if isinstance(state, dict) else {}
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "packbench_version": __version__,
        "torch_version": torch.__version__.split("+")[0],
        "kind": "learner" if "optimizer" in state else "module",
        "config": _plain_json(config),
        "counters": _plain_json(counters),
        "extra": _plain_json(extra or {}),
        "weights_file": pt_path.name,
        "weights_sha256": hashlib.sha256(data).hexdigest(),
        "weights_bytes": len(data),
    }
    atomic_write_bytes(pt_path, data)
    atomic_write_json(json_path, meta)
    return pt_path, json_path


def read_checkpoint_meta(path: str | os.PathLike) -> dict:
    """The JSON side of a checkpoint (config, counters, extra, versions).

    Environment keys a checkpoint predates are filled in from :data:`ENV_BEFORE_KEY`.
    """
    _, json_path = checkpoint_paths(path)
    try:
        meta = json.loads(json_path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{json_path}: checkpoint metadata not found") from exc
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{json_path}: not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{json_path}: not a {FORMAT} file")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise CheckpointError(f"{json_path}: format version {meta['format_version']} is newer than "
                              f"this packbench reads ({FORMAT_VERSION}); upgrade packbench")
    env = meta.get("config", {}).get("env") if isinstance(meta.get("config"), dict) else None
    if isinstance(env, dict):
        for key, value in ENV_BEFORE_KEY.items():
            env.setdefault(key, value)
    return meta


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def config_differences(saved: dict, expected: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(dotted key, saved value, expected value)`` for every key where ``saved`` differs from ``expected``.

    A key of ``expected`` that ``saved`` lacks counts as different; floats are compared to 1e-9
    relative. Keys only in ``saved`` are ignored: the caller states what must match.
    """
    diffs: list[tuple[str, Any, Any]] = []
    for key, exp in expected.items():
        full = f"{prefix}.{key}" if prefix else str(key)
        if key not in saved:
            diffs.append((full, "<missing>", exp))
        elif isinstance(exp, dict) and isinstance(saved[key], dict):
            diffs.extend(config_differences(saved[key], exp, full))
        elif not _same(saved[key], exp):
            diffs.append((full, saved[key], exp))
    return diffs


def load_checkpoint(path: str | os.PathLike, expected_config: dict | None = None,
                    map_location: str = "cpu") -> tuple[dict, dict]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: checkpoint stem (or either file).
        expected_config: the config the caller will use the weights with; every key present
            here must match the saved config (nested dicts compared key by key). None skips
            the check.
        map_location: torch device for the tensors.

    Returns:
        ``(state_dict, saved_config)``.

    Raises:
        CheckpointMismatchError: the configs differ; the message lists each differing key with
            its saved and expected value.
        CheckpointError: files missing, or weights not matching their recorded hash.
    """
    import torch

    pt_path, json_path = checkpoint_paths(path)
    meta = read_checkpoint_meta(path)
    saved = meta.get("config", {})
    if expected_config is not None:
        diffs = config_differences(saved, _plain_json(expected_config))
        if diffs:
            lines = "; ".join(f"{k}: saved {s!r}, expected {e!r}" for k, s, e in diffs)
            raise CheckpointMismatchError(
                f"{json_path}: saved config does not match the environment ({len(diffs)} key(s)): {lines}")
    try:
        data = pt_path.read_bytes()
    except FileNotFoundError as exc:
        raise CheckpointError(f"{pt_path}: checkpoint weights not found") from exc
    if hashlib.sha256(data).hexdigest() != meta.get("weights_sha256"):
        raise CheckpointError(f"{pt_path}: weights do not match the SHA-256 recorded in {json_path.name} "
                              "(torn write or edited file)")
    try:
        state = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types; its advice (weights_only=False) is unsafe
        raise CheckpointError(f"{pt_path}: not a readable torch checkpoint ({type(exc).__name__}); the file is "
                              "corrupt or not a packbench checkpoint, although its hash matches "
                              f"{json_path.name}") from None
    return state, saved
