"""The live view on a long run: does the viewer keep up, and what does it cost?

    pip install playwright           # a dev tool: the system Chromium, no browser download
    python benchmarks/bench_live.py [--episodes 20000] [--steps auto] [--baseline]

Starts `asmq watch --run R --serve-web --rrd live.rrd` (the web viewer on 127.0.0.1,
everything it sends also written to live.rrd), opens the viewer in headless Chromium
(software WebGL, as docs/take_screenshot.py does), then `asmq run` of a paper-preset run
(`asmq-bootstrap`, greedy episodes every 10) in a temporary folder. Samples every 0.5 s the
resident memory of the watcher (its own process: the viewer's server is another) and of
Chromium's page renderer. When the run is over, takes a screenshot every second until the
page is steady (the top bar no longer says "... s latency" and three screenshots in a row
are the same): that wait is how far behind the run the viewer was. Prints the run's
seconds (and, with --baseline, the same run's without a watcher first, so the two compare
on one machine), the peaks, the catch-up and the size of what the watcher sent (live.rrd:
the viewer's server keeps it all while it is under its memory limit, 1 GiB: nothing of
the early episodes is dropped). Targets (the live view at paper scale): watcher <= 500 MB, the viewer within
5 s of the run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_view import GL, VIEWPORT, free_port, latency_shown, wait_for_port  # noqa: E402

ASMQ = [sys.executable, "-m", "asmq"]


class Sampler(threading.Thread):
    def __init__(self, watcher_pid: int):
        super().__init__(daemon=True)
        self.watcher_pid = watcher_pid
        self.browser_pid: int | None = None
        self.watcher = self.renderer = 0
        self.stop = threading.Event()

    def run(self) -> None:
        import psutil

        while not self.stop.is_set():
            try:
                self.watcher = max(self.watcher, psutil.Process(self.watcher_pid).memory_info().rss)
            except psutil.Error:
                pass
            if self.browser_pid is not None:
                try:
                    for p in psutil.Process(self.browser_pid).children(recursive=True):
                        if "--type=renderer" in " ".join(p.cmdline()):
                            self.renderer = max(self.renderer, p.memory_info().rss)
                except psutil.Error:
                    pass
            self.stop.wait(0.5)


def run_args(folder: Path, run: str, episodes: int) -> list[str]:
    return [*ASMQ, "run", "--algo", "asm-bootstrap", "--episodes", str(episodes),
            "--greedy-every", "10", "--run", run, "--out", str(folder), "--quiet"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20000)
    p.add_argument("--steps", default="auto", help="asmq watch --steps")
    p.add_argument("--baseline", action="store_true", help="time the run alone first")
    p.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = p.parse_args()
    from io import BytesIO

    import psutil
    from PIL import Image
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if args.baseline:
            t0 = time.monotonic()
            subprocess.run(run_args(folder, "alone", args.episodes), check=True)
            print(f"run alone: {time.monotonic() - t0:.0f} s (load average "
                  f"{os.getloadavg()[0]:.2f})", flush=True)
        port = free_port()
        live = folder / "live.rrd"
        watcher = subprocess.Popen([*ASMQ, "watch", "--run", "live", "--serve-web", "--port",
                                    str(port), "--out", str(folder), "--rrd", str(live),
                                    "--steps", args.steps, "--timeout", "600"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                   start_new_session=True)
        sampler = Sampler(watcher.pid)
        sampler.start()
        run = None
        try:
            wait_for_port(port, 120)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=args.chromium, args=GL)
                sampler.browser_pid = next(
                    c.pid for c in psutil.Process(os.getpid()).children(recursive=True)
                    if "chrom" in c.name().lower() and "--type=" not in " ".join(c.cmdline()))
                page = browser.new_page(viewport=VIEWPORT)
                from urllib.parse import quote

                page.goto(f"http://127.0.0.1:{port}/?url="
                          + quote(f"rerun+http://127.0.0.1:{port + 1}/proxy", safe=""))
                time.sleep(5)
                t0 = time.monotonic()
                run = subprocess.Popen(run_args(folder, "live", args.episodes))
                run.wait()
                ended = time.monotonic()
                print(f"run with the live view: {ended - t0:.0f} s (load average "
                      f"{os.getloadavg()[0]:.2f})", flush=True)
                same, last, steady = 0, None, None
                while time.monotonic() - ended < 600:
                    at = time.monotonic() - ended
                    try:
                        image = Image.open(BytesIO(page.screenshot(timeout=60_000))).convert("RGB")
                    except Exception:
                        same, last = 0, None
                        continue
                    data = image.tobytes()
                    if latency_shown(image) or data != last:
                        same, steady = 0, at
                    else:
                        same += 1
                        if same >= 2:
                            break
                    last = data
                    time.sleep(1.0)
                page.screenshot(path=str(Path(tempfile.gettempdir()) / "bench_live.png"))
                browser.close()
            sampler.stop.set()
            print(f"viewer steady {steady:.0f} s after the run ended; watcher peak "
                  f"{sampler.watcher / 1e6:,.0f} MB, renderer peak {sampler.renderer / 1e6:,.0f} "
                  f"MB; the watcher sent {live.stat().st_size / 1e6 if live.exists() else 0:,.1f}"
                  f" MB (live.rrd)", flush=True)
        finally:
            if run is not None and run.poll() is None:
                run.send_signal(signal.SIGINT)
                run.wait(120)
            if watcher.poll() is None:
                watcher.send_signal(signal.SIGTERM)
                try:
                    watcher.wait(60)
                except subprocess.TimeoutExpired:
                    watcher.kill()
            err = watcher.stderr.read() if watcher.stderr else ""
            if "Traceback" in err:
                print(err[-3000:])


if __name__ == "__main__":
    main()
