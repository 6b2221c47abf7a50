"""The services' own messages: one stdlib logger per process (`asmq.trainer`,
`asmq.evaluator`, `asmq.recorder`, `asmq.router`, `asmq`), written to stderr.

Where a person reads the stream (a terminal, a test's pipe) a line is the message alone, as
it always was: `trainer: saved the end checkpoint (17.3 MiB in 0.17 s)`. Under `asmq run`
the three children share `<run>.log`, so there each line starts with the time and the pid
that wrote it (`2026-12-25 13:01:02.123 pid 4242 trainer: ...`): a week-long run's log says
when, and which incarnation of a restarted consumer, without guessing. `asmq run` sets
`ASMQ_RUN_LOG=1` for its children; `message_of` takes the prefix off again for the lines
it repeats on the terminal.
"""

from __future__ import annotations

import logging
import os
import re
import sys

RUN_LOG_ENV = "ASMQ_RUN_LOG"  # set by `asmq run` for the children whose stderr is <run>.log
RUN_LOG_FORMAT = "%(asctime)s.%(msecs)03d pid %(process)d %(message)s"
RUN_LOG_DATES = "%Y-%m-%d %H:%M:%S"
_PREFIX = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} pid \d+ ")


class _Stderr(logging.Handler):
    """Writes to whatever `sys.stderr` is at the time (a test may have replaced it), in the
    run log's format when this process writes into one."""

    def __init__(self):
        super().__init__()
        self._plain = logging.Formatter("%(message)s")
        self._dated = logging.Formatter(RUN_LOG_FORMAT, RUN_LOG_DATES)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            form = self._dated if os.environ.get(RUN_LOG_ENV) == "1" else self._plain
            sys.stderr.write(form.format(record) + "\n")
            sys.stderr.flush()
        except (OSError, ValueError):  # a closed or full stream: the message is lost, not
            pass  # the process


def process_logger(name: str) -> logging.Logger:
    """The logger of one process kind (`trainer`, ...; `asmq` for shared code)."""
    log = logging.getLogger("asmq" if name == "asmq" else f"asmq.{name}")
    # one handler, by a mark rather than its class: this module imported again (a test
    # that reloads, a second import path) is a second class
    if not any(getattr(h, "asmq_stderr", False) for h in log.handlers):
        handler = _Stderr()
        handler.asmq_stderr = True
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False  # an embedding application's root handlers would print twice
    return log


def message_of(line: str) -> str:
    """A run log's line without its time and pid (what the terminal repeats)."""
    return _PREFIX.sub("", line, count=1)
