"""Soak: a paper-preset run through a router, the recorder and then the evaluator killed
(kill -9) and the run resumed after each, ending complete; every process's RSS over the run.

    python benchmarks/soak.py --episodes 3000 --out /tmp/soak [--kill-after 20]

Prints one line per event and, at the end, the verify line and the peak and last RSS of
each process (sampled every second from /proc/PID/status). Exit status 0 when verify says
complete.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from asmq.services.transport import free_port  # noqa: E402

RUN = "soak"


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class Sampler(threading.Thread):
    def __init__(self):
        super().__init__(daemon=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self.t0 = time.monotonic()
        self.stop = threading.Event()

    def watch(self, name: str, proc: subprocess.Popen) -> None:
        self.procs[name] = proc

    def run(self) -> None:
        while not self.stop.wait(1.0):
            for name, proc in list(self.procs.items()):
                if proc.poll() is None and (mb := rss_mb(proc.pid)) is not None:
                    self.samples.setdefault(name, []).append((time.monotonic() - self.t0, mb))


def log(text: str, t0: float) -> None:
    print(f"[{time.monotonic() - t0:7.1f} s] {text}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--out", default="/tmp/asmq-soak")
    ap.add_argument("--kill-after", type=float, default=20.0,
                    help="seconds into a segment before its consumer is killed")
    args = ap.parse_args()
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    asmq = [sys.executable, "-m", "asmq"]
    client = ["--mode", "client", "--connect", endpoint, "--run", RUN]
    sampler = Sampler()
    sampler.start()
    t0 = sampler.t0

    def start(name: str, *cmd: str) -> subprocess.Popen:
        logf = open(out / f"{name}.log", "a")
        proc = subprocess.Popen([*asmq, *cmd], stdout=logf, stderr=logf)
        sampler.watch(name + f"#{len([k for k in sampler.procs if k.startswith(name)])}", proc)
        return proc

    router = start("router", "router", "--listen", endpoint)
    time.sleep(2)
    trainer_args = [*client, "--checkpoint-dir", str(out / "checkpoints"),
                    "--checkpoint-seconds", "5", "--wait", "120"]
    segments = [("recorder", signal.SIGKILL), ("evaluator", signal.SIGKILL), (None, None)]
    for n, (victim, sig) in enumerate(segments):
        first = ["--preset", "paper", "--episodes", str(args.episodes)] if n == 0 else ["--resume"]
        procs = {"trainer": start("trainer", "trainer", *trainer_args, *first),
                 "evaluator": start("evaluator", "evaluator", *client),
                 "recorder": start("recorder", "recorder", *client, "--out", str(out))}
        log(f"segment {n} started", t0)
        started = time.monotonic()
        if victim:
            while time.monotonic() - started < args.kill_after:
                if procs["trainer"].poll() is not None:
                    break
                time.sleep(0.2)
            if procs["trainer"].poll() is None:
                procs[victim].send_signal(sig)
                log(f"killed the {victim} (signal {sig.name})", t0)
        for name, proc in procs.items():
            code = proc.wait(1800)
            log(f"{name} exited {code}", t0)
        if all(p.returncode == 0 for p in procs.values()):
            break
    router.send_signal(signal.SIGTERM)
    router.wait(30)
    sampler.stop.set()
    verify = subprocess.run([*asmq, "verify", str(out / f"{RUN}.mcap")], capture_output=True,
                            text=True)
    log(f"verify: {verify.stdout.strip()} (exit {verify.returncode})", t0)
    print("RSS (MB) per process: peak / last sample / samples")
    for name, samples in sampler.samples.items():
        peak = max(mb for _, mb in samples)
        print(f"  {name:12s} {peak:8.1f} / {samples[-1][1]:8.1f} / {len(samples)}")
    return verify.returncode


if __name__ == "__main__":
    sys.exit(main())
