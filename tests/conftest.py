"""Shared fixtures: small worlds that exercise every rule quickly."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys

import pytest
from hypothesis import settings

from asmq.config import build_config
from asmq.dataset import generate_dataset

# CI explores the same examples every run, so a landing never hangs on a fresh random draw;
# locally each run draws new ones and can find new counterexamples.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def short_battery_config(**overrides):
    """Five near fields and a 30-action battery: completions and crashes both happen."""
    base = {
        "uav.endurance_min": 5.0,
        "farm.tasks": 5,
        "farm.distance_min_m": 120.0,
        "farm.distance_max_m": 360.0,
        "env.max_steps": 1000,
        "learner.exploit": 0.3,
    }
    base.update(overrides)
    return build_config("small", overrides=base)


@pytest.fixture
def small_config():
    return build_config("small")


@pytest.fixture
def small_dataset(small_config):
    return generate_dataset(small_config)


def run_asmq(*args, cwd=None, timeout: float = 300) -> subprocess.CompletedProcess:
    """`asmq ARGS...` as a user runs it: a real process, its exit code and its output.
    For where a process is the point (signals, several processes, the installed command)."""
    return subprocess.run([sys.executable, "-m", "asmq", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=timeout)


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    """`asmq ARGS...` in this process (no interpreter start-up): for parsing and bad-input
    tests, where what matters is the exit status and the lines printed."""
    from asmq.services.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd or os.getcwd()), contextlib.redirect_stdout(out), \
            contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:  # argparse's own errors and --help
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def pytest_addoption(parser):
    parser.addoption("--kill-matrix", action="store_true",
                     help="also run every case of benchmarks/kill_matrix.py (~72 runs)")
