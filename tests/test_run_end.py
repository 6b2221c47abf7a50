"""What `asmq run` says when its children are done (`run.report_end`): the recording
decides. A consumer that stopped after its part was on disk (a SIGTERM while it was paused
at the end message: the trainer then finishes without its acknowledgement) costs no
command; a recording that is not complete is a fault with the command that continues it."""

from __future__ import annotations

import subprocess
import sys

import pytest

from asmq.services.cli import build_parser
from asmq.services.errors import EXIT_FAULT, EXIT_OK
from asmq.services.processes.run import report_end
from asmq.services.processes.supervisor import RunPlan, Supervisor
from asmq.services.signals import Signals
from tests.conftest import run_asmq
from tests.helpers import SMALL


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("end")
    done = run_asmq("run", *SMALL, "--episodes", "3", "--run", "e", "--out", str(out), "--quiet")
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def _ended(out, codes: dict[str, int]) -> Supervisor:
    """A supervisor whose children really ran and exited with `codes`."""
    sup = Supervisor(RunPlan("e", out, [], 1.0, {}), Signals())
    for role, code in codes.items():
        sup.children[role] = subprocess.Popen([sys.executable, "-c", f"raise SystemExit({code})"])
        sup.children[role].wait()
    sup.early = [role for role, code in codes.items() if role != "trainer" and code]
    return sup


def _args(out):
    argv = ["run", *SMALL, "--episodes", "3", "--run", "e", "--out", str(out)]
    args = build_parser("run").parse_args(argv)
    args.argv_run = ["asmq", *argv]
    return args


def test_a_consumer_stopped_after_its_part_was_on_disk_costs_no_command(finished, capsys):
    sup = _ended(finished, {"trainer": 0, "evaluator": 0, "recorder": 143})
    assert report_end(_args(finished), sup, None, finished / "checkpoints") == EXIT_OK
    said = capsys.readouterr().out
    assert "recording: " in said and ": complete" in said, said
    assert "the recorder exited (status 143) before the trainer: its part was on disk" in said
    assert "resume with" not in said, said


def test_a_recording_that_is_not_complete_is_still_a_fault(finished, tmp_path, capsys):
    cut = tmp_path / "cut"
    cut.mkdir()
    data = (finished / "e.mcap").read_bytes()
    (cut / "e.mcap").write_bytes(data[: len(data) // 2])  # the recorder died mid-file
    sup = _ended(cut, {"trainer": 0, "evaluator": 0, "recorder": 137})
    assert report_end(_args(cut), sup, None, cut / "checkpoints") == EXIT_FAULT
    said = capsys.readouterr().out
    assert "before the trainer: a fault" in said, said
