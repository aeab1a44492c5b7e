"""Few malloc arenas: the fix for memory that grows with a long recording's threads.

glibc gives each thread that allocates its own arena (up to 8 per core). The JPEG decode
pool, the read-ahead thread and one encoder thread per camera each churn through frame-sized
buffers, and the freed space stays fragmented across arenas: a 10-minute ingest climbed to
1.6 GB RSS with the default, and stays flat at 1.24 GB with two arenas
(`benchmarks/memory.py`, benchmarks/results/memory.json). Processes started from here
(ingest workers, Ray workers) read MALLOC_ARENA_MAX at start; this one is told by mallopt.
"""
from __future__ import annotations

import ctypes
import os

ARENAS = 2
_M_ARENA_MAX = -8   # glibc's mallopt parameter number


def limit_arenas() -> None:
    """Two arenas for this process and its children, unless the user set MALLOC_ARENA_MAX."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return
    os.environ["MALLOC_ARENA_MAX"] = str(ARENAS)
    try:
        ctypes.CDLL(None).mallopt(_M_ARENA_MAX, ARENAS)
    except (OSError, AttributeError):   # not glibc (macOS, musl): their allocators differ
        pass
