"""Writer processes for the crash test, forked from a pre-imported parent so each starts in milliseconds.

Usage: python crash_writer.py ROOT SESSION_ID STEPS_PER_TRIAL. The parent prints "zygote ready", then
for each line "fork LOGFILE" on stdin it forks a writer, prints the writer's pid, waits for it and
prints "exited STATUS". A writer opens the store, appends "ready" to LOGFILE, then records synthetic
steps (and annotation revisions) forever, appending "step T S" / "rev T S N" after each commit; the
test kills it with SIGKILL at a random moment.
"""

from __future__ import annotations

import os
import sys
import traceback

from sessions.records import StepKey
from sessions.store import SQLiteSessionStore
from sessions.synthetic import synthetic_step


def aux_for(trial: int, index: int, rev: int):
    """The auxiliary actions revision ``rev`` appends: regenerable by the test."""
    return synthetic_step("rope", trial, index, seed=1000 + rev, n_points=1, n_candidates=0, n_auxiliary=1).stage1.auxiliary


def expected_step(trial: int, index: int):
    return synthetic_step("rope", trial, index, seed=5, n_auxiliary=3, with_frame=index % 4 == 0)


def write_forever(root: str, sid: str, per_trial: int, log_fd: int) -> None:
    def log(line: str) -> None:  # a write() survives SIGKILL (page cache), no flush needed
        os.write(log_fd, (line + "\n").encode())

    store = SQLiteSessionStore(root)
    log("ready")
    while True:
        rp = store.resume(sid)
        if not rp.trial_open:
            store.start_trial(sid, seed=rp.trial)
            continue
        if rp.step >= per_trial:
            store.end_trial(sid, rp.trial, "max_steps")
            continue
        store.record_step(sid, expected_step(rp.trial, rp.step))
        log(f"step {rp.trial} {rp.step}")
        if rp.step % 2 == 0:  # an offline-style revision right after the step
            rev = store.add_auxiliary(StepKey(sid, rp.trial, rp.step), aux_for(rp.trial, rp.step, 2))
            log(f"rev {rp.trial} {rp.step} {rev.revision}")


def main() -> None:
    root, sid, per_trial = sys.argv[1], sys.argv[2], int(sys.argv[3])
    print("zygote ready", flush=True)
    for line in sys.stdin:
        cmd, _, arg = line.strip().partition(" ")
        if cmd != "fork":
            break
        fd = os.open(arg, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        pid = os.fork()
        if pid == 0:
            try:
                write_forever(root, sid, per_trial, fd)
            except BaseException:
                traceback.print_exc()
            finally:
                os._exit(1)
        os.close(fd)
        print(pid, flush=True)
        _, status = os.waitpid(pid, 0)
        print(f"exited {status}", flush=True)


if __name__ == "__main__":
    main()
