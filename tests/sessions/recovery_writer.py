"""A writer process for the recovery tests: records into a session, then waits to be told more or killed.

Usage: python recovery_writer.py ROOT SESSION_ID STEPS [--debris]. It opens the store, opens a trial
(or continues the open one), records STEPS synthetic steps and prints "ready PID". With ``--debris`` it
first leaves what a kill between a blob's rename and its commit leaves: the next step's blob without
its row, and a temporary file. Then each line "step" on stdin records one more step and prints
"done T S"; end of input closes the store cleanly and exits.
"""

from __future__ import annotations

import os
import sys

from hardware.files import atomic_write
from sessions.codec import npz_bytes, observation_arrays
from sessions.store import SQLiteSessionStore
from sessions.synthetic import synthetic_step


def step_for(trial: int, index: int):
    return synthetic_step("rope", trial, index, seed=11, n_points=200)


def main() -> None:
    root, sid, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    store = SQLiteSessionStore(root)
    rp = store.resume(sid)
    if not rp.trial_open:
        store.start_trial(sid, seed=rp.trial)
        rp = store.resume(sid)
    trial, step = rp.trial, rp.step
    for _ in range(n):
        store.record_step(sid, step_for(trial, step))
        step += 1
    if "--debris" in sys.argv:
        folder = store.root / "blobs" / sid
        atomic_write(folder / f"t{trial:04d}-s{step:04d}.npz", npz_bytes(observation_arrays(step_for(trial, step).observation)))
        (folder / f".t{trial:04d}-s{step:04d}.npz.tmp-{os.getpid()}-0badf00d").write_bytes(b"half a blob")
    print(f"ready {os.getpid()}", flush=True)
    for line in sys.stdin:
        if line.strip() == "step":
            store.record_step(sid, step_for(trial, step))
            print(f"done {trial} {step}", flush=True)
            step += 1
    store.close()


if __name__ == "__main__":
    main()
