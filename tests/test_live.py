"""Live data for anyone: the run file, `asmq watch --run` before the run, a rate-limited
watch, the stand-alone example subscriber (history and live)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from asmq.services import runfile

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--preset", "small", "--set", "env.max_steps=600", "--set", "farm.tasks=6"]


def spawn(*args, cwd) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "asmq", *map(str, args)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_run_file_round_trip_update_and_bad_files(tmp_path):
    path = runfile.run_file_path(tmp_path, "r1")
    info = runfile.RunInfo(run_id="r1", prefix="asmq", connect=["tcp/127.0.0.1:7447"],
                           pids={"trainer": os.getpid()}, topics=runfile.topic_encodings())
    runfile.write_run_file(path, info)
    back = runfile.read_run_file(path)
    assert back.key == "asmq/run/r1" and back.live and back.connect == ["tcp/127.0.0.1:7447"]
    assert back.topics["steps"] == "application/protobuf;asmq.v1.StepBlock"
    runfile.update_run_file(path, pids={"recorder": 1}, state="finished")
    back = runfile.read_run_file(path)
    assert back.pids == {"trainer": os.getpid(), "recorder": 1} and not back.live
    with pytest.raises(runfile.RunFileError, match="says finished"):
        runfile.wait_for_run(tmp_path, "r1", timeout=0.3)
    assert runfile.wait_for_run(tmp_path, "r1", timeout=0.3, live_only=False).state == "finished"
    for text, match in (("{", "not JSON"), ("[]", "not a run file"),
                        (json.dumps({"format": "asmq.run/1", "run_id": 3}), "not a str")):
        path.write_text(text)
        with pytest.raises(runfile.RunFileError, match=match):
            runfile.read_run_file(path)
    with pytest.raises(runfile.RunFileError, match="cannot name"):
        runfile.run_file_path(tmp_path, "../x")


def test_watch_started_before_the_run_prints_live_episodes_and_exits_0(tmp_path):
    """`asmq watch --run ID` first, `asmq run --run ID` second, the same folder: the watcher
    waits for the run file, connects, prints every episode and exits 0 at the end."""
    watch = spawn("watch", "--run", "early", "--out", tmp_path, "--timeout", "120",
                  cwd=tmp_path)
    time.sleep(0.5)  # it is waiting: no run file yet
    assert watch.poll() is None
    run = spawn("run", *SMALL, "--episodes", "4", "--greedy-every", "2", "--run", "early",
                "--out", tmp_path, "--quiet", cwd=tmp_path)
    try:
        run_out, run_err = run.communicate(timeout=240)
        out, err = watch.communicate(timeout=60)
    finally:
        for proc in (run, watch):
            if proc.poll() is None:
                proc.kill()
    assert run.returncode == 0, run_out + run_err
    info = runfile.read_run_file(tmp_path / "early.json")
    assert f"listening on {info.connect[0]}" in run_out
    assert info.state == "finished" and info.end["episodes"] == 4
    assert set(info.pids) == {"run", "trainer", "evaluator", "recorder"}
    assert Path(info.recording) == (tmp_path / "early.mcap").resolve()
    assert watch.returncode == 0, err
    episodes = [line.split()[1:4] for line in out.splitlines() if line.split()[1] == "episode"]
    assert sorted(episodes) == sorted(
        [["episode", str(e), "learn"] for e in range(4)]
        + [["episode", str(e), "greedy"] for e in (2, 4)]), out
    assert "end: finished" in out.splitlines()[-1]
