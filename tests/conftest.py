"""Shared by the whole suite."""

import pytest
import torch


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny ops on one thread: a second OpenMP thread only adds synchronisation (and is catastrophic on a loaded
    2-core box), and separate processes then compute bit-identical results."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
