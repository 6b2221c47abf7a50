"""`asmq figures`: the paper's Figures 2-7 from real recordings, and its table."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import matplotlib.colors
import numpy as np
import pytest

from asmq.services.tools import figure_groups
from asmq.services.tools.figures import (
    FIGURES,
    Run,
    make_figures,
    moving_average,
    robust_limits,
    window_for,
)
from tests.conftest import cli
from tests.conftest import run_asmq as asmq

# One worker builds the module's `recordings` fixture once (with -n, tests spread over
# workers would each build it: a module scope is per process).
pytestmark = pytest.mark.xdist_group("figures")

SMALL = ["--preset", "small", "--episodes", "6", "--greedy-every", "3", "--quiet"]
RUNS = {  # run id -> (algo, step cap)
    "asm500": ("asm", 500),
    "q500": ("q", 500),
    "asm400": ("asm", 400),
}


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("figures")
    procs = {
        run: subprocess.Popen(
            [
                sys.executable,
                "-m",
                "asmq",
                "run",
                *SMALL,
                "--algo",
                algo,
                "--set",
                f"env.max_steps={cap}",
                "--run",
                run,
                "--out",
                str(out),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for run, (algo, cap) in RUNS.items()
    }
    for run, proc in procs.items():
        output, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, f"{run}: {output}"
    return {run: out / f"{run}.mcap" for run in RUNS}


def table_rows(markdown: str) -> dict[str, list[str]]:
    """The runs table of figures.md: run id -> its cells."""
    lines = markdown.split("## Runs", 1)[1].splitlines()
    rows = [line.strip().strip("|").split("|") for line in lines if line.startswith("|")]
    header, body = [c.strip() for c in rows[0]], rows[2:]
    assert header[:5] == ["run", "algo", "seed", "cap", "episodes"]
    return {cells[0].strip(): [c.strip() for c in cells] for cells in body}


def assert_real_png(path: Path) -> None:
    from matplotlib.image import imread

    assert path.is_file(), f"{path.name} was not written"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    image = imread(path)
    height, width = image.shape[:2]
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert 300 <= width <= 4000 and 200 <= height <= 4000, (path.name, image.shape)
    rgb = image[..., :3].reshape(-1, 3)
    assert rgb.std() > 0.02, f"{path.name} is blank"
    assert len(np.unique(rgb, axis=0)) > 50, f"{path.name} has hardly any colours"


def test_figures_from_three_runs(recordings, tmp_path):
    out = tmp_path / "figs"
    proc = asmq("figures", *(str(p) for p in recordings.values()), "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for name in FIGURES:
        assert_real_png(out / name)
    rows = table_rows((out / "figures.md").read_text())
    assert sorted(rows) == sorted(RUNS)
    for run, (algo, cap) in RUNS.items():
        cells = rows[run]
        assert cells[1:5] == [algo, "0", str(cap), "6"], cells
        # the last greedy episode: steps / T*, or its tasks when it did not finish them all
        assert re.fullmatch(r"(\d\.\d{3}|\d+/\d+ tasks) \(episode \d+\)", cells[-1]), cells
    assert "skipped" not in (out / "figures.md").read_text()


def test_default_out_is_next_to_the_first_recording_and_skips_what_is_not_there(
    recordings, tmp_path
):
    # Two runs with one step cap: no step-cap figure, and figures.md says why.
    for run in ("asm500", "q500"):
        (tmp_path / f"{run}.mcap").write_bytes(recordings[run].read_bytes())
    (tmp_path / "step_cap.png").write_bytes(b"an old figure")
    proc = asmq(
        "figures",
        str(tmp_path / "asm500.mcap"),
        str(tmp_path / "q500.mcap"),
        str(tmp_path / "asm500.mcap"),
    )  # a run given twice counts once
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not (tmp_path / "step_cap.png").exists(), "a stale step_cap.png was left"
    for name in FIGURES:
        if name != "step_cap.png":
            assert_real_png(tmp_path / name)
    text = (tmp_path / "figures.md").read_text()
    assert "| `step_cap.png` | skipped | no algorithm was run with two different" in text
    assert sorted(table_rows(text)) == ["asm500", "q500"]
    assert "skipped step_cap.png" in proc.stdout


@pytest.mark.parametrize(
    "make, expected",
    [
        (lambda d: [str(d / "nope.mcap")], "no such file"),
        (lambda d: [str(d)], "is a folder"),
        (lambda d: [str(d / "bad.mcap")], "not an MCAP file"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, make, expected):
    (tmp_path / "bad.mcap").write_text("not a recording\n")
    proc = cli("figures", *make(tmp_path))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("asmq figures: error: "), proc.stderr
    assert expected in lines[0]


def test_out_that_is_a_file_is_bad_input(recordings, tmp_path):
    (tmp_path / "taken").write_text("")
    proc = cli("figures", str(recordings["q500"]), "--out", str(tmp_path / "taken"))
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "not a folder" in proc.stderr


def test_moving_average():
    np.testing.assert_allclose(moving_average([1, 2, 3, 4, 5], 2), [1, 1.5, 2.5, 3.5, 4.5])
    # centred: a jump shows where it happens
    np.testing.assert_allclose(moving_average([0, 0, 0, 6, 6, 6], 3), [0, 0, 2, 4, 6, 6])
    np.testing.assert_allclose(moving_average([4, 4], 10), [4, 4])
    assert len(moving_average([], 3)) == 0
    assert window_for(6) == 3 and window_for(1) == 1 and window_for(10_000) == 500


def test_table_from_a_run_that_learns(tmp_path):
    n = 40
    episode = np.arange(n)
    steps = np.where(episode < 10, 300, 50)
    score = np.where(episode < 10, -200, 40)
    run = Run(
        run_id="synthetic",
        path=tmp_path / "synthetic.mcap",
        algo="asm",
        seed=3,
        cap=300,
        tasks=3,
        optimal_steps=45,
        episode=episode,
        total_score=score,
        total_steps=steps,
        average_score=score / steps,
        tasks_completed=np.where(episode < 10, 1, 3),
        greedy_episode=np.array([10, 20]),
        greedy_score=np.array([30, 44]),
        greedy_steps=np.array([60, 50]),
        greedy_tasks=np.array([3, 3]),
    )
    made, skipped = make_figures([run], tmp_path)
    assert set(skipped) == {"step_cap.png"}
    text = (tmp_path / "figures.md").read_text()
    cells = table_rows(text)["synthetic"]
    assert cells[1:] == [
        "asm",
        "3",
        "300",
        "40",
        "10",
        "40.0",
        "50.0",
        "0.800",
        "1.111 (episode 20)",
    ]
    assert "†" not in text  # every tail episode scores > 0
    for name in made:
        assert_real_png(tmp_path / name)


def test_robust_limits_clip_only_real_outliers():
    steady = np.linspace(0, 10, 200)
    assert robust_limits(steady) is None
    lo, hi = robust_limits(np.concatenate([steady, [-19_000]]))
    assert -2 < lo < 0 and 10 < hi < 12


def test_mixed_worlds_and_duplicate_runs_are_said_and_seeds_make_one_band(recordings, tmp_path):
    """A run with another run's config and seed (the same results) is drawn once, with a
    warning; runs of another world (the shipped sample: another farm) are named in a
    warning; two seeds of one learner are one setting (one band in the figures)."""
    from asmq.services.recording.reader import read_recording
    from asmq.services.tools.figures import group_label, load_run, seed_groups

    for run, seed in (("asm500b", 0), ("asm500s1", 1)):
        asmq("run", *SMALL, "--algo", "asm", "--set", "env.max_steps=500", "--seed", str(seed),
             "--run", run, "--out", str(tmp_path))
    sample = Path(__file__).resolve().parents[1] / "asmq" / "data" / "sample.mcap"
    files = [recordings["asm500"], tmp_path / "asm500b.mcap", tmp_path / "asm500s1.mcap", sample]
    out = tmp_path / "figs"
    proc = asmq("figures", *map(str, files), "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if "warning" in line]
    assert len(warnings) == 2, proc.stderr
    assert "asm500b has the config and seed of asm500" in warnings[0]
    assert "2 different worlds" in warnings[1] and "sample" in warnings[1]
    assert sorted(table_rows((out / "figures.md").read_text())) == ["asm500", "asm500s1",
                                                                     "sample"]
    runs = [load_run(read_recording([p])) for p in files[:3:2]]  # asm500 and asm500s1
    (group,) = seed_groups(runs)
    assert {r.run_id for r in group} == {"asm500", "asm500s1"}
    assert group_label(group, False) == "asm: mean of 2 seeds (0, 1), band min-max"
    # another setting of the same learner, cap and world is not a seed of it
    other = dataclasses.replace(runs[1], run_id="asm500-perstep", config=json.dumps(
        json.loads(runs[1].config) | {"learner": {"exploration": "per-step"}}))
    assert [{r.run_id for r in g} for g in seed_groups([*runs, other])] in (
        [{"asm500", "asm500s1"}, {"asm500-perstep"}], [{"asm500-perstep"}, {"asm500", "asm500s1"}])


def test_each_setting_has_a_colour_of_its_own_and_seeds_share_theirs(recordings):
    """Four step caps of one learner were four near-identical shades; now each setting
    (another cap here) gets a distinct colour, the learner's own first, and a second seed
    of a setting stays in its colour (one band)."""
    from asmq.services.recording.reader import read_recording
    from asmq.services.tools.figure_groups import colour_groups
    from asmq.services.tools.figures import load_run

    asm500, asm400, q500 = (load_run(read_recording([recordings[r]]))
                            for r in ("asm500", "asm400", "q500"))
    capped = [dataclasses.replace(asm500, run_id=f"asm{cap}", cap=cap, config=json.dumps(
        json.loads(asm500.config) | {"env": {"max_steps": cap}})) for cap in (600, 700)]
    seed1 = dataclasses.replace(asm500, run_id="asm500s1", seed=1, config=json.dumps(
        json.loads(asm500.config) | {"seed": 1}))
    runs = [asm500, asm400, q500, *capped, seed1]
    colour_groups(["q", "asm"], runs)
    asm_colours = [r.color for r in (asm400, asm500, *capped)]
    rgb = np.array([matplotlib.colors.to_rgb(c) for c in asm_colours])
    apart = min(np.linalg.norm(a - b) for i, a in enumerate(rgb) for b in rgb[i + 1:])
    assert apart > 0.3, asm_colours  # told apart at a glance, not shades of one hue
    assert seed1.color == asm500.color  # seeds of one setting: one band, one colour
    assert q500.color not in asm_colours
    assert asm400.color == matplotlib.colors.to_hex(
        f"C{figure_groups.learner_rank('asm') % 10}")  # the learner's own, first setting
