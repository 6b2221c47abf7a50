"""Showing a recording: the native viewer, or the web viewer served on 127.0.0.1.

The viewer's processes are `rerun` (the CLI of the installed rerun-sdk), always bound to
127.0.0.1. `--serve-web` runs until Ctrl-C or SIGTERM, and stops its server either way,
so that the ports are free again when the command returns.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from urllib.parse import quote

from asmq.services import flags
from asmq.services.errors import UsageError
from asmq.services.signals import capture_signals

DEFAULT_WEB_PORT = flags.DEFAULT_WEB_PORT


def rerun_command() -> list[str]:
    return [sys.executable, "-m", "rerun_cli"]


SPAWN_CHECK_S = 5.0  # a native viewer that cannot open a window exits within this


class ViewerDied(Exception):
    """The native viewer exited right after it was started (no display, no GPU driver)."""


def spawn_viewer(path: Path | None = None, quiet: bool = False,
                 port: int | None = None) -> subprocess.Popen:
    """The native viewer (its own gRPC server listens on 127.0.0.1 only, on `port` or
    Rerun's default), showing `path` if given. Raises ViewerDied, with the viewer's own
    reason, if it exits within SPAWN_CHECK_S (its exit status says nothing: 0 either way)."""
    import tempfile

    cmd = [*rerun_command(), "--bind", "127.0.0.1"] + (["--port", str(port)] if port else []) \
        + ([str(path)] if path else [])
    log = tempfile.TemporaryFile()
    viewer = subprocess.Popen(cmd, start_new_session=True, stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=log)
    try:
        viewer.wait(SPAWN_CHECK_S)
    except subprocess.TimeoutExpired:
        if not quiet:
            print(f"viewer started (pid {viewer.pid})")
        return viewer
    log.seek(0)
    lines = [line.strip() for line in log.read().decode(errors="replace").splitlines()]
    errors = [line for line in lines if line.startswith("Error")] or lines[-1:] or [
        f"exit status {viewer.returncode}"]
    raise ViewerDied(f"the viewer exited at once ({errors[-1][:300]}); with no display, "
                     "serve the web viewer instead: --serve-web")


def viewer_url(port: int) -> str:
    grpc = quote(f"rerun+http://127.0.0.1:{port + 1}/proxy", safe="")
    return f"http://127.0.0.1:{port}/?url={grpc}"


def check_ports_free(port: int) -> None:
    """Both ports of the web viewer free, else one line (the server itself only warns,
    and exits 0 without serving)."""
    from asmq.services.transport import TransportError, check_port_free

    for p, what in ((port, "web viewer"), (port + 1, "its gRPC server")):
        try:
            check_port_free(f"tcp/127.0.0.1:{p}")
        except TransportError:
            raise UsageError(f"port {p} ({what}) is in use on 127.0.0.1; choose another "
                             "--port (the server takes it and the one after)") from None


def start_web_server(port: int, path: Path | None = None,
                     memory_limit_mib: int = 1024) -> subprocess.Popen:
    """`rerun --serve-web` on 127.0.0.1: the web viewer on `port`, gRPC on `port + 1`
    (a live view connects there), showing `path` if given. It drops the oldest data
    beyond its memory limit."""
    check_ports_free(port)
    cmd = [*rerun_command(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
           str(port), "--port", str(port + 1), "--server-memory-limit",
           f"{memory_limit_mib}MiB"] + ([str(path)] if path else [])
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, start_new_session=True)


def stop_server(server: subprocess.Popen) -> None:
    """Stop the server and everything it started: `python -m rerun_cli` runs the viewer
    binary as its child, which a plain terminate() leaves holding the ports."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(server.pid, sig)  # its own process group (start_new_session)
        except (ProcessLookupError, PermissionError):
            server.terminate() if sig == signal.SIGTERM else server.kill()
        try:
            server.wait(timeout=10)
            return
        except subprocess.TimeoutExpired:
            continue


def serve_web(path: Path, port: int, quiet: bool = False) -> int:
    """Serve `path` in the web viewer on 127.0.0.1:port (gRPC on port + 1) until Ctrl-C or
    SIGTERM (exit 128 + the signal); the server is stopped either way."""
    limit_mib = max(1024, 4 * (path.stat().st_size >> 20))
    if not quiet:
        print(f"web viewer: {viewer_url(port)} (Ctrl-C to stop)", flush=True)
    with capture_signals("asmq replay") as stop:
        server = start_web_server(port, path, limit_mib)
        try:
            while server.poll() is None and not stop:
                stop.wait(0.2)
        finally:
            if server.poll() is None:
                stop_server(server)
        return stop.exit_code if stop else server.returncode


def free_web_ports() -> int:
    """A port of 127.0.0.1 free together with the next one (the web viewer and its gRPC
    server), for scripts that serve a viewer of their own (benchmarks, screenshots)."""
    import socket

    while True:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        with socket.socket() as sock:
            if port < 65534 and sock.connect_ex(("127.0.0.1", port + 1)) != 0:
                return port


def wait_for_port(port: int, timeout: float = 60.0) -> None:
    """Until something listens on 127.0.0.1:port; one line (SystemExit) after `timeout`."""
    import socket
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise SystemExit(f"nothing listens on 127.0.0.1:{port}")
