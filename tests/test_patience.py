"""Starvation is not death: a wait counts only the time the awaited process could run.

Real processes on one CPU (pinned, so the figures do not depend on the machine's cores): a
busy loop at normal priority beside a busy one at nice 19 starves the latter; a sleeping
process is not starved. The waits that use it are real: a Zenoh session on loopback waiting
for a liveliness token that never comes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from asmq.services import transport
from asmq.services.errors import TransportError
from asmq.services.patience import RUN_FILE_ENV, RUN_PID_ENV, Patience, supervised_pids

pytestmark = pytest.mark.skipif(not os.path.exists("/proc/self/schedstat"),
                                reason="the kernel keeps no schedstat")

ONE_CPU = sorted(os.sched_getaffinity(0))[:1]
BUSY = f"import os; os.sched_setaffinity(0, {ONE_CPU!r}); exec('while True: pass')"


@pytest.fixture
def starved_and_sleeping():
    """(pid of a process kept off the CPU, pid of one that sleeps); ended after the test."""
    hog = subprocess.Popen([sys.executable, "-c", BUSY])
    starved = subprocess.Popen(["nice", "-n", "19", sys.executable, "-c", BUSY])
    sleeping = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    time.sleep(0.5)  # both pinned and at it
    try:
        yield starved.pid, sleeping.pid
    finally:
        for proc in (hog, starved, sleeping):
            proc.kill()
            proc.wait()


def test_a_starved_process_waits_barely_count_and_a_sleeping_ones_in_full(
        starved_and_sleeping):
    starved, sleeping = starved_and_sleeping
    for_starved, for_sleeping = Patience(lambda: [starved]), Patience(lambda: [sleeping])
    time.sleep(3.0)
    assert for_starved.starved() > 2.0  # it was runnable nearly all the time, off the CPU
    assert for_starved.elapsed() < 1.0
    assert "more while starved of CPU" in for_starved.said()
    assert for_sleeping.starved() < 0.5
    assert for_sleeping.elapsed() > 2.5 and for_sleeping.said() == ""
    for_starved.restart()  # counts afresh
    assert for_starved.elapsed() < 0.5 and for_starved.starved() < 0.5


def test_a_wait_for_a_token_outlasts_its_timeout_only_while_the_awaited_process_starves(
        starved_and_sleeping):
    starved, sleeping = starved_and_sleeping
    session = transport.open_session(transport.Endpoints(
        listen=(f"tcp/127.0.0.1:{transport.free_port()}",)))
    try:
        started = time.monotonic()
        with pytest.raises(TransportError, match="waited 1 s for recorder on run r1"):
            transport.wait_for_roles(session, "asmq", "r1", {"recorder"}, 1.0,
                                     patience=Patience(lambda: [sleeping]))
        assert time.monotonic() - started < 2.5
        # the same wait, for a process that is starved: 3 s pass and it still waits
        stop_at = time.monotonic() + 3.0
        assert not transport.wait_for_roles(
            session, "asmq", "r1", {"recorder"}, 1.0, stop=lambda: time.monotonic() > stop_at,
            patience=Patience(lambda: [starved]))
    finally:
        session.close()


def test_only_a_child_of_asmq_run_reads_its_peers_pids_from_the_run_file(tmp_path):
    run_file = tmp_path / "r1.json"
    run_file.write_text(json.dumps({"pids": {"trainer": 11, "recorder": 12, "run": 10}}))
    probe = ("from asmq.services.patience import supervised_pids; "
             "print(supervised_pids('recorder')(), supervised_pids('trainer', launcher=False)())")

    def pids_seen(run_pid: str) -> str:
        env = {**os.environ, RUN_PID_ENV: run_pid, RUN_FILE_ENV: str(run_file)}
        return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                              text=True, check=True).stdout.strip()

    assert pids_seen(str(os.getpid())) == f"[{os.getpid()}, 12] [11]"  # we are its parent
    assert pids_seen("1") == "[] []"  # an environment inherited from elsewhere: no pids
    assert supervised_pids("recorder")() == []  # this process: not a child of asmq run
