"""What the process tests share: the small world they run, how they start `asmq` processes,
and how they wait for something to happen (never a fixed sleep: a slow machine only waits
longer, a fast one does not pass by luck)."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

# Six near fields and a 600-step cap: a run of a few hundred episodes takes seconds.
SMALL = ["--preset", "small", "--set", "env.max_steps=600", "--set", "farm.tasks=6"]


def spawn(*args, **kw) -> subprocess.Popen:
    """`asmq ARGS...` as a real process, its output captured as text."""
    kw.setdefault("stdout", subprocess.PIPE)
    kw.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen([sys.executable, "-m", "asmq", *map(str, args)], text=True, **kw)


def wait_for(condition, timeout: float, what: str, poll: float = 0.05) -> None:
    """Return once `condition()` is true; fail the test, saying `what`, after `timeout` s."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(poll)


def listening(endpoint: str) -> bool:
    """Whether something accepts TCP connections at a tcp/HOST:PORT locator."""
    host, port = endpoint[4:].rsplit(":", 1)
    with socket.socket() as sock:
        return sock.connect_ex((host, int(port))) == 0


def web_ports_listening(port: int, proc: subprocess.Popen, listen: bool = True,
                        timeout: float = 120) -> None:
    """Wait until a web viewer's two ports (the page at `port`, its gRPC server at
    `port + 1`, on 127.0.0.1) both listen, or with `listen=False` both are free; fail on
    the timeout, or when `proc` exits while they are awaited up (with its stderr)."""
    deadline = time.monotonic() + timeout
    while True:
        up = [listening(f"tcp/127.0.0.1:{p}") for p in (port, port + 1)]
        if all(up) if listen else not any(up):
            return
        assert time.monotonic() < deadline, (f"the viewer's ports {port}, {port + 1} are "
                                             f"{'not up' if listen else 'still held'}")
        if listen:
            assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.2)


def run_file(out: Path, run_id: str) -> dict | None:
    """The run file's fields once the trainer has written it, else None."""
    try:
        return json.loads((Path(out) / f"{run_id}.json").read_text())
    except (OSError, ValueError):
        return None


def joins(out: Path, run_id: str) -> list[str]:
    """The flags a hand-started evaluator or recorder of a run needs: the run and the folder
    of its run file, through which it finds the run and its credentials."""
    return ["--run", run_id, "--out", str(out)]


@contextlib.contextmanager
def read_only_folder(folder: Path):
    """`folder`, made, that takes no file: a read-only tmpfs mounted on it (as root, whom no
    mode bits stop), else mode 0500; skips the test where neither holds."""
    import pytest

    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o500)
        try:
            yield folder
        finally:
            folder.chmod(0o700)
        return
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(folder)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here: {mounted.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)
