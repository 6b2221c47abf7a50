"""A slow outside subscriber of `steps` holds the whole run back (docs/services.md).

    python benchmarks/bench_slow_subscriber.py
    python benchmarks/bench_slow_subscriber.py --sleep-ms 10 --episodes 300

Times `asmq run --preset small` alone, then again with a subscriber in this process that
finds the run through its run file (as any client would) and sleeps in its callback for
every step block: every publisher is RELIABLE with congestion control BLOCK, so the
trainer waits for it as it waits for the recorder.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from asmq.services import transport


def timed_run(out: Path, run: str, episodes: int) -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "asmq", "run", "--preset", "small", "--episodes",
                    str(episodes), "--run", run, "--out", str(out), "--quiet"], check=True,
                   capture_output=True)
    return time.perf_counter() - started


def slow_subscriber(run_file: Path, key: str, sleep_s: float, done: threading.Event,
                    got: list) -> None:
    while not run_file.exists() and not done.is_set():
        time.sleep(0.02)
    time.sleep(0.2)  # the run file gets its endpoint once the trainer listens
    endpoints = json.loads(run_file.read_text())["connect"]
    session = transport.open_session(transport.Endpoints(connect=tuple(endpoints)))

    def on_block(sample) -> None:
        got.append(1)
        time.sleep(sleep_s)

    subscriber = session.declare_subscriber(key, on_block)
    done.wait()
    subscriber.undeclare()
    session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--sleep-ms", type=float, default=50.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        alone = timed_run(out, "alone", args.episodes)
        done, got = threading.Event(), []
        watcher = threading.Thread(target=slow_subscriber, args=(
            out / "slowed.json", "asmq/run/slowed/steps", args.sleep_ms / 1000, done, got))
        watcher.start()
        slowed = timed_run(out, "slowed", args.episodes)
        done.set()
        watcher.join()
    print(f"asmq run --preset small --episodes {args.episodes}: {alone:.1f} s alone, "
          f"{slowed:.1f} s with a subscriber of steps that sleeps {args.sleep_ms:g} ms a "
          f"block ({len(got)} blocks reached it)")


if __name__ == "__main__":
    main()
