"""Built-in dataset recipes (docs/method/datasets.md): ``blockout``, ``general``, ``kitchen``, ``abc``.

A :class:`Recipe` knows where its shapes come from (procedural generators, the user's
``--source`` folders, or the offline defaults that ship inside registry packages), the prepare
config deviations (``recipes/<name>.yaml``), and hints for the environment (Δθ). Recipes are
registered by versioned name in :data:`packbench.registry.datasets`; a prepared recipe lands in
``<data root>/datasets/<name>-v<version>``.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from packbench import _libm as libm
from packbench.config import ConfigError, PrepareConfig, load_yaml, with_overrides

__all__ = ["Recipe", "recipes_dir", "get_recipe", "blockout_recipe", "general_recipe", "kitchen_recipe", "abc_recipe",
           "cut_recipe"]


def recipes_dir() -> Path:
    """The shipped recipe YAMLs (deviations from the dataclass defaults): ``packbench/recipes``.

    Found through the imported package, so a wheel install reads the same files as a checkout
    (the repository's top-level ``recipes/`` is a link to this folder).
    """
    return Path(os.fspath(importlib.resources.files("packbench") / "recipes"))


@dataclass(frozen=True)
class Recipe:
    """A named way to build a dataset.

    Attributes:
        name / version: the registry id is ``f"{name}-v{version}"``.
        description: one line for ``packbench datasets list``.
        shapes: ``shapes(sources: list[Path], limit: int | None, seed: int, cfg=None, log=None)
            -> (iterable of Shape or rejected-input records, list of source descriptions)``;
            ``cfg`` is the resolved :class:`PrepareConfig` (its ``scale`` and ``source``
            sections size and read the sources; None: the defaults) and ``log`` receives
            warnings (default: stderr).
        overrides: prepare-config deviations (from ``recipes/<name>.yaml``).
        env_hints: environment hints stored in the manifest (``dtheta`` in radians).
        sequence_generator: the default sequence generator of the built dataset (``uniform`` or
            ``category``; the YAML's ``sequences.generator``), recorded in the manifest's
            ``sequences`` section and read by :func:`packbench.env.factory.make_generator`.
        finish: ``finish(out: Path, cfg: PrepareConfig, log) -> report`` run after the pipeline
            on the prepared folder (the ``cut`` recipes write their instances and certificates
            there); None for the others.
        reads: which of the recipe-specific config sections (:data:`RECIPE_SECTIONS`) this
            recipe reads; a ``--set`` into another one is refused (it would change the config
            hash and nothing else). ``scale.min_extent_m`` applies to every recipe.
    """

    name: str
    version: int
    description: str
    shapes: Callable[..., tuple[Iterable[Any], list[dict]]]
    overrides: dict = field(default_factory=dict)
    env_hints: dict = field(default_factory=dict)
    sequence_generator: str = "uniform"
    finish: Callable[..., Any] | None = None
    reads: tuple[str, ...] = ()

    @property
    def id(self) -> str:
        """The registry id, ``"<name>-v<version>"`` (e.g. ``"blockout-v1"``)."""
        return f"{self.name}-v{self.version}"

    def prepare_config(self, extra: dict | None = None) -> PrepareConfig:
        """The resolved config: defaults <- recipe YAML <- ``extra`` overrides.

        Raises:
            ConfigError: an ``extra`` setting in a section this recipe does not read.
        """
        for section, used_by in RECIPE_SECTIONS.items():
            given = (extra or {}).get(section)
            keys = sorted(given) if isinstance(given, dict) else ([] if given is None else [""])
            keys = [k for k in keys if (section, k) not in _EVERY_RECIPE]
            if keys and section not in self.reads:
                where = f"{section}.{keys[0]}" if keys[0] else section
                raise ConfigError(f"--set {where}=...: the {self.name} recipe does not read {section}.* "
                                  f"(used by {used_by})")
        cfg = with_overrides(PrepareConfig(), self.overrides.get("prepare", {}))
        return with_overrides(cfg, extra or {}) if extra else cfg


#: config sections only some recipes read, with who reads them
RECIPE_SECTIONS = {
    "blockout": "the blockout recipe",
    "cut": "the known-optimum recipes cut, cut16, cut32, jigsaw16",
    "scale": "the recipes that size a source for the bin: general, abc",
    "source": "the recipes that read --source folders: general, kitchen, abc",
}
#: (section, key) that every recipe reads
_EVERY_RECIPE = {("scale", "min_extent_m")}


def _yaml(name: str) -> dict:
    """The recipe file ``<name>.yaml``.

    A missing one is an error: an empty recipe would build another dataset under the same name.
    """
    path = recipes_dir() / f"{name}.yaml"
    if not path.is_file():
        raise ConfigError(f"{path}: recipe file missing; this packbench install is incomplete (reinstall it)")
    return load_yaml(path)


def _hints(data: dict, default: dict, name: str) -> dict:
    """The recipe's environment hints: ``default`` updated by the ``env`` section of its YAML.

    ``dtheta`` (radians) may be written as a number or as a product/quotient of numbers and
    ``pi`` (``pi/2``, ``2*pi/3``, ``0.25*pi``); see :func:`parse_angle`.

    Raises:
        ValueError: naming ``recipes/<name>.yaml``, for a ``dtheta`` that is anything else.
    """
    hints = dict(default)
    hints.update(data.get("env", {}))
    if "dtheta" in hints:
        try:
            hints["dtheta"] = parse_angle(hints["dtheta"])
        except ValueError as exc:
            raise ValueError(f"{recipes_dir() / f'{name}.yaml'}: env.dtheta: {exc}") from None
    return hints


#: sequence generators a recipe may name (docs/method/protocol.md)
SEQUENCE_GENERATORS = ("uniform", "category")


def _sequence_generator(data: dict, name: str) -> str:
    """The recipe's ``sequences.generator`` (default ``uniform``).

    Raises:
        ValueError: naming ``recipes/<name>.yaml``, for a generator other than :data:`SEQUENCE_GENERATORS`.
    """
    gen = (data.get("sequences") or {}).get("generator", "uniform")
    if gen not in SEQUENCE_GENERATORS:
        raise ValueError(f"{recipes_dir() / f'{name}.yaml'}: sequences.generator: {gen!r} is not one of "
                         f"{', '.join(SEQUENCE_GENERATORS)}")
    return gen


def parse_angle(value: Any) -> float:
    """A positive, finite angle in radians from a number or an expression like ``2*pi/3``.

    The grammar is ``factor (("*" | "/") factor)*`` with ``factor := number | pi``; nothing is
    evaluated as code.

    Raises:
        ValueError: for anything else, a non-positive or non-finite result, or a division by zero.
    """
    import ast
    import operator

    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ValueError(f"{value!r} is not a number or an expression like pi/2")
    if not isinstance(value, str):
        out = float(value)
    else:
        ops = {ast.Mult: operator.mul, ast.Div: operator.truediv}

        def ev(node: ast.AST) -> float:
            if isinstance(node, ast.BinOp) and type(node.op) in ops:
                return ops[type(node.op)](ev(node.left), ev(node.right))
            if isinstance(node, ast.Constant) and type(node.value) in (int, float):
                return float(node.value)
            if isinstance(node, ast.Name) and node.id == "pi":
                return math.pi
            raise ValueError(f"{value!r} is not a number or a product/quotient of numbers and pi (e.g. pi/2, 2*pi/3)")

        try:
            out = ev(ast.parse(value.strip(), mode="eval").body)
        except ZeroDivisionError:
            raise ValueError(f"{value!r} divides by zero") from None
        except (SyntaxError, RecursionError, MemoryError):
            raise ValueError(f"{value!r} is not a number or a product/quotient of numbers and pi "
                             f"(e.g. pi/2, 2*pi/3)") from None
    if not (math.isfinite(out) and out > 0):
        raise ValueError(f"{value!r} is not a positive, finite angle")
    return out


def _limit(items: list, limit: int | None) -> list:
    return items if limit is None else items[: int(limit)]


# --------------------------------------------------------------------------- blockout
def _blockout_shapes(sources: list[Path], limit: int | None, seed: int, cfg=None, log=None):
    from packbench.build.procedural import blockout_pieces

    if sources:
        raise ValueError("the blockout recipe is procedural and takes no --source")
    cell = (cfg or PrepareConfig()).blockout.cell_m
    return _limit(blockout_pieces(cell), limit), [{"kind": "procedural", "generator": "blockout_pieces",
                                                    "cube_m": cell}]


def blockout_recipe() -> Recipe:
    """docs/method/datasets.md BlockOut: the 8 flat polycubes (0.059 m cells) in their 23 axis-aligned poses; Δθ = π/2.

    Version 2: version 1 used exact 6 cm cells and kept 26 poses, four of them tilted onto a
    diagonal hull face (not BlockOut poses), with the Z tetromino's end pose missing.
    """
    data = _yaml("blockout")
    return Recipe("blockout", 2, "8 BlockOut polycubes, 0.059 m cells, 23 axis-aligned poses (docs/method/datasets.md)",
                  _blockout_shapes, data, _hints(data, {"dtheta": math.pi / 2}, "blockout"),
                  _sequence_generator(data, "blockout"), reads=("blockout",))


# --------------------------------------------------------------------------- general
def bin_scale(shapes: list, container=None, target_count: int = 30) -> float:
    """One scale factor for a whole source, so the bin holds on the order of 20-40 objects.

    Rule (documented in the README): :func:`packbench.build.sources.scale_for_bin` gives the
    largest extent ``e`` at which ``target_count`` objects of the source's median fill ratio
    occupy 40% of the bin; every object is multiplied by ``e / median(largest extent)``, so
    relative sizes within the source are kept. The factor is capped so that no object exceeds
    90% of the bin's smallest side. It is recorded per object (``scale``) in the manifest.
    """
    import numpy as np

    from packbench.build.sources import scale_for_bin
    from packbench.types import Container

    container = container or Container()
    good = [s for s in shapes if hasattr(s, "vertices")]
    if not good:
        return 1.0
    ext = np.array([float(np.ptp(np.asarray(s.vertices), axis=0).max()) for s in good])
    k = scale_for_bin(good, container, target_count) / float(np.median(ext))
    return float(min(k, 0.9 * min(container.size) / float(ext.max())))


def _scaled(shapes: list, k: float) -> list:
    from packbench.build.sources import rescale

    out = []
    for s in shapes:
        if hasattr(s, "vertices"):
            extent = float(np.ptp(np.asarray(s.vertices), axis=0).max()) if len(s.vertices) else 0.0
            out.append(rescale(s, extent * k) if extent > 0 and abs(k - 1) > 1e-12 else s)
        else:
            out.append(s)
    return out


def size_spread(shapes: list) -> float:
    """How far a source's sizes spread: 90th / 10th percentile of the objects' largest extents.

    The percentiles are taken on the logarithm, so one outlier barely moves it, and two objects
    100x apart give 40x.
    """
    ext = [float(np.ptp(np.asarray(s.vertices), axis=0).max()) for s in shapes if hasattr(s, "vertices")]
    logs = libm.log([e for e in ext if e > 0 and math.isfinite(e)])
    if len(logs) == 0:
        return 1.0
    lo, hi = np.percentile(logs, [10, 90])
    return libm.exp(float(hi - lo))


def _drawn_extent(seed: int, name: str, typical: float, cfg: PrepareConfig) -> float:
    """Largest extent (m) of one object under ``per_object`` scaling.

    Uniform in ``[draw_low, draw_high] * typical``, capped at 90% of the bin's smallest side.
    Seeded by ``seed`` and the name only, so an object's size does not depend on the others or
    ``--limit``.
    """
    rng = np.random.default_rng(int.from_bytes(hashlib.sha256(f"{seed}:scale:{name}".encode()).digest()[:8], "little"))
    return float(min(typical * rng.uniform(cfg.scale.draw_low, cfg.scale.draw_high), 0.9 * min(cfg.container.size)))


def scale_source(shapes: list, cfg: PrepareConfig, seed: int, where: str, sample: list | None = None,
                 log: Callable[[str], None] | None = None) -> tuple[list, dict]:
    """Size one source's objects for the bin by ``cfg.scale`` (the README's "Scale rule").

    Args:
        shapes: the source's shapes (rejected-input records pass through).
        cfg: the resolved prepare config (``scale``, ``container``).
        seed: seeds the per-object draws.
        where: the source, for the warning.
        sample: the shapes the rule's statistics come from (default: ``shapes``).
        log: receives the warning when ``auto`` picks ``per_object``, or when ``folder`` keeps
            a wide spread (default: stderr).

    Returns:
        the scaled shapes (``Shape.scale`` records each factor) and the source description's
        scale keys: ``scale_mode``, ``size_spread``, plus ``scale`` (the folder factor) or
        ``typical_extent_m`` (per_object).
    """
    from packbench.build.sources import rescale, scale_for_bin
    from packbench.types import Shape

    log = log or (lambda msg: print(msg, file=sys.stderr))
    good = [s for s in (shapes if sample is None else sample) if isinstance(s, Shape)]
    spread = size_spread(good)
    mode, limit = cfg.scale.mode, cfg.scale.max_spread
    if mode == "auto":
        mode = "per_object" if spread > limit else "folder"
        if mode == "per_object":
            log(f"warning: {where}: object sizes spread {spread:.0f}x (> scale.max_spread = {limit:g}; mixed units?): "
                "sizing each object for the bin on its own (scale.mode=per_object); "
                "--set scale.mode=folder keeps relative sizes")
    elif mode == "folder" and spread > limit:
        log(f"warning: {where}: object sizes spread {spread:.0f}x (> scale.max_spread = {limit:g}) under "
            f"scale.mode=folder: the smallest may end below scale.min_extent_m = {cfg.scale.min_extent_m:g} m "
            "and be rejected; --set scale.mode=per_object sizes each object on its own")
    desc: dict = {"scale_mode": mode, "size_spread": round(spread, 3)}
    if mode == "none" or not good:
        return list(shapes), desc
    if mode == "folder":
        k = bin_scale(good, cfg.container)
        return _scaled(shapes, k), {**desc, "scale": k}
    typical = scale_for_bin(good, cfg.container)  # fill ratios V/L^3 do not depend on the units
    out = [rescale(s, _drawn_extent(seed, s.name, typical, cfg)) if isinstance(s, Shape) else s for s in shapes]
    return out, {**desc, "typical_extent_m": typical}


def _read_folders(sources: list[Path], cfg: PrepareConfig, limit: int | None) -> list[tuple[Path, list]]:
    """``(folder, items)`` for each ``--source`` folder.

    ``limit`` counts inputs over all of them, in order, and files past it are not read.
    """
    import itertools

    from packbench.build import sources as src

    out, left = [], limit
    for root in sources:
        prefix = f"{Path(root).name}_" if len(sources) > 1 else ""
        items = src.FolderSource(root, name_prefix=prefix, max_file_bytes=cfg.source.max_file_bytes)
        got = list(items if left is None else itertools.islice(items, max(left, 0)))
        left = None if left is None else left - len(got)
        out.append((Path(root), got))
    return out


def _scaled_folders(sources: list[Path], limit: int | None, seed: int, cfg: PrepareConfig | None, log):
    """Every ``--source`` folder read and sized by its own scale rule, with descriptions."""
    from packbench.build.sources import readable

    cfg = cfg or PrepareConfig()
    shapes, desc = [], []
    for root, items in _read_folders(sources, cfg, limit):
        scaled, keys = scale_source(items, cfg, seed, f"--source {readable(root)}", log=log)
        shapes.extend(scaled)
        desc.append({"kind": "folder", "path": readable(root), **keys})
    return shapes, desc


def _general_shapes(sources: list[Path], limit: int | None, seed: int, cfg=None, log=None):
    from packbench.build import sources as src

    if sources:
        return _scaled_folders(sources, limit, seed, cfg, log)
    out, dropped = [], []
    for s in src.RandomUrdfsSource():
        reason = src.is_degenerate(s) if hasattr(s, "vertices") else None
        if reason:
            dropped.append(src.Rejected(s.name, s.provenance, f"degenerate: {reason}"))
        else:
            out.append(s)
        if limit is not None and len(out) >= max(limit, _SCALE_SAMPLE):
            break
    # The scale comes from the first objects only, so a --limit subset is scaled exactly like
    # the full set.
    sample = out[:_SCALE_SAMPLE]
    out = _limit(out, limit)
    kept = {s.name for s in out}
    dropped = [d for d in dropped if limit is None or d.name < max(kept)]
    scaled, keys = scale_source(out, cfg or PrepareConfig(), seed, "pybullet_data random_urdfs", sample, log)
    return scaled + dropped, [{"kind": "pybullet_data.random_urdfs", "licence": "Zlib", **keys}]


#: number of leading source objects the bin-scale rule looks at
_SCALE_SAMPLE = 100


def general_recipe() -> Recipe:
    """General: the user's real scans (``--source``), else pybullet_data's random_urdfs."""
    data = _yaml("general")
    return Recipe("general", 1, "daily-life objects: --source folders, default pybullet_data random_urdfs",
                  _general_shapes, data, _hints(data, {"dtheta": math.pi / 4}, "general"),
                  _sequence_generator(data, "general"), reads=("scale", "source"))


# --------------------------------------------------------------------------- kitchen
def _kitchen_shapes(sources: list[Path], limit: int | None, seed: int, cfg=None, log=None):
    from packbench.build import sources as src
    from packbench.build.procedural_kitchen import boards, bowls
    from packbench.types import Shape

    rng = np.random.default_rng(seed)
    if sources:  # the user's bowls (e.g. ShapeNet's): largest extent 8-18 cm, our bowls' rim diameters
        items = [s for _, got in _read_folders(sources, cfg or PrepareConfig(), None) for s in got]
        across = np.random.default_rng([seed, 1]).uniform(*_BOWL_ACROSS_M, size=len(items))
        bowl_shapes = [s if not isinstance(s, Shape) else _with_category(src.rescale(s, float(d)), "bowl")
                       for s, d in zip(items, across)]
    else:
        bowl_shapes = bowls(54, rng)
    # "Fruit": the 106 most compact objects of the General default (largest extent / smallest
    # extent closest to 1), each rescaled to a largest extent drawn in [4, 7] cm so it fits a bowl.
    fruit = [s for s in src.RandomUrdfsSource() if isinstance(s, Shape) and not src.is_degenerate(s)]
    fruit.sort(key=lambda s: (_elongation(s), s.name))
    sizes = rng.uniform(0.04, 0.07, size=106)
    fruit = [_with_category(src.rescale(s, float(e)), "fruit") for s, e in zip(fruit[:106], sizes)]
    board_shapes = boards(20, rng)
    if limit is not None and (limit < 3 or limit % 3):
        raise ValueError(f"--limit {limit}: the kitchen recipe takes the same number of bowls, boards and fruit, "
                         f"so --limit must be a multiple of 3 (e.g. {max(3, limit - limit % 3)})")
    n = None if limit is None else limit // 3
    shapes = _limit(bowl_shapes, n) + _limit(board_shapes, n) + _limit(fruit, n)
    bowl_desc = ({"kind": "procedural", "generator": "bowls"} if not sources else
                 {"kind": "folder", "role": "bowl", "largest_extent_m": list(_BOWL_ACROSS_M)})
    desc = [bowl_desc,
            {"kind": "procedural", "generator": "boards"}, {"kind": "pybullet_data.random_urdfs", "role": "fruit"}]
    return shapes, desc


#: largest extent of a Kitchen bowl, metres: the procedural bowls' rim diameters (radius 4-9 cm)
_BOWL_ACROSS_M = (0.08, 0.18)


def _elongation(shape) -> float:
    ext = np.sort(np.ptp(np.asarray(shape.vertices), axis=0))
    return float(ext[2] / max(ext[0], 1e-12))


def _with_category(shape, category: str):
    from dataclasses import replace

    return replace(shape, category=category)


def kitchen_recipe() -> Recipe:
    """Kitchen: bowls, boards and fruit, categorised for the category emitter."""
    data = _yaml("kitchen")
    return Recipe("kitchen", 1, "bowls, flat boards and small fruit-like objects (3 categories)",
                  _kitchen_shapes, data, _hints(data, {"dtheta": math.pi / 4}, "kitchen"),
                  _sequence_generator(data, "kitchen"), reads=("source",))


# --------------------------------------------------------------------------- abc
def _abc_shapes(sources: list[Path], limit: int | None, seed: int, cfg=None, log=None):
    from packbench.build.procedural_mech import mechanical_parts

    if sources:
        return _scaled_folders(sources, limit, seed, cfg, log)
    parts = mechanical_parts(120, np.random.default_rng(seed))
    scaled, keys = scale_source(_limit(parts, limit), cfg or PrepareConfig(), seed, "procedural mechanical_parts",
                                sample=parts, log=log)
    return scaled, [{"kind": "procedural", "generator": "mechanical_parts", **keys}]


def abc_recipe() -> Recipe:
    """ABC: the user's CAD parts (``--source``), else procedural mechanical parts."""
    data = _yaml("abc")
    return Recipe("abc", 1, "mechanical CAD parts: --source folders, default procedural CSG parts",
                  _abc_shapes, data, _hints(data, {"dtheta": math.pi / 4}, "abc"),
                  _sequence_generator(data, "abc"), reads=("scale", "source"))


# --------------------------------------------------------------------------- cut (known optimum)
def _cut_shapes(sources: list[Path], limit: int | None, seed: int, cfg=None, log=None):
    from dataclasses import asdict

    from packbench.build.cut import cut_shapes

    if sources:
        raise ValueError("the cut recipes are procedural and take no --source")
    cfg = cfg or PrepareConfig()
    if cfg.target_extent_m > 0:
        raise ValueError(f"target_extent_m {cfg.target_extent_m:g}: the cut recipes keep the pieces' sizes "
                         "(a rescaled piece no longer fits back into its solid)")
    return cut_shapes(cfg, limit), [{"kind": "procedural", "generator": f"cut.{cfg.cut.mode}", **asdict(cfg.cut)}]


def _cut_finish(out: Path, cfg: PrepareConfig, log=None):
    from packbench.build.certificate import build_instances

    return build_instances(out, cfg, log)


def cut_recipe(name: str = "cut") -> Recipe:
    """Known-optimum instances (``recipes/<name>.yaml``): a solid filling ``cut.fill`` of the bin, cut into pieces.

    ``--limit`` counts instances. After the pipeline, :func:`packbench.build.certificate.build_instances`
    writes each instance's sequence and certificate into the dataset folder.
    """
    import dataclasses

    from packbench.config import CutConfig

    data = _yaml(name)
    # read from the file, not a built config: describing a recipe validates nothing
    c = {f.name: f.default for f in dataclasses.fields(CutConfig)} | (data.get("prepare", {}).get("cut") or {})
    return Recipe(name, 1, f"known optimum: {c['n_instances']} solids cut into {c['n_pieces']} {c['mode']} pieces",
                  _cut_shapes, data, _hints(data, {"dtheta": math.pi / 4}, name), _sequence_generator(data, name),
                  finish=_cut_finish, reads=("cut",))


def cut16_recipe() -> Recipe:
    """16 Voronoi pieces per solid (convex)."""
    return cut_recipe("cut16")


def cut32_recipe() -> Recipe:
    """32 Voronoi pieces per solid (convex)."""
    return cut_recipe("cut32")


def jigsaw16_recipe() -> Recipe:
    """16 jigsaw pieces per solid (non-convex: Voronoi cells exchanging tabs)."""
    return cut_recipe("jigsaw16")


def get_recipe(name: str) -> Recipe:
    """Look a recipe up by name or versioned id (lists the known ones when unknown)."""
    from packbench.registry import datasets

    return datasets.make(name)
