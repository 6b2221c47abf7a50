"""The sample recording kept in git is current: the command in recordings/README.md
regenerates it step for step (the learner is deterministic for a seed; only log times
differ), and it verifies."""

from __future__ import annotations

import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest

from asmq.config import RunConfig
from asmq.services.recording.reader import read_recording
from tests.conftest import run_asmq

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "recordings" / "sample.mcap"
README = ROOT / "recordings" / "README.md"


def asmq(*args, **kw) -> subprocess.CompletedProcess:
    return run_asmq(*args, cwd=ROOT, **kw)


def readme_command() -> list[str]:
    """The `asmq run ...` line of recordings/README.md, as arguments after `asmq`."""
    lines = [
        line.strip()
        for line in README.read_text().splitlines()
        if line.strip().startswith("asmq run ")
    ]
    assert len(lines) == 1, f"expected one `asmq run` line in {README}, found {len(lines)}"
    args = shlex.split(lines[0])[1:]
    out = args.index("--out")
    assert args[out + 1] == "recordings" and args[args.index("--run") + 1] == "sample", args
    return args


def score_rows(recording) -> list[tuple]:
    return [
        (
            s.episode,
            s.greedy,
            s.total_score,
            s.total_steps,
            s.average_score,
            s.tasks_completed,
            s.crashes,
            s.optimal_steps,
        )
        for s in recording.scores
    ]


def test_sample_is_small_and_kept_in_git():
    assert SAMPLE.is_file(), "recordings/sample.mcap is missing"
    assert SAMPLE.stat().st_size < 1_000_000
    try:
        ignored = subprocess.run(
            ["git", "check-ignore", "-q", str(SAMPLE)], cwd=ROOT, capture_output=True
        )
    except FileNotFoundError:
        pytest.skip("no git here")
    if ignored.returncode == 128:
        pytest.skip("not a git checkout")
    assert ignored.returncode == 1, ".gitignore ignores recordings/sample.mcap"


def test_readme_names_the_commands_that_use_the_sample():
    text = README.read_text()
    for command in (
        "asmq replay recordings/sample.mcap --spawn",
        "asmq verify recordings/sample.mcap",
        "asmq figures recordings/sample.mcap",
    ):
        assert command in text


def test_sample_regenerates_step_for_step(tmp_path):
    args = readme_command()
    args[args.index("--out") + 1] = str(tmp_path)
    proc = asmq(*args)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    fresh = read_recording([tmp_path / "sample.mcap"])
    committed = read_recording([SAMPLE])

    # Compared as validated configs: a key added since the sample was made, at its
    # default, is the same run.
    assert RunConfig.model_validate_json(fresh.configs[0].config_json) == \
        RunConfig.model_validate_json(committed.configs[0].config_json), \
        "the README's command makes another config"
    assert fresh.dataset() == committed.dataset()
    blocks = 0
    for (got_msg, got), (want_msg, want) in zip(
        fresh.iter_step_blocks(), committed.iter_step_blocks(), strict=True
    ):
        header = ("seq", "episode", "greedy", "first_step", "episode_done", "steps")
        assert [getattr(got_msg, h) for h in header] == [getattr(want_msg, h) for h in header]
        assert got.dtype == want.dtype
        for name in want.dtype.names:
            np.testing.assert_array_equal(
                got[name], want[name], err_msg=f"block {want_msg.seq}: {name}"
            )
        blocks += 1
    assert blocks == len(committed.steps) > 0
    assert score_rows(fresh) == score_rows(committed)
    assert len(score_rows(committed)) > 0


def test_sample_verifies():
    proc = asmq("verify", "recordings/sample.mcap")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("ok: sample,")


def test_a_policy_forms_in_the_sample():
    """What a viewer of the sample should see: Q values learned, guided states, tasks done,
    and greedy episodes that get better."""
    recording = read_recording([SAMPLE])
    records = recording.step_records()
    assert (records["q"] != 0).any() and records["guided"].any()
    assert (np.nan_to_num(records["t2"]) > 0).any()  # similar states pass their values on
    assert records["completed"].sum() > 0
    greedy = [s for s in recording.scores if s.greedy]
    n_tasks = len(recording.dataset()["tasks"])
    assert greedy[0].tasks_completed < n_tasks
    assert greedy[-1].tasks_completed == n_tasks
    assert greedy[-1].total_steps < 1.2 * greedy[-1].optimal_steps
