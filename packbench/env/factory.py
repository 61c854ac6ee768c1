"""Build environment configs, packing cores and sequence generators for a prepared dataset."""

from __future__ import annotations

from packbench.config import EnvConfig, ShapeSplitConfig, with_overrides
from packbench.datasets.sequences import CategoryGenerator, SequenceGenerator, UniformGenerator, select_shapes
from packbench.datasets.store import PreparedDataset, load_dataset
from packbench.env.core import PackingCore

__all__ = ["env_config_for", "make_core", "make_generator"]


def env_config_for(dataset: PreparedDataset, overrides: dict | None = None) -> EnvConfig:
    """EnvConfig for ``dataset``: its container and recipe hints, then ``overrides``.

    Hints are EnvConfig fields stored in the manifest by the recipe: BlockOut's
    ``{"dtheta": π/2}`` (axis-aligned set, docs/method/candidates.md); General's ``{"dtheta": π/4, "dg": 1}``
    (docs/method/protocol.md: a finer FLB grid is the one finer setting that helps; +0.76 ± 0.42 points for
    ``ours`` on 200 validation sequences, at ~3× the decision time). An unknown hint is a
    ConfigError naming the key.
    """
    base = {"container": dataset.container.to_list(), **dataset.env_hints}
    return with_overrides(with_overrides(EnvConfig(), base), overrides or {})


def make_core(dataset: str | PreparedDataset, env_overrides: dict | None = None) -> PackingCore:
    """A :class:`~packbench.env.core.PackingCore` on ``dataset`` with :func:`env_config_for`'s config.

    The one set-up of every process that plays episodes (benchmark and tuning workers, Ray
    actors): they receive the dataset's name or folder and the overrides, not the objects.

    Args:
        dataset: a prepared dataset, or its name / folder (loaded and checked).
        env_overrides: EnvConfig overrides (nested dict), as for :func:`env_config_for`.
    """
    ds = dataset if isinstance(dataset, PreparedDataset) else load_dataset(dataset)
    return PackingCore(ds, env_config_for(ds, env_overrides))


def make_generator(dataset: PreparedDataset, name: str | None = None, shapes: ShapeSplitConfig | None = None,
                   **kwargs) -> tuple[SequenceGenerator, str]:
    """The dataset's sequence generator and its id, ``(generator, id)``.

    Args:
        dataset: the prepared dataset.
        name: ``uniform`` or ``category`` (optionally ``-v0``); None: the dataset's own,
            :attr:`~packbench.datasets.store.PreparedDataset.sequence_generator` (its recipe's
            ``sequences.generator``: category for Kitchen, uniform for the others).
        shapes: the shape subset to draw from (the environment's ``shapes``); None = all shapes.
        **kwargs: passed to the generator (e.g. ``margin``).

    Raises:
        ValueError: an unknown generator name, or an empty shape subset.
    """
    if name is None:
        name = dataset.sequence_generator
    objects = select_shapes(dataset, shapes) if shapes is not None else list(dataset.objects)
    common = dict(container=dataset.container, dataset=dataset.name, **kwargs)
    if name in ("uniform", "uniform-v0"):
        return UniformGenerator(objects, **common), "uniform-v0"
    if name in ("category", "category-v0"):
        return CategoryGenerator(objects, **common), "category-v0"
    raise ValueError(f"unknown generator {name!r}; known: uniform, category")
