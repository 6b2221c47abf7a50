"""How long one process has waited for others, counted so that starvation is not death.

A wait on the wall clock ends when the process waited for is only starved: at `nice -n 19`
beside two busy loops a process gets ~1.5 % of a core here, so a start-up of 3 s of CPU
takes minutes. The kernel keeps the evidence that survives starvation: on Linux,
`/proc/<pid>/schedstat` gives the time a process's main thread spent runnable but waiting
for a CPU. `Patience` counts wall time less the most that any awaited process spent so: the
time it could have run. A process that is blocked (on the network, a stopped peer, a bug
that waits for ever) is not runnable, so its wait counts in full; one kept off the CPU
does not count.

The awaited processes must be on this host and known: the children of one `asmq run` (it
writes their pids in the run file and names that file in `ASMQ_RUN_FILE`). Elsewhere (a
service started by hand, a peer on another host, not Linux) a wait is the wall clock, as
docs/services.md says.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable

RUN_PID_ENV = "ASMQ_RUN_PID"  # set by `asmq run` in its children's environment
RUN_FILE_ENV = "ASMQ_RUN_FILE"


def cpu_wait_s(pid: int) -> float | None:
    """Seconds `pid`'s main thread has spent runnable but off the CPU; None when it is gone
    or the kernel does not say (no schedstat)."""
    try:
        with open(f"/proc/{pid}/schedstat") as stat:
            return int(stat.read().split()[1]) / 1e9
    except (OSError, ValueError, IndexError):
        return None


class Patience:
    """Seconds since `restart()`, less the time the most starved of `pids()` spent waiting
    for a CPU since then (since it was first seen, for one that came later)."""

    def __init__(self, pids: Callable[[], Iterable[int]] = tuple):
        self.pids = pids
        self.restart()

    def restart(self) -> None:
        self.started = time.monotonic()
        self.first: dict[int, float] = {}
        self.last: dict[int, float] = {}
        self._look()

    def _look(self) -> None:
        for pid in self.pids():
            waited = cpu_wait_s(pid)
            if waited is not None:  # a process that is gone keeps what it was last seen at
                self.first.setdefault(pid, waited)
                self.last[pid] = waited

    def starved(self) -> float:
        """Seconds of the wait that the awaited processes spent kept off the CPU."""
        self._look()
        return max((self.last[pid] - self.first[pid] for pid in self.first), default=0.0)

    def elapsed(self) -> float:
        starved = self.starved()
        return max(0.0, time.monotonic() - self.started - starved)

    def said(self) -> str:
        """For a line that says how long it waited: the starved time beside it, if any."""
        starved = self.starved()
        return f" (and {starved:.0f} s more while starved of CPU)" if starved >= 1 else ""


def launcher_pid() -> int | None:
    """The pid of the `asmq run` this process is a child of; None when it is not one."""
    run_pid = os.environ.get(RUN_PID_ENV)
    return int(run_pid) if run_pid and run_pid == str(os.getppid()) else None


def supervised_pids(*roles: str, launcher: bool = True) -> Callable[[], list[int]]:
    """The pids of `roles` (and with `launcher` of `asmq run` itself, which starts them)
    when this process is a child of `asmq run`, read afresh from the run file at each call
    (a consumer started again has a new pid); nothing otherwise."""
    run_pid, path = launcher_pid(), os.environ.get(RUN_FILE_ENV)
    if not path or run_pid is None:
        return list

    def pids() -> list[int]:
        try:
            with open(path) as file:
                known = json.load(file).get("pids", {})
        except (OSError, ValueError, AttributeError):
            known = {}
        return [run_pid] * launcher + [int(known[role]) for role in roles
                                       if isinstance(known.get(role), int)]
    return pids
