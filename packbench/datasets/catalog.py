"""Built-in dataset recipes (SPEC §8): ``blockout``, ``general``, ``kitchen``, ``abc``.

A :class:`Recipe` knows where its shapes come from (procedural generators, the user's
``--source`` folders, or the offline defaults that ship inside registry packages), the prepare
config deviations (``recipes/<name>.yaml``), and hints for the environment (Δθ). Recipes are
registered by versioned name in :data:`packbench.registry.datasets`; a prepared recipe lands in
``<data root>/datasets/<name>-v<version>``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from packbench.config import PrepareConfig, load_yaml, with_overrides

__all__ = ["Recipe", "recipes_dir", "get_recipe", "blockout_recipe", "general_recipe", "kitchen_recipe", "abc_recipe"]


def recipes_dir() -> Path:
    """The repository's ``recipes/`` folder (YAML deviations from the dataclass defaults)."""
    return Path(__file__).resolve().parents[2] / "recipes"


@dataclass(frozen=True)
class Recipe:
    """A named way to build a dataset.

    Attributes:
        name / version: the registry id is ``f"{name}-v{version}"``.
        description: one line for ``packbench datasets list``.
        shapes: ``shapes(sources: list[Path], limit: int | None, seed: int) -> (iterable of
            Shape or rejected-input records, list of source descriptions)``.
        overrides: prepare-config deviations (from ``recipes/<name>.yaml``).
        env_hints: environment hints stored in the manifest (``dtheta`` in radians).
    """

    name: str
    version: int
    description: str
    shapes: Callable[[list[Path], int | None, int], tuple[Iterable[Any], list[dict]]]
    overrides: dict = field(default_factory=dict)
    env_hints: dict = field(default_factory=dict)

    @property
    def id(self) -> str:
        return f"{self.name}-v{self.version}"

    def prepare_config(self, extra: dict | None = None) -> PrepareConfig:
        """The resolved config: defaults <- recipe YAML <- ``extra`` overrides."""
        cfg = with_overrides(PrepareConfig(), self.overrides.get("prepare", {}))
        return with_overrides(cfg, extra or {}) if extra else cfg


def _yaml(name: str) -> dict:
    path = recipes_dir() / f"{name}.yaml"
    return load_yaml(path) if path.exists() else {}


def _hints(data: dict, default: dict) -> dict:
    hints = dict(default)
    hints.update(data.get("env", {}))
    if isinstance(hints.get("dtheta"), str):  # allow "pi/2" in YAML
        hints["dtheta"] = float(eval(hints["dtheta"], {"__builtins__": {}}, {"pi": math.pi}))
    return hints


def _limit(items: list, limit: int | None) -> list:
    return items if limit is None else items[: int(limit)]


# --------------------------------------------------------------------------- blockout
def _blockout_shapes(sources: list[Path], limit: int | None, seed: int):
    from packbench.datasets.procedural import blockout_pieces

    if sources:
        raise ValueError("the blockout recipe is procedural and takes no --source")
    return _limit(blockout_pieces(), limit), [{"kind": "procedural", "generator": "blockout_pieces", "cube_m": 0.06}]


def blockout_recipe() -> Recipe:
    """SPEC §8 BlockOut: the 8 flat polycubes of 6 cm cubes; Δθ = π/2."""
    data = _yaml("blockout")
    return Recipe("blockout", 1, "8 BlockOut polycube pieces of 6 cm cubes (SPEC §8)", _blockout_shapes,
                  data, _hints(data, {"dtheta": math.pi / 2}))


# --------------------------------------------------------------------------- general
def _general_shapes(sources: list[Path], limit: int | None, seed: int):
    from packbench.datasets import sources as src

    if sources:
        shapes: list = []
        for root in sources:
            shapes.extend(src.FolderSource(root))
        return _limit(shapes, limit), [{"kind": "folder", "path": str(p)} for p in sources]
    out, dropped = [], []
    for s in src.RandomUrdfsSource():
        reason = src.is_degenerate(s) if hasattr(s, "vertices") else None
        if reason:
            dropped.append(src.Rejected(s.name, s.provenance, f"degenerate: {reason}"))
        else:
            out.append(s)
        if limit is not None and len(out) >= limit:
            break
    return out + dropped, [{"kind": "pybullet_data.random_urdfs", "licence": "zlib"}]


def general_recipe() -> Recipe:
    """General: the user's real scans (``--source``), else pybullet_data's random_urdfs."""
    data = _yaml("general")
    return Recipe("general", 1, "daily-life objects: --source folders, default pybullet_data random_urdfs",
                  _general_shapes, data, _hints(data, {"dtheta": math.pi / 4}))


# --------------------------------------------------------------------------- kitchen
def _kitchen_shapes(sources: list[Path], limit: int | None, seed: int):
    import numpy as np

    from packbench.datasets import sources as src
    from packbench.datasets.procedural import boards, bowls
    from packbench.types import Shape

    rng = np.random.default_rng(seed)
    if sources:  # ShapeNet bowls supplied by the user
        bowl_shapes = [s if not isinstance(s, Shape) else _with_category(s, "bowl") for r in sources
                       for s in src.FolderSource(r)]
    else:
        bowl_shapes = bowls(54, rng)
    fruit, _ = _general_shapes([], None, seed)
    fruit = [s for s in fruit if isinstance(s, Shape)]
    fruit.sort(key=lambda s: float(np.ptp(s.vertices, axis=0).max()))  # "small objects of General"
    fruit = [_with_category(s, "fruit") for s in fruit[:106]]
    board_shapes = boards(20, rng)
    n = None if limit is None else max(1, limit // 3)
    shapes = _limit(bowl_shapes, n) + _limit(board_shapes, n) + _limit(fruit, n)
    desc = [{"kind": "procedural", "generator": "bowls" if not sources else "folder"},
            {"kind": "procedural", "generator": "boards"}, {"kind": "pybullet_data.random_urdfs", "role": "fruit"}]
    return shapes, desc


def _with_category(shape, category: str):
    from dataclasses import replace

    return replace(shape, category=category)


def kitchen_recipe() -> Recipe:
    """Kitchen: bowls, boards and fruit, categorised for the category emitter."""
    data = _yaml("kitchen")
    return Recipe("kitchen", 1, "bowls, flat boards and small fruit-like objects (3 categories)",
                  _kitchen_shapes, data, _hints(data, {"dtheta": math.pi / 4}))


# --------------------------------------------------------------------------- abc
def _abc_shapes(sources: list[Path], limit: int | None, seed: int):
    from packbench.datasets import sources as src
    from packbench.datasets.procedural import mechanical_parts

    if sources:
        shapes: list = []
        for root in sources:
            shapes.extend(src.FolderSource(root))
        return _limit(shapes, limit), [{"kind": "folder", "path": str(p)} for p in sources]
    import numpy as np

    return _limit(mechanical_parts(120, np.random.default_rng(seed)), limit), [
        {"kind": "procedural", "generator": "mechanical_parts"}]


def abc_recipe() -> Recipe:
    """ABC: the user's CAD parts (``--source``), else procedural mechanical parts."""
    data = _yaml("abc")
    return Recipe("abc", 1, "mechanical CAD parts: --source folders, default procedural CSG parts",
                  _abc_shapes, data, _hints(data, {"dtheta": math.pi / 4}))


def get_recipe(name: str) -> Recipe:
    """Look a recipe up by name or versioned id (lists the known ones when unknown)."""
    from packbench.registry import datasets

    return datasets.make(name)
