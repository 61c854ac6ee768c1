"""Where packbench keeps its data: ``$PACKBENCH_HOME`` or ``~/.cache/packbench``."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["data_root", "datasets_root", "cache_root", "dataset_dir", "relative_to_data_root", "portable_path",
           "local_path"]


def data_root() -> Path:
    """The data root (not created). Read from the environment on every call, never cached."""
    env = os.environ.get("PACKBENCH_HOME")
    return Path(env).expanduser().resolve() if env else Path.home() / ".cache" / "packbench"


def datasets_root() -> Path:
    """Where prepared datasets live, one folder per dataset name: ``<data root>/datasets``."""
    return data_root() / "datasets"


def relative_to_data_root(path: str | os.PathLike) -> str | None:
    """``path`` as a POSIX path relative to the data root, or None when it lies outside it.

    Run folders record this instead of a machine's absolute path.
    """
    # absolute, not resolved: a dataset linked into the data root counts as inside it
    try:
        return Path(os.path.abspath(Path(path).expanduser())).relative_to(os.path.abspath(data_root())).as_posix()
    except ValueError:
        return None


def portable_path(path: str | os.PathLike) -> str:
    """How a record names ``path`` without this machine's folders.

    Returns:
        ``<data root>/...`` inside the data root, ``packbench/...`` inside the installed package,
        else the bare file name.
    """
    rel = relative_to_data_root(path)
    if rel is not None:
        return f"<data root>/{rel}"
    package_parent = Path(__file__).resolve().parent.parent
    try:
        return Path(os.path.abspath(Path(path).expanduser())).relative_to(package_parent).as_posix()
    except ValueError:
        return Path(path).name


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


def local_path(recorded: str) -> Path:
    """The inverse of :func:`portable_path` on this machine.

    ``<data root>/x`` is ``x`` under the data root, ``packbench/x`` is ``x`` in the installed
    package; anything else (a bare file name, a path recorded before records were portable) is
    returned as given.
    """
    text = str(recorded)
    if text.startswith("<data root>/"):
        return data_root() / text[len("<data root>/"):]
    if text.startswith("packbench/"):
        return Path(__file__).resolve().parent.parent / text
    return Path(text)
