"""Shared fixtures for the policy tests: one torch thread (robust on a shared 2-core CPU)."""

import pytest


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    yield
