"""The `asmq` command: real processes for whole jobs, in-process calls for parsing."""

import json

import pytest

from tests.conftest import cli
from tests.conftest import run_asmq as asmq
from tests.helpers import SMALL


def test_train_writes_the_summary(tmp_path):
    out = tmp_path / "summary.json"
    proc = asmq(
        "train",
        "--preset",
        "small",
        "--episodes",
        "3",
        "--algo",
        "asm-bootstrap",
        "--seed",
        "4",
        "--summary",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["config"]["learner"]["algo"] == "asm-bootstrap" and data["config"]["seed"] == 4
    assert len(data["episodes"]) == 3
    keys = {
        "episode",
        "total_steps",
        "total_score",
        "average_score",
        "tasks_completed",
        "crashes",
        "optimal_steps",
        "steps_over_optimal",
        "steps_ratio",
        "frontier_task",
        "greedy",
        "history_nodes",
    }
    assert all(set(e) == keys for e in data["episodes"])
    assert [e["episode"] for e in data["episodes"]] == [0, 1, 2]
    assert data["episodes"][2]["history_nodes"] > data["episodes"][0]["history_nodes"]
    assert "trained asm-bootstrap for 3 episodes" in proc.stdout


def test_train_rows_are_each_episode_scored_in_order(tmp_path):
    """Scored on a second thread while the loop runs on, the rows are still the episodes
    in order, each the score of its own records (more episodes than record buffers)."""
    from asmq.config import build_config
    from asmq.dataset import generate_dataset
    from asmq.metrics import Scorer
    from asmq.training import train

    out = tmp_path / "summary.json"
    proc = cli("train", "--preset", "small", "--episodes", "30", "--seed", "2",
               "--summary", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(out.read_text())["episodes"]
    config = build_config("small", overrides={"episodes": 30, "seed": 2})
    scorer = Scorer.for_dataset(generate_dataset(config))
    for row, result in zip(rows, train(config), strict=True):
        want = scorer.score_episode(result.records, masks=False)
        assert row["episode"] == result.episode
        assert row["total_score"] == want.total_score
        assert row["tasks_completed"] == want.tasks_completed
        assert row["history_nodes"] == result.summary.history_nodes


def test_train_stopped_by_ctrl_c_keeps_a_row_for_every_episode_learnt(tmp_path, monkeypatch):
    """Ctrl-C during episode 7: that episode ends, and the rows still being scored are
    waited for, not dropped."""
    import os
    import signal

    from asmq.learners.tabular import TabularLearner

    run_episode = TabularLearner.run_episode

    def ctrl_c_at_seven(self, *args, **kwargs):
        if self.episode == 7 and not kwargs.get("greedy"):
            os.kill(os.getpid(), signal.SIGINT)  # a real signal, to this very process
        return run_episode(self, *args, **kwargs)

    monkeypatch.setattr(TabularLearner, "run_episode", ctrl_c_at_seven)
    out = tmp_path / "summary.json"
    proc = cli("train", "--preset", "small", "--episodes", "30", "--summary", out, "--quiet")
    assert proc.returncode == 130
    rows = json.loads(out.read_text())["episodes"]
    assert [r["episode"] for r in rows] == list(range(8))
    assert "stopped asm after 8 episodes (" in proc.stdout


def test_sigterm_stops_train_as_ctrl_c_does_and_the_summary_is_written(tmp_path):
    """A batch scheduler's time limit sends SIGTERM: what was learnt is still reported."""
    import signal
    import subprocess
    import sys
    import time

    out, progress = tmp_path / "summary.json", tmp_path / "progress.txt"
    with progress.open("wb") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "asmq", "train", "--preset", "paper", "--episodes",
             "1000000", "--summary", str(out)], stdout=subprocess.PIPE, stderr=stderr)
    deadline = time.monotonic() + 180
    while b"steps_s=" not in progress.read_bytes():  # the bar: episodes are being learnt
        assert time.monotonic() < deadline and proc.poll() is None, progress.read_bytes()[-500:]
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout = proc.communicate(timeout=60)[0].decode()
    assert proc.returncode == -signal.SIGTERM, stdout
    rows = json.loads(out.read_text())["episodes"]
    assert rows and [r["episode"] for r in rows] == list(range(len(rows)))
    assert f"stopped asm after {len(rows)} episodes (" in stdout


def test_ctrl_c_in_a_shell_loop_stops_the_loop_and_the_shell_says_130(tmp_path):
    """Ctrl-C reaches the terminal's whole process group: the command stops cleanly, then
    dies of SIGINT, so the shell stops its loop (an exit status of 130 alone would not)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    progress = tmp_path / "progress.txt"
    train = (f"{sys.executable} -m asmq train --preset paper --episodes 1000000 "
             f"--summary {tmp_path / 'summary.json'} 2>>{progress}")
    loop = f"for i in 1 2; do {train}; echo \"status $? after run $i\"; done"
    shell = subprocess.Popen(["bash", "-c", loop], stdout=subprocess.PIPE, text=True,
                             start_new_session=True)  # its own group, as a terminal's job
    deadline = time.monotonic() + 180
    while not progress.exists() or b"steps_s=" not in progress.read_bytes():
        assert time.monotonic() < deadline and shell.poll() is None
        time.sleep(0.05)
    os.killpg(shell.pid, signal.SIGINT)  # what the terminal does at Ctrl-C
    try:
        stdout = shell.communicate(timeout=60)[0]
    finally:  # a loop that went on (the old behaviour) is ended with its group
        if shell.poll() is None:
            os.killpg(shell.pid, signal.SIGKILL)
    assert shell.returncode == -signal.SIGINT, stdout  # bash ended its loop: Ctrl-C
    assert "after run 2" not in stdout and progress.read_text().count("steps_s=") >= 1
    # a SIGTERM to the command alone: the shell sees the status it always saw, 143
    progress.write_bytes(b"")
    shell = subprocess.Popen(["bash", "-c", f"{train}; echo \"status $?\""],
                             stdout=subprocess.PIPE, text=True)
    while b"steps_s=" not in progress.read_bytes():
        assert time.monotonic() < deadline + 180 and shell.poll() is None
        time.sleep(0.05)
    with open(f"/proc/{shell.pid}/task/{shell.pid}/children") as children:
        (train_pid,) = map(int, children.read().split())
    os.kill(train_pid, signal.SIGTERM)
    assert shell.communicate(timeout=60)[0].splitlines()[-1] == "status 143"


def test_greedy_episodes_go_into_the_summary(tmp_path):
    out = tmp_path / "summary.json"
    proc = asmq("train", "--preset", "small", "--episodes", "4", "--greedy-every", "2",
                "--summary", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(out.read_text())["episodes"]
    assert [r["greedy"] for r in rows] == [False, False, True, False, False, True]
    for greedy in rows[2::3]:
        assert greedy["optimal_steps"] > 0
        assert 0 <= greedy["tasks_completed"] <= len(greedy["task_optimal"])
        assert len(greedy["task_steps"]) == len(greedy["task_optimal"]) >= 1
        assert sum(greedy["task_steps"]) == greedy["total_steps"]
        if greedy["tasks_completed"] < 10:
            assert greedy["steps_ratio"] is None and greedy["frontier_task"] is not None
    assert "last greedy episode (after 4 learning episodes)" in proc.stdout


def test_dataset_file_feeds_training(tmp_path):
    path = tmp_path / "ds.json"
    assert (
        asmq("dataset", "--preset", "small", "--set", "farm.tasks=4", "-o", str(path)).returncode
        == 0
    )
    proc = asmq("train", "--preset", "small", "--episodes", "1", "--dataset", str(path), "--quiet")
    assert proc.returncode == 0 and "4 tasks" in proc.stdout


@pytest.mark.parametrize(
    "args, needle",
    [
        (["train", "--set", "learner.alpha=5"], "learner.alpha"),
        (["train", "--episodes", "0"], "episodes"),
        (["train", "--config", "missing.yaml"], "not found"),
        (["train", "--dataset", "missing.json"], "not found"),
        (["train", "--set", "novalue"], "KEY=VALUE"),
        (["train", "--greedy-every", "-1"], "--greedy-every"),
        # a negative count reached the trainer's config message as a traceback in its log
        (["run", "--greedy-every", "-1", "--out", "out"], "--greedy-every must be 0 or more"),
        (["run", "--checkpoint-every", "-3", "--out", "out"], "--checkpoint-every"),
        (["trainer", "--greedy-every", "-2"], "--greedy-every must be 0 or more"),
        (["train", "--set", "learner.gamma=0.9"], "extension of asm-bootstrap"),
        (["train", "--set", "learner.step_two=maybe"], "learner.step_two"),
        (["train", "--summary", "/no/such/folder/out.json"], "does not exist"),
        (["theory", "--max-length", "99"], "max"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    proc = cli(*args, cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()  # refused before anything was made


@pytest.mark.parametrize(
    "command, locator, needle",
    [
        # was an OverflowError from the trainer's bind; `asmq run` exited 1 and offered the
        # same command again
        ("trainer", "tcp/127.0.0.1:99999", "the port must be a number in 0..65535"),
        ("run", "tcp/127.0.0.1:99999", "the port must be a number in 0..65535"),
        ("trainer", "tcp/127.0.0.1:http", "the port must be a number"),
        ("run", "tcp/[::1]:65536", "the port must be a number"),
        ("run", "tcp/192.0.2.1:7447", "not an address of this machine"),  # TEST-NET-1
        ("trainer", "tcp/::1:7447", "in brackets"),
        ("run", "pigeon/coop:7447", "not a Zenoh protocol"),
    ],
)
def test_a_bad_listen_locator_is_one_line_and_exit_2_before_anything_starts(
        tmp_path, command, locator, needle):
    where = ["--checkpoint-dir", tmp_path / "ck"] if command == "trainer" else ["--quiet"]
    proc = asmq(command, "--listen", locator, *SMALL, "--run", "bad", "--out", tmp_path / "out",
                *where, cwd=tmp_path, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"asmq {command}: error: --listen {locator}: "), lines[0]
    assert needle in lines[0] and proc.stdout == ""
    assert list(tmp_path.iterdir()) == []  # no folder, no checkpoint: no trainer started


def test_unknown_names_are_rejected_by_the_parser():
    proc = cli("train", "--algo", "sarsa")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


def test_theory_prints_both_verdicts():
    proc = asmq("theory", "--max-length", "6")
    assert proc.returncode == 0
    assert "Theorem 2" in proc.stdout and "Theorem 3" in proc.stdout


def test_every_flag_of_every_command_has_help():
    """`asmq COMMAND --help` explains every flag: no argument of any subparser is bare."""
    import argparse

    from asmq.services.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    bare = []
    for name, sub in commands.choices.items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if not action.help or action.help == argparse.SUPPRESS:
                bare.append(f"asmq {name} {'/'.join(action.option_strings) or action.dest}")
    assert not bare, "flags without help: " + ", ".join(bare)


def test_running_out_of_memory_is_one_line_and_exit_1(monkeypatch):
    """The tree outgrowing what the system gives the process (a `ulimit -v`, say)."""
    from asmq.learners.tabular import TabularLearner

    def no_room(self, *args, **kwargs):
        raise MemoryError("no room for 10,001,916 rows of the history tree")

    monkeypatch.setattr(TabularLearner, "run_episode", no_room)
    proc = cli("train", "--preset", "small", "--episodes", "3", "--quiet")
    assert proc.returncode == 1
    assert proc.stderr.strip() == ("asmq train: error: out of memory "
                                   "(no room for 10,001,916 rows of the history tree)")
