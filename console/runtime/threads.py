"""How many torch threads this process uses, and how idle OpenMP threads wait.

On a small shared machine torch's default (one thread per core, OpenMP threads spinning between
parallel regions) collapses when another process keeps a core busy: every parallel region waits for
the thread that shares its core, often a whole scheduler time slice. Measured on the 2-core machine
(docs/BENCHMARKS.md "Busy machine"): the decision several times slower with two threads than with
one. The policy here gives each run the cores that are free when it starts, and makes idle threads
sleep (``OMP_WAIT_POLICY=PASSIVE``) so a waiting thread never takes a busy core's time.

The wait policy is read once, when torch's OpenMP runtime loads, so ``prepare_openmp`` runs at the
top of the command line before anything imports torch; the thread count can be set at any time.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

from hardware.errors import UsageError
from hardware.host import usable_cores

#: Environment variable that fixes the thread count for every deformpam program (like --threads).
THREADS_ENV = "DEFORMPAM_THREADS"


@dataclass(frozen=True)
class ThreadChoice:
    """threads: torch intra-op threads to use; cores: CPUs this process may run on; others_busy: the
    number of cores the rest of the machine kept busy when chosen (0 when not sampled); why: one line for logs and benches."""

    threads: int
    cores: int
    others_busy: float
    why: str

    def to_dict(self) -> dict[str, object]:
        return {"threads": self.threads, "cores": self.cores, "others_busy": round(self.others_busy, 2),
                "why": self.why, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "")}


def prepare_openmp() -> bool:
    """Make idle OpenMP threads sleep instead of spinning, unless the user chose a policy. Returns
    whether the setting can still take effect (False when torch was already imported)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return "torch" not in sys.modules


def _cpu_jiffies() -> tuple[int, int]:
    """(busy, total) clock ticks of the whole machine since boot, from /proc/stat's first line."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def _own_ticks() -> int:
    """This process's user + system clock ticks (all its threads)."""
    with open("/proc/self/stat") as f:
        after_name = f.read().rsplit(")", 1)[1].split()
    return int(after_name[11]) + int(after_name[12])  # utime, stime (fields 14 and 15)


def others_busy_cores(window_s: float = 0.3) -> float:
    """How many cores the rest of the machine keeps busy now, sampled over ``window_s`` from /proc
    (the load average lags by a minute: a job that just started would be missed). Falls back to
    the 1-minute load average where /proc is not there."""
    try:
        b0, t0 = _cpu_jiffies()
        o0 = _own_ticks()
        time.sleep(window_s)
        b1, t1 = _cpu_jiffies()
        o1 = _own_ticks()
    except (OSError, ValueError, IndexError):
        try:
            return os.getloadavg()[0]
        except OSError:
            return 0.0
    total = max(1, t1 - t0)
    ncpu = os.cpu_count() or 1
    return max(0.0, (b1 - b0 - (o1 - o0)) / total * ncpu)


#: What a run mostly does: "compute" (training, data collection: large tensors that intra-op threads
#: split well) or "decide" (the step loop: chains of small operations, docs/decisions/0085).
WORKLOADS = ("compute", "decide")


def choose_threads(requested: int | None = None, *, cores: int | None = None, load: float | None = None,
                   workload: str = "compute") -> ThreadChoice:
    """The thread count for this run: ``requested`` (a --threads option) wins, then $DEFORMPAM_THREADS,
    else for ``workload="compute"`` one thread per core that the rest of the machine leaves free (at
    least one), for ``"decide"`` one: a decision's operations are too small for torch to split, a
    second intra-op thread only adds hand-offs (measured ×1.2 slower), and the implicit reward runs its
    two models side by side on two threads of its own instead. ``load``: how many cores other
    processes keep busy (default: sampled now, ``others_busy_cores``)."""
    if workload not in WORKLOADS:
        raise ValueError(f"workload must be one of {WORKLOADS}, got {workload!r}")
    cores = usable_cores() if cores is None else max(1, cores)
    if requested is not None or os.environ.get(THREADS_ENV, "").strip() or workload == "decide":
        others = 0.0 if load is None else load  # an explicit choice needs no sampling
    else:
        others = others_busy_cores() if load is None else max(0.0, load)
    if requested is not None:
        if requested < 1:
            raise UsageError(f"--threads must be at least 1, got {requested}")
        return ThreadChoice(requested, cores, others, f"{requested} as asked")
    env = os.environ.get(THREADS_ENV, "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise UsageError(f"${THREADS_ENV} must be a whole number of threads, got {env!r}") from None
        if n < 1:
            raise UsageError(f"${THREADS_ENV} must be at least 1, got {n}")
        return ThreadChoice(n, cores, others, f"{n} from ${THREADS_ENV}")
    if workload == "decide":
        return ThreadChoice(1, cores, others, "1 for the decision loop: its operations are too small to split; "
                                              "the reward's two models run side by side instead")
    busy = min(cores, math.floor(others + 0.5))  # cores other work keeps busy, rounded to the nearest
    n = max(1, cores - busy)
    why = (f"{n} of {cores} cores: the rest of the machine keeps about {busy} busy (load {others:.1f})" if busy
           else f"{n}: one per core, the machine is quiet (load {others:.1f})")
    return ThreadChoice(n, cores, others, why)


def apply_threads(choice: ThreadChoice) -> ThreadChoice:
    """Set torch's intra-op thread count to the choice (imports torch)."""
    import torch  # deferred: choosing is cheap, torch is not

    torch.set_num_threads(choice.threads)
    return choice


def add_threads_option(parser, workload: str = "compute") -> None:
    """The ``--threads`` option of a command that runs torch, and the workload its default follows
    (``console.cli.main`` applies the choice before the command runs)."""
    if workload not in WORKLOADS:
        raise ValueError(f"workload must be one of {WORKLOADS}, got {workload!r}")
    default = ("1 for the decision loop" if workload == "decide"
               else "one per core that other work leaves free")
    parser.add_argument("--threads", type=int, default=None,
                        help=f"torch intra-op threads (default: {default}; or ${THREADS_ENV})")
    parser.set_defaults(workload=workload)
