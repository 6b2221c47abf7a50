"""Running a study's runs: one attempt at one run (the same code on this machine and on a
Ray worker), the study's status file, and the local runner (subprocesses, `--jobs` at a
time).

An attempt looks at what the run's folder already holds and does the least that finishes it:
- a recording that verifies, is not interrupted and has the planned episodes: nothing;
- a checkpoint: `asmq run --resume` (a new segment of the same recording);
- a recording without a checkpoint (killed before its first one): moved to `stale/`, run
  again from the start;
- nothing: `asmq run`.

Every run is tried at most twice (`ATTEMPTS`); one that fails both times is written to the
status file `<out>/study.json` as failed, and the report lists it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

from asmq.services.files import replace_atomically
from asmq.services.signals import die_with_parent, note_stop
from asmq.services.tools.study.plan import RunSpec, StudyPlan

ATTEMPTS = 2
CHILD_STOP_S = 120.0  # a stopped run ends its episode, checkpoints and closes its file
STOP = threading.Event()  # set on Ctrl-C/SIGTERM: runs are stopped, nothing more starts
STOPPED_BY: list[int] = []  # the signals that set it (the study exits 128 + the first)
RUNNING: set[subprocess.Popen] = set()
STOPPED: set[subprocess.Popen] = set()
STATUS_FILE = "study.json"
LOCK_WAIT_S = 300.0  # an orphaned run of an earlier attempt ends its episode and stops


@dataclass
class Outcome:
    name: str
    state: str = "pending"  # complete | failed | pending
    attempts: int = 0
    codes: list[int] = field(default_factory=list)
    seconds: float = 0.0
    how: list[str] = field(default_factory=list)  # per attempt: fresh | resumed | restarted
    node: str = ""
    problems: list[str] = field(default_factory=list)
    # the wall time of the attempts that made its recording, kept when a later start of the
    # study finds the run complete (the report's "wall time per run")
    run_seconds: float = 0.0


def _files_of(rec_dir: Path, name: str) -> list[Path]:
    from asmq.services.recording.segments import glob_escape

    esc = glob_escape(name)
    return sorted({*rec_dir.glob(f"{esc}.mcap"), *rec_dir.glob(f"{esc}.part*.mcap")})


def _checkpoint(rec_dir: Path, name: str) -> Path:
    return rec_dir / "checkpoints" / f"{name}.ckpt.npz"


def recording_state(rec_dir: Path, spec: RunSpec) -> tuple[str, list[str]]:
    """'complete', 'incomplete' (a recording that does not verify, or is short),
    'unreadable' (the reader gives up on it) or 'absent'; with the problems found."""
    from asmq.services.errors import RecordingError
    from asmq.services.recording.reader import read_recording
    from asmq.services.recording.segments import segment_paths
    from asmq.services.recording.verify import check

    first = rec_dir / f"{spec.name}.mcap"
    if not first.exists():
        return ("unreadable", ["segment 0 missing"]) if _files_of(rec_dir, spec.name) \
            else ("absent", [])
    try:
        report = check(read_recording(segment_paths(first)))
    except RecordingError as exc:
        return "unreadable", [str(exc)]
    problems = list(report.problems)
    if report.interrupted:
        problems.append("the run was interrupted")
    if report.episodes != spec.episodes:
        problems.append(f"{report.episodes} of {spec.episodes} episodes")
    return ("complete" if not problems else "incomplete"), problems


def run_state(rec_dir: Path, spec: RunSpec) -> tuple[str, list[str]]:
    """What an attempt does: 'complete' (nothing), 'resume', 'restart' (a stale recording
    moved aside first: one without a checkpoint, or one that no resume can mend because
    the reader gives up on it) or 'fresh'."""
    state, problems = recording_state(rec_dir, spec)
    if state == "complete":
        return state, problems
    if state != "unreadable" and _checkpoint(rec_dir, spec.name).is_file():
        return "resume", problems
    return ("fresh" if state == "absent" else "restart"), problems


def _move_aside(rec_dir: Path, name: str) -> None:
    stale = rec_dir / "stale" / f"{name}.{time.strftime('%Y%m%d-%H%M%S')}.{os.getpid()}"
    stale.mkdir(parents=True)
    for path in [*_files_of(rec_dir, name), rec_dir / f"{name}.log"]:
        if path.exists():
            path.rename(stale / path.name)
    for path in (rec_dir / "checkpoints").glob(f"{name}.ckpt.npz*"):
        path.rename(stale / path.name)


def _clean_checkpoint(rec_dir: Path, name: str) -> None:
    """A finished run needs no checkpoint; they are large."""
    for path in (rec_dir / "checkpoints").glob(f"{name}.ckpt.npz*"):
        path.unlink(missing_ok=True)


def _argv(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv[:-1] else None


def leftovers(rec_dir: Path, name: str) -> tuple[list[int], list[int]]:
    """The service processes of an earlier attempt at this run that outlived their
    `asmq run` (Ray kills a dead worker's children, not theirs): the trainer whose
    checkpoints go to this folder, and the evaluator and recorder connected to it."""
    proc = Path("/proc")
    if not proc.is_dir():
        return [], []
    table = {int(p.name): _argv(int(p.name)) for p in proc.iterdir() if p.name.isdigit()}
    ckpt = str(rec_dir / "checkpoints")
    trainers = {pid: _flag(argv, "--listen") for pid, argv in table.items()
                if "trainer" in argv and _flag(argv, "--run") == name
                and _flag(argv, "--checkpoint-dir") == ckpt}
    endpoints = {e for e in trainers.values() if e}
    consumers = [pid for pid, argv in table.items()
                 if ("evaluator" in argv or "recorder" in argv) and _flag(argv, "--run") == name
                 and _flag(argv, "--connect") in endpoints]
    return list(trainers), consumers


def stop_leftovers(rec_dir: Path, name: str, wait: float = 120.0) -> list[int]:
    """End an earlier attempt's leftover processes the way Ctrl-C ends a run: SIGTERM to
    the trainer (it ends its episode, checkpoints and sends its end message); the consumers
    then finish by themselves (SIGTERM after 30 s). Whatever is left is killed. The next
    attempt resumes from that checkpoint."""
    trainers, consumers = leftovers(rec_dir, name)
    for pid in trainers:
        _signal(pid, signal.SIGTERM)
    _wait_for(trainers, wait)
    _wait_for(consumers, 30.0)
    for pid in consumers:
        _signal(pid, signal.SIGTERM)
    _wait_for(consumers, 15.0)
    for pid in trainers + consumers:
        _signal(pid, signal.SIGKILL)
    return trainers + consumers


def _signal(pid: int, sig: int) -> None:
    if _alive(pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


def _wait_for(pids: list[int], seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@contextlib.contextmanager
def run_lock(rec_dir: Path, name: str, wait: float = LOCK_WAIT_S):
    """One attempt at a run at a time, in this folder. The lock's descriptor goes to the
    `asmq run` child too, so it is held until that child is gone, even if we are not."""
    locks = rec_dir / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    fd = os.open(locks / f"{name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{name}: an earlier attempt still holds {locks}") from None
                time.sleep(0.5)
        yield fd
    finally:
        os.close(fd)


def attempt(spec: RunSpec, rec_dir: Path, greedy_every: int,
            run_args: tuple[str, ...] = ()) -> tuple[int, str, float]:
    """One attempt at `spec` in `rec_dir`: (exit code, how, seconds). Exit 0 means the
    recording is complete (already, or now)."""
    rec_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with run_lock(rec_dir, spec.name) as fd:
        stopped = stop_leftovers(rec_dir, spec.name)
        how, _ = run_state(rec_dir, spec)
        if stopped:
            with open(rec_dir / f"{spec.name}.study.log", "a") as log:
                log.write(f"\n== stopped processes {stopped} left by an earlier attempt\n")
        if how == "complete":
            _clean_checkpoint(rec_dir, spec.name)
            return 0, "complete", time.perf_counter() - started
        if how == "restart":
            _move_aside(rec_dir, spec.name)
        command = (spec.resume_command(rec_dir, run_args) if how == "resume"
                   else spec.command(rec_dir, greedy_every, run_args))
        with open(rec_dir / f"{spec.name}.study.log", "a") as log:
            log.write(f"\n== {time.strftime('%Y-%m-%d %H:%M:%S')} {how} on "
                      f"{socket.gethostname()} (pid {os.getpid()}): {' '.join(command)}\n")
            log.flush()
            # Its own session: a Ctrl-C reaches the study only, which passes it on once.
            proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, pass_fds=(fd,),
                                    start_new_session=True,
                                    # SIGTERM, which `asmq run` takes as Ctrl-C: it ends the
                                    # episode, checkpoints and closes
                                    preexec_fn=die_with_parent(signal.SIGTERM, unblock=True))
            code = _wait(proc)
        if code == 0:
            state, problems = recording_state(rec_dir, spec)
            if state != "complete":  # asmq run said yes; the study checks for itself
                code = 1
                with open(rec_dir / f"{spec.name}.study.log", "a") as log:
                    log.write(f"recording {state}: {'; '.join(problems)}\n")
            else:
                _clean_checkpoint(rec_dir, spec.name)
    return code, how, time.perf_counter() - started


def _wait(proc: subprocess.Popen) -> int:
    """Wait for the run; if the study is stopping (STOP, or a KeyboardInterrupt here: Ray's
    cancel), pass it on as Ctrl-C and let the run end its episode and checkpoint."""
    RUNNING.add(proc)
    try:
        while True:
            try:
                return proc.wait(0.5)
            except subprocess.TimeoutExpired:
                if STOP.is_set() and proc not in STOPPED:
                    STOPPED.add(proc)
                    proc.send_signal(signal.SIGINT)
            except KeyboardInterrupt:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(CHILD_STOP_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                raise
    finally:
        RUNNING.discard(proc)


# -- the status file -------------------------------------------------------------------------


class Status:
    """`<out>/study.json`: the plan and every run's outcome, rewritten as each run ends, so
    the report (and `--report-only`) can name the runs that did not complete."""

    def __init__(self, out: Path, study: StudyPlan, backend: str):
        self.path = out / STATUS_FILE
        self.lock = threading.Lock()
        # Attempts count per start of the study: a run that failed twice before gets two
        # more tries when the study is started again.
        self.outcomes = {spec.name: Outcome(spec.name) for spec in study.runs}
        self.before = self._load(self.path).get("runs", {})
        self.data = {"kind": study.kind, "preset": study.preset, "backend": backend,
                     "runs": {s.name: s.describe() for s in study.runs}}
        self.save()

    @staticmethod
    def _load(path: Path) -> dict:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return {}

    def update(self, outcome: Outcome) -> None:
        if outcome.how == ["complete"]:  # nothing run now: keep what made the recording
            outcome.run_seconds = float(self.before.get(outcome.name, {}).get("run_seconds", 0))
        else:
            outcome.run_seconds = outcome.seconds
        with self.lock:
            self.outcomes[outcome.name] = outcome
            self.save()

    def save(self) -> None:
        for name, described in self.data["runs"].items():
            described |= asdict(self.outcomes[name])
            described.pop("name", None)
        replace_atomically(self.path, json.dumps(self.data, indent=1).encode())


def read_status(out: Path) -> dict:
    return Status._load(out / STATUS_FILE)


def run_timings(out: Path) -> dict[str, float]:
    """Each complete run's wall time, as the status file keeps it (0: not known)."""
    runs = read_status(out).get("runs", {})
    return {name: r["run_seconds"] for name, r in runs.items()
            if r.get("state") == "complete" and r.get("run_seconds")}


# -- the local runner ------------------------------------------------------------------------


def run_local(study: StudyPlan, out: Path, jobs: int, status: Status,
              run_args: tuple[str, ...] = ()) -> dict[str, Outcome]:
    """Every run as `asmq run` subprocesses here, `jobs` at a time, each tried at most twice.
    Ctrl-C (or SIGTERM) stops the runs in hand cleanly, starts nothing more, and leaves them
    to be resumed by the same command."""
    rec_dir = out / "recordings"
    node = socket.gethostname()

    def one(spec: RunSpec) -> Outcome:
        outcome = Outcome(spec.name, node=node)
        while outcome.attempts < ATTEMPTS and not STOP.is_set():
            code, how, seconds = attempt(spec, rec_dir, study.greedy_every, run_args)
            outcome.attempts += 1
            outcome.codes.append(code)
            outcome.how.append(how)
            outcome.seconds += seconds
            if code == 0:
                break
        return finish(outcome, spec, rec_dir, status)

    with stopping_on_signals(), ThreadPoolExecutor(max_workers=jobs) as pool:
        return {o.name: o for o in pool.map(one, study.runs)}


@contextlib.contextmanager
def stopping_on_signals(interrupt_main: bool = False):
    """While the study runs: SIGINT and SIGTERM set STOP (and with `interrupt_main`, raise
    KeyboardInterrupt in the main thread once, so a Ray driver can cancel its tasks)."""
    STOP.clear()
    STOPPED.clear()
    STOPPED_BY.clear()

    def handler(signum, frame):
        first = not STOP.is_set()
        STOP.set()
        STOPPED_BY.append(signum)
        note_stop(signum)  # the study dies of it at its end, as every asmq command does
        print(f"study: {signal.Signals(signum).name}: stopping the runs in hand (they "
              "checkpoint); the same command resumes them", file=sys.stderr, flush=True)
        if first and interrupt_main:
            raise KeyboardInterrupt

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, previous in old.items():
            signal.signal(sig, previous)


def finish(outcome: Outcome, spec: RunSpec, rec_dir: Path, status: Status) -> Outcome:
    """Settle a run's outcome from its recording, print one line, record it."""
    state, problems = recording_state(rec_dir, spec)
    if state == "complete":
        outcome.state, outcome.problems = "complete", []
    else:
        outcome.state = "interrupted" if STOP.is_set() else "failed"
        outcome.problems = problems or ["no recording"]
        last = _last_line(rec_dir / f"{spec.name}.study.log")
        if last and outcome.state == "failed":
            outcome.problems.append(f"last output: {last}")
    if outcome.how == ["complete"]:
        print(f"study: {spec.name}: already complete", flush=True)
    else:
        tried = ", ".join(f"{h} exit {c}" for h, c in zip(outcome.how, outcome.codes))
        print(f"study: {spec.name}: {outcome.state} after {outcome.seconds:.0f} s "
              f"({tried}{'; ' + '; '.join(outcome.problems) if outcome.problems else ''})",
              flush=True)
    status.update(outcome)
    return outcome


def _last_line(path: Path) -> str:
    try:
        lines = [x.strip() for x in path.read_text(errors="replace").splitlines()[-20:]]
    except OSError:
        return ""
    lines = [x for x in lines if x and not x.startswith("==")]
    return lines[-1][:200] if lines else ""
