"""End-to-end recording speed: trainer -> Zenoh -> evaluator + recorder -> MCAP.

    python benchmarks/bench_services.py --episodes 300

Runs, in one command: the learner alone in this process (no recording), then `asmq run`
(three processes on loopback) on the same config, and prints both rates, their ratio and
the bytes per recorded step on disk. The recorded rate is steady state: recorded steps
divided by the time between the first and the last step block's log time (a block's log
time is the trainer's time of making it, the run's clock: with BLOCK flow control the
trainer runs at most the consumers' queues, 256 blocks, ahead of the recorder, so on long
runs this is the recorded rate), so process start-up is left out; the wall
time of the whole command is printed beside it. Targets: recording costs at most
2x, at least 1 M recorded steps/s, at most 16 bytes per recorded step.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from asmq.config import build_config
from asmq.services.recording.reader import read_recording
from asmq.training import make_learner


def unrecorded_rate(algo: str, episodes: int) -> float:
    trainer = make_learner(build_config("paper", overrides={"learner.algo": algo}))
    trainer.run_episode(copy_records=False)
    steps, started = 0, time.perf_counter()
    for _ in range(episodes):
        steps += trainer.run_episode(copy_records=False).summary.total_steps
    return steps / (time.perf_counter() - started)


def recorded_run(algo: str, episodes: int, out: Path) -> tuple[float, float, int, int]:
    """(steady steps/s, wall seconds, steps, bytes on disk) of one `asmq run`."""
    started = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "asmq", "run", "--algo", algo, "--episodes", str(episodes),
         "--greedy-every", "0", "--run", "bench", "--out", str(out), "--quiet"],
        check=True, capture_output=True,
    )
    wall = time.perf_counter() - started
    path = out / "bench.mcap"
    recording = read_recording([path])
    times = [raw.log_time for raw in recording.iter_raw("/steps")]
    steps = recording.total_steps
    first_block = recording.steps[0].steps
    steady = (steps - first_block) / ((times[-1] - times[0]) / 1e9)
    return steady, wall, steps, path.stat().st_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--algo", default="asm")
    args = parser.parse_args()
    alone = unrecorded_rate(args.algo, args.episodes)
    with tempfile.TemporaryDirectory() as folder:
        steady, wall, steps, size = recorded_run(args.algo, args.episodes, Path(folder))
    print(f"paper preset, {args.algo}, {args.episodes} episodes, {steps:,} steps")
    print(f"unrecorded training (one process):   {alone:>12,.0f} steps/s")
    print(f"recorded end to end (steady state):  {steady:>12,.0f} steps/s")
    print(f"recording costs:                     {alone / steady:>12.2f}x")
    print(f"whole `asmq run` incl. start-up:     {wall:>12.1f} s ({steps / wall:,.0f} steps/s)")
    print(f"on disk:                             {size / steps:>12.2f} bytes/step "
          f"({size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main()
