"""A learner registered in one file outside the package (`tests/toy_learner.py`) is taken
by `asmq train`, `asmq run` and `asmq study`, in processes that load it through
`ASMQ_PLUGINS`, as a user's own learner would be."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from asmq.learners import LearnerSpec, get_learner, register_learner

ROOT = Path(__file__).resolve().parents[1]
SMALL = ("--preset", "small", "--set", "farm.tasks=3", "--set", "env.max_steps=400")


def asmq_with_toy(*args, timeout=180):
    env = os.environ | {"ASMQ_PLUGINS": "tests.toy_learner", "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "asmq", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_train_takes_the_toy_learner(tmp_path):
    summary = tmp_path / "s.json"
    proc = asmq_with_toy("train", "--algo", "toy", *SMALL, "--episodes", "2", "--quiet",
                         "--summary", summary)
    assert proc.returncode == 0, proc.stderr
    episodes = json.loads(summary.read_text())["episodes"]
    assert len(episodes) == 2 and all(e["tasks_completed"] == 3 for e in episodes)


def test_run_records_and_verifies_the_toy_learner(tmp_path):
    proc = asmq_with_toy("run", "--algo", "toy", *SMALL, "--episodes", "3", "--run", "toy1",
                         "--out", tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    verify = asmq_with_toy("verify", tmp_path / "toy1.mcap")
    assert verify.returncode == 0, verify.stdout
    from asmq.services.recording.reader import read_recording

    config = json.loads(read_recording(tmp_path / "toy1.mcap").configs[0].config_json)
    assert config["learner"]["algo"] == "toy"
    assert config["learner"]["toy"] == {"explore": 0.05}  # its settings, from its own module


def test_a_plugin_s_settings_are_its_config_section_validated_by_its_model(tmp_path):
    """`learner.toy` is the toy learner's section, validated by the model its spec names:
    set, it changes the run; out of range or unknown, it is one line and exit 2; and no
    other learner's run carries it."""
    summary = tmp_path / "s.json"
    proc = asmq_with_toy("train", "--algo", "toy", *SMALL, "--episodes", "2", "--quiet",
                         "--set", "learner.toy.explore=1", "--summary", summary)
    assert proc.returncode == 0, proc.stderr
    episodes = json.loads(summary.read_text())["episodes"]
    # every action random: no task done in the cap (at the default 0.05 all three are)
    assert all(e["tasks_completed"] < 3 and e["total_steps"] == 400 for e in episodes), episodes
    for setting, said in (("learner.toy.explore=2", "learner.toy.explore: Input should be "
                           "less than or equal to 1"),
                          ("learner.toy.speed=1", "learner.toy.speed: Extra inputs are not "
                           "permitted")):
        bad = asmq_with_toy("train", "--algo", "toy", *SMALL, "--episodes", "1", "--quiet",
                            "--set", setting)
        assert bad.returncode == 2 and said in bad.stderr, bad.stderr
        assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    from asmq.config import build_config

    assert "toy" not in build_config("small").learner.model_dump()


def test_study_takes_the_toy_learner(tmp_path):
    proc = asmq_with_toy("study", "quick", "--learners", "toy", "--seeds", "1", "--episodes",
                         "2", "--out", tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "recordings" / "quick-toy-s0.mcap").is_file()
    assert "| toy |" in (tmp_path / "report.md").read_text()


def test_an_installed_package_s_entry_point_needs_no_variable(tmp_path):
    """A distribution that names its spec under the `asmq.learners` entry points (here the
    metadata pip would write, on the path) is found by every process, with no ASMQ_PLUGINS."""
    dist = tmp_path / "toy_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[asmq.learners]\ntoy = tests.toy_learner:SPEC\n")
    env = {k: v for k, v in os.environ.items() if k != "ASMQ_PLUGINS"}
    env["PYTHONPATH"] = f"{tmp_path}{os.pathsep}{ROOT}"
    summary = tmp_path / "s.json"
    proc = subprocess.run([sys.executable, "-m", "asmq", "run", "--algo", "toy", *SMALL,
                           "--episodes", "2", "--run", "ep", "--out", tmp_path / "out",
                           "--quiet"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr  # the run's children found it too
    (dist / "entry_points.txt").write_text("[asmq.learners]\nbroken = no_such_module:SPEC\n")
    proc = subprocess.run([sys.executable, "-m", "asmq", "train", *SMALL, "--episodes", "1",
                           "--quiet", "--summary", summary], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0 and "learner plugin broken" in proc.stderr, proc.stderr


def test_without_the_plugin_the_name_is_unknown():
    proc = subprocess.run([sys.executable, "-m", "asmq", "train", "--set", "learner.algo=toy"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60,
                          env={k: v for k, v in os.environ.items() if k != "ASMQ_PLUGINS"})
    assert proc.returncode == 2 and "unknown learner" in proc.stderr and "asm-bootstrap" in proc.stderr


def test_a_name_cannot_be_registered_twice_with_another_learner():
    with pytest.raises(ValueError, match="already registered"):
        register_learner(LearnerSpec("asm", "somewhere:Else", "another asm"))
    assert get_learner("asm").factory == "asmq.learners.tabular:TabularLearner"
