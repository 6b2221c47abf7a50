"""What a finished run leaves on disk, and how long the command takes after its last step.

    python benchmarks/bench_finished_run.py a71a49e .                  # 300 and 5,000 episodes
    python benchmarks/bench_finished_run.py HEAD~ . --episodes 300 --rounds 3

For each commit (exported as `bench_levers.py` does; `.` is the work tree), one `asmq run
--preset paper` per episode count and round, interleaved: the bytes left in its folder
(the recording, the checkpoints folder, everything else), the command's wall time, and
the seconds from the last step to the command's end (the exit against the last step
block's time in the recording: the end checkpoint, the end message, the recorder's last
write and the exits). A short run of each commit first compiles its numba code. Medians
per commit, the load average beside them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_levers import export  # noqa: E402


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def last_step_ns(recording: Path) -> int:
    from asmq.services.recording.reader import read_recording

    return max(message.log_time for message in read_recording(recording).iter_raw("/steps"))


def one_run(path: Path, episodes: int, out: Path) -> dict:
    command = [sys.executable, "-m", "asmq", "run", "--quiet", "--preset", "paper",
               "--episodes", str(episodes), "--run", "r", "--out", str(out)]
    started = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True, cwd=path,
                          env={**os.environ, "PYTHONPATH": str(path)})
    ended_ns, wall = time.time_ns(), time.monotonic() - started
    if done.returncode != 0:
        raise SystemExit(f"asmq run exited {done.returncode}: {done.stdout[-500:]}")
    recording = out / "r.mcap"
    return {"wall_s": wall, "tail_s": (ended_ns - last_step_ns(recording)) / 1e9,
            "recording_mb": recording.stat().st_size / 1e6,
            "checkpoints_mb": folder_bytes(out / "checkpoints") / 1e6,
            "other_mb": (folder_bytes(out) - recording.stat().st_size
                         - folder_bytes(out / "checkpoints")) / 1e6,
            "files": sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("commits", nargs="+", help="commits to compare ('.': the work tree)")
    parser.add_argument("--episodes", type=int, nargs="+", default=[300, 5000])
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        paths = [export(c, Path(tmp) / f"c{i}") for i, c in enumerate(args.commits)]
        for i, path in enumerate(paths):  # every process compiles its code once, here
            one_run(path, 3, Path(tmp) / f"warm-{i}")
        results: dict[tuple[int, int], list[dict]] = {}
        for r in range(args.rounds):
            for episodes in args.episodes:
                for i in range(len(paths)):
                    out = Path(tmp) / f"out-{r}-{episodes}-{i}"
                    results.setdefault((i, episodes), []).append(
                        one_run(paths[i], episodes, out))
        print(f"load average {os.getloadavg()[0]:.1f} (1 min) at the end")
        for episodes in args.episodes:
            for i, commit in enumerate(args.commits):
                rows = results[(i, episodes)]
                med = {k: statistics.median(row[k] for row in rows)
                       for k in ("wall_s", "tail_s", "recording_mb", "checkpoints_mb",
                                 "other_mb")}
                print(f"{episodes:>6,} episodes  {commit:>10}: recording "
                      f"{med['recording_mb']:7.1f} MB, checkpoints {med['checkpoints_mb']:7.1f} "
                      f"MB, other {med['other_mb']:5.2f} MB; wall {med['wall_s']:6.1f} s, last "
                      f"step to exit {med['tail_s']:5.2f} s; files: "
                      f"{', '.join(rows[-1]['files'])}")


if __name__ == "__main__":
    main()
