"""`asmq study --ray`: a Ray head on 127.0.0.1 that the test starts itself, a quick study as
Ray tasks, every recording verified; a Ray worker killed under a run, and the study still
completes (the run is retried and resumes from its checkpoint).

The head is `ray start --head --block` in a process group of its own, so the test stops its
own head (the group) rather than `ray stop`, which stops every Ray on the machine.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="needs the ray extra: pip install -e '.[ray]'")
# One Ray head for the module: with the suite spread over workers, keep its tests on one.
pytestmark = pytest.mark.xdist_group("ray")

from tests.conftest import run_asmq as asmq  # noqa: E402

RAY = Path(sys.executable).with_name("ray")
LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
# Loopback only: Ray otherwise swaps 127.0.0.1 for the host's outward address.
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def group_pids(pgid: int) -> set[int]:
    pids = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.getpgid(int(entry.name)) == pgid:
                    pids.add(int(entry.name))
            except OSError:
                pass
    return pids


@pytest.fixture(scope="module")
def ray_head():
    if not RAY.exists():
        pytest.skip(f"no ray command next to {sys.executable}")
    temp = Path(tempfile.mkdtemp(prefix="asmq-ray-", dir="/tmp"))  # short: socket paths
    port = free_port()
    env = os.environ | RAY_ENV
    scratch = Path(tempfile.gettempdir(), "asmq-study")
    before = set(scratch.iterdir()) if scratch.is_dir() else set()
    log = open(temp / "head.log", "w")
    head = subprocess.Popen(
        [str(RAY), "start", "--head", "--block", "--node-ip-address", "127.0.0.1",
         "--port", str(port), "--num-cpus", "2", "--include-dashboard", "false",
         "--ray-client-server-port", str(free_port()),
         "--dashboard-agent-listen-port", str(free_port()),
         "--disable-usage-stats", "--temp-dir", str(temp)],
        stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while "Ray runtime started" not in (temp / "head.log").read_text():
            assert head.poll() is None, (temp / "head.log").read_text()
            assert time.monotonic() < deadline, "the Ray head did not start in 120 s"
            time.sleep(0.5)
        yield {"address": f"127.0.0.1:{port}", "pgid": head.pid, "env": env, "temp": temp}
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # the head drains, then stops its processes
        deadline = time.monotonic() + 5  # some of them never do: 20 s here changed nothing
        while group_pids(head.pid) - {head.pid} and time.monotonic() < deadline:
            time.sleep(0.5)
        try:
            os.killpg(head.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        head.wait(30)
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
        for folder in (set(scratch.iterdir()) if scratch.is_dir() else set()) - before:
            shutil.rmtree(folder, ignore_errors=True)  # the workers' folders of these studies


def asmq_ray(*args, env, timeout=600):
    return subprocess.run([sys.executable, "-m", "asmq", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)


def find_run(name: str) -> int | None:
    """The pid of the `asmq run` of run `name` that records into the Ray workers' scratch
    folder, if one is running: a run of that name elsewhere on the machine, such as another
    test's quick study, is not this test's to kill (this module's tests run one at a time)."""
    scratch = str(Path(tempfile.gettempdir(), "asmq-study")).encode()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"run" in argv and b"--run" in argv and name.encode() in argv \
                    and b"asmq" in argv and any(a.startswith(scratch) for a in argv):
                return int(entry.name)
    return None


def parent_of(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[1])


def loopback_only(pgid: int) -> None:
    """Every socket the head's processes (and their workers) listen on is on loopback."""
    import psutil

    pids = group_pids(pgid)
    listening = [c for c in psutil.net_connections(kind="inet")
                 if c.status == psutil.CONN_LISTEN and c.pid in pids]
    assert listening and all(c.laddr.ip in LOOPBACK for c in listening), listening


def test_quick_study_on_ray_records_every_run(ray_head, tmp_path):
    pytest.importorskip("torch", reason="the quick study runs drqn: pip install -e '.[drqn]'")
    out = tmp_path / "study"
    env = ray_head["env"]
    # 20 episodes (2 of them followed by a greedy one): what is tested is the runs as Ray
    # tasks, not what they learn (drqn's 300 of the quick study take ~60 s here)
    proc = asmq_ray("study", "quick", "--ray", ray_head["address"], "--seeds", "1",
                    "--episodes", "20", "--out", out, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    firsts = sorted((out / "recordings").glob("*.mcap"))
    assert [p.name for p in firsts] == [
        "quick-asm-bootstrap-s0.mcap", "quick-asm-s0.mcap", "quick-drqn-s0.mcap",
        "quick-q-s0.mcap"]
    verify = asmq("verify", *firsts)
    assert verify.returncode == 0 and verify.stdout.count("ok: ") == 4, verify.stdout
    status = json.loads((out / "study.json").read_text())
    assert status["backend"] == "ray"
    assert all(r["state"] == "complete" and r["attempts"] == 1 for r in status["runs"].values())
    report = (out / "report.md").read_text()
    assert "| drqn | 0 |" in report and "did not complete" not in report
    assert not list(Path(tempfile.gettempdir(), "asmq-study").glob("*/recordings/quick-q-s0*"))
    loopback_only(ray_head["pgid"])

    # Started again with the same --out: every run is complete, nothing is submitted.
    again = asmq_ray("study", "quick", "--ray", ray_head["address"], "--seeds", "1",
                     "--episodes", "20", "--out", out, env=env)
    assert again.returncode == 0, again.stdout + again.stderr
    assert again.stdout.count("already complete") == 4, again.stdout


def test_a_killed_worker_is_retried_and_its_run_resumes(ray_head, tmp_path):
    out = tmp_path / "study"
    # q over 2,500 episodes is ~10 s; its worker is killed once ~100 episodes are recorded.
    victim = "quick-q-s0"
    proc = subprocess.Popen(
        [sys.executable, "-m", "asmq", "study", "quick", "--ray", ray_head["address"],
         "--seeds", "1", "--learners", "q", "asm", "--episodes", "2500", "--out", str(out)],
        env=ray_head["env"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    try:
        deadline = time.monotonic() + 300
        while killed is None and proc.poll() is None and time.monotonic() < deadline:
            run = find_run(victim)
            scratch = list(Path(tempfile.gettempdir(), "asmq-study").glob(
                f"*/recordings/{victim}.mcap"))
            if run and scratch and scratch[0].stat().st_size > 1_000_000:
                worker = parent_of(run)
                assert Path(f"/proc/{worker}/cmdline").read_bytes().startswith(b"ray::"), \
                    "the run's parent is not a Ray worker"
                os.kill(worker, signal.SIGKILL)
                killed = worker
            time.sleep(0.1)
        output, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed, f"never found {victim} running under a Ray worker:\n{output}"
    assert proc.returncode == 0, output
    assert f"{victim}: attempt 1 lost: WorkerCrashedError" in output, output

    firsts = sorted(p for p in (out / "recordings").glob("*.mcap") if ".part" not in p.name)
    assert [p.name for p in firsts] == ["quick-asm-s0.mcap", "quick-q-s0.mcap"]
    verify = asmq("verify", *firsts)
    assert verify.returncode == 0 and verify.stdout.count("ok: ") == 2, verify.stdout
    status = json.loads((out / "study.json").read_text())
    run = status["runs"][victim]
    log = (out / "recordings" / f"{victim}.study.log").read_text()
    assert run["state"] == "complete" and run["attempts"] == 2, (run, log)
    # The first attempt's processes were stopped (they checkpointed), the second resumed.
    assert run["how"][0].startswith("lost") and run["how"][1] == "resume", (run, log)
    assert (out / "recordings" / f"{victim}.part1.mcap").is_file()  # the resumed segment
    assert status["runs"]["quick-asm-s0"]["attempts"] == 1
    assert "did not complete" not in (out / "report.md").read_text()
