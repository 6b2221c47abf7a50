"""Compiled code and its cache: only the first use in an environment compiles, and says so.

Every numba function of the project is `cache=True`: numba writes the machine code next to
the source (`asmq/__pycache__`, `schemas/__pycache__`) or, where that folder is read-only
(an installed wheel), into its per-user cache folder (`NUMBA_CACHE_DIR` overrides both). A
later process, any command, loads it instead of compiling: `tests/test_jit_cache.py` checks
that a second process compiles nothing.

Compiling takes seconds (the learner loop, the scorer, the codec: about 10-20 s on a slow
core), so the first compilation in a process prints one line on stderr before it starts;
a process that finds everything cached prints nothing. `compilations()` counts the project's
functions compiled in this process (the tests read it with numba's own dispatcher stats).
"""

from __future__ import annotations

import os
import sys

from numba.core import event

PACKAGES = ("asmq",)
_compiled: list[str] = []


def _is_ours(dispatcher) -> bool:
    module = getattr(getattr(dispatcher, "py_func", None), "__module__", "") or ""
    return module.split(".")[0] in PACKAGES


class _CompileNote(event.Listener):
    """On numba's "numba:compile" event (a cache miss): a note on the first one."""

    def on_start(self, ev) -> None:
        dispatcher = (ev.data or {}).get("dispatcher")
        if not _is_ours(dispatcher):
            return
        if not _compiled and not os.environ.get("ASMQ_QUIET_COMPILE"):
            print("asmq: compiling the numba code (first use in this environment: 10-20 s, "
                  "once; later runs load it from the cache) ...", file=sys.stderr, flush=True)
        _compiled.append(f"{dispatcher.py_func.__module__}.{dispatcher.py_func.__qualname__}")

    def on_end(self, ev) -> None:
        pass


def compilations() -> list[str]:
    """The project's functions compiled (not loaded from the cache) in this process."""
    return list(_compiled)


_LISTENER = _CompileNote()
event.register("numba:compile", _LISTENER)
