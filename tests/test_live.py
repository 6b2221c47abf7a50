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
from tests.helpers import SMALL, joins, spawn, wait_for, web_ports_listening

ROOT = Path(__file__).resolve().parents[1]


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


def test_the_run_files_spare_room_never_follows_a_symlink(tmp_path):
    precious = tmp_path / "precious"
    precious.write_text("precious")
    path = runfile.run_file_path(tmp_path, "s")
    runfile.spare_path(path).symlink_to(precious)
    runfile.write_run_file(path, runfile.RunInfo(run_id="s", prefix="asmq",
                                                 connect=["tcp/127.0.0.1:7447"]))
    runfile.reserve_room(path)
    runfile.finish_run(path, "finished", None)
    assert precious.read_text() == "precious"
    assert runfile.read_run_file(path).state == "finished"


def test_watch_started_before_the_run_prints_live_episodes_and_exits_0(tmp_path):
    """`asmq watch --run ID` first, `asmq run --run ID` second, the same folder: the watcher
    waits for the run file, connects, prints every episode and exits 0 at the end."""
    watch = spawn("watch", "--run", "early", "--out", tmp_path, "--timeout", "120",
                  cwd=tmp_path)
    assert watch.poll() is None and not (tmp_path / "early.json").exists()  # it waits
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


EXAMPLE = ROOT / "examples" / "subscribe_run.py"


def test_the_example_imports_nothing_from_the_project():
    import ast

    tree = ast.parse(EXAMPLE.read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    roots = {name.split(".")[0] for name in names}
    assert roots <= {"__future__", "argparse", "importlib", "json", "queue", "shutil",
                     "subprocess", "sys", "tempfile", "time", "pathlib", "zenoh", "google",
                     "grpc_tools"}, roots


def test_the_example_subscriber_joins_mid_run_and_gets_every_episode(tmp_path):
    """Standalone trainer, evaluator and a slowed recorder (so the run lasts a few
    seconds); the example, started after some episodes with only the run file, gets every
    episode summary and score of the run, from history and live, each decoded by the
    message its encoding names.

    A step block is one episode, and the trainer runs ahead of a slow recorder by what its
    consumers hold (10-40 episodes here): 40 episodes at 6 ms each once ended before the
    example joined, and 150 at 10 ms once did too, under the parallel suite's load. 150 at
    20 ms keep the run going ~3 s past the join."""
    from asmq.schemas import asmq_v1_pb2 as pb
    from asmq.schemas.topics import EVAL_EPISODES
    from asmq.services.recording.reader import read_recording
    from asmq.services.transport import Endpoints, open_session, run_key

    world = ["--preset", "small", "--set", "env.max_steps=6000", "--set", "farm.tasks=6"]
    trainer = spawn("trainer", *world, "--episodes", "150", "--greedy-every", "5", "--run", "mid",
                    "--out", tmp_path, "--checkpoint-dir", tmp_path / "ckpt", cwd=tmp_path)
    procs = [trainer]
    try:
        info = runfile.wait_for_run(tmp_path, "mid", 60)
        procs.append(spawn("evaluator", *joins(tmp_path, "mid"), cwd=tmp_path))
        session = open_session(Endpoints(config_file=info.client_config))
        scored = []
        sub = session.declare_subscriber(run_key("asmq", "mid", EVAL_EPISODES.key),
                                         lambda s: scored.append(1))
        procs.append(spawn("recorder", *joins(tmp_path, "mid"), "--throttle-ms", "20",
                           cwd=tmp_path))
        wait_for(lambda: len(scored) >= 5 or trainer.poll() is not None, 120, "five scores")
        assert trainer.poll() is None, trainer.communicate()
        joined = time.time_ns()
        example = subprocess.run([sys.executable, str(EXAMPLE), str(tmp_path / "mid.json")],
                                 capture_output=True, text=True, timeout=180, cwd=tmp_path)
        sub.undeclare()
        session.close()
        assert example.returncode == 0, example.stderr
        codes = [p.wait(120) for p in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    assert codes == [0, 0, 0]
    rows = [json.loads(line) for line in example.stdout.splitlines()]
    for row in rows:  # each decoded by the message its encoding names, with a timestamp
        assert row["encoding"].startswith("application/protobuf;asmq.v1.")
        assert row["sent_unix_ns"] > 0
    by_type: dict = {}
    for row in rows:
        by_type.setdefault(row["encoding"].rpartition(".")[2], []).append(row)
    recording = read_recording([tmp_path / "mid.mcap"])
    want = {(s.episode, s.greedy) for s in recording.scores}
    assert len(want) == 150 + 30

    def idents(rows):
        return {(r["message"].get("episode", 0), r["message"].get("greedy", False))
                for r in rows}

    assert idents(by_type["LearnerEpisode"]) == want
    assert idents(by_type["EpisodeScore"]) == want
    assert len(by_type["RunConfig"]) == 1 and len(by_type["RunEnd"]) == 1
    sent = [r["sent_unix_ns"] for r in by_type["EpisodeScore"]]
    assert min(sent) < joined < max(sent), "not both history and live"
    assert pb.RunEnd  # the project's own classes are used by the test only


def test_episode_lines_keep_to_their_rate_and_sum_up_the_rest():
    from asmq.schemas import asmq_v1_pb2 as pb
    from asmq.services.tools.watch_output import EpisodeLines

    now = [0.0]
    out: list[tuple[float, str]] = []
    lines = EpisodeLines(lambda line: out.append((now[0], line)), max_rate=3,
                         summary_every=1.0, clock=lambda: now[0])
    for i in range(100):  # 50 episodes a second for 2 s
        lines.episode("r", pb.EpisodeScore(episode=i, total_steps=10, optimal_steps=7))
        now[0] += 0.02
    lines.flush("r")
    shown = [t for t, line in out if line.split()[1] == "episode"]
    hidden = sum(int(line.split("... ")[1].split()[0]) for _, line in out if "... " in line)
    assert len(shown) + hidden == 100 and lines.shown + lines.summarised == 100
    assert all(sum(1 for u in shown if t <= u < t + 1.0) <= 3 for t in shown)
    assert sum("T* 7" in line for _, line in out) == 1


def test_the_episodes_a_reader_looks_for_are_never_folded_away():
    """Every greedy episode (the best so far marked) and the first learning episode with
    every task get their line, whatever the rate; the summary fits 100 columns."""
    from asmq.schemas import asmq_v1_pb2 as pb
    from asmq.services.tools.watch_output import EpisodeLines

    now = [0.0]
    out: list[str] = []
    lines = EpisodeLines(out.append, max_rate=1, summary_every=1.0, clock=lambda: now[0])
    run = "asm-bootstrap-s0-20261225-083000"
    for i in range(200):
        tasks = 80 if i >= 58 else i % 40
        lines.episode(run, pb.EpisodeScore(episode=i, total_steps=900 - i, optimal_steps=700,
                                           tasks_completed=tasks, tasks_total=80))
        if i % 10 == 9:
            lines.episode(run, pb.EpisodeScore(episode=i + 1, greedy=True, optimal_steps=700,
                                               total_steps=1000 - i, tasks_completed=80,
                                               tasks_total=80))
        now[0] += 0.01
    lines.flush(run)
    first_all = [line for line in out if "first episode with every task" in line]
    assert len(first_all) == 1 and "episode    58" in first_all[0], first_all
    assert sum(" greedy " in line for line in out) == 20
    assert sum("best greedy so far" in line for line in out) == 19  # each one shorter
    # than the one before (the first has none to beat)
    summaries = [line for line in out if "... " in line]
    assert summaries and all(len(line) <= 100 for line in summaries), summaries
    hidden = sum(int(line.split("... ")[1].split()[0]) for line in summaries)
    assert lines.shown + hidden == 220 and lines.summarised == hidden


def test_watch_on_a_paper_run_prints_at_most_its_rate(tmp_path):
    """A paper-preset run scores ~100 episodes a second here; `--max-rate 4` keeps the
    episode lines to 4 a second and sums up the rest, and nothing goes missing."""
    import selectors

    watch = spawn("watch", "--run", "fast", "--out", tmp_path, "--max-rate", "4",
                  "--summary-every", "1", cwd=tmp_path)
    run = spawn("run", "--preset", "paper", "--episodes", "120", "--greedy-every", "10",
                "--run", "fast", "--out", tmp_path, "--quiet", cwd=tmp_path)
    got: list[tuple[float, str]] = []
    try:
        sel = selectors.DefaultSelector()
        sel.register(watch.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            if sel.select(1.0):
                line = watch.stdout.readline()
                if not line:
                    break
                got.append((time.monotonic(), line))
        assert run.wait(120) == 0, run.stdout.read() + run.stderr.read()
        assert watch.wait(30) == 0, watch.stderr.read()
    finally:
        for proc in (run, watch):
            if proc.poll() is None:
                proc.kill()
    shown = [t for t, line in got if line.split()[1] == "episode"]
    hidden = sum(int(line.split("... ")[1].split()[0]) for _, line in got if "... " in line)
    assert len(shown) + hidden == 120 + 12
    greedy = [line for _, line in got if line.split()[1] == "episode" and "greedy" in line]
    assert len(greedy) == 12, "every greedy episode is shown, never folded away"
    paced = [t for t, line in got if line.split()[1] == "episode" and "greedy" not in line
             and "<-" not in line]
    span = got[-1][0] - got[0][0]
    assert hidden > 0 and len(paced) <= 4 * (span + 1), (len(paced), span)
    assert all(len(line.rstrip("\n")) <= 100 for _, line in got if "... " in line), got


def test_a_recording_decodes_with_stock_tools_and_has_the_layouts_channels(tmp_path):
    """`asmq run --per-step`, then examples/read_recording.py (mcap + mcap-protobuf-support,
    no project import) decodes every message from the embedded schemas; episode messages
    carry the run's clock as log time and the sender's send time as publish time; the
    descriptors keep the proto's comments; every channel of docs/foxglove-layout.json is
    there."""
    import re

    run = spawn("run", *SMALL, "--episodes", "3", "--greedy-every", "3", "--run", "plots",
                "--out", tmp_path, "--quiet", "--per-step", cwd=tmp_path)
    out, err = run.communicate(timeout=240)
    assert run.returncode == 0, out + err
    path = tmp_path / "plots.mcap"
    reader = ROOT / "examples" / "read_recording.py"
    source = reader.read_text()
    assert "asmq" not in re.findall(r"^(?:from|import) (\w+)", source, re.M)
    done = subprocess.run([sys.executable, str(reader), str(path), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    topics = report["topics"]
    from asmq.services.recording.reader import read_recording

    steps = read_recording(path).total_steps  # 3 episodes and a greedy one, capped at 600
    assert 4 * 500 <= steps <= 4 * 600
    assert topics["/step"]["count"] == topics["/eval/step"]["count"] == steps
    assert topics["/eval/episodes"]["count"] == topics["/episodes"]["count"] == 4
    assert topics["/step"]["first"]["message"]["action"].startswith("ACTION_")
    assert report["comments"] > 50  # e.g. "T*: C* of the start state, ..."
    for topic in ("/episodes", "/eval/episodes"):
        first = topics[topic]["first"]
        assert first["log_time"] == int(first["message"]["end_unix_ns"])
        assert first["publish_time"] >= first["log_time"]
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    paths = [p["value"] for panel in layout["configById"].values()
             for p in panel.get("paths", [])]
    paths += [panel["topicPath"] for panel in layout["configById"].values()
              if "topicPath" in panel]
    wanted = {re.match(r"(/[a-z/]+?)(?=[.{]|$)", p).group(1) for p in paths}
    assert wanted and wanted <= set(topics), wanted - set(topics)


def test_the_shipped_descriptor_set_is_current(tmp_path):
    """schemas/asmq_v1.desc is protoc's output for the .proto, comments included (README:
    Development has the command)."""
    from grpc_tools import protoc

    out = tmp_path / "asmq_v1.desc"
    assert protoc.main(["protoc", f"-I{ROOT / 'schemas'}", "--include_source_info",
                        f"--descriptor_set_out={out}", str(ROOT / "schemas" / "asmq_v1.proto")]) == 0
    assert out.read_bytes() == (ROOT / "schemas" / "asmq_v1.desc").read_bytes(), \
        "regenerate schemas/asmq_v1.desc (README: Development)"


def test_the_key_table_of_docs_services_is_the_topic_table():
    import re

    from asmq.schemas.topics import TOPICS

    text = (ROOT / "docs" / "services.md").read_text()
    section = text[text.index("## Keys"):text.index("Late joiners:")]
    rows = re.findall(r"^\| `([^`]+)` \| (\w+) \| `?([\w ]+?)`? \|", section, re.M)
    documented = {key: (sender, message) for key, sender, message in rows}
    for topic in TOPICS:
        assert documented.get(topic.key) == (topic.sender, topic.message.DESCRIPTOR.name), \
            topic.key


def test_watch_serve_web_serves_its_page_before_the_run_exists(tmp_path):
    """`asmq watch --run ID --serve-web` with no run yet: the web viewer and its gRPC server
    listen on 127.0.0.1 at once (showing "waiting for run ID"), while the watcher waits for
    the run file; SIGTERM frees both ports."""
    import signal

    from asmq.services.tools.replay.serve import free_web_ports

    port = free_web_ports()
    watch = spawn("watch", "--run", "later", "--serve-web", "--port", port, "--out", tmp_path,
                  "--timeout", "300", cwd=tmp_path)
    try:
        web_ports_listening(port, watch)
        assert not (tmp_path / "later.json").exists()  # no run: the page is up all the same
        watch.send_signal(signal.SIGTERM)
        out, err = watch.communicate(timeout=60)
        assert f"web viewer: http://127.0.0.1:{port}/" in out
        web_ports_listening(port, watch, listen=False, timeout=10)
    finally:
        if watch.poll() is None:
            watch.kill()


def test_watch_on_a_finished_run_says_so_at_once(tmp_path):
    """The run file says finished: the first line says so and how to see the run, before
    any wait (the wait that follows is for a resumed run)."""
    path = runfile.run_file_path(tmp_path, "done")
    info = runfile.RunInfo(run_id="done", prefix="asmq", connect=["tcp/127.0.0.1:7447"],
                           pids={}, topics=runfile.topic_encodings(),
                           recording=str(tmp_path / "done.mcap"))
    runfile.write_run_file(path, info)
    runfile.update_run_file(path, state="finished")
    result = subprocess.run([sys.executable, "-m", "asmq", "watch", "--run", "done", "--out",
                             str(tmp_path), "--timeout", "1"], capture_output=True, text=True,
                            timeout=60, cwd=tmp_path)
    assert result.returncode == 1, result.stderr
    first = result.stderr.splitlines()[0]
    assert "run done is over (its run file says finished)" in first
    assert f"asmq replay {tmp_path / 'done.mcap'}" in first
