"""Small helpers shared by the CLI commands (no heavy imports)."""

from __future__ import annotations

import errno
import sys
from typing import Any, NoReturn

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
        for i, p in enumerate(parts[:-1]):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                fail(f"--set {key}: {'.'.join(parts[:i + 1])} was given a value ({node!r}); it is a group of "
                     f"settings, set its keys ({'.'.join(parts[:i + 1])}.KEY=VALUE)")
        if isinstance(node.get(parts[-1]), dict):
            fail(f"--set {item}: {key} is a group of settings (set its keys, {key}.KEY=VALUE), not a value")
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def checkpoint_arg(ctx, param, value: str | None) -> str | None:
    """Click callback: accept a checkpoint as its stem, ``.pt`` or ``.json``.

    One whose weights file is missing is refused, naming the file.
    """
    if value is None:
        return None
    from packbench.learned.checkpoint import checkpoint_paths  # torch-free at import

    pt, js = checkpoint_paths(value)
    missing = [p.name for p in (pt, js) if not p.exists()]
    if missing:
        raise click.BadParameter(f"{pt.with_suffix('')}: no checkpoint there ({' and '.join(missing)} missing); "
                                 "give a checkpoint's stem, .pt or .json")
    return value


def one_door(overrides: dict, path: str, value: Any, flag: str, pop: bool = False, prefix: str = "") -> Any:
    """Write a convenience flag's ``value`` into ``overrides`` at the dotted ``path``.

    A flag and ``--set`` name one parameter: when both are given and disagree the command is
    refused instead of one silently winning. ``value`` None (flag not given) leaves the
    override as it is. With ``pop`` the entry is removed and returned (for parameters the
    command passes on separately). ``prefix`` is how the user spells the root of ``overrides``
    in ``--set`` (``"env."`` when ``overrides`` is the environment part).

    Returns:
        the parameter's value (the flag's, else the ``--set`` one's, else None).
    """
    *parents, key = path.split(".")
    node = overrides
    for p in parents:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            fail(f"--set {prefix}{'.'.join(parents[:parents.index(p) + 1])}={child!r}: expected a group of "
                 f"settings (e.g. --set {prefix}{path}=...), not a value")
        node = child
    if value is not None and key in node and node[key] != value:
        fail(f"{flag} {value} contradicts --set {prefix}{path}={_shown(node[key])}; they set the same parameter, "
             f"give one")
    if value is not None:
        node[key] = value
    result = node.get(key)
    if pop:
        node.pop(key, None)
    return result


def _shown(value: Any) -> str:
    """A ``--set`` value as the user would retype it: a string that reads as another type is quoted."""
    if not isinstance(value, str):
        return str(value)
    try:
        plain = yaml.safe_load(value) == value
    except yaml.YAMLError:
        plain = False
    return value if plain else repr(value)


def env_sets(sets: tuple[str, ...] | list[str]) -> dict:
    """``--set env.KEY=VALUE`` items as an EnvConfig override dict; any other key is refused.

    ``eval`` and ``tune`` take only environment settings through ``--set`` (their other
    settings have flags), under the same ``env.`` path as ``train --set env.KEY``, so one
    parameter is spelt one way in every command.
    """
    out = parse_sets(sets)
    other = sorted(k for k in out if k != "env")
    if other:
        fail(f"--set {other[0]}=...: this command's --set takes environment settings, spelt env.KEY=VALUE "
             f"(e.g. --set env.dg=1, --set env.sim.mode=partial)")
    env = out.get("env", {})
    if not isinstance(env, dict):
        fail(f"--set env={env!r}: expected env.KEY=VALUE")
    return env


def refuse_inert_split(env: dict, prefix: str = "env.") -> None:
    """Refuse a held-out split's fraction or seed set while the shape subset is ``all``.

    They only choose which shapes are seen and unseen; with every shape in play they would
    change nothing but the run's config hash (``packbench sequences`` refuses the same).
    """
    shapes = env.get("shapes")
    if not isinstance(shapes, dict) or shapes.get("subset", "all") != "all":
        return
    given = [k for k in ("fraction", "seed") if k in shapes]
    if given:
        fail(f"--set {prefix}shapes.{given[0]}={shapes[given[0]]}: it sets the held-out split, used only with "
             f"{prefix}shapes.subset seen or unseen; this run draws from all shapes")


def explicit(ctx, name: str) -> bool:
    """Whether the option ``name`` was given (command line or environment), not left at its default."""
    from click.core import ParameterSource

    return ctx.get_parameter_source(name) in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)


def merge_flags(ctx, overrides: dict, flags: dict[str, str]) -> dict:
    """Flags that are fields of the command's config, merged into its ``--set`` overrides.

    Each flag is a convenience door to one config field (``flags``: parameter name -> field):
    given on the command line it must agree with a ``--set`` of that field; otherwise the
    ``--set`` value stands, else the flag's default.
    """
    from click.core import ParameterSource

    for name, key in flags.items():
        value = ctx.params[name]
        explicit = ctx.get_parameter_source(name) in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)
        if key in overrides:
            if explicit and overrides[key] != value:
                fail(f"--{name.replace('_', '-')} {value} contradicts --set {key}={_shown(overrides[key])}; they "
                     "set the same parameter, give one")
        elif value is not None:
            overrides[key] = value
    return overrides


def parse_size(ctx, param, value: str) -> tuple[int, int]:
    """Click callback: ``"WxH"`` -> ``(W, H)`` pixels, each 16..8192."""
    parts = str(value).lower().split("x")
    try:
        w, h = (int(v) for v in parts)
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected WIDTHxHEIGHT in pixels, e.g. 480x360") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise click.BadParameter(f"{value!r}: each side must be 16..8192 pixels")
    return w, h


class SafeGroup(click.Group):
    """The command group, turning an operating-system error into one line and exit 2.

    A full disk, a folder that is a file, or a permission problem is the user's to fix; it is
    reported with the path and the system's reason instead of a traceback. Work already done
    is never lost: every file is written atomically and every command resumes.
    """

    def invoke(self, ctx):
        """Run the command; an ``OSError`` naming a file or an errno becomes ``error: ...``, exit 2."""
        try:
            return super().invoke(ctx)
        except OSError as exc:
            if exc.errno is None and not exc.filename:
                raise
            where = exc.filename or "a file"
            hint = "; free some space and re-run the command (it resumes)" if exc.errno == errno.ENOSPC else ""
            fail(f"{where}: {exc.strerror or exc}{hint}")
