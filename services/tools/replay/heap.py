"""Freed memory kept for reuse by a process that logs step rows to Rerun.

glibc hands every large block (above its mmap threshold, 128 kB to 32 MB) back to the
kernel when it is freed, so each chunk of rows builds its arrays in fresh pages, and every
page is faulted in on first touch: on this project's VMs that was a fifth of a replay's
time. Raising the threshold and the trim threshold keeps such blocks in the heap for the
next chunk; memory stays flat, since the chunks are bounded (`bench_replay.py` shows the
peak). Elsewhere than glibc nothing changes.
"""

from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 256 << 20  # blocks above this still come from (and go back to) the kernel
TRIM_THRESHOLD = 512 << 20  # free memory kept at the heap's top before it is given back

_done = False


def keep_freed_memory() -> bool:
    """Once per process; True where glibc took the settings."""
    global _done
    if _done:
        return True
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    except (OSError, AttributeError):
        return False  # not glibc (macOS, musl without mallopt): its own allocator as is
    _done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _done
