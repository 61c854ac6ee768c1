"""Shared fixtures: every test gets its own PACKBENCH_HOME (after Minari's conftest)."""

import pytest


@pytest.fixture(autouse=True)
def _packbench_home(tmp_path, monkeypatch):
    home = tmp_path / "packbench_home"
    monkeypatch.setenv("PACKBENCH_HOME", str(home))
    return home


@pytest.fixture(scope="session")
def blockout_dataset(tmp_path_factory):
    """The real BlockOut dataset, prepared once per test session (in-process, cached stages)."""
    import os

    from packbench.build.catalog import get_recipe
    from packbench.build.prepare import prepare_dataset
    from packbench.datasets.store import load_dataset

    home = tmp_path_factory.mktemp("blockout_home")
    old = os.environ.get("PACKBENCH_HOME")
    os.environ["PACKBENCH_HOME"] = str(home)
    try:
        recipe = get_recipe("blockout")
        shapes, sources = recipe.shapes([], None, 0)
        out = home / "datasets" / recipe.id
        prepare_dataset(shapes, out, recipe.prepare_config(), name=recipe.name, sources=sources,
                        env_hints=recipe.env_hints, workers=0, progress=False)
    finally:
        if old is None:
            os.environ.pop("PACKBENCH_HOME", None)
        else:
            os.environ["PACKBENCH_HOME"] = old
    return load_dataset(out)


@pytest.fixture(scope="session")
def cut_dataset(tmp_path_factory):
    """A tiny known-optimum dataset (2 solids of 4 Voronoi pieces), prepared once per session.

    Returns ``(dataset, prepare config, instance report)``.
    """
    import os

    from packbench.build.catalog import get_recipe
    from packbench.build.certificate import build_instances
    from packbench.build.prepare import prepare_dataset
    from packbench.datasets.store import load_dataset

    home = tmp_path_factory.mktemp("cut_home")
    old = os.environ.get("PACKBENCH_HOME")
    os.environ["PACKBENCH_HOME"] = str(home)
    try:
        recipe = get_recipe("cut")
        cfg = recipe.prepare_config({"cut": {"n_pieces": 4, "n_instances": 2, "fill": 0.5}})
        shapes, sources = recipe.shapes([], None, cfg.seed, cfg)
        out = home / "datasets" / recipe.id
        prepare_dataset(shapes, out, cfg, name=recipe.name, sources=sources, env_hints=recipe.env_hints,
                        workers=0, progress=False)
        report = build_instances(out, cfg)
    finally:
        if old is None:
            os.environ.pop("PACKBENCH_HOME", None)
        else:
            os.environ["PACKBENCH_HOME"] = old
    return load_dataset(out), cfg, report
