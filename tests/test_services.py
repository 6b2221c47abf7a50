"""The services end to end: separate processes, real Zenoh on 127.0.0.1, real MCAP files."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from asmq.config import build_config
from asmq.dataset import Dataset
from asmq.metrics import Scorer
from asmq.services.errors import EXIT_INCOMPLETE
from asmq.services.recording.reader import read_recording
from asmq.services.recording.segments import segment_paths
from asmq.training import make_learner
from tests.conftest import cli
from tests.conftest import run_asmq as asmq
from tests.helpers import SMALL, joins, spawn, wait_for

RERUN = Path(sys.executable).parent / "rerun"


def expected_steps(episodes: int, greedy_every: int, seed: int = 0) -> dict:
    """What an uninterrupted in-process run produces: records per (greedy, episode)."""
    config = build_config("small", overrides={"env.max_steps": 600, "farm.tasks": 6,
                                              "episodes": episodes, "seed": seed})
    trainer, out = make_learner(config), {}
    while trainer.episode < episodes:
        result = trainer.run_episode()
        out[(False, result.episode)] = result.records
        if greedy_every and trainer.episode % greedy_every == 0:
            result = trainer.run_episode(greedy=True)
            out[(True, result.episode)] = result.records
    return out


def recorded_steps(path: Path) -> dict:
    """Records per (greedy, episode) read back from a recording, later segments winning."""
    recording = read_recording(segment_paths(path))
    blocks = {}
    for msg, records in recording.iter_step_blocks():
        blocks[msg.seq] = (msg, records)
    assert sorted(blocks) == list(range(len(blocks))), "sequence numbers are not 0..n-1"
    out: dict = {}
    for seq in sorted(blocks):
        msg, records = blocks[seq]
        key = (msg.greedy, msg.episode)
        out[key] = np.concatenate([out[key], records]) if key in out else records
    return out


def assert_same_steps(recorded: dict, expected: dict) -> None:
    assert recorded.keys() == expected.keys()
    for key, records in expected.items():
        got = recorded[key]
        for name in ("step", "node", "action", "random", "guided", "reward", "task", "used", "q"):
            np.testing.assert_array_equal(got[name], records[name], err_msg=f"{key} {name}")


def assert_scores_judge_episodes(recording, expected: dict) -> None:
    """The evaluator's scores, summed block by block, judge each episode as the in-process
    scorer does on its whole records: tasks, per-task steps against C*_k, the frontier."""
    scorer = Scorer.for_dataset(Dataset.from_dict(recording.dataset()))
    assert {(s.greedy, s.episode) for s in recording.scores} == expected.keys()
    for s in recording.scores:
        want = scorer.score_episode(expected[(s.greedy, s.episode)])
        assert (s.total_steps, s.tasks_completed, s.total_score) == (
            want.total_steps, want.tasks_completed, want.total_score)
        assert s.tasks_total == len(scorer.task_optimal)
        assert list(s.task_steps) == want.task_steps.tolist()
        assert list(s.task_optimal_steps) == want.task_optimal.tolist()
        assert (s.frontier_task if s.HasField("frontier_task") else None) == want.frontier_task


def test_run_end_to_end_small_preset(tmp_path):
    proc = asmq("run", *SMALL, "--episodes", "6", "--greedy-every", "3", "--run", "e2e",
                "--out", str(tmp_path), "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    path = tmp_path / "e2e.mcap"
    assert_same_steps(recorded_steps(path), expected_steps(6, 3))
    recording = read_recording([path])
    scored = {b.seq: b.steps for b in recording.eval_steps}
    assert scored == {b.seq: b.steps for b in recording.steps}, "a step block was not scored"
    assert len([s for s in recording.scores if not s.greedy]) == 6
    assert_scores_judge_episodes(recording, expected_steps(6, 3))
    assert asmq("verify", str(path)).returncode == 0
    check = subprocess.run([str(RERUN), "mcap", "check", str(path)], capture_output=True,
                           text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    assert "error" not in (check.stdout + check.stderr).lower()


def test_kill_the_trainer_then_resume_gives_the_uninterrupted_run(tmp_path):
    ckpt = tmp_path / "checkpoints"
    trainer = spawn("trainer", *SMALL, "--episodes", "1000", "--greedy-every", "4",
                    "--checkpoint-every", "4", "--checkpoint-dir", str(ckpt), "--run", "fault",
                    "--out", str(tmp_path), "--window-mb", "1")
    # the consumers find the run, and its credentials, through its run file
    evaluator = spawn("evaluator", *joins(tmp_path, "fault"))
    # held back a little (5 ms a block: ~6 s for the run; the trainer's 1 MiB window keeps it
    # at the recorder's pace), so that the kill comes mid-run
    recorder = spawn("recorder", *joins(tmp_path, "fault"), "--throttle-ms", "5")
    # a checkpoint promoted once the recorder had it all (the first one is the run's start)
    wait_for(lambda: (ckpt / "fault.ckpt.npz.prev").exists() or trainer.poll() is not None,
             60, "a checkpoint past the start")
    assert trainer.poll() is None, trainer.communicate()
    trainer.send_signal(signal.SIGKILL)
    trainer.wait(10)
    for proc in (evaluator, recorder):  # what `asmq run` does when its trainer dies
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    first = tmp_path / "fault.mcap"
    assert first.exists()
    assert asmq("verify", str(first)).returncode == 1  # no end message yet: incomplete

    # no --greedy-every: the resume keeps the run's 4 (not the default 10)
    resumed = asmq("run", "--resume", "--run", "fault", "--out", str(tmp_path), "--quiet",
                   "--checkpoint-every", "4")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert (tmp_path / "fault.part1.mcap").exists()
    verify = asmq("verify", str(first))
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert_same_steps(recorded_steps(first), expected_steps(1000, 4))


def test_bad_input_is_one_line_and_non_zero(tmp_path):
    cases = [
        (["run", "--set", "learner.alpha=9", "--out", str(tmp_path)], 2, "learner.alpha"),
        (["run", "--resume", "--run", "nope", "--out", str(tmp_path)], 2, "no checkpoint"),
        (["verify", str(tmp_path / "missing.mcap")], 2, "missing.mcap"),
    ]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    cases.append((["verify", str(bad)], 2, "bad.mcap"))
    for args, code, needle in cases:
        proc = cli(*args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == code, (args, proc.stderr)
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr, args


def test_a_port_in_use_is_one_line(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = asmq("trainer", *SMALL, "--listen", f"tcp/127.0.0.1:{port}", "--run", "busy",
                    "--checkpoint-dir", str(tmp_path), "--out", str(tmp_path), "--wait", "1")
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "in use" in proc.stderr
    assert list(tmp_path.iterdir()) == [], "a trainer that cannot listen leaves nothing"


def test_trainer_waits_for_its_consumers_with_a_clear_message(tmp_path):
    proc = asmq("trainer", *SMALL, "--run", "lonely", "--checkpoint-dir", str(tmp_path),
                "--out", str(tmp_path),
                "--wait", "1.5")
    assert proc.returncode == 1
    assert "waited 1.5 s for evaluator, recorder" in proc.stderr


def test_a_slow_recorder_makes_the_trainer_wait_and_loses_nothing(tmp_path):
    throttle_s, episodes = 0.01, 1000  # one 1024-step block (~100 kB) per episode
    # a window of 4 MiB (~40 blocks) past what both consumers hold: the trainer's own back
    # pressure, which holds it to the recorder's pace once the window is full
    trainer = spawn("trainer", "--preset", "small", "--set", "env.max_steps=1024", "--episodes",
                    str(episodes), "--greedy-every", "0", "--run", "slow", "--window-mb", "4",
                    "--checkpoint-dir", str(tmp_path), "--out", str(tmp_path))
    evaluator = spawn("evaluator", *joins(tmp_path, "slow"))
    recorder = spawn("recorder", *joins(tmp_path, "slow"), "--throttle-ms",
                     str(throttle_s * 1000))
    assert trainer.wait(120) == 0
    assert recorder.wait(60) == 0 and evaluator.wait(60) == 0
    report = trainer.stderr.read()
    published = float(report.split("published in ")[1].split(" s")[0])
    # Unthrottled, these episodes publish in a second or two. The window takes ~40 blocks;
    # after that a recorder needing 10 ms a block holds the trainer back, for most of the
    # 10 s it needs in all.
    assert published >= 0.3 * episodes * throttle_s, report
    recording = read_recording([tmp_path / "slow.mcap"])
    assert [b.seq for b in recording.steps] == list(range(episodes))
    assert recording.total_steps == sum(b.steps for b in recording.steps)
    assert recording.run_end.steps == recording.total_steps
    assert asmq("verify", str(tmp_path / "slow.mcap")).returncode == 0


def test_ctrl_c_stops_asmq_run_cleanly_with_a_usable_file(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "asmq", "run", "--preset", "paper", "--episodes", "5000",
         "--run", "stopped", "--out", str(tmp_path), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    path = tmp_path / "stopped.mcap"
    wait_for(lambda: (path.exists() and path.stat().st_size > 200_000) or
             proc.poll() is not None, 60, "a recording under way")
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGINT, out + err
    assert "resume with: asmq run --resume --run stopped" in out
    verify = asmq("verify", str(path))
    assert verify.returncode == EXIT_INCOMPLETE, verify.stdout
    assert verify.stdout.startswith("incomplete, resumable: stopped,"), verify.stdout
    recording = read_recording([path])
    assert recording.run_end.interrupted and recording.run_end.episodes < 5000
    assert (tmp_path / "checkpoints" / "stopped.ckpt.npz").exists()


def test_drqn_runs_through_the_services_and_resumes(tmp_path):
    pytest.importorskip("torch")
    args = ["--preset", "small", "--set", "env.max_steps=300", "--algo", "drqn", "--run", "dq",
            "--out", str(tmp_path), "--quiet", "--greedy-every", "2"]
    assert asmq("run", *args, "--episodes", "2").returncode == 0
    resumed = asmq("run", "--resume", "--run", "dq", "--episodes", "4", "--out", str(tmp_path),
                   "--quiet", "--greedy-every", "2")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    verify = asmq("verify", str(tmp_path / "dq.mcap"))
    assert verify.returncode == 0 and "4 episodes (+2 greedy), 2 segments" in verify.stdout
    records = recorded_steps(tmp_path / "dq.mcap")
    assert all((r["node"] == -1).all() and np.isnan(r["t1"]).all() for r in records.values())
