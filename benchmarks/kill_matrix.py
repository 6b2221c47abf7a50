"""The kill matrix: each process of a run (trainer, evaluator, recorder, `asmq run` itself),
each way it can be stopped (kill -9; SIGTERM; SIGSTOP, then SIGTERM, then SIGCONT), at each
moment of a run's life; after each, at most one command that the run printed (or the usual
resume) must leave a complete recording.

    python benchmarks/kill_matrix.py --out /tmp/kill-matrix [--roles trainer,run] [--jobs 1]

Prints one line per case and then the table of outcomes (role x moment, the signals in each
cell), the seconds each SIGTERM took to end its process, and how long a run with a frozen
consumer took to end. Exit status 0 when every case ended complete.

The moments (`MOMENTS`), each found by watching the run from outside, as a user could:
- start: the process has just been started (for the trainer: before it listens);
- listening: the run file says the trainer listens (the consumers are joining);
- mid-run: the evaluator has scored a few episodes;
- checkpoint: a checkpoint is being written (its temporary file exists);
- end: the trainer's end message has gone out (seen by a watcher of the run);
- ack: the recorder has acknowledged the end (seen by the same watcher).
The run is `asmq run` on a small world (`WORLD`), so a case takes seconds; tests/test_faults.py
runs some cases in the default suite and every case with `--kill-matrix`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORLD = ["--preset", "small", "--set", "env.max_steps=600", "--set", "farm.tasks=6",
         "--set", "learner.similarity=sampled"]  # a step ~30x slower: faults land mid-run
EPISODES = 200
ROLES = ("trainer", "evaluator", "recorder", "run")
SIGNALS = {"kill -9": [signal.SIGKILL], "SIGTERM": [signal.SIGTERM],
           "SIGSTOP+TERM+CONT": [signal.SIGSTOP, signal.SIGTERM, signal.SIGCONT]}
MOMENTS = ("start", "listening", "mid-run", "checkpoint", "end", "ack")
WAIT_S = 120.0
FROZEN_S = 12.0


@dataclass
class Case:
    role: str
    how: str
    moment: str

    @property
    def name(self) -> str:
        return f"{self.role} {self.how} at {self.moment}"


@dataclass
class Outcome:
    case: Case
    complete: bool
    detail: str
    hit: bool = False  # the fault landed (else the run had passed that moment)
    stop_seconds: float | None = None  # SIGTERM to exit
    run_seconds: float | None = None  # fault to asmq run's exit
    resumed: list[str] = field(default_factory=list)


def asmq(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "asmq", *map(str, args)], capture_output=True,
                          text=True, timeout=WAIT_S * 2, **kw)


def children_of(pid: int) -> dict[str, int]:
    """The asmq service children of a process, by role (their command's first word)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid and cmd[1:3] == [b"-m", b"asmq"]:
            found[cmd[3].decode()] = int(entry.name)
    return found


class Watcher:
    """Follows the run as a watcher (its credentials from the run file): the end and the
    ack, the moment they are published."""

    def __init__(self, run_file: Path):
        from asmq.schemas.topics import ACK, END, EVAL_EPISODES
        from asmq.services import joining, runfile, transport

        info = runfile.read_run_file(run_file)
        endpoints = joining.endpoints_for(info, "watcher", transport.Endpoints())
        self.session = transport.open_session(endpoints)
        self.events = {"end": threading.Event(), "ack": threading.Event()}
        self.scores = 0

        def note(name):
            return lambda sample: self.events[name].set()

        def scored(_sample):
            self.scores += 1

        key = lambda t: transport.run_key(info.prefix, info.run_id, t.key)  # noqa: E731
        self.subs = [self.session.declare_subscriber(key(END), note("end")),
                     self.session.declare_subscriber(key(ACK), note("ack")),
                     self.session.declare_subscriber(key(EVAL_EPISODES), scored)]

    def close(self) -> None:
        self.session.close()


def wait_until(condition, timeout: float, stop) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if stop():
            return False
        time.sleep(0.001)
    return False


def _moment(case: Case, out: Path, run: subprocess.Popen, watcher_box: list) -> bool:
    """Block until the case's moment (True), or False if the run ended first."""
    run_file = out / "k.json"
    ended = lambda: run.poll() is not None  # noqa: E731
    if case.moment == "start":
        if case.role in ("run", "trainer"):
            return wait_until(lambda: case.role == "run" or "trainer" in children_of(run.pid),
                              30, ended)
        return wait_until(lambda: case.role in children_of(run.pid), 60, ended)
    if not wait_until(run_file.exists, 60, ended):
        return False
    if case.moment == "listening":
        return True
    try:
        watcher_box.append(Watcher(run_file))
    except Exception as exc:  # the run ended meanwhile, or its file is not there yet
        print(f"  (no watcher: {exc})", file=sys.stderr)
        return False
    watcher = watcher_box[0]
    if case.moment == "mid-run":
        return wait_until(lambda: watcher.scores >= 20, 60, ended)
    if case.moment == "checkpoint":
        pending = out / "checkpoints" / "k.ckpt.npz.pending.tmp"
        return wait_until(lambda: pending.exists() and watcher.scores >= 5, 60, ended)
    return wait_until(watcher.events[case.moment].is_set, WAIT_S, ended)


def _target(case: Case, run: subprocess.Popen) -> int | None:
    """The process to hit: asmq run itself, or its child of the case's role (a consumer is
    started just after the trainer listens: waited for a moment)."""
    if case.role == "run":
        return run.pid
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and run.poll() is None:
        pid = children_of(run.pid).get(case.role)
        if pid is not None:
            return pid
        time.sleep(0.01)
    return None


def _hit(case: Case, pid: int) -> float | None:
    """Send the case's signals to `pid`; for a SIGTERM, the seconds it took to exit."""
    sigs = SIGNALS[case.how]
    started = None
    for sig in sigs:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            return None
        if sig == signal.SIGTERM:
            started = time.monotonic()
        if sig == signal.SIGSTOP:
            time.sleep(FROZEN_S)  # frozen past Zenoh's lease: its link closes
    if started is None:
        return None
    while _alive(pid):
        if time.monotonic() - started > 30:
            return float("inf")
        time.sleep(0.01)
    return time.monotonic() - started


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _next_command(text: str) -> list[str] | None:
    """The command the run's last lines say to type next, if any."""
    for pattern in (r"resume with: (asmq run .*)$", r"start it again with: (asmq .*)$"):
        found = re.findall(pattern, text, re.M)
        if found:
            return shlex.split(found[-1])[1:]
    return None


def run_case(case: Case, folder: Path) -> Outcome:
    """One case in a fresh folder: run, fault, at most one command after it, verify."""
    out = folder / case.name.replace(" ", "_").replace("+", "")
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    original = ["run", *WORLD, "--episodes", str(EPISODES), "--run", "k", "--out", str(out),
                "--checkpoint-every", "10"]
    run = subprocess.Popen([sys.executable, "-m", "asmq", *original, "--quiet"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watcher_box: list = []
    outcome = Outcome(case, False, "")
    try:
        outcome.hit = _moment(case, out, run, watcher_box)
        pid = _target(case, run) if outcome.hit else None
        faulted = time.monotonic()
        if pid is not None:
            outcome.stop_seconds = _hit(case, pid)
        else:
            outcome.hit = False
        try:
            text, err = run.communicate(timeout=WAIT_S)
        except subprocess.TimeoutExpired:
            run.kill()
            text, err = run.communicate()
            outcome.detail = "asmq run did not end"
        outcome.run_seconds = time.monotonic() - faulted
    finally:
        for watcher in watcher_box:
            watcher.close()
        if run.poll() is None:
            run.kill()
            run.wait()
    command = _next_command(text)
    if command is None and not _complete(out):  # nothing printed (kill -9 of asmq run)
        command = ["run", "--resume", "--run", "k", "--out", str(out)]
        probe = asmq(*command, "--quiet")
        if probe.returncode == 2 and "start it again" in probe.stderr:
            command = original  # what the resume says: the run never began
        else:
            outcome.resumed.append(f"{shlex.join(command)} -> {probe.returncode}")
            command = None if probe.returncode == 0 else command
            if command is not None:
                outcome.detail = f"resume exit {probe.returncode}: {probe.stderr.strip()}"
                return outcome
    if command is not None:
        done = asmq(*command, "--quiet")
        outcome.resumed.append(f"{shlex.join(command)} -> {done.returncode}")
        if done.returncode != 0:
            outcome.detail = (f"{shlex.join(command)} exit {done.returncode}: "
                              f"{(done.stderr or done.stdout).strip().splitlines()[-1:]}")
            return outcome
    outcome.complete = _complete(out)
    if not outcome.complete:
        verify = asmq("verify", out / "k.mcap")
        lines = verify.stdout.strip().splitlines()
        outcome.detail = outcome.detail or "; ".join(lines[:3]) or verify.stderr.strip()
    return outcome


def _complete(out: Path) -> bool:
    """Whether the run's recording verifies, with every episode and not interrupted."""
    if not (out / "k.mcap").exists() and not list(out.glob("k.part*.mcap")):
        return False
    verify = asmq("verify", out / "k.mcap")
    return verify.returncode == 0 and f"{EPISODES:,} episodes" in verify.stdout \
        and "interrupted" not in verify.stdout


def cases(roles=ROLES, signals=tuple(SIGNALS), moments=MOMENTS) -> list[Case]:
    return [Case(r, s, m) for r in roles for m in moments for s in signals]


def table(outcomes: list[Outcome]) -> str:
    """Role x moment, each cell the signals that ended complete out of those tried."""
    rows = ["| role | " + " | ".join(MOMENTS) + " |", "|---" * (len(MOMENTS) + 1) + "|"]
    for role in ROLES:
        cells = []
        for moment in MOMENTS:
            mine = [o for o in outcomes if o.case.role == role and o.case.moment == moment]
            if not mine:
                cells.append("")
                continue
            good = sum(o.complete for o in mine)
            cells.append(f"{good}/{len(mine)}")
        if any(cells):
            rows.append(f"| {role} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/asmq-kill-matrix"))
    parser.add_argument("--roles", default=",".join(ROLES))
    parser.add_argument("--moments", default=",".join(MOMENTS))
    parser.add_argument("--signals", default=",".join(SIGNALS))
    args = parser.parse_args()
    chosen = cases(args.roles.split(","), args.signals.split(","), args.moments.split(","))
    outcomes = []
    for case in chosen:
        started = time.monotonic()
        outcome = run_case(case, args.out)
        outcomes.append(outcome)
        state = "complete" if outcome.complete else f"LOST: {outcome.detail}"
        print(f"{case.name:<38} {'hit' if outcome.hit else 'missed'}  {state}  "
              f"({time.monotonic() - started:.0f} s"
              + (f"; SIGTERM to exit {outcome.stop_seconds:.1f} s"
                 if outcome.stop_seconds is not None else "")
              + (f"; {outcome.resumed[0]}" if outcome.resumed else "") + ")", flush=True)
    print()
    print(table(outcomes))
    complete = sum(o.complete for o in outcomes)
    print(f"\n{complete} of {len(outcomes)} cases complete after at most one command; "
          f"{sum(o.hit for o in outcomes)} faults landed at their moment")
    consumers = [o for o in outcomes if o.case.role in ("evaluator", "recorder")]
    if consumers:  # a consumer's fault should cost no command: `asmq run` starts it again
        print(f"consumer cases complete with no command: "
              f"{sum(o.complete and not o.resumed for o in consumers)} of {len(consumers)}")
    stops = [o.stop_seconds for o in outcomes if o.stop_seconds is not None]
    if stops:
        print(f"SIGTERM to exit: at most {max(stops):.1f} s over {len(stops)} processes")
    frozen = [o.run_seconds for o in outcomes if o.case.how.startswith("SIGSTOP")
              and o.case.role in ("evaluator", "recorder") and o.run_seconds is not None]
    if frozen:
        print(f"a run with a frozen consumer ended after at most {max(frozen):.1f} s")
    json.dump([{"case": o.case.name, "complete": o.complete, "hit": o.hit,
                "detail": o.detail, "stop_seconds": o.stop_seconds,
                "run_seconds": o.run_seconds} for o in outcomes],
              open(args.out / "outcomes.json", "w"), indent=1)
    return 0 if complete == len(outcomes) else 1


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
