"""Which cores the tests run on: each xdist worker on a core of its own, and a way back to all of
them for a test that stands for a user's machine of several cores."""

from __future__ import annotations

import os
from contextlib import contextmanager

# The cores this test session was given, read before any worker is pinned to one of them.
ALL_CORES = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def pin_xdist_worker() -> None:
    """Put this xdist worker on its own share of the cores (one each on the 2-core CI machine),
    where there are at least as many cores as workers. What runs in it (and the processes it
    starts) then sizes itself to that share, instead of every worker starting a process or thread
    per core of the machine and all of them fighting over the cores: on the CI machine the
    simulator's second process, SimpleCNN's process beside the demo's TipNet and prepare's decoder
    threads cost CPU time and bought no speed there."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if worker.startswith("gw") and ALL_CORES and 0 < count <= len(ALL_CORES):
        share = len(ALL_CORES) // count
        k = int(worker[2:]) % count
        os.sched_setaffinity(0, set(ALL_CORES[k * share:(k + 1) * share]))


@contextmanager
def on_all_cores():
    """Run the block on every core the session was given (as a user's machine of several cores
    runs it), then return to this worker's own."""
    if not ALL_CORES:
        yield
        return
    mine = os.sched_getaffinity(0)
    os.sched_setaffinity(0, set(ALL_CORES))
    try:
        yield
    finally:
        os.sched_setaffinity(0, mine)
