"""Crash safety: a writer killed with SIGKILL at random moments loses at most the step in flight.

Each round forks a writer (from a pre-imported parent, so rounds are cheap) that resumes the session
and records steps as fast as it can, and kills it at a random moment: mostly mid-recording, sometimes
while it is still opening the store. After every kill the store must open, every step the writer
reported as committed must be there, every stored step must be complete and identical to what was
recorded, and recording resumes at the next step.

The moments follow the writer's progress, not the clock: a mid-recording round waits until the
writer has reported k commits (k random), then kills it a random fraction of one of its own steps
later, inside the step in flight. A slow machine thus tests the same thing, only more slowly.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hardware.files import TEMP_MARK
from sessions import SQLiteSessionStore, StepKey
from tests.sessions.conftest import assert_same_step
from tests.sessions.crash_writer import aux_for, expected_step
from tests.waiting import deadline

ROOT = Path(__file__).resolve().parents[2]
WRITER = Path(__file__).with_name("crash_writer.py")
PER_TRIAL = 6
ROUNDS = 24
COMMITS = (1, 4)  # a mid-recording round kills after k commits, k drawn from this range (inclusive)


def _check_store(root: Path, sid: str, committed: set, revised: set, checked: set) -> int:
    with SQLiteSessionStore(root) as store:
        assert store.verify(sid) == []
        keys = [(s.key.trial, s.key.index) for s in store.steps(sid)]
        trials = store.trials(sid)
        # Contiguous: trials 0..n-1, each with steps 0..k-1; only the last trial may be open.
        assert [t.index for t in trials] == list(range(len(trials)))
        assert all(not t.is_open for t in trials[:-1])
        for t in trials:
            idx = [i for (tt, i) in keys if tt == t.index]
            assert idx == list(range(len(idx)))
            if not t.is_open:  # ended by its writer, or interrupted: the kill left it open (issue 13)
                assert len(idx) == PER_TRIAL or t.outcome == "interrupted"
        assert committed <= set(keys), f"committed steps lost: {sorted(committed - set(keys))}"
        for t, i in keys:
            key = StepKey(sid, t, i)
            hist = store.annotation_history(key, "stage1")
            assert [h.revision for h in hist] == list(range(1, len(hist) + 1))
            if (t, i) in revised:
                assert len(hist) == 2
            if len(hist) == 2:
                np.testing.assert_array_equal(hist[1].value.auxiliary[-1].points, aux_for(t, i, 2)[0].points)
            if (t, i) in checked:
                continue
            want = expected_step(t, i)
            assert_same_step(store.read_step(key).record, want, annotations=False)
            np.testing.assert_array_equal(hist[0].value.a0.points, want.stage1.a0.points)
            checked.add((t, i))
        rp = store.resume(sid)
        if trials and trials[-1].is_open:
            assert (rp.trial, rp.step) == (trials[-1].index, sum(1 for tt, _ in keys if tt == trials[-1].index))
        return len(keys)


def _wait_for(path: Path, prefix: str, count: int = 1) -> None:
    """Wait until the writer's log has ``count`` lines starting with ``prefix`` (a hang fails)."""
    end = time.monotonic() + deadline(120)
    while time.monotonic() < end:
        if path.exists() and sum(ln.startswith(prefix) for ln in path.read_text().splitlines()) >= count:
            return
        time.sleep(0.002)
    raise AssertionError(f"writer never logged {count} x {prefix!r}")


@pytest.mark.timeout(600)
def test_sigkill_at_random_moments_loses_at_most_the_step_in_flight(tmp_path):
    rng = np.random.default_rng(2024)
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as store:
        sid = store.create_session("rope", "ranking", "crash-test").id
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    zygote = subprocess.Popen([sys.executable, str(WRITER), str(root), sid, str(PER_TRIAL)], cwd=ROOT, env=env,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    committed: set = set()
    revised: set = set()
    checked: set = set()
    counts, mid_write, least = [], 0, 0
    try:
        assert zygote.stdout.readline().strip() == "zygote ready"
        for rnd in range(ROUNDS):
            log = tmp_path / f"writer-{rnd}.log"
            zygote.stdin.write(f"fork {log}\n")
            zygote.stdin.flush()
            pid = int(zygote.stdout.readline())
            if rnd % 6 == 5:  # now and then, while the writer is still opening the store
                time.sleep(rng.uniform(0.0, 0.02))
            else:
                _wait_for(log, "ready")
                t_ready, k = time.monotonic(), int(rng.integers(COMMITS[0], COMMITS[1] + 1))
                _wait_for(log, "step ", k)
                per_step = (time.monotonic() - t_ready) / k  # this writer's own pace, on this machine
                time.sleep(rng.uniform(0.0, 1.0) * per_step)
                mid_write += 1
                least += k
            os.kill(pid, signal.SIGKILL)
            status = zygote.stdout.readline().split()
            assert status[0] == "exited" and os.WIFSIGNALED(int(status[1])), f"writer died on its own: {status}"
            assert os.WTERMSIG(int(status[1])) == signal.SIGKILL
            for line in (log.read_text() if log.exists() else "").splitlines():
                parts = line.split()
                if parts[0] == "step":
                    committed.add((int(parts[1]), int(parts[2])))
                elif parts[0] == "rev":
                    revised.add((int(parts[1]), int(parts[2])))
            counts.append(_check_store(root, sid, committed, revised, checked))
    finally:
        zygote.stdin.close()
        zygote.wait(timeout=deadline(60))
    assert mid_write >= 20 and least >= 40  # the seeded draws: enough commits for trials to end and restart
    assert counts[-1] >= least, f"fewer steps stored than the writers reported: {counts}"
    # After the last kill, recording continues at the next step and crash leftovers are gone.
    with SQLiteSessionStore(root) as store:
        rp = store.resume(sid)
        if not rp.trial_open:
            store.start_trial(sid, seed=rp.trial)
            rp = store.resume(sid)
        store.record_step(sid, expected_step(rp.trial, rp.step))
        assert store.verify(sid) == []
        assert not [p for p in (root / "blobs" / sid).iterdir() if TEMP_MARK in p.name]
