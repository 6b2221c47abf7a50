"""Replay speed and memory: MCAP recording -> .rrd with every per-step row.

    python benchmarks/bench_replay.py                 # 1 M and 6 M steps
    python benchmarks/bench_replay.py --steps 200000  # a quick one

Records one paper-preset run per size with `asmq run` (greedy episodes every 10; a paper
episode is 6000 steps until the learner finishes its tasks) into a temporary folder, and
times `asmq train` on the same config (its own steps/s line: the learner alone), then
replays each in fresh subprocesses (`--steps all`, so every step
gets its bar charts, flags, E(s, a) and UAV position), twice per process, and prints, per
size: steps, the replay's own time (reading, decoding, logging and writing the .rrd;
start-up and imports left out) and rate for the second ("warm") replay, its CPU time as a
rate (the process's, all threads: the figure that other load on this 2-core machine
disturbs least), the first ("cold") replay's rate, the bytes per step of the .rrd, and the
process's peak resident memory beside its resident memory before any replay. Memory should
stay flat: the larger recording should peak about where the smaller one does. Then the
whole `asmq replay` command (start-up and imports included) on the largest size.
Then, for the smallest size, Rerun alone: the replay's own send_columns calls captured
ahead and sent again to a fresh .rrd (no reading, decoding or building of columns), the
fastest any replay of these rows could be through Rerun's SDK on this machine.
Target: replay with every per-step row at least as fast as `asmq train`.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PAPER_EPISODE_STEPS = 6000
ASMQ = [sys.executable, "-c", "import sys; from asmq.services.cli import main; sys.exit(main())"]

# The child: imports first (not timed), then the replay twice (the first pays the one-time
# costs: lazy imports inside rerun, the recording stream's threads), then its figures as JSON.
CHILD = r"""
import json, os, resource, sys, time
import numpy, pyarrow, rerun, rerun.blueprint
from asmq.services.recording.reader import read_recording
from asmq.services.tools.replay.write import replay

def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
rec = read_recording(sys.argv[1])
out = {}
for name in ("cold", "warm"):
    path = f"{sys.argv[2]}.{name}.rrd"
    c0 = cpu()
    stats = replay([rec.paths], path, steps="all", recordings=[rec])
    out[name] = {"seconds": stats.seconds, "cpu": cpu() - c0}
    out["steps"], out["bytes"] = stats.steps, stats.bytes
    os.unlink(path)
out["rss_peak_kib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out["rss_before_kib"] = before
# Rerun alone (the smallest size only: the captured calls hold every row in memory): the
# same send_columns calls, made ahead and captured, then sent to a fresh .rrd and flushed;
# no reading, decoding or building of columns: the floor for these rows
if sys.argv[3] == "floor":
    from asmq.services.tools.replay.write import log_runs, new_stream
    calls = []
    class Capture:
        def send_columns(self, *args, **kwargs):
            calls.append((args, kwargs))
        def __getattr__(self, name):
            return lambda *a, **k: None
    log_runs(Capture(), [rec], steps="all")
    sink = new_stream()
    sink.save(f"{sys.argv[2]}.floor.rrd")
    t0 = time.perf_counter()
    for args, kwargs in calls:
        sink.send_columns(*args, **kwargs)
    sink.flush()
    out["rerun_only"] = time.perf_counter() - t0
    sink.disconnect()
    os.unlink(f"{sys.argv[2]}.floor.rrd")
    del calls
print(json.dumps(out))
"""


def record(folder: Path, episodes: int) -> Path:
    run = f"bench{episodes}"
    subprocess.run(
        [sys.executable, "-c", "import sys; from asmq.services.cli import main; sys.exit(main())",
         "run", "--preset", "paper", "--episodes", str(episodes), "--run", run, "--out",
         str(folder), "--quiet"],
        check=True, capture_output=True,
    )
    return folder / f"{run}.mcap"


def train_rate(episodes: int) -> float:
    """`asmq train`'s own steps/s on the same config (numba compiled before: it runs twice)."""
    rates = []
    for _ in range(2):
        out = subprocess.run([*ASMQ, "train", "--preset", "paper", "--episodes", str(episodes),
                              "--quiet"], check=True, capture_output=True, text=True).stdout
        rates.append(float(re.search(r"([\d,]+) steps/s", out).group(1).replace(",", "")))
    return max(rates)


def replay_in_child(mcap: Path, out: Path, floor: bool) -> dict:
    result = subprocess.run([sys.executable, "-c", CHILD, str(mcap), str(out),
                             "floor" if floor else "-"],
                            check=True, capture_output=True, text=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[1_000_000, 6_000_000],
                        help="recording sizes, in steps (paper preset: 6000 an episode)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="replays per size; the fastest is reported, memory is the most")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rows, floors = [], []
        for size in args.steps:
            episodes = max(1, math.ceil(size / PAPER_EPISODE_STEPS))
            mcap = record(folder, episodes)
            runs = [replay_in_child(mcap, folder / f"r{episodes}.{i}", floor=not floors)
                    for i in range(args.repeat)]
            floors += [(r["steps"], r["rerun_only"]) for r in runs if "rerun_only" in r]
            rows.append((
                episodes, runs[0]["steps"], runs[0]["bytes"],
                min(r["warm"]["seconds"] for r in runs), min(r["warm"]["cpu"] for r in runs),
                min(r["cold"]["seconds"] for r in runs),
                max(r["rss_peak_kib"] for r in runs), max(r["rss_before_kib"] for r in runs),
                train_rate(episodes),
            ))
        started = time.perf_counter()
        subprocess.run(
            [sys.executable, "-c", "import sys; from asmq.services.cli import main; sys.exit(main())",
             "replay", str(mcap), "-o", str(folder / "cli.rrd"), "--steps", "all", "--quiet"],
            check=True,
        )
        cli_wall = time.perf_counter() - started
    print(f"asmq replay, paper preset, --steps all; best of {args.repeat} processes "
          "(warm: a second replay in the same process; memory: the highest peak)")
    print(f"{'episodes':>8} {'steps':>11} {'warm s':>7} {'steps/s':>11} {'steps/cpu-s':>12} "
          f"{'cold steps/s':>13} {'train steps/s':>14} {'B/step':>7} {'peak RSS':>9} "
          f"{'RSS before':>11} {'growth':>7}")
    for episodes, steps, size, warm, cpu, cold, peak, before, train in rows:
        print(f"{episodes:>8} {steps:>11,} {warm:>7.2f} {steps / warm:>11,.0f} "
              f"{steps / cpu:>12,.0f} {steps / cold:>13,.0f} {train:>14,.0f} "
              f"{size / steps:>7.1f} {peak / 1024:>6.0f} MB {before / 1024:>8.0f} MB "
              f"{(peak - before) / 1024:>4.0f} MB")
    steps = rows[-1][1]
    print(f"whole `asmq replay` command, {steps:,} steps: {cli_wall:.2f} s "
          f"({steps / cli_wall:,.0f} steps/s, start-up and imports included)")
    floor_steps, floor_seconds = floors[0][0], min(seconds for _, seconds in floors)
    floor = floor_steps / floor_seconds
    print(f"Rerun alone, the same rows ({floor_steps:,} steps: the replay's send_columns "
          f"calls made ahead, then sent to an .rrd and flushed): {floor_seconds:.2f} s, "
          f"{floor:,.0f} steps/s = {floor / rows[0][8]:.2f}x asmq train")
    for row in rows:
        rate, train = row[1] / row[3], row[8]
        print(f"{row[1]:,} steps: replay {rate:,.0f} steps/s vs asmq train {train:,.0f} "
              f"steps/s: {'at least as fast' if rate >= train else 'SLOWER'} "
              f"({rate / train:.2f}x)")


if __name__ == "__main__":
    main()
