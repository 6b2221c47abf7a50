"""End-to-end recording speed and CPU: trainer -> Zenoh -> evaluator + recorder -> MCAP.

    python benchmarks/bench_services.py --episodes 300 --pairs 3

Runs `asmq train` and `asmq run` (three processes on loopback, every step recorded and
scored) on the same config, `--pairs` times interleaved, and prints for each pair the
rates, their ratio, the CPU of a recorded step and the bytes per recorded step on disk,
with the load average beside it; then the medians.

- steady rate: recorded steps divided by the time between the first and the last step
  block's log time (a block's log time is when the trainer finished it, the run's clock:
  with BLOCK flow control the trainer runs at most the consumers' queues ahead of the
  recorder, so on long runs this is the recorded rate); start-up is left out.
- CPU per recorded step, steady: the CPU time of every process of the run (`asmq run`
  itself, the trainer, the evaluator, the recorder; all their threads) over that same
  window, read from /proc every 20 ms and interpolated at the window's ends, per step;
  and the same for each of those four processes.
- CPU per recorded step, whole command: the user + system time of `asmq run` and all its
  children (`getrusage(RUSAGE_CHILDREN)`, start-up and imports included), per step.
- context switches per 1,000 steps: voluntary + involuntary, from the same rusage; minor
  page faults per 1,000 steps in the steady window, from /proc.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ASMQ = [sys.executable, "-m", "asmq"]
CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
POLL_S = 0.02


def _children_of(pid: int) -> list[int]:
    found = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                stat = f.read()
        except OSError:
            continue
        if int(stat.rsplit(b")", 1)[1].split()[1]) == pid:
            found.append(int(entry.name))
    return found


def _cpu_ticks(pid: int) -> tuple[int, int] | None:
    """(utime + stime in clock ticks, minor page faults) of a process (all its threads);
    None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12]), int(fields[7])


ROLES = ("run", "trainer", "evaluator", "recorder")  # `asmq run` and its three children


def _role(pid: int, root: int) -> str:
    """Which process of the run `pid` is: `run` (the root) or the child's command word."""
    if pid == root:
        return "run"
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = f.read().split(b"\0")
    except OSError:
        return "run"
    return next((role for role in ROLES[1:] if role.encode() in argv), "run")


class CpuSampler:
    """Samples (wall ns, CPU seconds, minor page faults of the run's processes, then the
    CPU seconds of each of `ROLES`) while a run lasts."""

    def __init__(self, root: int):
        self.root = root
        self.pids: list[int] = [root]
        self.roles: dict[int, str] = {root: "run"}
        self.last: dict[int, tuple[int, int]] = {}
        self.samples: list[tuple] = []
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        next_scan = 0.0
        while not self.done.is_set():
            now = time.monotonic()
            # run, trainer, evaluator, recorder; a child read as "run" had not exec'd yet
            unknown = [pid for pid in self.pids[1:] if self.roles[pid] == "run"]
            if (len(self.pids) < 4 or unknown) and now >= next_scan:
                self.pids = [self.root, *_children_of(self.root)]
                for pid in self.pids:
                    if self.roles.get(pid, "run") == "run":
                        self.roles[pid] = _role(pid, self.root)
                next_scan = now + 0.1
            for pid in self.pids:
                ticks = _cpu_ticks(pid)
                if ticks is not None:
                    self.last[pid] = ticks
            by_role = dict.fromkeys(ROLES, 0)
            for pid, (t, _) in self.last.items():
                by_role[self.roles[pid]] += t
            self.samples.append((time.time_ns(), sum(by_role.values()) * CLOCK_TICK_S,
                                 sum(f for _, f in self.last.values()),
                                 *(by_role[role] * CLOCK_TICK_S for role in ROLES)))
            self.done.wait(POLL_S)

    def stop(self) -> None:
        self.done.set()
        self.thread.join()

    def at(self, t_ns: int, column: int = 1) -> float:
        """CPU seconds (column 1), page faults (2) or the CPU seconds of ROLES[column - 3]
        of the run up to wall time `t_ns` (linear between samples)."""
        before = [s for s in self.samples if s[0] <= t_ns]
        after = [s for s in self.samples if s[0] >= t_ns]
        if not before or not after:
            raise RuntimeError("the steady window lies outside the CPU samples")
        t0, c0, t1, c1 = before[-1][0], before[-1][column], after[0][0], after[0][column]
        return c0 if t1 == t0 else c0 + (c1 - c0) * (t_ns - t0) / (t1 - t0)


def recorded_run(algo: str, episodes: int, out: Path, env: dict | None = None,
                 extra: tuple[str, ...] = (), preset: str = "paper", keep: bool = False,
                 cwd: Path | None = None) -> dict:
    """One `asmq run` of `episodes` (no greedy episodes): its steady rate, wall time,
    steps, bytes on disk, CPU per step (steady and whole command), context switches; with
    `keep`, its recording too (else its files are removed)."""
    from asmq.services.recording.reader import read_recording

    run = f"bench-{algo}-{time.monotonic_ns()}"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    proc = subprocess.Popen([*ASMQ, "run", "--preset", preset, "--algo", algo,
                             "--episodes", str(episodes), "--greedy-every", "0", "--run", run,
                             "--out", str(out), "--quiet", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=cwd,
                            env=None if env is None else {**os.environ, **env})
    sampler = CpuSampler(proc.pid)
    output = proc.communicate()[0]
    wall = time.perf_counter() - started
    sampler.stop()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"asmq run exited {proc.returncode}:\n{output.decode()[-2000:]}")
    path = out / f"{run}.mcap"
    recording = read_recording([path])
    times = [raw.log_time for raw in recording.iter_raw("/steps")]
    steps = recording.total_steps
    window_steps = steps - recording.steps[0].steps
    window_s = (times[-1] - times[0]) / 1e9
    cpu_steady = sampler.at(times[-1]) - sampler.at(times[0])
    faults = sampler.at(times[-1], 2) - sampler.at(times[0], 2)
    cpu_all = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    switches = (after.ru_nvcsw - before.ru_nvcsw) + (after.ru_nivcsw - before.ru_nivcsw)
    size = path.stat().st_size
    if not keep:
        recording = None
        for file in out.glob(f"{run}*"):
            if file.is_file():
                file.unlink()
    return {"path": path, "steady": window_steps / window_s, "wall": wall, "steps": steps,
            "blocks": len(times), "bytes": size, "ns_steady": cpu_steady / window_steps * 1e9,
            "ns_all": cpu_all / steps * 1e9, "switches": switches / steps * 1000,
            "faults": faults / window_steps * 1000,
            "ns_by_role": {role: (sampler.at(times[-1], 3 + i) - sampler.at(times[0], 3 + i))
                           / window_steps * 1e9 for i, role in enumerate(ROLES)},
            "recording": recording}


def train_rate(algo: str, episodes: int, env: dict | None = None,
               preset: str = "paper", cwd: Path | None = None) -> tuple[float, float, int]:
    """(steps/s as `asmq train` reports it, wall seconds of the command, steps)."""
    started = time.perf_counter()
    out = subprocess.run([*ASMQ, "train", "--preset", preset, "--algo", algo, "--episodes",
                          str(episodes), "--quiet"], check=True, capture_output=True,
                         text=True, cwd=cwd, env=None if env is None else {**os.environ, **env})
    wall = time.perf_counter() - started
    found = re.search(r"\(([\d,]+) steps, ([\d,]+) steps/s", out.stdout)
    if not found:
        raise RuntimeError(f"asmq train printed no rate:\n{out.stdout}{out.stderr}")
    steps, rate = (int(g.replace(",", "")) for g in found.groups())
    return rate, wall, steps


def recording_file(text: str) -> Path:
    """An argparse type: an existing file (argparse then says so in one line)."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such recording: {text}")
    return path


def paper_recording(algo: str, episodes: int, folder: str | Path, run: str) -> Path:
    """A recording to read back: `asmq run` of `episodes` paper-preset episodes of `algo`,
    no greedy episodes, in `folder` as `run`.mcap."""
    done = subprocess.run([*ASMQ, "run", "--preset", "paper", "--algo", algo, "--episodes",
                           str(episodes), "--greedy-every", "0", "--run", run, "--out",
                           str(folder), "--quiet"], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"asmq run failed: {(done.stderr.strip() or 'no output')[-400:]}")
    return Path(folder) / f"{run}.mcap"


def load() -> float:
    return os.getloadavg()[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--algo", default="asm")
    parser.add_argument("--pairs", type=int, default=3,
                        help="train/run pairs, interleaved (default 3)")
    args = parser.parse_args()
    rows = []
    print(f"paper preset, {args.algo}, {args.episodes} episodes; {os.cpu_count()} CPUs")
    print(f"{'pair':>4} {'train steps/s':>14} {'run steady':>12} {'ratio':>6} "
          f"{'ns/step':>8} {'(whole)':>8} {'sw/1k':>6} {'B/step':>7} {'load':>5}")
    with tempfile.TemporaryDirectory() as folder:
        for pair in range(args.pairs):
            train, _, _ = train_rate(args.algo, args.episodes)
            run = recorded_run(args.algo, args.episodes, Path(folder))
            row = (train, run["steady"], train / run["steady"], run["ns_steady"],
                   run["ns_all"], run["switches"], run["bytes"] / run["steps"], load())
            rows.append(row)
            print(f"{pair:>4} {row[0]:>14,.0f} {row[1]:>12,.0f} {row[2]:>5.2f}x {row[3]:>8.0f} "
                  f"{row[4]:>8.0f} {row[5]:>6.1f} {row[6]:>7.2f} {row[7]:>5.1f}", flush=True)
            print("     ns/step by process, steady: " + ", ".join(
                f"{role} {ns:.0f}" for role, ns in run["ns_by_role"].items()), flush=True)
    med = [statistics.median(column) for column in zip(*rows)]
    print(f"{'med':>4} {med[0]:>14,.0f} {med[1]:>12,.0f} {med[2]:>5.2f}x {med[3]:>8.0f} "
          f"{med[4]:>8.0f} {med[5]:>6.1f} {med[6]:>7.2f} {med[7]:>5.1f}")


if __name__ == "__main__":
    main()
