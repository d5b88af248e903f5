"""Shared fixtures of the console tests."""

import pytest

from sessions import open_store


@pytest.fixture
def store(tmp_path):
    """A fresh session store in the test's own folder."""
    s = open_store(tmp_path / "sessions")
    yield s
    s.close()
