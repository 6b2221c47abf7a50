"""`asmq replay`: real recordings from `asmq run`, real .rrd files checked with the `rerun`
CLI (`rerun rrd verify`, `rerun rrd stats`) and read back with `rerun.chunk.RrdReader`."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from asmq.services.recording.reader import read_recording
from asmq.services.tools.replay import layout, serve, source
from asmq.services.tools.replay.serve import free_web_ports
from tests.helpers import read_only_folder, web_ports_listening

# One worker builds the module's `runs` fixture once (with -n, tests spread over
# workers would each build it: a module scope is per process).
pytestmark = pytest.mark.xdist_group("replay")

RERUN = Path(sys.executable).parent / "rerun"
ASMQ = [sys.executable, "-c", "import sys; from asmq.services.cli import main; sys.exit(main())"]
SMALL = ["--preset", "small", "--set", "env.max_steps=500", "--greedy-every", "2", "--quiet"]

PER_EPISODE = layout.PER_EPISODE
GREEDY = layout.PER_GREEDY
MAP = layout.MAP_ENTITIES
EPISODE_MAP = ["map/path", "map/visits", "map/sprays"]  # every episode, whatever --steps
PER_STEP = layout.STEP_ENTITIES
STRIDE = layout.STRIDE


def asmq(*args, check=True):
    result = subprocess.run([*ASMQ, *map(str, args)], capture_output=True, text=True,
                            timeout=300)
    if check and result.returncode != 0:
        raise AssertionError(f"asmq {' '.join(map(str, args))} -> {result.returncode}\n"
                             f"{result.stdout}\n{result.stderr}")
    return result


def make_run(out: Path, run: str, episodes: int = 3, *extra) -> Path:
    asmq("run", *SMALL, "--episodes", episodes, "--run", run, "--out", out, *extra)
    return out / f"{run}.mcap"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two small runs (3 learning episodes of 500 steps, greedy every 2) in one folder."""
    out = tmp_path_factory.mktemp("runs")
    return make_run(out, "alpha"), make_run(out, "beta", 3, "--seed", 7)


def rrd_verify(path: Path) -> None:
    result = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr


def rrd_stats(path: Path) -> tuple[dict[str, int], dict[str, int], str]:
    """(chunks per entity, chunks per timeline, the whole report) from `rerun rrd stats`."""
    result = subprocess.run([str(RERUN), "rrd", "stats", str(path)], capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    text = result.stdout + result.stderr

    def section(title: str) -> dict[str, int]:
        body = text.split(title, 1)[1].split("\n\n", 1)[0]
        return {m.group(1): int(m.group(2))
                for m in re.finditer(r"^(\S+): (\d+)$", body, flags=re.M)}

    return section("Num chunks per entity"), section("Num chunks per index"), text


def read_rows(path: Path, static: bool = False) -> dict[str, list]:
    """Entity path -> its temporal (or static) chunks' record batches, from the .rrd."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static == static:
            out.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())
    return out


def column(batches, name: str) -> np.ndarray:
    return np.concatenate([b.column(name).to_numpy(zero_copy_only=False) for b in batches])


def scalars(batches) -> np.ndarray:
    """The rows' scalars: (rows,) for one series, (rows, k) for k."""
    rows = np.array([r for b in batches for r in b.column("Scalars:scalars").to_pylist()],
                    dtype=float)
    return rows[:, 0] if rows.shape[1] == 1 else rows


# -- the .rrd of one run ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def alpha_rrd(runs):
    alpha, _ = runs
    result = asmq("replay", alpha)
    out = alpha.with_suffix(".rrd")  # the default: next to the input
    assert out.is_file(), result.stdout
    assert f"wrote {out}" in result.stdout
    return out


def test_one_run_verifies_and_has_every_entity_and_timeline(alpha_rrd):
    rrd_verify(alpha_rrd)
    entities, timelines, report = rrd_stats(alpha_rrd)
    for name in PER_EPISODE + GREEDY + MAP + PER_STEP:
        assert f"/runs/alpha/{name}" in entities, name
    for timeline in ("episode", "step", "episode_step"):
        assert timeline in timelines, timeline
    # the blueprint travels in the file
    assert "StoreId(Blueprint" in report
    assert "blueprint" in timelines


def test_rows_match_the_recording(alpha_rrd, runs):
    rec = read_recording(runs[0])
    rows = read_rows(alpha_rrd)
    base = "/runs/alpha"
    total = rec.total_steps
    evals = list(rec.iter_eval_blocks())

    # int64 timelines: per-step rows on episode_step alone, per-episode rows on all three
    # (greedy episodes' paths: not on `episode`, where the map shows the learning episode)
    from rerun.chunk import RrdReader

    per_step = ("/steps/", "/map/task", "/map/done")
    for chunk in RrdReader(alpha_rrd).stream():
        if chunk.is_static or str(chunk.entity_path).startswith("/__"):
            continue
        names = set(chunk.timeline_names)
        if any(part in str(chunk.entity_path) for part in per_step):
            assert names == {"episode_step"}, (chunk.entity_path, names)
        else:
            assert {"step", "episode_step"} <= names <= {"episode", "step", "episode_step"}, (
                chunk.entity_path, names)
        batch = chunk.to_record_batch()
        assert all(str(batch.schema.field(t).type) == "int64" for t in names)

    # per step (a run this small gets per-step rows for every episode by default): one row
    # of steps/state per step, in block order on episode_step
    state = rows[f"{base}/steps/state"]
    at = column(state, "episode_step")
    assert at.dtype == np.int64 and len(np.unique(at)) == total == len(at)
    order = np.argsort(at)
    records = rec.step_records()
    greedy = np.concatenate([np.full(b.steps, b.greedy) for b in rec.steps])
    origin = records["episode"].astype(np.int64) * STRIDE - greedy * (STRIDE // 2)
    assert np.array_equal(at[order], origin + records["step"])
    values = scalars(state)[order]
    lanes = dict(layout.FLAG_LANES)
    assert values.shape == (total, len(lanes) + len(layout.SET_SERIES))

    def flag(name):
        i = [n for n, _ in layout.FLAG_LANES].index(name)
        return np.round((values[:, i] - lanes[name]) / layout.FLAG_HEIGHT, 6)

    assert np.array_equal(flag("greedy"), greedy)
    assert np.array_equal(flag("guided"), records["guided"])
    assert np.array_equal(flag("random"), records["random"])
    tabled = ~np.isnan(records["t1"][:, 0])
    assert np.array_equal(flag("tabled"), tabled)
    expected = np.concatenate([np.array(e.score) for e in evals])
    e_lane = values[:, list(lanes).index("E(s,a)")] - lanes["E(s,a)"]
    levels = layout.E_LEVELS
    assert np.allclose(e_lane, [levels[int(v)] for v in expected])
    # the similar sets' sizes after the lanes, on every tabled step (NaN elsewhere)
    sets = values[:, len(lanes):]
    assert np.array_equal(sets[tabled], np.stack([records["ene_size"], records["pos_size"]],
                                                  axis=1)[tabled].astype(float))
    assert np.isnan(sets[~tabled]).all()
    positions = np.array([r[0] for b in state for r in b.column("Points2D:positions").to_pylist()])
    assert np.array_equal(positions[order], np.stack([records["x"], -records["y"]], axis=1))
    # T1 and T2: twelve bars on the shared log scale where tabled, none elsewhere (up, -y,
    # for a positive value)
    bars = [r for b in state for r in b.column("Arrows2D:vectors").to_pylist()]
    bars = [bars[i] for i in order]
    assert {len(r) for r in bars} <= {0, 12}
    assert [len(r) == 12 for r in bars] == tabled.tolist()
    got = np.array([[v[1] for v in r] for r in bars if r])
    both = np.concatenate([records["t1"], records["t2"]], axis=1)[tabled]
    assert np.allclose(got, -layout.bar_length(both), atol=1e-6)
    # the marks: per action, in Π* (+1) and taken (+2), as their class
    marks = [r for b in state for r in b.column("Boxes2D:class_ids").to_pylist()]
    marks = np.array([marks[i] for i in order])
    masks = np.concatenate([np.array(e.optimal_mask) for e in evals])
    k = ((masks[:, None] >> np.arange(6)) & 1) + 2 * (records["action"][:, None] == np.arange(6))
    assert np.array_equal(marks, np.array(layout.MARK_CLASSES)[k])
    # ... and the tables as numbers, a text per step: T1 and T2 where tabled
    texts = [r for b in state for r in b.column("TextDocument:text").to_pylist()]
    texts = [texts[i][0] for i in order]
    assert len(texts) == total
    assert [("T1 " in t and "T2 " in t) for t in texts] == tabled.tolist()
    from asmq.services.tools.replay.numbers import table_line

    for i in np.flatnonzero(tabled)[::97]:  # the step's own values
        assert texts[i].splitlines()[-2:] == [table_line("T1", records["t1"][i]),
                                              table_line("T2", records["t2"][i])]

    # per episode: one row per scored learning episode, on the episode timeline
    learning = [s for s in rec.scores if not s.greedy]
    total_score = rows[f"{base}/episodes/total_score"]
    assert list(column(total_score, "episode")) == [s.episode for s in learning]
    assert list(scalars(total_score)) == [float(s.total_score) for s in learning]
    greedy_scores = [s for s in rec.scores if s.greedy]
    assert greedy_scores, "the fixture runs greedy episodes"
    assert list(scalars(rows[f"{base}/greedy/total_score"])) == [float(s.total_score)
                                                                 for s in greedy_scores]
    nodes = rows[f"{base}/episodes/history_nodes"]
    assert list(scalars(nodes)) == [float(e.history_nodes) for e in rec.episodes if not e.greedy]
    assert list(scalars(rows[f"{base}/episodes/optimal_steps"])) == [
        float(s.optimal_steps) for s in learning]
    # the exploration schedule from the run config (this one: constant exploit)
    exploit = json.loads(rec.configs[0].config_json)["learner"]["exploit"]
    assert set(scalars(rows[f"{base}/episodes/exploit"])) == {float(exploit)}
    # tasks done's line at the task count, from the first learning episode to the last
    line = rows[f"{base}/episodes/all_tasks"]
    assert set(scalars(line)) == {float(len(rec.dataset()["tasks"]))}
    reached = sorted(column(line, "episode"))
    assert (reached[0], reached[-1]) == (learning[0].episode, learning[-1].episode)

    # the map: each cell of the fields labelled with its tasks; per episode its path in
    # order (strips of moves, light to dark) and its visits, counted
    static = read_rows(alpha_rrd, static=True)
    fields = static[f"{base}/map/fields"][0]
    cells = [tuple(p) for p in fields.column("Points2D:positions").to_pylist()[0]]
    labels = fields.column("Points2D:labels").to_pylist()[0]
    tasks = rec.dataset()["tasks"]
    for k, t in enumerate(tasks):
        assert str(k) in labels[cells.index((t["right"], -t["forward"]))].split(",")
    path = rows[f"{base}/map/path"]
    episodes = len(rec.episodes)
    assert len(column(path, "episode_step")) == episodes
    strips = [s for b in path for r in b.column("LineStrips2D:strips").to_pylist() for s in r]
    moves = [(b[0] - a[0], b[1] - a[1]) for s in strips for a, b in zip(s, s[1:])]
    assert moves and {abs(x) + abs(y) for x, y in moves} <= {0, 1}
    visits = rows[f"{base}/map/visits"]
    counts = [sum(int(c) for c in r) for b in visits for r in b.column("Points2D:labels").to_pylist()]
    assert sum(counts) == total

    # Q(s, .): six bars or none (s not guided)
    q = rows[f"{base}/steps/q"]
    assert {len(r) for b in q for r in b.column("Arrows2D:vectors").to_pylist()} <= {0, 6}
    # the policy-formation panel: a small map per greedy episode (this run has few)
    labels = static[f"{base}/policy/labels"][0].column("Points2D:labels").to_pylist()[0]
    assert [int(label.split(":")[0].removeprefix("g")) for label in labels] == sorted(
        {s.episode for s in greedy_scores})  # titled `g2: 0/10 tasks` or `g4: 480`


def test_the_blueprint_names_the_views(alpha_rrd):
    from rerun.chunk import RrdReader

    reader = RrdReader(alpha_rrd)
    (blueprint,) = reader.blueprints()
    names = []
    for chunk in reader.stream(store=blueprint):
        batch = chunk.to_record_batch()
        for field in batch.schema.names:
            if field.endswith("display_name"):
                names += [v for row in batch.column(field).to_pylist() for v in (row or [])]
    for view in ("total score E", "history tree nodes", "map · alpha",
                 "Q · T1 · T2 (log scale) · alpha", "policy forming: greedy episodes · alpha",
                 "Q · T1 · T2 at the cursor · alpha",
                 "lanes 4 greedy · 3 guided · 2 random · 1 tabled · 0 E(s,a) · alpha",
                 "exploration: P(greedy choice)"):
        assert view in names, (view, names)


# -- several runs, segments, options ---------------------------------------------------------


def test_two_runs_side_by_side(runs, tmp_path):
    out = tmp_path / "both.rrd"
    asmq("replay", *runs, "-o", out)
    rrd_verify(out)
    entities, timelines, _ = rrd_stats(out)
    for run in ("alpha", "beta"):
        for name in PER_EPISODE + MAP + PER_STEP:
            assert f"/runs/{run}/{name}" in entities, (run, name)
    assert {"episode", "step", "episode_step"} <= set(timelines)
    # every run gets its per-step rows, not only the first (a loop variable once shadowed
    # the --steps mode, and the second run got none)
    rows = read_rows(out)
    for run, path in zip(("alpha", "beta"), runs):
        state = column(rows[f"/runs/{run}/steps/state"], "episode_step")
        assert len(state) == read_recording(path).total_steps, run


def test_same_run_twice_is_one_tree_and_same_id_twice_gets_a_suffix(runs, tmp_path):
    alpha, _ = runs
    out = tmp_path / "once.rrd"
    asmq("replay", alpha, alpha, "-o", out)
    entities, _, _ = rrd_stats(out)
    assert not any(e.startswith("/runs/alpha-2") for e in entities)
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(alpha, copy / alpha.name)
    out = tmp_path / "twice.rrd"
    asmq("replay", alpha, copy / alpha.name, "-o", out, "--steps", "none")
    entities, _, _ = rrd_stats(out)
    assert "/runs/alpha/episodes/total_score" in entities
    assert "/runs/alpha-2/episodes/total_score" in entities


def test_steps_option(runs, tmp_path):
    alpha, _ = runs
    sizes = {}
    for mode in ("none", "greedy", "all"):
        out = tmp_path / f"{mode}.rrd"
        asmq("replay", alpha, "-o", out, "--steps", mode)
        sizes[mode] = out.stat().st_size
        entities, _, _ = rrd_stats(out)
        # the per-episode series and the map are always there
        for name in PER_EPISODE + ["map/fields"] + (EPISODE_MAP if mode != "all" else []):
            assert f"/runs/alpha/{name}" in entities, (mode, name)
        has_steps = any(e.startswith("/runs/alpha/steps/") for e in entities)
        assert has_steps == (mode != "none"), mode
        if mode == "greedy":
            rows = read_rows(out)
            rec = read_recording(alpha)
            greedy_steps = sum(b.steps for b in rec.steps if b.greedy)
            state = rows["/runs/alpha/steps/state"]
            uav = [r for b in state for r in b.column("Points2D:positions").to_pylist()]
            # a row per greedy step, and an empty row at the start of each learning episode
            assert sum(1 for r in uav if r) == greedy_steps
            assert sum(1 for r in uav if not r) == len({b.episode for b in rec.steps
                                                        if not b.greedy})
    assert sizes["none"] < sizes["greedy"] < sizes["all"]


def test_resumed_run_reads_every_segment(tmp_path):
    out = tmp_path / "seg"
    first = make_run(out, "seg", 2, "--checkpoint-every", "1")
    asmq("run", "--run", "seg", "--resume", "--episodes", 4, "--out", out, "--quiet")
    assert (out / "seg.part1.mcap").is_file()
    rrd = tmp_path / "seg.rrd"
    asmq("replay", first, "-o", rrd)
    rrd_verify(rrd)
    rows = read_rows(rrd)
    rec = read_recording([out / "seg.mcap", out / "seg.part1.mcap"])
    learning = sorted({s.episode for s in rec.scores if not s.greedy})
    assert learning == [0, 1, 2, 3]
    assert sorted(set(column(rows["/runs/seg/episodes/total_score"], "episode"))) == learning
    steps = column(rows["/runs/seg/steps/state"], "episode_step")
    assert len(steps) == len(set(steps))  # a superseded block is not replayed twice
    assert len(steps) == sum(b.steps for b in source.RunReader(rec).blocks())


def test_truncated_recording_replays_up_to_the_truncation(runs, tmp_path):
    alpha, _ = runs
    data = alpha.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = asmq("replay", cut)
    assert "truncated" in result.stderr
    out = tmp_path / "cut.rrd"
    rrd_verify(out)
    entities, _, _ = rrd_stats(out)
    assert "/runs/alpha/steps/q" in entities


def test_a_web_port_in_use_is_one_line_before_any_work(runs, tmp_path):
    import socket

    port = free_web_ports()
    with socket.socket() as taken:  # the gRPC port, P + 1
        taken.bind(("127.0.0.1", port + 1))
        taken.listen()
        result = subprocess.run([*ASMQ, "replay", str(runs[0]), "-o", str(tmp_path / "w.rrd"),
                                 "--serve-web", "--port", str(port)], capture_output=True,
                                text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and f"port {port + 1}" in lines[0] and "in use" in lines[0]
    assert not (tmp_path / "w.rrd").exists()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["missing.mcap"], "no such file"),
        (["notes.txt"], "not an MCAP file"),
        (["ok", "-o", "nowhere/out.rrd"], "does not exist"),
        (["ok", "-o", "notes.txt/out.rrd"], "is a file, not a folder"),
        (["ok", "-o", "out.txt"], "must end in .rrd"),
        (["ok", "--port", "9999"], "--port goes with --serve-web"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(runs, tmp_path, args, needle):
    (tmp_path / "notes.txt").write_text("not a recording\n")
    args = [str(runs[0]) if a == "ok" else a for a in args]
    result = subprocess.run([*ASMQ, "replay", *args], capture_output=True, text=True,
                            cwd=tmp_path, timeout=120)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert not list(tmp_path.glob("*.rrd"))


def test_a_folder_that_takes_no_file_is_one_line_and_exit_2_before_any_work(tmp_path):
    """Was a 17-line traceback from Rerun, once the recordings were read. A real probe of
    the folder comes first: no progress bar either, the one line is all of stderr."""
    with read_only_folder(tmp_path / "ro") as ro:
        result = asmq("replay", "--sample", "-o", ro / "out.rrd", check=False)
        assert list(ro.iterdir()) == []
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith(f"asmq replay: error: cannot write {ro / 'out.rrd'}: folder "
                               f"{ro} is not writable: "), lines[0]
    assert result.stdout == ""


def test_spawn_and_serve_web_are_exclusive(runs):
    result = asmq("replay", runs[0], "--spawn", "--serve-web", check=False)
    assert result.returncode == 2


def test_spawn_and_serve_web_bind_loopback_only(runs, tmp_path, monkeypatch, capsys):
    """The viewer and the web server get 127.0.0.1 and the written file (the processes
    themselves are stand-ins here: no display, and no port left open by a test)."""
    from asmq.services.cli import main

    started = []

    class FakeProcess:
        pid = 4242
        returncode = 0

        def __init__(self, cmd, **kwargs):
            started.append(cmd)

        def poll(self):  # a server that has exited by itself
            return 0

        def wait(self, timeout=None):
            if timeout is not None:  # a viewer that is up: still running after the check
                raise subprocess.TimeoutExpired(started[-1], timeout)
            return 0

    monkeypatch.setattr(serve.subprocess, "Popen", FakeProcess)
    out = tmp_path / "view.rrd"
    assert main(["replay", str(runs[0]), "-o", str(out), "--steps", "none", "--spawn"]) == 0
    assert out.is_file()
    assert main(["replay", str(runs[0]), "-o", str(out), "--steps", "none", "--serve-web",
                 "--port", "19555"]) == 0
    spawn, web = started
    assert spawn[-1] == str(out) and spawn[spawn.index("--bind") + 1] == "127.0.0.1"
    assert "--serve-web" in web and web[web.index("--bind") + 1] == "127.0.0.1"
    assert web[web.index("--web-viewer-port") + 1] == "19555"
    assert web[web.index("--port") + 1] == "19556" and web[-1] == str(out)
    assert "http://127.0.0.1:19555/?url=" in capsys.readouterr().out


def test_spawn_with_no_display_says_the_viewer_died_and_exits_1(runs, tmp_path):
    """A real native viewer with no display to open: it exits at once (with status 0), and
    `asmq replay --spawn` says so in one line and exits 1; the .rrd is written."""
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY",
                                                             "WAYLAND_SOCKET")}
    out = tmp_path / "s.rrd"
    result = subprocess.run([*ASMQ, "replay", str(runs[0]), "-o", str(out), "--steps", "none",
                             "--spawn", "--quiet"], capture_output=True, text=True, env=env,
                            timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "viewer exited at once" in lines[0] and "--serve-web" in lines[0]
    assert out.is_file()


# -- rerun FILE.mcap ---------------------------------------------------------------------


def rerun_save(path: Path, out: Path) -> None:
    """`rerun FILE --save OUT`: what Rerun's own CLI makes of a file (its gRPC server on
    127.0.0.1)."""
    result = subprocess.run([str(RERUN), "--bind", "127.0.0.1", "--port", str(free_web_ports()),
                             str(path), "--save", str(out)], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0 and out.is_file(), result.stderr


def test_rerun_opens_an_mcap_with_its_own_importer_and_a_replay_with_the_asmq_view(
        runs, tmp_path, alpha_rrd):
    """What docs/rerun.md says of Rerun 0.41's CLI: `rerun FILE.mcap` imports the raw
    messages (its built-in MCAP importer; for a file type it imports itself it runs no
    external `rerun-importer-*`), and `rerun RUN.rrd` of a replay is the asmq view."""
    raw = tmp_path / "raw.rrd"
    rerun_save(runs[0], raw)
    entities, _, _ = rrd_stats(raw)
    assert "/steps" in entities and "/eval/episodes" in entities
    assert not any(e.startswith("/runs/") for e in entities)
    view = tmp_path / "view.rrd"
    rerun_save(alpha_rrd, view)
    entities, _, report = rrd_stats(view)
    assert "/runs/alpha/steps/state" in entities and "StoreId(Blueprint" in report


# -- the live view ----------------------------------------------------------------------------


def watch_then_run(folder: Path, run: str, live: Path, *extra) -> None:
    """`asmq watch --run RUN --rrd LIVE` started first, then `asmq run` of that run in the
    same folder with no endpoint given (the watcher finds it through its run file)."""
    watcher = subprocess.Popen([*ASMQ, "watch", "--run", run, "--rrd", str(live), "--out",
                                str(folder), "--timeout", "120", *extra],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        make_run(folder, run, 3)
        _, err = watcher.communicate(timeout=120)
    finally:
        if watcher.poll() is None:
            watcher.kill()
    assert watcher.returncode == 0, err


def test_live_rrd_started_before_the_run_matches_the_replay(tmp_path):
    """`asmq watch --run ID --rrd live.rrd`, started before `asmq run --run ID` in the same
    folder with no endpoint given (it finds the run through its run file), writes an .rrd
    that verifies and holds the entity paths of `asmq replay` of the recording."""
    live = tmp_path / "live.rrd"
    watch_then_run(tmp_path, "lv", live)
    # the run file stays, and says the run is over (which is what ended the view)
    assert json.loads((tmp_path / "lv.json").read_text())["state"] == "finished"
    rrd_verify(live)
    replayed = tmp_path / "replayed.rrd"
    asmq("replay", tmp_path / "lv.mcap", "-o", replayed)
    live_entities, live_timelines, _ = rrd_stats(live)
    replay_entities, _, _ = rrd_stats(replayed)

    def runs(entities):
        return {e for e in entities if e.startswith("/runs/")}

    assert runs(live_entities) == runs(replay_entities)
    assert {"episode", "step", "episode_step"} <= set(live_timelines)
    rows = read_rows(live)
    # a run this small: every episode gets per-step rows by default, as in the replay
    assert len(column(rows["/runs/lv/steps/state"], "episode_step")) == read_recording(
        tmp_path / "lv.mcap").total_steps


def test_asmq_run_hands_its_viewer_steps_to_the_live_view():
    from asmq.services.cli import build_parser
    from asmq.services.processes.run import viewer_command

    run = build_parser("run").parse_args(["run", "--viewer", "web", "--viewer-steps", "greedy"])
    command = viewer_command(run.viewer, run.viewer_steps, "r", Path("recs"))
    assert command[1:4] == ["-m", "asmq", "watch"]
    watch = build_parser("watch").parse_args(command[3:])
    assert (watch.run, watch.out, watch.viewer, watch.steps) == ("r", "recs", "web", "greedy")
    default = build_parser("run").parse_args(["run", "--viewer"])
    assert (default.viewer, default.viewer_steps) == ("spawn", "auto")


def test_live_rrd_with_per_step_rows_for_greedy_episodes_only(tmp_path):
    """`asmq watch --steps greedy` (for a viewer that cannot keep up with every step):
    per-step rows for the greedy episodes and none for the others, as `asmq replay
    --steps greedy` gives them."""
    live = tmp_path / "live.rrd"
    watch_then_run(tmp_path, "lg", live, "--steps", "greedy")
    rrd_verify(live)
    recording = read_recording(tmp_path / "lg.mcap")
    greedy_steps = sum(b.steps for b in recording.steps if b.greedy)
    assert 0 < greedy_steps < recording.total_steps
    rows = read_rows(live)
    uav = [r for b in rows["/runs/lg/steps/state"] for r in b.column("Points2D:positions").to_pylist()]
    assert sum(1 for r in uav if r) == greedy_steps  # (and an empty row per learning episode)
    replayed = tmp_path / "replayed.rrd"
    asmq("replay", tmp_path / "lg.mcap", "-o", replayed, "--steps", "greedy")
    assert {e for e in rrd_stats(live)[0] if e.startswith("/runs/")} == {
        e for e in rrd_stats(replayed)[0] if e.startswith("/runs/")}


def test_watch_live_flags_are_checked_up_front(tmp_path):
    for args, needle in ((["--rrd", "x.rrd"], "need --run"),
                         (["--run", "r", "--rrd", "x.txt"], "must end in .rrd"),
                         (["--run", "r", "--viewer", "nope"], "--viewer takes"),
                         (["--run", "r", "--rrd", "x.rrd", "--json"], "not --all or --json")):
        result = subprocess.run([*ASMQ, "watch", *args], capture_output=True, text=True,
                                cwd=tmp_path, timeout=60)
        assert result.returncode == 2 and needle in result.stderr, (args, result.stderr)


def test_serve_web_frees_its_ports_on_sigterm(runs, tmp_path):
    """SIGTERM stops the web viewer's server as Ctrl-C does: both ports are free after."""
    import signal

    port = free_web_ports()
    proc = subprocess.Popen([*ASMQ, "replay", str(runs[0]), "-o", str(tmp_path / "w.rrd"),
                             "--steps", "none", "--serve-web", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        web_ports_listening(port, proc)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == -signal.SIGTERM
        web_ports_listening(port, proc, listen=False, timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()


PAGE_FAULTS = r"""
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from asmq.services.tools.replay.heap import keep_freed_memory
    assert keep_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
first = np.ones(100 << 20, dtype=np.uint8)  # 100 MB, touched, then freed
del first
before = faults()
again = np.ones(100 << 20, dtype=np.uint8)
print(faults() - before)
"""


def test_a_replaying_process_reuses_freed_memory_instead_of_faulting_in_fresh_pages():
    """What `heap.keep_freed_memory` (called by every stream a replay or live view opens)
    is for: a large block freed and allocated again comes back without page faults; by
    default glibc gives it back to the kernel and the new one faults its pages in."""
    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", PAGE_FAULTS, mode], check=True,
                             capture_output=True, text=True).stdout
        return int(out.strip().splitlines()[-1])

    default, kept = faults("default"), faults("keep")
    assert default >= 100, default
    assert kept <= default // 10, (kept, default)


def test_bars_share_one_log_scale():
    """Every table on one log scale: 1 and beyond is the longest bar, 1e-10 half of it,
    1e-20 and below (and 0) nothing; a negative value draws the other way; a T2 of 1e-17
    is a stub beside a T1 of 1e-3 (each table scaled to its own maximum drew them alike)."""
    bar = layout.BAR
    lengths = layout.bar_length([1.0, 5.0, 1e-10, 1e-20, 1e-30, 0.0, -1e-10, 1e-3, 1e-17])
    assert np.allclose(lengths[:7], [bar, bar, bar / 2, 0, 0, 0, -bar / 2])
    assert lengths[8] < lengths[7] / 5
    # the kernel draws the same lengths (up is -y in the panel)
    from asmq.services.tools.replay.kernels import q_rows
    from asmq.services.tools.replay.steps import SCALE

    q = np.zeros((4, 6), dtype=np.float32)
    q[0] = [1.0, 1e-10, 0, -1e-10, 1e-3, 1e-17]
    q[1] = q[0]  # the same: no row
    q[3, 0] = 0.5  # after a step with no Q (s not guided): an empty row, then this
    present = np.any(q != 0, axis=1)
    idx, lens, vectors = q_rows(q, present, np.array([True, False, False, False]), *SCALE)
    assert idx.tolist() == [0, 2, 3] and lens.tolist() == [6, 0, 6]
    assert np.allclose(vectors[:6, 1], -layout.bar_length(q[0]), atol=1e-6)
    assert np.all(vectors[:, 0] == 0)


def test_default_steps_are_the_greedy_episodes_and_the_learning_episodes_that_matter():
    """`--steps auto` on a long run: per-step rows for every greedy episode (at most
    AUTO_GREEDY, spread), the first learning episode that does every task, and
    AUTO_LEARNING learning episodes spread over the run, the first and last among them."""
    from types import SimpleNamespace

    from asmq.services.tools.replay.choice import AUTO_GREEDY, AUTO_LEARNING, StepChoice

    tasks = 80
    scores = [SimpleNamespace(episode=e, greedy=False, tasks_completed=80 if e >= 58 else 3)
              for e in range(1000)]
    scores += [SimpleNamespace(episode=e, greedy=True, tasks_completed=80 if e >= 60 else 0)
               for e in range(10, 1001, 10)]
    choice = StepChoice.for_replay("auto", scores, tasks, list(range(10, 1001, 10)),
                                   list(range(1000)))
    learning = sorted(e for e in range(1000) if choice.wants(e, False))
    greedy = [e for e in range(10, 1001, 10) if choice.wants(e, True)]
    assert 58 in learning and learning[0] == 0 and learning[-1] == 999
    assert len(learning) == AUTO_LEARNING + 1
    assert len(greedy) == 100 <= AUTO_GREEDY
    many = StepChoice.for_replay("auto", [], tasks, list(range(10, 10001, 10)), [])
    assert sum(many.wants(e, True) for e in range(10, 10001, 10)) == AUTO_GREEDY
    # the explicit modes
    assert StepChoice("all").wants(3, False) and not StepChoice("none").wants(3, True)
    assert StepChoice("greedy").wants(3, True) and not StepChoice("greedy").wants(3, False)
    # a live view cannot choose ahead: the first greedy episodes, then every tenth; the
    # learning episodes 0, 1, 2, 4, 8, ... and every 200th
    live = StepChoice("auto")
    chosen = [e for e in range(10, 20001, 10) if live.wants(e, True)]
    assert chosen[:50] == list(range(10, 501, 10)) and len(chosen) == 50 + 195
    assert [e for e in range(1000) if live.wants(e, False)] == [
        0, 1, 2, 4, 8, 16, 32, 64, 128, 200, 256, 400, 512, 600, 800]


def test_live_view_sends_the_first_episodes_while_the_run_is_still_running(tmp_path):
    """The live view is live: `asmq watch --run ID --rrd live.rrd` beside a run has written
    the run's episode curves into its file (copied while the run file says running, read
    with `rerun rrd stats`, which reads a file cut short) before the run is over, not all
    at the end."""
    import shutil

    from asmq.services import runfile

    watcher = subprocess.Popen([*ASMQ, "watch", "--run", "early", "--rrd",
                                str(tmp_path / "live.rrd"), "--out", str(tmp_path),
                                "--timeout", "120"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    run = subprocess.Popen([*ASMQ, "run", *SMALL, "--episodes", "40", "--run", "early",
                            "--out", str(tmp_path)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    snapshots: list[Path] = []
    try:
        while run.poll() is None:
            for partial in tmp_path.glob(".live.rrd.*.partial"):
                copy = tmp_path / f"during-{len(snapshots)}.rrd"
                shutil.copyfile(partial, copy)
                try:
                    running = runfile.read_run_file(runfile.run_file_path(
                        tmp_path, "early")).state == "running"
                except runfile.RunFileError:
                    running = False
                if running:  # (copied before the run file was read)
                    snapshots.append(copy)
            time.sleep(0.1)
        assert run.wait(300) == 0
        _, err = watcher.communicate(timeout=120)
    finally:
        for p in (run, watcher):
            if p.poll() is None:
                p.kill()
    assert watcher.returncode == 0, err
    assert snapshots, "no live file while the run was running"
    assert any("/runs/early/episodes/total_score" in rrd_stats(s)[0] for s in snapshots[-3:]), \
        "no episode reached the view while the run was running"


def test_the_live_pace_sends_what_a_viewer_takes_in():
    """A send of many chunks makes the next wait (at most FLUSH_MAX_S), a small one waits
    FLUSH_SECONDS; the curves of the tab not on show go in every OTHER_CURVES_EVERY-th."""
    from asmq.services.tools.replay import live

    pace = live.Pace()
    assert pace.ready(0.0) and pace.all_curves()
    pace.sent(10.0, 1000)
    assert not pace.ready(10.0 + live.FLUSH_MAX_S - 0.01) and pace.ready(10.0 + live.FLUSH_MAX_S)
    pace.sent(20.0, 1)
    assert pace.ready(20.0 + live.FLUSH_SECONDS)
    pace.sent(30.0, int(3 * live.VIEWER_CHUNKS_PER_S))
    assert pace.due == 30.0 + 3
    sends = [pace.all_curves() for _ in range(8) if not pace.sent(0.0, 0)]
    assert sum(sends) == 8 // live.OTHER_CURVES_EVERY
    assert ("episodes", "total_score") in live.SHOWN_CURVES
    assert ("episodes", "history_nodes") not in live.SHOWN_CURVES
    assert "every episode's curves" in live.thinned_note("auto")
