"""compose.yaml: the services it names, and its very commands run end to end on loopback.

No container runtime is needed: each service's `command` is run as
`python -m services.cli <command>` (the image's entrypoint is `asmq`), with the router's
host and 0.0.0.0 replaced by 127.0.0.1, the port by a free one and /app/recordings by a
temporary folder.
"""

from __future__ import annotations

import re
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from asmq.services.transport import free_port

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "compose.yaml").read_text())
SERVICES = ("router", "trainer", "evaluator", "recorder")
CLIENTS = ("trainer", "evaluator", "recorder")
RUN_ID = "compose-demo"
RECORDINGS = "/app/recordings"


def command(name: str) -> list[str]:
    cmd = COMPOSE["services"][name]["command"]
    assert isinstance(cmd, list) and all(isinstance(a, str) for a in cmd), \
        f"{name}: command must be a plain list of strings"
    return cmd


def test_compose_names_the_four_services_and_the_volume():
    services = COMPOSE["services"]
    assert set(SERVICES) <= set(services)
    assert "recordings" in COMPOSE["volumes"]
    for name in ("trainer", "recorder"):
        assert f"recordings:{RECORDINGS}" in services[name]["volumes"]
    assert command("router")[0] == "router"
    for name in CLIENTS:
        cmd = command(name)
        assert cmd[0] == name
        joined = " ".join(cmd)
        assert "--mode client" in joined and "--connect tcp/router:7447" in joined
        assert f"--run {RUN_ID}" in joined
        depends = services[name]["depends_on"]
        assert "router" in depends
    assert "--preset small" in " ".join(command("trainer"))
    for name in ("trainer", "recorder"):  # the run file and the recording: in the volume
        assert f"--out {RECORDINGS}" in " ".join(command(name)), name


def test_every_service_builds_from_the_repo_dockerfile():
    for name in SERVICES:
        build = COMPOSE["services"][name]["build"]
        if isinstance(build, str):
            build = {"context": build}
        assert (ROOT / build["context"]).resolve() == ROOT, name
        assert build.get("dockerfile", "Dockerfile") == "Dockerfile", name
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", dockerfile, re.M)
    assert re.search(r"^RUN pip install \.", dockerfile, re.M)
    assert re.search(r'^ENTRYPOINT \["asmq"\]', dockerfile, re.M)
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert ".venv" in ignored and ".git" in ignored and "recordings/*" in ignored
    # ... except the sample, which the wheel ships as package data (asmq/data/sample.mcap)
    assert "!recordings/sample.mcap" in ignored


def localize(cmd: list[str], port: int, recordings: Path) -> list[str]:
    out = []
    for arg in cmd:
        arg = re.sub(r"tcp/(router|0\.0\.0\.0):7447", f"tcp/127.0.0.1:{port}", arg)
        arg = arg.replace(RECORDINGS, str(recordings))
        assert "0.0.0.0" not in arg and "router:" not in arg and "/app/" not in arg, arg
        out.append(arg)
    return out


def asmq(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "asmq", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=log.open("w"), text=True)


def read_line(proc: subprocess.Popen, timeout: float) -> str:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    assert sel.select(timeout), f"no line within {timeout} s"
    return proc.stdout.readline()


def test_compose_commands_run_the_demo_end_to_end(tmp_path):
    port = free_port()
    recordings = tmp_path / "recordings"
    recordings.mkdir()
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["router"] = asmq(localize(command("router"), port, recordings),
                               tmp_path / "router.log")
        assert f"tcp/127.0.0.1:{port}" in read_line(procs["router"], 20)
        for name in CLIENTS:
            procs[name] = asmq(localize(command(name), port, recordings),
                               tmp_path / f"{name}.log")
        deadline = time.monotonic() + 60
        for name in CLIENTS:
            try:
                procs[name].wait(max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} did not finish; its log:\n"
                            + (tmp_path / f"{name}.log").read_text())
        codes = {name: procs[name].returncode for name in CLIENTS}
        logs = {name: (tmp_path / f"{name}.log").read_text() for name in CLIENTS}
        assert codes == dict.fromkeys(CLIENTS, 0), logs
        procs["router"].send_signal(signal.SIGTERM)
        assert procs["router"].wait(20) == -signal.SIGTERM
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    recording = recordings / f"{RUN_ID}.mcap"
    assert recording.is_file()
    # the trainer's run file lands in the recordings volume too, not in the checkout
    assert (recordings / f"{RUN_ID}.json").is_file()
    verify = subprocess.run([sys.executable, "-m", "asmq", "verify", str(recording)],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert verify.stdout.startswith("ok:"), verify.stdout
