"""`asmq replay`: real recordings from `asmq run`, real .rrd files checked with the `rerun`
CLI (`rerun rrd verify`, `rerun rrd stats`) and read back with `rerun.chunk.RrdReader`."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from asmq.services.recording.reader import read_recording
from asmq.services.tools.replay import layout, serve, source

RERUN = Path(sys.executable).parent / "rerun"
ASMQ = [sys.executable, "-c", "import sys; from asmq.services.cli import main; sys.exit(main())"]
SMALL = ["--preset", "small", "--set", "env.max_steps=500", "--greedy-every", "2", "--quiet"]

PER_EPISODE = layout.PER_EPISODE
GREEDY = layout.PER_GREEDY
MAP = layout.MAP_ENTITIES
EPISODE_MAP = ["map/path", "map/sprays", "map/recharges"]  # episodes without per-step rows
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

    # int64 timelines: per-step rows on episode and episode_step, per-episode rows on all
    from rerun.chunk import RrdReader

    for chunk in RrdReader(alpha_rrd).stream():
        if chunk.is_static or str(chunk.entity_path).startswith("/__"):
            continue
        names = set(chunk.timeline_names)
        assert {"episode", "episode_step"} <= names <= {"episode", "step", "episode_step"}, (
            chunk.entity_path, names)
        batch = chunk.to_record_batch()
        assert all(str(batch.schema.field(t).type) == "int64" for t in names)

    # per step: the lanes and the UAV on every step, in block order on episode_step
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
    assert values.shape == (total, len(lanes))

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
    positions = np.array([r[0] for b in state for r in b.column("Points2D:positions").to_pylist()])
    assert np.array_equal(positions[order], np.stack([records["x"], -records["y"]], axis=1))
    # the set sizes on every tabled step, with T1/T2
    tables = rows[f"{base}/steps/tables"]
    sets = [r for b in tables for r in b.column("Scalars:scalars").to_pylist()]
    at_tables = column(tables, "episode_step")
    with_sets = {t: v for t, v in zip(at_tables, sets) if v}
    tabled_at = (origin + records["step"])[tabled]
    assert sorted(with_sets) == sorted(tabled_at.tolist())
    first = tabled_at[0] if len(tabled_at) else None
    if first is not None:
        i = int(np.flatnonzero(tabled)[0])
        assert with_sets[first] == [records["ene_size"][i], records["pos_size"][i]]
    arrows = [len(r) for b in tables for r in b.column("Arrows2D:vectors").to_pylist()]
    assert set(arrows) <= {0, 12}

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

    # the map: the fields of the dataset; the trail, an arrow per move
    fields = read_rows(alpha_rrd, static=True)[f"{base}/map/fields"][0].column(
        "Points2D:positions").to_pylist()[0]
    tasks = rec.dataset()["tasks"]
    assert [tuple(p) for p in fields] == [(t["right"], -t["forward"]) for t in tasks]
    trail = rows[f"{base}/map/trail"]
    vectors = [v for b in trail for r in b.column("Arrows2D:vectors").to_pylist() for v in r]
    assert vectors and all(abs(x) + abs(y) == 1 for x, y in vectors)

    # Q(s, .): six arrows or none (Q all zero); Π*: one mark per optimal action, after the
    # mark of the action taken
    q = rows[f"{base}/steps/q"]
    assert {len(r) for b in q for r in b.column("Arrows2D:vectors").to_pylist()} <= {0, 6}
    marks = rows[f"{base}/steps/marks"]
    masks = np.concatenate([np.array(e.optimal_mask) for e in evals])
    where = {t: i for i, t in enumerate((origin + records["step"]).tolist())}
    for t, row in zip(column(marks, "episode_step"),
                      [r for b in marks for r in b.column("Points2D:class_ids").to_pylist()]):
        i = where[int(t)]
        assert row[0] == records["action"][i]
        assert row[1:] == [6] * bin(int(masks[i])).count("1")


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
                 "Q · T1 · T2 over f b l r p e · alpha", "flags, E · alpha"):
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
            assert len(column(rows["/runs/alpha/steps/state"], "episode")) == greedy_steps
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


def free_port_pair() -> int:
    """A port P of 127.0.0.1 with P + 1 free too (the web viewer takes both)."""
    import socket

    from asmq.services.transport import free_port

    while True:
        port = free_port()
        with socket.socket() as sock:
            if port < 65534 and sock.connect_ex(("127.0.0.1", port + 1)) != 0:
                return port


def test_a_web_port_in_use_is_one_line_before_any_work(runs, tmp_path):
    import socket

    port = free_port_pair()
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

        def __init__(self, cmd, **kwargs):
            started.append(cmd)

        def wait(self, timeout=None):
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


# -- rerun-loader-asmq --------------------------------------------------------------------


def test_external_loader_streams_the_replay_view_and_refuses_other_files(runs, tmp_path,
                                                                         alpha_rrd):
    """Rerun's external data-loader protocol: the path, --recording-id and the viewer's
    other settings (unknown ones ignored), an .rrd stream on stdout, exit 66 otherwise."""
    loader = Path(sys.executable).parent / "rerun-loader-asmq"
    out = tmp_path / "loaded.rrd"
    with open(out, "wb") as fh:
        result = subprocess.run(
            [str(loader), str(runs[0]), "--recording-id", "X", "--application-id", "viewer",
             "--opened-recording-id", "Y", "--static", "--some-future-flag", "1"],
            stdout=fh, stderr=subprocess.PIPE, timeout=300)
    assert result.returncode == 0, result.stderr
    rrd_verify(out)
    entities, _, report = rrd_stats(out)
    assert 'StoreId(Recording, "viewer", "X")' in report
    assert 'StoreId(Blueprint' in report
    replayed, _, _ = rrd_stats(alpha_rrd)
    assert {e for e in entities if e.startswith("/runs/")} == {
        e for e in replayed if e.startswith("/runs/")}
    (tmp_path / "notes.txt").write_text("not a recording\n")
    for other in (tmp_path / "notes.txt", tmp_path / "missing.mcap"):
        result = subprocess.run([str(loader), str(other), "--recording-id", "X"],
                                capture_output=True, timeout=60)
        assert result.returncode == 66 and result.stdout == b"", other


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
    assert (default.viewer, default.viewer_steps) == ("spawn", "all")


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
    assert len(column(rows["/runs/lg/steps/state"], "episode_step")) == greedy_steps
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
    import socket
    import time

    port = free_port_pair()
    proc = subprocess.Popen([*ASMQ, "replay", str(runs[0]), "-o", str(tmp_path / "w.rrd"),
                             "--steps", "none", "--serve-web", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def listening(p):
        with socket.socket() as sock:
            return sock.connect_ex(("127.0.0.1", p)) == 0

    try:
        deadline = time.monotonic() + 120
        while not (listening(port) and listening(port + 1)):
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()
            time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
        deadline = time.monotonic() + 10
        while listening(port) or listening(port + 1):
            assert time.monotonic() < deadline, "the server still holds its ports"
            time.sleep(0.2)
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


def test_table_rows_log_changes_scale_each_table_and_name_its_decade():
    """`kernels.table_rows`, step by step: a row where a table appears, changes or goes
    (an empty row), none where it stays; each table scaled to its largest |value|; the
    decade of that value (float32 0.001 is ~1e-03: float32 log10 had put it at ~1e-04)."""
    from asmq.services.tools.replay.kernels import DECADE_CLASS, ZERO_CLASS, table_rows

    q = np.zeros((7, 12), dtype=np.float32)
    q[0, 0], q[0, 8] = 0.001, -0.5  # T1 ~1e-03, T2 ~1e-01
    q[1] = q[0]  # the same: no row
    q[2, 1] = np.float32(0.0999999)  # T1 ~1e-02, T2 all zero
    q[3:5] = np.nan  # no table: an empty row, then nothing
    q[5, 5] = 4.0
    q[6] = q[5]
    present = ~np.isnan(q[:, 0])
    new_episode = np.zeros(7, dtype=bool)
    new_episode[0] = new_episode[6] = True  # step 6 starts an episode: a row all the same
    idx, lengths, vectors, label_idx, label_lengths, keys = table_rows(
        q, present, new_episode, False, 1.0)
    assert idx.tolist() == [0, 2, 3, 5, 6]
    assert lengths.tolist() == [12, 12, 0, 12, 12]
    rows = vectors.reshape(-1, 12, 2)
    assert np.all(rows[..., 0] == 0)
    assert rows[0, 0, 1] == -1.0 and rows[0, 8, 1] == 1.0 and rows[0, 1, 1] == 0  # up is -y
    assert rows[1, 1, 1] == -1.0 and np.all(rows[1, 6:, 1] == 0)
    assert label_idx.tolist() == [0, 2, 3, 5, 6]
    assert label_lengths.tolist() == [2, 2, 0, 2, 2]
    assert keys.tolist() == [DECADE_CLASS - 3, DECADE_CLASS - 1, DECADE_CLASS - 2, ZERO_CLASS,
                             DECADE_CLASS + 0, ZERO_CLASS, DECADE_CLASS + 0, ZERO_CLASS]
    # with the set sizes: a row on every step where a table is present
    idx, *_ = table_rows(q, present, new_episode, True, 1.0)
    assert idx.tolist() == [0, 1, 2, 3, 5, 6]
