"""The services' messages (services/logs.py): the message alone where a person reads the
stream, the time and the pid in front under `asmq run`, where three processes share
`<run>.log`; `asmq run` repeats a line on the terminal without them."""

from __future__ import annotations

import io
import os
import re
import sys

from asmq.services.logs import RUN_LOG_ENV, message_of, process_logger


def _said(monkeypatch, run_log: bool) -> str:
    stream = io.StringIO()
    monkeypatch.setattr(sys, "stderr", stream)  # the handler writes to stderr as it is now
    if run_log:
        monkeypatch.setenv(RUN_LOG_ENV, "1")
    else:
        monkeypatch.delenv(RUN_LOG_ENV, raising=False)
    process_logger("trainer").info("trainer: saved the end checkpoint (1.0 MiB in 0.01 s)")
    return stream.getvalue()


def test_a_terminal_gets_the_message_alone(monkeypatch):
    assert _said(monkeypatch, run_log=False) == \
        "trainer: saved the end checkpoint (1.0 MiB in 0.01 s)\n"


def test_the_run_log_gets_the_time_and_the_pid_and_the_terminal_gets_them_off(monkeypatch):
    line = _said(monkeypatch, run_log=True)
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} pid (\d+) trainer: saved the "
                        r"end checkpoint \(1\.0 MiB in 0\.01 s\)\n", line), line
    assert f" pid {os.getpid()} " in line
    assert message_of(line) == "trainer: saved the end checkpoint (1.0 MiB in 0.01 s)\n"
    assert message_of("Traceback (most recent call last):") == \
        "Traceback (most recent call last):"  # a line not written by a logger stays


def test_one_handler_however_often_a_module_asks(monkeypatch):
    first, again = process_logger("evaluator"), process_logger("evaluator")
    ours = [h for h in first.handlers if getattr(h, "asmq_stderr", False)]  # (pytest adds
    assert first is again and len(ours) == 1 and not first.propagate       # its own too)
