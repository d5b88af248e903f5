"""The console app does more with the store than its loop records (targets, mode switches, the review):
it takes the loop's store as the whole ``SessionStore`` and says so when the loop holds less."""

from __future__ import annotations

import dataclasses

import pytest

from console.tui.app import ConsoleApp
from sessions import TrialRecorder
from tests.sessions.narrowed import Narrowed


def test_the_console_uses_the_loops_whole_store(setup, store):
    assert ConsoleApp(setup.loop).store is store


def test_the_console_refuses_a_loop_that_holds_only_a_trial_recorder(setup, store):
    loop = dataclasses.replace(setup.loop, store=Narrowed(store, TrialRecorder))
    with pytest.raises(ValueError, match="needs the loop's whole session store.*got Narrowed"):
        ConsoleApp(loop)
