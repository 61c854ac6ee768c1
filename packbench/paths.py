"""Where packbench keeps its data: ``$PACKBENCH_HOME`` or ``~/.cache/packbench``."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["data_root", "datasets_root", "cache_root", "dataset_dir"]


def data_root() -> Path:
    """The data root (not created). Read from the environment on every call, never cached."""
    env = os.environ.get("PACKBENCH_HOME")
    return Path(env).expanduser().resolve() if env else Path.home() / ".cache" / "packbench"


def datasets_root() -> Path:
    return data_root() / "datasets"


def cache_root() -> Path:
    """Content-addressed caches (e.g. convex decompositions)."""
    return data_root() / "cache"


def dataset_dir(name: str, version: int | None = None) -> Path:
    """Folder of a named dataset under the data root: ``datasets/<name>-v<version>``.

    With ``version=None`` the highest existing version is returned (or ``v1`` when none exists).
    """
    root = datasets_root()
    if version is not None:
        return root / f"{name}-v{version}"
    found = sorted(
        (int(p.name.rsplit("-v", 1)[1]), p)
        for p in root.glob(f"{name}-v*")
        if p.is_dir() and p.name.rsplit("-v", 1)[1].isdigit()
    )
    return found[-1][1] if found else root / f"{name}-v1"
