"""Shared fixtures: every test gets its own PACKBENCH_HOME (after Minari's conftest)."""

import pytest


@pytest.fixture(autouse=True)
def _packbench_home(tmp_path, monkeypatch):
    home = tmp_path / "packbench_home"
    monkeypatch.setenv("PACKBENCH_HOME", str(home))
    return home
