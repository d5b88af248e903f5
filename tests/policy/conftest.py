"""Shared fixtures for the policy tests: one torch thread (robust on a shared 2-core CPU), tiny models."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Two threads on a loaded 2-core machine can be 10x slower than one (measured); restore afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
