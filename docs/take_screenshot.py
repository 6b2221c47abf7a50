"""Screenshot of the Rerun web viewer showing a replayed run, for docs/.

    pip install websocket-client   # only for this script
    python docs/take_screenshot.py recordings/sample.mcap docs/rerun-viewer.png

Starts `asmq replay FILE --serve-web` on 127.0.0.1, opens the viewer in headless Chromium
(software WebGL) through its DevTools port on 127.0.0.1, waits until the viewer has drawn
(it takes 30-90 s in software), then captures the page. Chromium's one-shot `--screenshot`
fires before the viewer has started, which is why this drives it over DevTools.
"""

from __future__ import annotations

import base64
import json
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import websocket


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for_http(url: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=2).read(1)
            return
        except OSError:
            time.sleep(0.5)
    raise SystemExit(f"nothing answered at {url} within {timeout:g} s")


def main() -> None:
    recording, out = Path(sys.argv[1]), Path(sys.argv[2])
    wait_s = float(sys.argv[3]) if len(sys.argv) > 3 else 75.0
    web_port, devtools_port = free_port(), free_port()
    viewer = subprocess.Popen([sys.executable, "-m", "asmq", "replay", str(recording),
                               "--serve-web", "--port", str(web_port), "-o",
                               str(Path(tempfile.mkdtemp()) / "replay.rrd")],
                              stdout=subprocess.PIPE, text=True)
    profile = tempfile.mkdtemp(prefix="chromium-")
    browser = None
    try:
        url = ""
        for line in viewer.stdout:  # "web viewer: http://127.0.0.1:PORT/?url=... (Ctrl-C ...)"
            if line.startswith("web viewer: "):
                url = line.split()[2]
                break
        if not url.startswith("http://127.0.0.1:"):
            raise SystemExit("asmq replay --serve-web did not print its viewer URL")
        wait_for_http(f"http://127.0.0.1:{web_port}", 60)
        browser = subprocess.Popen([
            "chromium", "--headless", "--no-sandbox", "--disable-gpu-sandbox",
            "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
            "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
            "--window-size=1600,1000", f"--remote-debugging-port={devtools_port}",
            "--remote-debugging-address=127.0.0.1", url,
        ], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_for_http(f"http://127.0.0.1:{devtools_port}/json/version", 30)
        pages = json.loads(urllib.request.urlopen(
            f"http://127.0.0.1:{devtools_port}/json/list").read())
        page = next(p for p in pages if p["type"] == "page")
        ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=120)
        time.sleep(wait_s)  # the viewer loads its wasm, then the data, then draws
        ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot",
                            "params": {"format": "png"}}))
        while True:
            reply = json.loads(ws.recv())
            if reply.get("id") == 1:
                break
        out.write_bytes(base64.b64decode(reply["result"]["data"]))
        print(f"wrote {out} ({out.stat().st_size:,} bytes)")
    finally:
        if browser is not None:
            browser.kill()
        viewer.terminate()
        viewer.wait(10)


if __name__ == "__main__":
    main()
