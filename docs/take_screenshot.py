"""Every Rerun screenshot of docs/, made again: Playwright driving the system Chromium.

    pip install playwright        # only for this script; no browser download: it uses
    python docs/take_screenshot.py [--out docs] [--chromium /usr/bin/chromium]

Records what it shows (into a temporary folder): an `asm-bootstrap` run and an `asm` run
on the small preset (300 episodes, a greedy episode every 10), where a policy forms, and
a slow `drqn` run for the live view. Then, for each picture, it serves the view in the
web viewer on 127.0.0.1 (software WebGL: it takes 30-90 s to draw), clicks into the time
panel's time field, types the time of an episode and a step on the `episode_step`
timeline, and captures the page:

  rerun-mid-learning.png  greedy episode 150 of asm-bootstrap, early in it (the policy
                          after 150 learning episodes, half way to doing every task)
  rerun-converged.png     greedy episode 300 of the same run, which does every task
  rerun-two-runs.png      asm-bootstrap and asm side by side, greedy episode 300
(the typed time lands within some tens of steps of the one asked for: the viewer's time
field is a drag value)
  rerun-live.png          `asmq watch --run live --serve-web` while `asmq run` trains,
                          once the viewer has caught up, paused on the newest step (while
                          it follows the newest data, the per-step plots stay empty)

It waits until the viewer has caught up (the top bar's "... s latency" is gone), finds
the time panel's row by its blue play button, and types into the time field on that row;
if a Rerun upgrade moves them, PLAY_X, TIME_FIELD_X and LATENCY_BOX are what to change.
Needs Pillow (it comes with matplotlib).
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

VIEWPORT = {"width": 1800, "height": 1050}
TIME_FIELD_X = 487  # the time panel's current-time field, in page pixels (its row is found)
PLAY_X = 26  # the time panel's play button, blue: its row is the time field's
LATENCY_BOX = (215, 6, 330, 30)  # where the top bar says "... s latency" while loading
STRIDE = 100_000  # episode_step = episode * STRIDE (greedy: - STRIDE / 2) + step
ASMQ = [sys.executable, "-m", "asmq"]
GL = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
      "--no-sandbox"]


def greedy_at(episode: int, step: int) -> int:
    return episode * STRIDE - STRIDE // 2 + step


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for_port(port: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.3)
    raise SystemExit(f"nothing listens on 127.0.0.1:{port}")


def record(folder: Path, run: str, algo: str, episodes: int, *extra: str) -> Path:
    subprocess.run([*ASMQ, "run", "--algo", algo, "--preset", "small", "--episodes",
                    str(episodes), "--greedy-every", "10", "--run", run, "--out", str(folder),
                    "--quiet", *extra], check=True)
    return folder / f"{run}.mcap"


def viewer_page(browser, port: int):
    page = browser.new_page(viewport=VIEWPORT)
    grpc = quote(f"rerun+http://127.0.0.1:{port + 1}/proxy", safe="")
    page.goto(f"http://127.0.0.1:{port}/?url={grpc}")
    return page


def shot(page):
    from io import BytesIO

    from PIL import Image

    return Image.open(BytesIO(page.screenshot())).convert("RGB")


def wait_until_loaded(page, at_most: float) -> None:
    """Until the top bar stops saying how far behind the viewer is (twice in a row)."""
    deadline = time.monotonic() + at_most
    quiet = 0
    time.sleep(20)
    while time.monotonic() < deadline and quiet < 2:
        image = shot(page).crop(LATENCY_BOX)
        dark = sum(1 for p in image.get_flattened_data() if sum(p) < 450)
        quiet = quiet + 1 if dark < 5 else 0
        time.sleep(5)


def time_field_y(page) -> int:
    """The row of the time panel's controls: the first blue pixels of the play button."""
    image = shot(page)
    rows = [y for y in range(image.height)
            if (lambda p: p[2] > 200 and p[0] < 80 and 100 < p[1] < 170)(
                image.getpixel((PLAY_X, y)))]
    if not rows:
        raise SystemExit("the time panel's play button is not where it was")
    end = rows[0]
    while end + 1 in rows:
        end += 1
    return (rows[0] + end) // 2


def go_to(page, when: int) -> None:
    """Click into the time field, type the time, Enter."""
    page.mouse.dblclick(TIME_FIELD_X, time_field_y(page))
    time.sleep(1.0)
    page.keyboard.press("Control+A")
    page.keyboard.type(str(when))
    page.keyboard.press("Enter")
    time.sleep(1.0)
    page.mouse.move(VIEWPORT["width"] // 2, 5)  # no hover tooltip on the picture
    time.sleep(25.0)  # the viewer fetches the chunks around the new time, then draws


def shoot_replay(browser, files: list[Path], out: Path, when: int, load_s: float) -> None:
    port = free_port()
    rrd = files[0].with_name(out.stem + ".rrd")
    server = subprocess.Popen([*ASMQ, "replay", *map(str, files), "-o", str(rrd), "--steps",
                               "greedy", "--quiet", "--serve-web", "--port", str(port)])
    try:
        wait_for_port(port)
        page = viewer_page(browser, port)
        wait_until_loaded(page, load_s)  # the viewer loads its wasm, then the data, draws
        go_to(page, when)
        page.screenshot(path=str(out))
        page.close()
    finally:
        server.terminate()
        server.wait(30)
    print(f"wrote {out}")


def shoot_live(browser, folder: Path, out: Path, load_s: float, run_s: float) -> None:
    port = free_port()
    watcher = subprocess.Popen([*ASMQ, "watch", "--run", "live", "--serve-web", "--port",
                                str(port), "--out", str(folder), "--timeout", "600"])
    # the watcher finds the run through its run file, then serves the viewer
    # enough episodes that the run is still going when the picture is taken (Ctrl-C after)
    run = subprocess.Popen([*ASMQ, "run", "--algo", "drqn", "--preset", "small",
                            "--episodes", "2000", "--greedy-every", "5", "--run", "live",
                            "--out", str(folder), "--quiet"])
    try:
        wait_for_port(port, 120)
        page = viewer_page(browser, port)
        time.sleep(load_s + run_s)  # mid-run: the view follows the newest data
        # A viewer that is behind (the top bar's "... s latency") has not drawn the newest
        # steps yet, and the per-step panels around the cursor are empty: let it catch up.
        wait_until_loaded(page, load_s * 3)
        # Stop following the newest data (the time panel's first button), so the cursor
        # stays put while the picture is taken.
        page.mouse.click(PLAY_X, time_field_y(page))
        time.sleep(15)
        page.mouse.move(VIEWPORT["width"] // 2, 5)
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
    parser.add_argument("--load", type=float, default=400.0,
                        help="seconds the viewer may take to load and draw (software WebGL)")
    parser.add_argument("--only", nargs="*", help="some of: mid converged two live")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    out = Path(args.out)
    only = set(args.only or ("mid", "converged", "two", "live"))
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        folder = Path(tmp)
        browser = pw.chromium.launch(executable_path=args.chromium, args=GL)
        if only & {"mid", "converged", "two"}:
            boot = record(folder, "asm-bootstrap", "asm-bootstrap", 300)
        if "mid" in only:
            shoot_replay(browser, [boot], out / "rerun-mid-learning.png", greedy_at(150, 40),
                         args.load)
        if "converged" in only:
            shoot_replay(browser, [boot], out / "rerun-converged.png", greedy_at(300, 60),
                         args.load)
        if "two" in only:
            asm = record(folder, "asm", "asm", 300)
            shoot_replay(browser, [boot, asm], out / "rerun-two-runs.png", greedy_at(300, 40),
                         args.load * 1.3)
        if "live" in only:
            shoot_live(browser, folder, out / "rerun-live.png", 40.0, 110.0)
        browser.close()


if __name__ == "__main__":
    main()
