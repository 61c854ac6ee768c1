"""Fixtures of the dataset tests."""

import shutil

import pytest


@pytest.fixture()
def copy(blockout_dataset, tmp_path):
    """A private copy of the session's BlockOut build (work folder included), safe to tamper with."""
    dst = tmp_path / "blockout-v2"
    shutil.copytree(blockout_dataset.root, dst)
    return dst
