"""`asmq run`'s three children: started, watched, started again, ended.

The trainer starts first; once its run file says where it listens, the evaluator and the
recorder start with their credentials, and their pids go in the run file (their peers find
them there: services/patience.py). The children share a process group of their own, so
Ctrl-C reaches only `asmq run`, which passes it on to the trainer. A consumer that a signal
ended (killed, or stopped from outside) while the trainer runs is started again, at most
`CONSUMER_RESTARTS` times each, and catches up from what the trainer and the evaluator
kept; one that exited saying why (a full disk, bad input) would only say it again, so the
trainer is told to stop. Every child dies with `asmq run` (Linux's parent-death signal),
and the group is killed on the way out.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from asmq.schemas.topics import EVALUATOR, RECORDER
from asmq.services import runfile
from asmq.services.errors import EXIT_OK, EXIT_USAGE, RunFileError
from asmq.services.files import open_append
from asmq.services.logs import RUN_LOG_ENV
from asmq.services.patience import RUN_FILE_ENV, RUN_PID_ENV, Patience
from asmq.services.signals import STOP_DEADLINE_S, Signals, die_with_parent

CHILD_EXIT_WAIT_S = 120.0  # after a trainer that finished: the consumers end on its end
# After a trainer that did not finish: consumers still at it by then are stopped (one that
# waits for a recorder that never came, say, would otherwise wait out its own timeout).
CHILD_AFTER_FAULT_S = 10.0
CONSUMER_RESTARTS = 3
# A consumer that cannot be started again is a fault: the trainer is told to stop after
# this long (a short run's end may have gone out before `asmq run`'s own session joined).
CONSUMER_LEFT_GRACE_S = 2.0
LISTEN_GRACE_S = 30.0  # the trainer's own start-up, beyond its --wait, before it listens


def died(code: int) -> bool:
    """Whether a child ended by a signal (killed, or stopped from outside) rather than by
    its own decision: a consumer that said why it stops (a full disk, 1; bad input, 2)
    would only say it again."""
    return code < 0 or code >= 128


def describe_exit(code: int) -> str:
    """`status 1`, or `killed by SIGKILL` for a child that a signal ended."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"status {code}"


def stop_child(proc: subprocess.Popen) -> int:
    """SIGTERM, and SIGKILL if it is still there `STOP_DEADLINE_S` later; its exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(STOP_DEADLINE_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


class TrainerNeverListened(Exception):
    """The trainer exited (or was stopped) before its run file said where it listens."""

    def __init__(self, code: int):
        super().__init__(f"the trainer exited ({code}) before it listened")
        self.code = code


@dataclass(frozen=True)
class RunPlan:
    """What one `asmq run` starts: the children's command lines (after `asmq`) and where
    the run's files go. Its command builds this from the flags."""

    run_id: str
    out: Path
    trainer: list[str]
    wait: float  # the trainer's --wait: how long it waits for its consumers
    consumer_flags: dict[str, list[str]]  # role -> what it needs beyond how it joins

    @property
    def log_path(self) -> Path:
        return self.out / f"{self.run_id}.log"

    @property
    def run_file(self) -> Path:
        return runfile.run_file_path(self.out, self.run_id)


class Supervisor:
    """The children of one `asmq run`, by role; `stop` is the command's signals."""

    def __init__(self, plan: RunPlan, stop: Signals):
        self.plan, self.stop = plan, stop
        self.children: dict[str, subprocess.Popen] = {}
        self.commands: dict[str, list[str]] = {}
        self.restarts = {EVALUATOR: 0, RECORDER: 0}
        self.early: list[str] = []  # consumers that exited while the trainer ran: a fault
        self.left_at = 0.0
        self.forwarded = 0  # stop signals passed on to the trainer
        self.log = None

    def _start(self, role: str, words: list[str], group: int | None) -> subprocess.Popen:
        """A service in the children's process group, logging to the run's log."""
        self.children[role] = subprocess.Popen(
            [sys.executable, "-m", "asmq", *words], process_group=group or 0,
            preexec_fn=die_with_parent(), stdout=self.log, stderr=self.log,
            env={**os.environ, RUN_PID_ENV: str(os.getpid()),
                 RUN_FILE_ENV: str(self.plan.run_file), RUN_LOG_ENV: "1"})
        return self.children[role]

    @property
    def trainer(self) -> subprocess.Popen:
        return self.children["trainer"]

    @property
    def codes(self) -> dict[str, int | None]:
        return {name: proc.returncode for name, proc in self.children.items()}

    def start_trainer(self) -> runfile.RunInfo:
        """Start the trainer and wait until its run file says where it listens: for its
        --wait and `LISTEN_GRACE_S` of its own time (its starved time does not count);
        TrainerNeverListened if it exits or a stop signal comes first."""
        self.log = open_append(self.plan.log_path)
        group = self._start("trainer", self.plan.trainer, None).pid
        try:
            return runfile.wait_for_run(
                self.plan.out, self.plan.run_id, timeout=self.plan.wait + LISTEN_GRACE_S,
                stop=lambda: self.trainer.poll() is not None or bool(self.stop),
                accept=lambda info: info.pids.get("trainer") == group,
                patience=Patience(lambda: [group]))
        except RunFileError:
            code = stop_child(self.trainer)
            self.log.close()
            raise TrainerNeverListened(code) from None

    def start_consumers(self, joins: dict[str, list[str]]) -> None:
        """The evaluator and the recorder, each with how it joins (`joins[role]`) and its
        own flags; their pids go in the run file."""
        for role in (EVALUATOR, RECORDER):
            self.commands[role] = [role, *joins[role], *self.plan.consumer_flags.get(role, [])]
            self._start(role, self.commands[role], self.trainer.pid)
        runfile.update_run_file(self.plan.run_file, pids={
            role: self.children[role].pid for role in self.commands})

    def tend(self, ended: bool) -> None:
        """One look at the children while the trainer runs: pass on stop signals (one:
        end after this episode; two: now), start again a consumer that a signal ended,
        and stop the trainer shortly after one that cannot be. `ended`: the trainer's end
        message went out, after which a consumer that exits 0 is done."""
        if self.stop.count > self.forwarded:
            self.trainer.send_signal(signal.SIGINT)
            self.forwarded = self.stop.count
        for role in self.commands:
            code = self.children[role].poll()
            if code is None or role in self.early or (code == EXIT_OK and ended):
                continue
            if died(code) and self.restarts[role] < CONSUMER_RESTARTS and not self.stop:
                self.restarts[role] += 1
                print(f"run {self.plan.run_id}: the {role} exited ({describe_exit(code)}); "
                      f"starting it again ({self.restarts[role]} of {CONSUMER_RESTARTS})",
                      flush=True)
                pid = self._start(role, self.commands[role], self.trainer.pid).pid
                runfile.update_run_file(self.plan.run_file, pids={role: pid})
                continue
            self.early.append(role)
            self.left_at = time.monotonic()
        if (self.early and not self.forwarded
                and time.monotonic() - self.left_at > CONSUMER_LEFT_GRACE_S):
            self.trainer.send_signal(signal.SIGTERM)
            self.forwarded = 1

    def wind_down(self, timeout: float | None = None) -> None:
        """After the trainer: let the consumers finish (they end on its end message) for
        `timeout` (by default as long as the trainer's exit allows), then stop them."""
        if timeout is None:
            code = self.trainer.returncode
            timeout = (STOP_DEADLINE_S if self.stop else
                       CHILD_EXIT_WAIT_S if code == EXIT_OK else CHILD_AFTER_FAULT_S)
        deadline = time.monotonic() + timeout
        code = self.trainer.returncode
        # killed (no end message went out) or failed before it could send one
        trainer_failed = code is not None and (code < 0 or code == EXIT_USAGE)
        for role in self.commands:
            proc = self.children[role]
            if trainer_failed and proc.poll() is None:
                time.sleep(1.0)  # a killed trainer sends no end: give the consumers a moment
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                stop_child(proc)

    def kill_all(self) -> None:
        """Every child still running, now (a stop that overran its deadline)."""
        for proc in self.children.values():
            if proc.poll() is None:
                proc.kill()

    def close(self) -> None:
        """On the way out: nothing of the run is left running, the log is closed."""
        self.kill_all()
        if "trainer" in self.children:
            try:
                os.killpg(self.trainer.pid, signal.SIGKILL)  # anything the children left
            except (ProcessLookupError, PermissionError):
                pass
        for proc in self.children.values():
            proc.wait()
        if self.log is not None:
            self.log.close()
