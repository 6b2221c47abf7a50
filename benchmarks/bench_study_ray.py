"""What Ray adds to a study: the quick study locally and on a one-host Ray cluster.

    python benchmarks/bench_study_ray.py                 # quick study, --seeds 1, 2 rounds
    python benchmarks/bench_study_ray.py --rounds 3 --seeds 1

Starts its own Ray head on 127.0.0.1 (loopback only, 2 CPUs, like tests/test_study_ray.py)
and stops it (its process group) at the end. Prints: the head's start-up; per round, the
wall time of `asmq study quick` with local subprocesses (`--jobs 2`) and with `--ray`
(2 CPUs, 1 per run), alternated so both see the same machine load; then what Ray costs on
its own: `ray.init` against the running head, an empty task's round trip, and carrying a
recording's bytes back from a task (the study's own recordings' sizes, and 100 MB).
Needs the ray extra.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_head(temp: Path) -> tuple[subprocess.Popen, str, float]:
    port = free_port()
    log = open(temp / "head.log", "w")
    started = time.perf_counter()
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
         "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2",
         "--include-dashboard", "false", "--ray-client-server-port", str(free_port()),
         "--dashboard-agent-listen-port", str(free_port()), "--disable-usage-stats",
         "--temp-dir", str(temp)],
        stdout=log, stderr=subprocess.STDOUT, env=os.environ | RAY_ENV, start_new_session=True)
    while "Ray runtime started" not in (temp / "head.log").read_text():
        if head.poll() is not None:
            raise SystemExit((temp / "head.log").read_text())
        time.sleep(0.1)
    return head, f"127.0.0.1:{port}", time.perf_counter() - started


def stop_head(head: subprocess.Popen) -> None:
    os.killpg(head.pid, signal.SIGTERM)
    try:
        head.wait(20)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(head.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def study(out: Path, seeds: int, ray: str | None) -> float:
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "asmq", "study", "quick", "--seeds", str(seeds), "--out",
           str(out)] + (["--ray", ray] if ray else [])
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ | RAY_ENV)
    seconds = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(proc.stdout + proc.stderr)
    return seconds


def ray_costs(address: str, sizes: list[int]) -> dict[str, float]:
    os.environ.update(RAY_ENV)
    import ray

    started = time.perf_counter()
    ray.init(address=address, log_to_driver=False)
    costs = {"ray.init": time.perf_counter() - started}

    @ray.remote(num_cpus=1, max_retries=0)
    def nothing():
        return None

    @ray.remote(num_cpus=1, max_retries=0)
    def payload(n):
        return b"\0" * n

    ray.get(nothing.remote())  # a worker up
    rounds = []
    for _ in range(5):
        t = time.perf_counter()
        ray.get(nothing.remote())
        rounds.append(time.perf_counter() - t)
    costs["empty task round trip"] = statistics.median(rounds)
    for n in sizes:
        t0 = time.perf_counter()
        ray.get(nothing.remote())
        base = time.perf_counter() - t0
        t = time.perf_counter()
        data = ray.get(payload.remote(n))
        assert len(data) == n
        costs[f"{n / 1e6:.1f} MB back from a task (minus an empty task)"] = max(
            0.0, time.perf_counter() - t - base)
    ray.shutdown()
    return costs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seeds", type=int, default=1)
    args = p.parse_args()
    temp = Path(tempfile.mkdtemp(prefix="asmq-bench-ray-", dir="/tmp"))
    head, address, head_s = start_head(temp)
    try:
        print(f"ray head on {address}: up in {head_s:.1f} s")
        local, on_ray = [], []
        for r in range(args.rounds):
            local.append(study(temp / "local", args.seeds, None))
            on_ray.append(study(temp / "ray", args.seeds, address))
            print(f"round {r + 1}: local {local[-1]:.1f} s, ray {on_ray[-1]:.1f} s", flush=True)
        sizes = sorted(p.stat().st_size for p in (temp / "ray" / "recordings").glob("*.mcap"))
        print(f"quick study, --seeds {args.seeds}: local (--jobs 2) median "
              f"{statistics.median(local):.1f} s, ray (2 CPUs) median "
              f"{statistics.median(on_ray):.1f} s, ray adds "
              f"{statistics.median(on_ray) - statistics.median(local):+.1f} s")
        print(f"recordings: {', '.join(f'{s / 1e6:.1f} MB' for s in sizes)}")
        for name, seconds in ray_costs(address, [max(sizes), 100_000_000]).items():
            print(f"{name}: {seconds * 1000:.0f} ms")
    finally:
        stop_head(head)
        shutil.rmtree(temp, ignore_errors=True)


if __name__ == "__main__":
    main()
