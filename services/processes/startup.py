"""What a service process does once its start-up is over.

Everything made while starting (the modules, numba's compiled code, the pydantic models,
the Zenoh session) lives as long as the process, yet Python's cycle collector walks all of
it again at each full collection, and a service handling messages triggers those steadily.
`gc.freeze()` takes what exists now out of the collector's sight. Measured on `asmq run
--preset paper --episodes 600` here (three runs each, one sitting): 7.0-7.3 s of user CPU
with it against 7.4-7.9 s without, and 0.1-0.4 s less wall time.

A service also handles a step block of ~600 kB several times a second per copy it makes
(received, encoded, written): glibc's malloc gives such a buffer back to the kernel when it
is freed (an mmap of its own, or a trimmed heap top), so the next one is page faults again
(~150 of them, each page cleared). `keep_freed_memory` keeps freed memory in the process
instead: measured on `asmq run --preset paper --episodes 300` (`python
benchmarks/bench_levers.py HEAD~ HEAD`, three rounds, load 4.8): 43 -> 20 minor page faults
per 1,000 recorded steps (most of the rest are the history tree's new rows), 1,092 -> 1,054
ns of CPU per recorded step.
"""

from __future__ import annotations

import ctypes
import gc
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
MMAP_THRESHOLD = 32 << 20  # allocations below this come from the heap (glibc's maximum)
TRIM_THRESHOLD = 64 << 20  # free memory kept at the heap's top before it is given back


def freeze_startup_objects() -> None:
    """Call once, when start-up is over: the objects that exist now are never collected."""
    gc.freeze()


def keep_freed_memory() -> None:
    """Call once, early: freed buffers of up to 32 MB stay in the process for the next
    ones (glibc; elsewhere nothing changes). The process's memory stays near its peak."""
    if not sys.platform.startswith("linux"):
        return
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return
    mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
