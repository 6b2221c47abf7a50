"""Is the recording whole when a user's machine does what machines do? Counts "whole: K of N".

A run is whole when `asmq run` exits 0, leaves one segment, and `asmq verify` calls it
complete, with no command typed after the fault. The cases, each through `asmq run` as a
user types it:

- unfaulted, warm numba cache, and cold (a fresh `NUMBA_CACHE_DIR`: every process compiles);
- starved: `nice -n 19` beside two busy loops at normal priority, from the start (a small
  world: ~1.5 % of a core each) and from mid-run (every process reniced, the loops started);
- paused: the evaluator or the recorder gets SIGSTOP for 12 s or 30 s, then SIGCONT, at
  start-up (as soon as it runs), mid-run, or at the end message (when the trainer says it
  sent the end);
- killed: the evaluator or the recorder gets SIGKILL mid-run (`asmq run` starts it again).

    python benchmarks/whole_under_pressure.py                  # every case once
    python benchmarks/whole_under_pressure.py --repeat 3 --only pause
    python benchmarks/whole_under_pressure.py --episodes 1000 --preset small

Each line: the case, whole or not (and why), the run's wall time; then per group
"whole: K of N". Only processes this script started are signalled, by pid.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

END_LINE = "trainer: sent the end of run"


def run_file_pids(out: Path, run: str) -> dict:
    try:
        return json.loads((out / f"{run}.json").read_text()).get("pids", {})
    except (OSError, ValueError):
        return {}


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def one_run(args, out: Path, run: str, fault=None, env=None, prefix=(),
            world=None) -> tuple[bool, str, float]:
    """One `asmq run` (of `world`, else the flags' preset and episodes); `fault(out, run)`
    runs beside it. (whole, why not, wall seconds)."""
    world = world or ("--preset", args.preset, "--episodes", str(args.episodes))
    command = [*prefix, sys.executable, "-m", "asmq", "run", "--quiet", *world, "--algo",
               args.algo, "--run", run, "--out", str(out)]
    started = time.monotonic()
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, **(env or {})})
    try:
        if fault is not None:
            fault(out, run)
        output, _ = proc.communicate(timeout=args.timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        output, _ = proc.communicate()
        return False, f"no end within {args.timeout:g} s", time.monotonic() - started
    wall = time.monotonic() - started
    segments = sorted(p.name for p in out.glob(f"{run}*.mcap"))
    verify = subprocess.run([sys.executable, "-m", "asmq", "verify", str(out / f"{run}.mcap")],
                            capture_output=True, text=True)
    problems = []
    if proc.returncode != 0:
        problems.append(f"exit {proc.returncode}")
    if len(segments) != 1:
        problems.append(f"{len(segments)} segments")
    if verify.returncode != 0 or not verify.stdout.startswith("ok"):
        problems.append("verify: " + (verify.stdout + verify.stderr).strip().splitlines()[-1])
    if problems:
        tail = [line for line in output.splitlines() if line.strip()][-3:]
        return False, "; ".join(problems) + " | " + " / ".join(tail), wall
    note = ""
    if run in PAUSES:
        rates = rates_around(out / f"{run}.mcap", *PAUSES[run])
        note = ("" if rates is None else
                f"steps/s 3 s before the pause {rates[0]:,.0f}, 2-5 s after {rates[1]:,.0f}")
    return True, note, wall


def signal_consumer(role: str, moment: str, action, at_s: float):
    """A fault: `action(pid)` on the role's process at the moment named."""
    def fault(out: Path, run: str) -> None:
        if not wait_until(lambda: role in run_file_pids(out, run), 60):
            return
        if moment == "mid":
            time.sleep(at_s)
        elif moment == "end":
            log = out / f"{run}.log"
            wait_until(lambda: log.exists() and END_LINE in log.read_text(errors="replace"),
                       600)
        pid = run_file_pids(out, run).get(role)
        if pid:
            if action is kill:
                kill(pid)
            else:
                action(pid, run)
    return fault


PAUSES: dict[str, tuple[int, int]] = {}  # run -> (SIGSTOP, SIGCONT) in UNIX ns


def pause(seconds: float):
    def action(pid: int, run: str = "") -> None:
        stopped = time.time_ns()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(seconds)
        os.kill(pid, signal.SIGCONT)
        PAUSES[run] = (stopped, time.time_ns())
    return action


def rates_around(path: Path, stopped: int, resumed: int, window_s: float = 3.0):
    """The trainer's steps/s (from the step blocks' times on its clock) in the `window_s`
    before the pause and from 2 s after it: whether the run is back to speed within
    seconds. None where the run ended before that window."""
    from asmq.schemas import asmq_v1_pb2 as pb
    from asmq.services.recording.reader import read_recording

    window = int(window_s * 1e9)
    before = after = 0
    last = 0
    for message in read_recording(path).iter_raw("/steps"):
        steps = pb.StepBlockHeader.FromString(message.data).steps
        last = max(last, message.log_time)
        if stopped - window <= message.log_time < stopped:
            before += steps
        if resumed + 2e9 <= message.log_time < resumed + 2e9 + window:
            after += steps
    if last < resumed + 2e9 + window or not before:
        return None
    return before / window_s, after / window_s


def kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def busy_loops(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


LOOPS: list[subprocess.Popen] = []  # started by a fault; ended after its run


def starve_mid_run(at_s: float):
    """A fault: `at_s` into the run, every process of it to nice 19 and two busy loops
    beside them (what a shared machine does to a long run)."""
    def fault(out: Path, run: str) -> None:
        if not wait_until(lambda: "recorder" in run_file_pids(out, run), 60):
            return
        time.sleep(at_s)
        for pid in run_file_pids(out, run).values():
            subprocess.run(["renice", "-n", "19", "-p", str(pid)], capture_output=True)
        LOOPS.extend(busy_loops(2))
    return fault


def cases(args):
    """(group, name, keyword arguments of one_run) for every case."""
    yield "unfaulted", "warm", {}
    yield "unfaulted", "cold cache", {"env": {"NUMBA_CACHE_DIR": tempfile.mkdtemp()}}
    # a process at nice 19 beside two busy loops gets ~1.5 % of a core here: a small world,
    # so that the run ends within the timeout; what counts is that no process is taken as gone
    yield "starved", "nice 19 beside 2 busy loops", {
        "prefix": ("nice", "-n", "19"), "busy": 2,
        "world": ("--preset", "small", "--episodes", str(args.starved_episodes))}
    yield "starved", "nice 19 and 2 busy loops from mid-run", {
        "fault": starve_mid_run(args.mid_s),
        "world": ("--preset", "small", "--episodes", str(args.starved_episodes))}
    for role in ("evaluator", "recorder"):
        for seconds in (12, 30):
            for moment in ("start", "mid", "end"):
                yield "pause", f"{role} SIGSTOP {seconds} s at {moment}", {
                    "fault": signal_consumer(role, moment, pause(seconds), args.mid_s)}
        yield "kill", f"{role} SIGKILL mid-run", {
            "fault": signal_consumer(role, "mid", kill, args.mid_s)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--algo", default="asm")
    p.add_argument("--episodes", type=int, default=4000)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--starved-episodes", type=int, default=300,
                   help="episodes of the small world for the starved case")
    p.add_argument("--only", choices=("unfaulted", "starved", "pause", "kill"))
    p.add_argument("--mid-s", type=float, default=3.0, help="mid-run: seconds after start")
    p.add_argument("--timeout", type=float, default=600.0)
    args = p.parse_args()
    tally: dict[str, list[int]] = {}
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        n = 0
        for _ in range(args.repeat):
            for group, name, kw in cases(args):
                if args.only and group != args.only:
                    continue
                n += 1
                loops = busy_loops(kw.pop("busy", 0))
                try:
                    whole, why, wall = one_run(args, out, f"w{n}", **kw)
                finally:
                    for loop in loops + LOOPS:
                        loop.kill()
                        loop.wait()
                    LOOPS.clear()
                counts = tally.setdefault(group, [0, 0])
                counts[0] += whole
                counts[1] += 1
                print(f"{group:9} {name:34} {'whole' if whole else 'NOT WHOLE'} "
                      f"{wall:6.1f} s {why}", flush=True)
    for group, (k, total) in tally.items():
        print(f"{group}: whole: {k} of {total}")
    k, total = (sum(c[i] for c in tally.values()) for i in (0, 1))
    print(f"all: whole: {k} of {total}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
