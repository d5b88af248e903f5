"""Fixtures and hooks shared by every test package."""

import os

import pytest
import torch

from tests.waiting import slowdown

FULL_ENV = "DEFORMPAM_TEST_FULL"

# `make test` runs the suite in one pytest-xdist worker per core. Each worker then gets one torch
# thread: two workers with two threads each on two cores oversubscribe them, and torch's thread pool
# is up to 10x slower then (docs/decisions/0008-torch-thread-policy.md). A plain `pytest` keeps torch's own choice.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
    os.environ.setdefault("DEFORMPAM_THREADS", "1")  # and a CLI main() run in-process keeps it (console.runtime.threads)


def pytest_addoption(parser):
    parser.addoption("--full", action="store_true",
                     help=f"also run the full-size versions of the count-sized heavy tests (or {FULL_ENV}=1)")


def pytest_configure(config):
    config.addinivalue_line("markers", "full: the full-size version of a count-sized heavy test (skipped unless "
                            f"--full or {FULL_ENV}=1; 'make test-full' runs them)")


def pytest_collection_modifyitems(config, items):
    """Skip the full-size tests unless asked for, and scale every pytest-timeout by the slowdown factor
    (tests/waiting.py): a timeout is a safety net against hangs, never a speed assertion."""
    full = config.getoption("--full") or os.environ.get(FULL_ENV) == "1"
    factor = slowdown()
    default = config.getoption("timeout", None) or config.getini("timeout")
    for item in items:
        if item.get_closest_marker("full") and not full:
            item.add_marker(pytest.mark.skip(reason=f"full-size version: run with --full or {FULL_ENV}=1"))
        if factor == 1.0:
            continue
        mark = item.get_closest_marker("timeout")
        base = (mark.args[0] if mark.args else mark.kwargs.get("timeout")) if mark else default
        if base:
            item.add_marker(pytest.mark.timeout(float(base) * factor), append=False)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread: two on the loaded 2-core machine can be 10x slower than one (measured in
    docs/decisions/0008-torch-thread-policy.md); the previous setting is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
