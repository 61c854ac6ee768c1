"""Small helpers shared by the CLI commands (no heavy imports)."""

from __future__ import annotations

import sys
from typing import NoReturn

import click
import yaml


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``error: message`` to stderr and exit with ``code``."""
    click.echo(f"error: {message}", err=True)
    sys.exit(code)


def parse_sets(sets: tuple[str, ...] | list[str]) -> dict:
    """Turn ``("dedup.c=0.05", "verify.enabled=false")`` into a nested override dict.

    Values are parsed as YAML scalars (numbers, booleans, strings).
    """
    out: dict = {}
    for item in sets:
        if "=" not in item:
            fail(f"--set expects KEY=VALUE, got {item!r}")
        key, _, raw = item.partition("=")
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def checkpoint_arg(ctx, param, value: str | None) -> str | None:
    """Click callback: accept a checkpoint as its stem, ``.pt`` or ``.json``; refuse, naming the
    file, one whose weights file is missing."""
    if value is None:
        return None
    from packbench.learned.checkpoint import checkpoint_paths  # torch-free at import

    pt, js = checkpoint_paths(value)
    missing = [p.name for p in (pt, js) if not p.exists()]
    if missing:
        raise click.BadParameter(f"{pt.with_suffix('')}: no checkpoint there ({' and '.join(missing)} missing); "
                                 "give a checkpoint's stem, .pt or .json")
    return value
