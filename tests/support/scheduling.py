"""SVT-AV1 (LeRobot's default video codec) run as root moves the thread that opens an encoder
to SCHED_FIFO priority 99, and every thread and process that thread starts afterwards inherits
it. A real-time test worker then starves everything else on the machine: a CI run as root
stalled 30 minutes at a load of 60 (a Ray cluster and an ingest pool started from such a
worker), and three tests timed out. Where a test encodes AV1 on its own thread it restores
the policy; `conftest.py` fails any test that leaves its thread real-time."""
from __future__ import annotations

import os
from contextlib import contextmanager


def policy() -> tuple[int, int]:
    """The calling thread's (scheduling policy, priority)."""
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def restore(saved: tuple[int, int]) -> None:
    if policy() != saved:
        os.sched_setscheduler(0, saved[0], os.sched_param(saved[1]))


@contextmanager
def kept_scheduling():
    """Gives the calling thread back the scheduling policy it had before the block."""
    saved = policy()
    try:
        yield
    finally:
        restore(saved)
