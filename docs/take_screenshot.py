"""Every Rerun screenshot of docs/, made again: Playwright driving the system Chromium.

    pip install playwright        # only for this script; no browser download: it uses
    python docs/take_screenshot.py [--out docs] [--chromium /usr/bin/chromium]
                                   [--only policy mid converged live] [--recording R.mcap]

Records what it shows (into a temporary folder, or takes --recording): a paper-size
`asm-bootstrap` run (the paper preset, 1,000 learning episodes, a greedy episode every 10:
about 1.3 M steps, a minute here), and, for the live view, a run of 20,000 episodes watched
while it trains. For each picture it serves the view in the web viewer on 127.0.0.1
(software WebGL), waits until the viewer has every chunk (the top bar's "... s latency"
is gone), then, for the per-step pictures, switches the time panel to the `episode_step`
timeline and types the time of an episode and a step into its time field:

  rerun-policy.png        the view as it opens (paused, on the `episode` timeline): the
                          curves, the map of episode 0 and the policy-formation panel
  rerun-mid-learning.png  greedy episode 30 (the policy after 30 learning episodes: 29 of
                          80 tasks in 1,124 steps), step 800
  rerun-converged.png     greedy episode 1,000, step 300: every task, near T*
  rerun-live.png          `asmq watch --run live --serve-web` beside `asmq run` of 20,000
                          episodes, following the newest episode (once caught up)

It finds the time panel's row by its play button; the timeline menu and the time
field sit on that row (TIMELINE_X, TIME_FIELD_X), the menu's `episode_step` item
MENU_STEP_DY below it; if a Rerun upgrade moves them, those are what to change. The typed
time lands within some tens of steps of the one asked for (the time field is a drag
value). Needs Pillow (it comes with matplotlib).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

from asmq.services.tools.replay.serve import free_web_ports, wait_for_port

VIEWPORT = {"width": 1800, "height": 1050}
TIME_FIELD_X = 470  # the time panel's current-time field, in page pixels (its row is found)
TIMELINE_X = 175  # ... its timeline menu
MENU_STEP_DY = 51  # the menu's second item (episode_step), below the row
PLAY_X = 24  # the time panel's play button's left edge: its row is the time field's
PLAY_RUN = 8  # ... that many pixels tall
LATENCY_BOX = (215, 6, 330, 30)  # where the top bar says "... s latency" while loading
STRIDE = 100_000  # episode_step = episode * STRIDE (greedy: - STRIDE / 2) + step
ASMQ = [sys.executable, "-m", "asmq"]
GL = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
      "--no-sandbox"]


def greedy_at(episode: int, step: int) -> int:
    return episode * STRIDE - STRIDE // 2 + step




def record(folder: Path, run: str, episodes: int) -> Path:
    subprocess.run([*ASMQ, "run", "--algo", "asm-bootstrap", "--episodes", str(episodes),
                    "--greedy-every", "10", "--run", run, "--out", str(folder), "--quiet"],
                   check=True)
    return folder / f"{run}.mcap"


def viewer_page(browser, port: int):
    page = browser.new_page(viewport=VIEWPORT)
    grpc = quote(f"rerun+http://127.0.0.1:{port + 1}/proxy", safe="")
    page.goto(f"http://127.0.0.1:{port}/?url={grpc}")
    return page


def shot(page):
    from io import BytesIO

    from PIL import Image

    return Image.open(BytesIO(page.screenshot(timeout=120_000))).convert("RGB")


def wait_until_loaded(page, at_most: float) -> None:
    """Until the top bar stops saying how far behind the viewer is (twice in a row)."""
    deadline = time.monotonic() + at_most
    quiet = 0
    time.sleep(10)
    while time.monotonic() < deadline and quiet < 2:
        image = shot(page).crop(LATENCY_BOX)
        dark = sum(1 for p in image.get_flattened_data() if sum(p) < 450)
        quiet = quiet + 1 if dark < 5 else 0
        time.sleep(3)


def wait_until_still(page, at_most: float = 120.0) -> None:
    """Until two screenshots 3 s apart are the same (the software renderer has drawn)."""
    deadline = time.monotonic() + at_most
    last = None
    while time.monotonic() < deadline:
        data = shot(page).tobytes()
        if data == last:
            return
        last = data
        time.sleep(3)


def time_row_y(page) -> int:
    """The row of the time panel's controls: the play button's left edge (grey when
    paused, on blue when following), the first run of PLAY_RUN such pixels in column PLAY_X
    below the middle of the page."""
    image = shot(page)

    def button(p) -> bool:
        return sum(p) < 450 or (p[2] > 200 and p[0] < 80 and 100 < p[1] < 170)

    run = 0
    for y in range(image.height // 2, image.height):
        run = run + 1 if button(image.getpixel((PLAY_X, y))) else 0
        if run >= PLAY_RUN:
            start = y - run + 1
            while y + 1 < image.height and button(image.getpixel((PLAY_X, y + 1))):
                y += 1
            return (start + y) // 2
    raise SystemExit("the time panel's play button is not where it was")


def go_to_step(page, when: int) -> None:
    """The `episode_step` timeline, then the time typed into the time field."""
    y = time_row_y(page)
    page.mouse.click(TIMELINE_X, y)
    time.sleep(2)
    page.mouse.click(TIMELINE_X + 30, y + MENU_STEP_DY)
    time.sleep(3)
    page.mouse.dblclick(TIME_FIELD_X, y)
    time.sleep(1.0)
    page.keyboard.press("Control+A")
    page.keyboard.type(str(when))
    page.keyboard.press("Enter")
    time.sleep(1.0)
    page.mouse.move(VIEWPORT["width"] // 2, 5)  # no hover tooltip on the picture
    time.sleep(20.0)  # the viewer draws the steps around the new time


def shoot_replay(browser, rrd: Path, out: Path, when: int | None, load_s: float) -> None:
    port = free_web_ports()
    server = subprocess.Popen([sys.executable, "-m", "rerun_cli", "--serve-web", "--bind",
                               "127.0.0.1", "--web-viewer-port", str(port), "--port",
                               str(port + 1), str(rrd)], stdin=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for_port(port)
        page = viewer_page(browser, port)
        wait_until_loaded(page, load_s)
        if when is not None:
            go_to_step(page, when)
        page.mouse.move(VIEWPORT["width"] // 2, 5)  # no hover tooltip on the picture
        wait_until_loaded(page, load_s)
        wait_until_still(page)
        page.screenshot(path=str(out))
        page.close()
    finally:
        os.killpg(server.pid, signal.SIGTERM)  # the CLI and the viewer binary it runs
        server.wait(30)
    print(f"wrote {out}")


def shoot_live(browser, folder: Path, out: Path) -> None:
    port = free_web_ports()
    watcher = subprocess.Popen([*ASMQ, "watch", "--run", "live", "--serve-web", "--port",
                                str(port), "--out", str(folder), "--timeout", "600"])
    # the watcher serves the page at once, finds the run through its run file, then logs it
    run = None
    try:
        wait_for_port(port, 120)
        page = viewer_page(browser, port)
        time.sleep(10)
        run = subprocess.Popen([*ASMQ, "run", "--algo", "asm-bootstrap", "--episodes", "20000",
                                "--greedy-every", "10", "--run", "live", "--out",
                                str(folder), "--quiet"])
        # on this machine the viewer falls behind a run at full speed (both cores are the
        # run's): the picture is taken once it has caught up, following the newest episode
        run.wait()
        page.mouse.move(VIEWPORT["width"] // 2, 5)
        wait_until_loaded(page, 600)
        wait_until_still(page)
        page.screenshot(path=str(out))
        page.close()
    finally:
        if run is not None:
            run.send_signal(2)  # Ctrl-C: the run ends cleanly after this episode
            try:
                run.wait(120)
            except subprocess.TimeoutExpired:
                run.kill()
        watcher.terminate()
        watcher.wait(30)
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent))
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    parser.add_argument("--load", type=float, default=300.0,
                        help="seconds the viewer may take to load (software WebGL)")
    parser.add_argument("--recording", help="a paper-size recording to show (else: made)")
    parser.add_argument("--only", nargs="*", help="some of: policy mid converged live")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    out = Path(args.out)
    only = set(args.only or ("policy", "mid", "converged", "live"))
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        folder = Path(tmp)
        browser = pw.chromium.launch(executable_path=args.chromium, args=GL)
        if only & {"policy", "mid", "converged"}:
            mcap = Path(args.recording) if args.recording else record(folder, "paper", 1000)
            rrd = folder / "paper.rrd"
            subprocess.run([*ASMQ, "replay", str(mcap), "-o", str(rrd), "--quiet"], check=True)
        if "policy" in only:
            shoot_replay(browser, rrd, out / "rerun-policy.png", None, args.load)
        if "mid" in only:
            shoot_replay(browser, rrd, out / "rerun-mid-learning.png", greedy_at(30, 800),
                         args.load)
        if "converged" in only:
            shoot_replay(browser, rrd, out / "rerun-converged.png", greedy_at(1000, 300),
                         args.load)
        if "live" in only:
            shoot_live(browser, folder, out / "rerun-live.png")
        browser.close()


if __name__ == "__main__":
    main()
