"""The torch thread policy: one thread per core that other work leaves free, idle threads asleep."""

import os
import subprocess
import sys

import pytest

from console.runtime.threads import (
    THREADS_ENV,
    choose_threads,
    others_busy_cores,
    prepare_openmp,
    usable_cores,
)


def test_an_asked_count_wins_and_needs_no_sampling(monkeypatch):
    monkeypatch.setenv(THREADS_ENV, "3")
    c = choose_threads(2, cores=8)
    assert c.threads == 2 and "as asked" in c.why


def test_the_environment_fixes_the_count(monkeypatch):
    monkeypatch.setenv(THREADS_ENV, "3")
    assert choose_threads(cores=8, load=7.0).threads == 3


@pytest.mark.parametrize("cores, load, threads", [(2, 0.0, 2), (2, 0.4, 2), (2, 0.6, 1), (2, 1.0, 1), (2, 5.0, 1),
                                                  (8, 3.4, 5), (8, 0.0, 8), (1, 0.0, 1)])
def test_one_thread_per_free_core_and_never_none(monkeypatch, cores, load, threads):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    c = choose_threads(cores=cores, load=load)
    assert c.threads == threads and c.cores == cores and c.others_busy == load


@pytest.mark.parametrize("bad", ["0", "-1", "two"])
def test_a_bad_environment_value_is_named(monkeypatch, bad):
    monkeypatch.setenv(THREADS_ENV, bad)
    with pytest.raises(ValueError, match=THREADS_ENV):
        choose_threads(cores=2, load=0.0)


def test_a_bad_option_is_named():
    with pytest.raises(ValueError, match="--threads"):
        choose_threads(0)


def test_the_wait_policy_is_set_unless_the_user_chose_one(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    prepare_openmp()
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    assert prepare_openmp() is False  # torch is loaded in this process: the policy can no longer change
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


def test_a_spinning_process_is_seen_as_a_busy_core():
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        assert others_busy_cores(window_s=0.5) >= 0.5
    finally:
        spin.kill()
        spin.wait(timeout=30)


def test_usable_cores_is_the_affinity_mask():
    assert 1 <= usable_cores() <= (os.cpu_count() or 1)


def test_the_decision_loop_takes_one_thread_unless_told_otherwise(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    for cores, load in ((2, 0.0), (8, 0.0), (2, 5.0)):
        c = choose_threads(cores=cores, load=load, workload="decide")
        assert c.threads == 1 and "decision loop" in c.why
    assert choose_threads(2, cores=8, workload="decide").threads == 2
    monkeypatch.setenv(THREADS_ENV, "3")
    assert choose_threads(cores=8, workload="decide").threads == 3
    with pytest.raises(ValueError, match="workload"):
        choose_threads(cores=2, load=0.0, workload="fast")


def test_the_console_commands_decide_and_the_training_commands_compute():
    from console.cli import build_parser

    parser = build_parser()
    workloads = {argv[0] + (" " + argv[1] if argv[0] == "bench" else ""): parser.parse_args(argv).workload
                 for argv in (["demo"], ["run", "--task", "rope", "--mode", "guided"], ["bench", "perf"], ["bench", "policy"], ["train", "sl", "--task", "rope",
                              "--data", "d", "--out", "o"], ["experiment", "--task", "rope"])}
    assert workloads == {"demo": "decide", "run": "decide", "bench perf": "decide", "bench policy": "compute",
                         "train": "compute", "experiment": "compute"}
