"""Fixtures shared by every test package."""

import pytest
import torch


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread: two on the loaded 2-core machine can be 10x slower than one (measured in
    docs/ARCHITECTURE.md); the previous setting is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
