"""Fixtures shared by the Textual app's tests."""

import pytest

from console.runtime.wiring import build_cell_loop
from tests.console.tui.test_app import ExpertProposer


@pytest.fixture
def setup(store):
    """The rope cell in guided mode with the expert proposing (a file may override it with its own)."""
    st = build_cell_loop("rope", store, "guided", seed=1)
    st.loop.proposer = ExpertProposer(st.sim)
    yield st
    st.close()
