"""How fast a replay's .rrd opens in Rerun's web viewer, and how much memory it takes.

    pip install playwright           # a dev tool: the system Chromium, no browser download
    python benchmarks/bench_view.py FILE.rrd [FILE.rrd ...] [--chromium /usr/bin/chromium]

For each file: serves it with `rerun --serve-web` on 127.0.0.1 (the CLI of the installed
rerun-sdk), opens the viewer in headless Chromium (software WebGL, as
docs/take_screenshot.py does), and takes a screenshot every second until the page is
steady: the top bar no longer says "... s latency" (the viewer has every chunk) and
STEADY screenshots in a row are the same. Prints the file's size, the seconds from opening
the page to the first screenshot without the latency note and to the first of the
steady ones, the peak resident memory of the page's
renderer process (the viewer's WebAssembly heap lives there) and of all of Chromium, and
the load average (other work on the machine slows the viewer: compare files measured in
one run). Targets (a paper-size run's view): steady in <= 20 s, the renderer <= 1 GB.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from io import BytesIO
from pathlib import Path
from urllib.parse import quote

from asmq.services.tools.replay.serve import free_web_ports, wait_for_port

VIEWPORT = {"width": 1800, "height": 1050}
GL = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
      "--no-sandbox"]
LATENCY_BOX = (215, 6, 330, 30)  # where the top bar says "... s latency" while loading
STEADY = 3  # identical screenshots in a row




class Peak(threading.Thread):
    """Samples the resident memory of a Chromium's processes every 0.25 s."""

    def __init__(self, browser_pid: int):
        super().__init__(daemon=True)
        self.pid = browser_pid
        self.renderer = 0
        self.total = 0
        self.stop = threading.Event()

    def run(self) -> None:
        import psutil

        root = psutil.Process(self.pid)
        while not self.stop.is_set():
            try:
                procs = [root, *root.children(recursive=True)]
                total = renderer = 0
                for p in procs:
                    try:
                        rss = p.memory_info().rss
                        total += rss
                        if "--type=renderer" in " ".join(p.cmdline()):
                            renderer = max(renderer, rss)
                    except psutil.Error:
                        pass
                self.total = max(self.total, total)
                self.renderer = max(self.renderer, renderer)
            except psutil.Error:
                pass
            self.stop.wait(0.25)


def latency_shown(image) -> bool:
    box = image.crop(LATENCY_BOX)
    return sum(1 for p in box.get_flattened_data() if sum(p) < 450) >= 5


def measure(pw, chromium: str, rrd: Path, limit: float) -> dict:
    from PIL import Image

    port = free_web_ports()
    server = subprocess.Popen(
        [sys.executable, "-m", "rerun_cli", "--serve-web", "--bind", "127.0.0.1",
         "--web-viewer-port", str(port), "--port", str(port + 1), "--server-memory-limit",
         "4GiB", str(rrd)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True)
    browser = None
    try:
        wait_for_port(port)
        wait_for_port(port + 1)
        browser = pw.chromium.launch(executable_path=chromium, args=GL)
        pid = next(p.pid for p in __import__("psutil").Process(os.getpid()).children(
            recursive=True) if "chrom" in p.name().lower() and "--type=" not in
            " ".join(p.cmdline()))
        peak = Peak(pid)
        peak.start()
        page = browser.new_page(viewport=VIEWPORT)
        grpc = quote(f"rerun+http://127.0.0.1:{port + 1}/proxy", safe="")
        started = time.monotonic()
        page.goto(f"http://127.0.0.1:{port}/?url={grpc}")
        same, last, steady_at, loaded_at = 0, None, None, None
        while time.monotonic() - started < limit:
            shot_at = time.monotonic() - started
            try:
                image = Image.open(BytesIO(page.screenshot(timeout=60_000))).convert("RGB")
            except Exception:  # the page too busy to be captured: not steady
                same, last = 0, None
                continue
            data = image.tobytes()
            behind = latency_shown(image)
            if not behind and loaded_at is None:
                loaded_at = shot_at
            if behind or data != last:
                same, steady_at = 0, shot_at
            else:
                same += 1
                if same >= STEADY - 1:
                    break
            last = data
            time.sleep(1.0)
        else:
            steady_at = None
        peak.stop.set()
        peak.join()
        return {"file": str(rrd), "mb": rrd.stat().st_size / 1e6, "steady_s": steady_at,
                "loaded_s": loaded_at,
                "renderer_mb": peak.renderer / 1e6, "chromium_mb": peak.total / 1e6,
                "load": os.getloadavg()[0]}
    finally:
        if browser is not None:
            browser.close()
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(30)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", type=Path)
    p.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    p.add_argument("--limit", type=float, default=300.0, help="give up after this (s)")
    args = p.parse_args()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        for rrd in args.files:
            r = measure(pw, args.chromium, rrd, args.limit)
            steady = f"{r['steady_s']:.0f} s" if r["steady_s"] is not None else "not steady"
            loaded = f"{r['loaded_s']:.0f} s" if r["loaded_s"] is not None else "never"
            print(f"{r['file']}: {r['mb']:.1f} MB, no latency shown after {loaded}, steady "
                  f"after {steady}, renderer peak "
                  f"{r['renderer_mb']:,.0f} MB, all of Chromium {r['chromium_mb']:,.0f} MB "
                  f"(load average {r['load']:.2f})", flush=True)


if __name__ == "__main__":
    main()
