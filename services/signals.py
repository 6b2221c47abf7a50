"""One way to stop, for every `asmq` process: `capture_signals()`.

SIGINT (Ctrl-C) and SIGTERM (a scheduler's time limit, `docker stop`, `kill`) ask for a clean
stop: the first at the next safe point (the trainer finishes its episode, sends its end
message and saves a checkpoint; the recorder finishes its file), a second one now. The
command then ends as the shell expects of a process a signal stopped (uvicorn's way): once
it has finished, it dies of that first signal (`end_as_signalled`), so the shell says 130
for Ctrl-C and 143 for SIGTERM, and a shell loop around the command stops too. The
children of `asmq run` exit with those statuses instead (128 + the signal's number), which
is how their supervisor tells a clean stop from a kill. The old handlers come back when
the block ends.

A clean stop can hang where Python cannot see the signal: a put that Zenoh blocks because a
consumer is frozen never returns to the interpreter, so no handler runs. So the signal is
also written to a pipe (`signal.set_wakeup_fd`, which the C-level handler does at once) that
a watchdog thread reads: if the process is still in the block `deadline` seconds after the
first signal, the watchdog says so in one line and ends the process with the same status.
That costs time, never data: checkpoints and the run file are written atomically, and a
checkpoint is only used once the recorder has everything it covers.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator

from asmq.services.errors import exit_for_signal
from asmq.services.logs import process_logger

log = process_logger("asmq")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# How long a clean stop may take before the watchdog ends the process (the bound for
# every process is 5 s; `asmq run` waits for its children a little longer than they take).
STOP_DEADLINE_S = 4.0


_EARLY: list[int] = []  # stop signals that came before a command captured them
_STOPPED_BY: list[int] = []  # the first stop signal any capture took, for end_as_signalled


def hold_early_signals() -> None:
    """Keep a stop signal that comes while a command is still starting (importing, say),
    for its `capture_signals` to take: `asmq run` stopped as it starts then says so and
    what to type, instead of dying without a word."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda signum, _frame: _EARLY.append(signum))


class Signals:
    """What arrived so far: how many stop signals, and the first one."""

    def __init__(self):
        self.count = 0
        self.first: int | None = None
        self.at: float | None = None  # time.monotonic() of the first
        self.event = threading.Event()

    def _add(self, signum: int) -> None:
        self.count += 1
        note_stop(signum)
        if self.first is None:
            self.first, self.at = signum, time.monotonic()
        self.event.set()

    def __bool__(self) -> bool:
        return self.count > 0

    @property
    def now(self) -> bool:
        """A second signal: stop at once, not at the next safe point."""
        return self.count > 1

    @property
    def name(self) -> str | None:
        return None if self.first is None else signal.Signals(self.first).name

    @property
    def exit_code(self) -> int | None:
        """128 + the first signal's number, or None when none came."""
        return None if self.first is None else exit_for_signal(self.first)

    def since(self) -> float:
        """Seconds since the first signal (0 when none came)."""
        return 0.0 if self.at is None else time.monotonic() - self.at

    def wait(self, timeout: float) -> bool:
        """Sleep up to `timeout`, waking at once on a signal; True if one has come."""
        return self.event.wait(timeout)


class _Watchdog:
    """Reads the wakeup pipe; ends the process `deadline` s after the first signal."""

    def __init__(self, who: str, deadline: float, on_deadline: Callable[[], None] | None):
        self.who, self.deadline, self.on_deadline = who, deadline, on_deadline
        self.read_fd, self.write_fd = os.pipe()
        os.set_blocking(self.write_fd, False)
        self.done = threading.Event()
        self.previous_fd = signal.set_wakeup_fd(self.write_fd, warn_on_full_buffer=False)
        self.thread = threading.Thread(target=self._watch, name="stop-watchdog", daemon=True)
        self.thread.start()

    def _watch(self) -> None:
        signum = None
        while signum not in STOP_SIGNALS:  # the pipe also hears other handled signals
            try:
                data = os.read(self.read_fd, 1)
            except OSError:
                return
            if not data or self.done.is_set():
                return
            signum = data[0]
        if self.done.wait(self.deadline):
            return
        log.warning(f"{self.who}: still stopping {self.deadline:g} s after "
                    f"{signal.Signals(signum).name}; exiting now "
                    "(what was saved stays; a resume continues from the last checkpoint)")
        if self.on_deadline is not None:
            try:
                self.on_deadline()
            except Exception:
                pass
        _die_of(signum)

    def close(self) -> None:
        self.done.set()
        signal.set_wakeup_fd(self.previous_fd)
        os.close(self.write_fd)  # the reader wakes with b"" and ends
        self.thread.join(1.0)
        os.close(self.read_fd)


@contextlib.contextmanager
def capture_signals(who: str, deadline: float | None = STOP_DEADLINE_S,
                    on_deadline: Callable[[], None] | None = None) -> Iterator[Signals]:
    """Count SIGINT/SIGTERM inside the block (see the module doc); restore the old handlers
    after it. `who` names the process in the watchdog's line; `deadline` None: no watchdog
    (a process that cannot block, or one run inside a test's own process)."""
    caught = Signals()
    previous = {sig: signal.signal(sig, lambda signum, _frame: caught._add(signum))
                for sig in STOP_SIGNALS}
    for signum in _EARLY:  # came while the command was starting
        caught._add(signum)
    _EARLY.clear()
    watchdog = _Watchdog(who, deadline, on_deadline) if deadline is not None else None
    try:
        yield caught
    finally:
        if watchdog is not None:
            watchdog.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def die_with_parent(sig: int = signal.SIGKILL, unblock: bool = False) -> Callable[[], None]:
    """A `preexec_fn` for a child process: before exec, `sig` when its parent dies (Linux's
    PR_SET_PDEATHSIG; elsewhere nothing), so no orphan writes on beside the next attempt.
    `unblock`: no blocked signals either (a Ray worker blocks SIGINT, which its children
    would inherit, and then `asmq run` could never pass Ctrl-C on to its trainer)."""
    def preexec() -> None:
        if unblock:
            signal.pthread_sigmask(signal.SIG_SETMASK, [])
        if sys.platform.startswith("linux"):
            import ctypes

            with contextlib.suppress(OSError, AttributeError):
                ctypes.CDLL(None, use_errno=True).prctl(1, int(sig), 0, 0, 0)  # PDEATHSIG
    return preexec


def _supervised() -> bool:
    """A child of `asmq run`: its supervisor reads its exit status."""
    from asmq.services.patience import launcher_pid

    return launcher_pid() is not None


def _die_of(signum: int) -> None:
    """End the process now as `signum` would have, flushed (a child of `asmq run`: with
    the status 128 + signum)."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    if not _supervised():
        signal.signal(signum, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signum])
        os.kill(os.getpid(), signum)
        time.sleep(1.0)  # delivered at once: this line is never passed
    os._exit(exit_for_signal(signum))


def note_stop(signum: int) -> None:
    """A stop signal came (to a handler of this module's or of another's, as the study's):
    the first one is what the command dies of at its end."""
    if not _STOPPED_BY:
        _STOPPED_BY.append(signum)


def end_as_signalled(code: int) -> int:
    """A command's exit status; when it is a stop signal's (128 + N) and that signal did
    stop it, the process dies of the signal instead, so that the shell knows it was
    interrupted (a loop around `asmq run` stops at Ctrl-C)."""
    if _STOPPED_BY and code == exit_for_signal(_STOPPED_BY[0]):
        _die_of(_STOPPED_BY[0])
    return code
