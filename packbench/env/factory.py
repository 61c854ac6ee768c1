"""Build environment configs and sequence generators for a prepared dataset."""

from __future__ import annotations

from packbench.config import EnvConfig, with_overrides
from packbench.datasets.sequences import CategoryGenerator, SequenceGenerator, UniformGenerator
from packbench.datasets.store import PreparedDataset

__all__ = ["env_config_for", "make_generator"]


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


def make_generator(dataset: PreparedDataset, name: str | None = None, **kwargs) -> tuple[SequenceGenerator, str]:
    """The dataset's sequence generator and its id, ``(generator, id)``.

    ``uniform`` or ``category`` (default: category when every object has a category, as Kitchen
    does; uniform otherwise).
    """
    if name is None:
        name = "category" if dataset.objects and all(o.category for o in dataset.objects) else "uniform"
    common = dict(container=dataset.container, dataset=dataset.name, **kwargs)
    if name in ("uniform", "uniform-v0"):
        return UniformGenerator(dataset.objects, **common), "uniform-v0"
    if name in ("category", "category-v0"):
        return CategoryGenerator(dataset.objects, **common), "category-v0"
    raise ValueError(f"unknown generator {name!r}; known: uniform, category")
