"""Optional dependencies, imported where they are used, with the install hint in the error."""

from __future__ import annotations

from typing import Any

__all__ = ["import_ray"]


def import_ray() -> Any:
    """The ``ray`` module, or ImportError saying how to install it (``packbench[ray]``)."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError("--backend ray needs Ray: pip install 'packbench[ray]' (or pip install ray)") from exc
    return ray
