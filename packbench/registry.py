"""Versioned, lazily-imported registries (after Gymnasium's ``registration.py``).

Ids look like ``name-vN`` (``blbf-v0``, ``blockout-v2``). Looking up a bare ``name`` gives its
highest version. An entry point is either a callable or a ``"module.path:attr"`` string imported
only when the entry is first made, so registering costs nothing at import time.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass, field
from typing import Any, Callable

__all__ = ["Registry", "RegistryError", "Spec", "methods", "datasets", "generators"]

_ID_RE = re.compile(r"^(?P<name>[a-z0-9][a-z0-9_.\-/]*?)(?:-v(?P<version>\d+))?$")


#: the module whose import registers the built-in datasets, generators and methods
BUILTINS_MODULE = "packbench._builtins"


class RegistryError(KeyError):
    """Unknown or duplicate registry id."""

    def __str__(self) -> str:  # KeyError quotes its message; we want it readable
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class Spec:
    """One registered entry: ``id`` = ``name-v{version}``; ``kwargs`` are default arguments."""

    name: str
    version: int
    entry_point: Callable[..., Any] | str
    kwargs: dict = field(default_factory=dict)
    description: str = ""

    @property
    def id(self) -> str:
        """The registry id, ``"<name>-v<version>"`` (e.g. ``"blbf-v0"``)."""
        return f"{self.name}-v{self.version}"

    def load(self) -> Callable[..., Any]:
        """Resolve the entry point (importing its module on first use)."""
        if callable(self.entry_point):
            return self.entry_point
        module, _, attr = self.entry_point.partition(":")
        obj = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj


def parse_id(id_: str) -> tuple[str, int | None]:
    """Split ``"name-v3"`` into ``("name", 3)``; a bare name gives ``(name, None)``."""
    m = _ID_RE.match(id_)
    if not m:
        raise RegistryError(f"malformed id {id_!r}: expected 'name' or 'name-vN' (lower case)")
    v = m.group("version")
    return m.group("name"), (int(v) if v is not None else None)


class Registry:
    """A namespace of versioned entries of one kind (methods, datasets, generators)."""

    def __init__(self, kind: str):
        self.kind = kind
        self._specs: dict[tuple[str, int], Spec] = {}

    @staticmethod
    def _builtins() -> None:
        # The built-in entries are registered on first lookup, not at ``import packbench``. They
        # are named by module, like every entry point here: the registrations module uses this
        # one, this one only loads it by name (Gymnasium's registration works the same way).
        importlib.import_module(BUILTINS_MODULE)

    def register(
        self,
        id_: str,
        entry_point: Callable[..., Any] | str,
        description: str = "",
        **kwargs: Any,
    ) -> Spec:
        """Register ``id_`` (must carry a version). Duplicates are refused."""
        name, version = parse_id(id_)
        if version is None:
            raise RegistryError(f"{self.kind} id {id_!r} must carry a version, e.g. '{id_}-v0'")
        key = (name, version)
        if key in self._specs:
            raise RegistryError(f"{self.kind} {id_!r} is already registered")
        spec = Spec(name, version, entry_point, dict(kwargs), description)
        self._specs[key] = spec
        return spec

    def spec(self, id_: str) -> Spec:
        """Find a spec; a bare name resolves to its highest version."""
        self._builtins()
        name, version = parse_id(id_)
        if version is None:
            versions = [v for (n, v) in self._specs if n == name]
            if versions:
                return self._specs[(name, max(versions))]
        elif (name, version) in self._specs:
            return self._specs[(name, version)]
        known = ", ".join(self.ids()) or "(none)"
        raise RegistryError(f"unknown {self.kind} {id_!r}; known: {known}")

    def make(self, id_: str, *, dataset: Any = None, **kwargs: Any) -> Any:
        """Instantiate an entry; ``kwargs`` override the registered defaults.

        Args:
            id_: ``name-vN`` or a bare name (its highest version).
            dataset: the :class:`~packbench.datasets.store.PreparedDataset` a method will act
                on. An entry point with a ``for_dataset(dataset, **kwargs)`` constructor (a
                method whose parameters are tuned or trained per dataset: ``surface``, ``ours``)
                is built through it and then needs ``dataset``; other entries ignore it.
            **kwargs: constructor arguments.

        Raises:
            RegistryError: unknown id, or a per-dataset entry without ``dataset``.
        """
        spec = self.spec(id_)
        factory = spec.load()
        merged = {**spec.kwargs, **kwargs}
        if hasattr(factory, "for_dataset"):
            if dataset is None:
                raise RegistryError(f"{self.kind} {spec.id!r} is tuned per dataset: name the dataset")
            return factory.for_dataset(dataset, **merged)
        return factory(**merged)

    def ids(self) -> list[str]:
        """Every registered id (built-ins included), sorted."""
        self._builtins()
        return sorted(s.id for s in self._specs.values())

    def names(self) -> list[str]:
        """Every registered name without its version, sorted and unique."""
        self._builtins()
        return sorted({s.name for s in self._specs.values()})

    def __contains__(self, id_: str) -> bool:
        try:
            self.spec(id_)
        except RegistryError:
            return False
        return True

    def __iter__(self):
        self._builtins()
        return iter(sorted(self._specs.values(), key=lambda s: (s.name, s.version)))


methods = Registry("method")
datasets = Registry("dataset")
generators = Registry("generator")
