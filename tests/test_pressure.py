"""A paused consumer costs time, never a block and no command (docs/services.md, "Catching
up"). SIGSTOP for 12 s is past Zenoh's 10 s lease: the consumer's link closes and what it
held on the way is gone, so only the trainer's retention and the consumer asking again make
the run whole. The whole matrix (12 and 30 s, at start-up, mid-run and at the end message,
kills, cold caches, starvation) is `python benchmarks/whole_under_pressure.py`."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from tests.helpers import SMALL, spawn, wait_for
from tests.test_faults import verify_ok

SLOW = [*SMALL, "--set", "learner.similarity=sampled"]  # faults land mid-run
EPISODES = 500
PAUSE_S = 12.0


def pid_of(out, run: str, role: str) -> int | None:
    try:
        return json.loads((out / f"{run}.json").read_text())["pids"].get(role)
    except (OSError, ValueError, KeyError):
        return None


@pytest.mark.parametrize("role", ["evaluator", "recorder"])
def test_a_consumer_paused_past_zenohs_lease_costs_time_only(tmp_path, role):
    out = tmp_path / "out"
    run = spawn("run", *SLOW, "--episodes", str(EPISODES), "--run", "p", "--out", out,
                "--quiet", "--checkpoint-every", "50")
    ckpt = out / "checkpoints" / "p.ckpt.npz.prev"  # a second checkpoint: well into the run
    wait_for(lambda: ckpt.exists() or run.poll() is not None, 90, "a checkpoint")
    assert run.poll() is None, run.communicate()
    pid = pid_of(out, "p", role)
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(PAUSE_S)
    finally:
        os.kill(pid, signal.SIGCONT)
    out_text, err_text = run.communicate(timeout=240)
    log = (out / "p.log").read_text()
    assert run.returncode == 0, out_text + err_text + log
    assert f"the {role}'s link went" in log, log  # the pause did close its link
    assert "starting it again" not in out_text  # paused, not dead: nothing was restarted
    assert f"{EPISODES:,} episodes" in verify_ok(out / "p.mcap")
    assert not list(out.glob("p.part*.mcap")), "one segment"
