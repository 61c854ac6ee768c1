"""Fixtures of the learned-policy tests."""

import pytest


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """The machine's cores are shared: intra-op threads would only contend (10x slower)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
