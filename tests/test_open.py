"""`asmq.open(path)` and `asmq export`: real runs' recordings as Arrow tables and Parquet
files, held to what `asmq verify` and the reader say of the same files."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

import asmq
from asmq.records import STEP_FIELDS
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services.recording.reader import read_recording
from asmq.services.recording.segments import segment_paths
from tests.conftest import cli, run_asmq
from tests.helpers import joins, read_only_folder, spawn

# One worker builds the module's `small` fixture once (with -n, tests spread over
# workers would each build it: a module scope is per process).
pytestmark = pytest.mark.xdist_group("open")

RUN = ["--preset", "small", "--quiet"]
ROOT = Path(__file__).resolve().parents[1]


def asmq_ok(*args) -> str:
    done = run_asmq(*args)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def verified(path: Path) -> tuple[int, int, int, int]:
    """(steps, learning episodes, greedy episodes, segments) as `asmq verify` says them."""
    out = cli("verify", path)
    assert out.returncode == 0, out.stdout + out.stderr
    m = re.search(r"([\d,]+) steps in .* blocks, ([\d,]+) episodes \(\+(\d+) greedy\), "
                  r"(\d+) segments?", out.stdout)
    return tuple(int(g.replace(",", "")) for g in m.groups())


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """30 episodes of the small preset, a greedy one every 10."""
    out = tmp_path_factory.mktemp("small")
    asmq_ok("run", *RUN, "--episodes", 30, "--run", "s30", "--out", out)
    return out / "s30.mcap"


@pytest.fixture(scope="module")
def resumed(tmp_path_factory) -> Path:
    """2 episodes, then resumed to 4: two segments."""
    out = tmp_path_factory.mktemp("resumed")
    asmq_ok("run", *RUN, "--episodes", 2, "--greedy-every", 1, "--checkpoint-every", 1,
            "--run", "seg", "--out", out)
    asmq_ok("run", "--resume", "--run", "seg", "--episodes", 4, "--out", out, "--quiet")
    assert (out / "seg.part1.mcap").is_file()
    return out / "seg.mcap"


@pytest.fixture(scope="module")
def replayed(tmp_path_factory) -> Path:
    """4 episodes (a greedy one every 2), resumed from the run's first checkpoint (the one
    kept as `.prev`): the second segment starts at seq 0, so every block of the first,
    greedy episodes included, is superseded."""
    out = tmp_path_factory.mktemp("replayed")
    # the services by hand (a finished `asmq run` keeps no `.prev`): the trainer keeps it
    trainer = spawn("trainer", "--preset", "small", "--episodes", 4, "--greedy-every", 2,
                    "--checkpoint-every", 1, "--run", "rep", "--out", out,
                    "--checkpoint-dir", out / "checkpoints")
    consumers = [spawn("evaluator", *joins(out, "rep")),
                 spawn("recorder", *joins(out, "rep"))]
    assert all(p.wait(120) == 0 for p in (trainer, *consumers))
    ckpt = out / "checkpoints" / "rep.ckpt.npz"
    shutil.move(ckpt.with_name(ckpt.name + ".prev"), ckpt)
    asmq_ok("run", "--resume", "--run", "rep", "--episodes", 4, "--out", out, "--quiet")
    rec = read_recording(segment_paths(out / "rep.mcap"))
    assert [f.config.start_seq for f in rec.files] == [0, 0]
    assert any(m.greedy for m in rec.scores)  # the first segment's, superseded
    return out / "rep.mcap"


def steps_optimal(path: Path, episode: int) -> int:
    """T* of a learning episode, from the reader's score message."""
    return next(m.optimal_steps for m in read_recording(path).scores
                if m.episode == episode and not m.greedy)


def keys(table: pa.Table) -> list[tuple[int, bool]]:
    return list(zip(table["episode"].to_pylist(), table["greedy"].to_pylist()))


# -- the episodes ------------------------------------------------------------------------


def test_the_episode_rows_are_the_episodes_verify_counts(small):
    run = asmq.open(small)
    steps, learning, greedy, segments = verified(small)
    table = run.episodes
    assert table.num_rows == learning + greedy == 33
    assert pc.sum(pc.cast(table["greedy"], pa.int64())).as_py() == greedy == 3
    assert len(set(keys(table))) == table.num_rows
    assert table["first_seq"].to_pylist() == sorted(table["first_seq"].to_pylist())  # as run
    assert pc.sum(table["total_steps"]).as_py() == steps == run.step_count()
    assert run.run_id == "s30" and run.finished and not run.truncated
    assert run.config["episodes"] == 30 and run.config["learner"]["algo"] == "asm"
    assert len(run.dataset["tasks"]) == run.config["farm"]["tasks"]
    assert repr(run) == ("<asmq run s30: 30 episodes (+3 greedy), "
                         f"{steps:,} steps, {segments} segment, finished>")


def test_episode_columns_and_dtypes(small):
    schema = asmq.open(small).episodes.schema
    learner = [f.name for f in pb.LearnerEpisode.DESCRIPTOR.fields]
    score = [f.name for f in pb.EpisodeScore.DESCRIPTOR.fields]
    expected = ["episode", "greedy", *learner[2:],
                *(f"eval_{n}" if n in learner else n for n in score[2:]), "all_tasks"]
    assert schema.names == expected
    types = {f.name: f.type for f in schema}
    assert types["episode"] == pa.int32() and types["greedy"] == pa.bool_()  # as the steps'
    # (Arrow's join takes no list columns: q, t1 and t2 are left out, or use pandas)
    steps = asmq.open(small).steps(episodes=3, columns=["action", "score"])
    joined = steps.join(asmq.open(small).episodes.select(["episode", "greedy", "optimal_steps"]),
                        ["episode", "greedy"])
    assert set(joined["optimal_steps"].to_pylist()) == {steps_optimal(small, 3)}
    assert types["total_steps"] == types["eval_total_steps"] == pa.uint32()
    assert types["total_reward"] == pa.int32()  # sint32
    assert types["total_score"] == types["start_unix_ns"] == pa.int64()
    assert types["history_nodes"] == types["first_seq"] == pa.uint64()
    assert types["average_score"] == types["wall_seconds"] == pa.float64()
    assert types["task_steps"] == types["task_optimal_steps"] == pa.list_(pa.uint32())
    assert types["frontier_task"] == pa.uint32() and types["all_tasks"] == pa.bool_()
    assert schema.metadata[b"asmq.run_id"] == b"s30"


def test_each_row_is_its_summary_and_its_score(small):
    run = asmq.open(small)
    rec = read_recording(small)
    summaries = {(m.episode, m.greedy): m for m in rec.episodes}
    scores = {(m.episode, m.greedy): m for m in rec.scores}
    rows = run.episodes.to_pylist()
    for row in rows:
        key = (row["episode"], row["greedy"])
        learner, score = summaries[key], scores[key]
        for f in pb.LearnerEpisode.DESCRIPTOR.fields:
            assert row[f.name] == getattr(learner, f.name), (key, f.name)
        assert row["total_score"] == score.total_score
        assert row["eval_total_steps"] == score.total_steps == row["total_steps"]
        assert row["optimal_steps"] == score.optimal_steps
        assert row["task_steps"] == list(score.task_steps)
        assert row["frontier_task"] == (score.frontier_task if score.HasField("frontier_task")
                                         else None)
        assert row["all_tasks"] == (score.tasks_completed == score.tasks_total)


# -- the steps ---------------------------------------------------------------------------


def test_the_steps_are_the_recorded_steps_scored(small):
    run = asmq.open(small)
    rec = read_recording(small)
    steps = run.steps()
    assert steps.num_rows == pc.sum(run.episodes["total_steps"]).as_py() == rec.total_steps
    records = rec.step_records()
    for f in STEP_FIELDS:
        column = steps[f.name]
        if f.width > 1:
            values = column.combine_chunks().flatten().to_numpy().reshape(-1, f.width)
            np.testing.assert_array_equal(values, records[f.name], err_msg=f.name)
        else:
            np.testing.assert_array_equal(column.to_numpy(), records[f.name], err_msg=f.name)
    evals = list(rec.iter_eval_blocks())
    assert steps["score"].to_pylist() == [s for e in evals for s in e.score]
    assert steps["optimal_mask"].to_pylist() == [s for e in evals for s in e.optimal_mask]
    assert steps["remaining"].to_pylist() == [s for e in evals for s in e.remaining]
    # each episode's per-step scores add up to its score, its steps to its length
    sums = steps.group_by(["episode", "greedy"]).aggregate([("score", "sum"), ("step", "count")])
    by_key = {(e, g): (s, n) for e, g, s, n in zip(*(sums[c].to_pylist() for c in (
        "episode", "greedy", "score_sum", "step_count")))}
    for row in run.episodes.to_pylist():
        assert by_key[(row["episode"], row["greedy"])] == (row["total_score"],
                                                           row["total_steps"])


def test_step_columns_and_dtypes(small):
    schema = asmq.open(small).steps(episodes=0).schema
    assert schema.names[:4] == ["episode", "greedy", "step", "seq"]
    assert schema.names[-3:] == ["score", "optimal_mask", "remaining"]
    assert set(schema.names) == {"greedy", "seq", "score", "optimal_mask", "remaining",
                                 *(f.name for f in STEP_FIELDS)}
    types = {f.name: f.type for f in schema}
    assert types["q"] == types["t1"] == types["t2"] == pa.list_(pa.float32(), 6)
    assert types["action"] == types["reward"] == pa.int8()
    assert types["episode"] == types["node"] == pa.int32()
    assert types["x"] == pa.int16() and types["random"] == pa.bool_()
    assert types["seq"] == pa.uint64() and types["score"] == pa.int32()
    assert types["optimal_mask"] == pa.uint8() and types["remaining"] == pa.uint32()


def test_steps_of_the_episodes_asked_for(small):
    run = asmq.open(small)
    table = run.episodes
    length = {k: n for k, n in zip(keys(table), table["total_steps"].to_pylist())}
    one = run.steps(episodes=5)
    assert one.num_rows == length[(5, False)]
    assert set(one["episode"].to_pylist()) == {5}
    assert one["step"].to_pylist() == list(range(one.num_rows))
    # episode 10 is a learning episode and a greedy one
    both = run.steps(episodes=[10])
    assert both.num_rows == length[(10, False)] + length[(10, True)]
    assert run.steps(episodes=[10], greedy=True).num_rows == length[(10, True)]
    span = sum(n for (e, g), n in length.items() if 3 <= e < 7 and not g)
    for chosen in ("3:7", range(3, 7), slice(3, 7), np.arange(3, 7), pa.array([3, 4, 5, 6]),
                   table.filter(pc.and_(pc.greater_equal(table["episode"], 3),
                                        pc.less(table["episode"], 7)))["episode"]):
        assert run.steps(episodes=chosen, greedy=False).num_rows == span, chosen
    assert run.step_count("3:7", greedy=False) == span
    few = run.steps(episodes=5, columns=["action", "score"])
    assert few.schema.names == ["episode", "greedy", "step", "seq", "action", "score"]
    assert few["action"].equals(one["action"]) and few["score"].equals(one["score"])
    assert run.steps(episodes=[999]).num_rows == 0
    assert run.steps(episodes=[999]).schema == one.schema
    with pytest.raises(ValueError, match="no step column"):
        run.steps(episodes=5, columns=["nope"])
    with pytest.raises(ValueError, match="--episodes"):
        run.steps(episodes="7:3")
    with pytest.raises(TypeError):
        run.steps(episodes=True)


def test_a_resumed_run_reads_as_one(resumed):
    steps, learning, greedy, segments = verified(resumed)
    assert segments == 2
    run = asmq.open(resumed)
    assert run.paths == [resumed, resumed.with_name("seg.part1.mcap")]
    assert asmq.open(run.paths[1]).episodes.equals(run.episodes)  # any segment opens it
    assert run.episodes.num_rows == learning + greedy
    assert sorted(e for e, g in keys(run.episodes) if not g) == [0, 1, 2, 3]
    assert run.steps().num_rows == steps == pc.sum(run.episodes["total_steps"]).as_py()
    seqs = run.steps(columns=["score"])["seq"].to_pylist()
    assert seqs == sorted(seqs)


def test_superseded_blocks_and_their_episodes_are_left_out(replayed):
    steps, learning, greedy, _ = verified(replayed)
    run = asmq.open(replayed)
    assert (learning, greedy) == (4, 0)
    assert keys(run.episodes) == [(e, False) for e in range(4)]
    table = run.steps()
    assert table.num_rows == steps == pc.sum(run.episodes["total_steps"]).as_py()
    assert pc.sum(table["score"]).as_py() == pc.sum(run.episodes["total_score"]).as_py()
    assert table["seq"].to_pylist() == sorted(table["seq"].to_pylist())


# -- export ------------------------------------------------------------------------------


def test_export_writes_the_tables(small, tmp_path):
    run = asmq.open(small)
    out = tmp_path / "pq"
    done = cli("export", small, "--parquet", out)
    assert done.returncode == 0, done.stderr
    said = f"every step of the run, {run.step_count():,} steps of 33 episodes"
    assert done.stdout.startswith(f"steps.parquet: {said}")  # said before the work
    assert f"wrote {out / 'episodes.parquet'} (33 episodes" in done.stdout
    episodes, steps = pq.read_table(out / "episodes.parquet"), pq.read_table(out / "steps.parquet")
    assert episodes.equals(run.episodes, check_metadata=True)
    assert steps.equals(run.steps(), check_metadata=True)
    assert pq.ParquetFile(out / "steps.parquet").metadata.num_rows == run.step_count()
    assert sorted(p.name for p in out.iterdir()) == ["episodes.parquet", "steps.parquet"]

    done = cli("export", small, "--parquet", out, "--episodes", "3:5", "--quiet")
    assert done.returncode == 0 and done.stdout == "", done.stdout + done.stderr
    assert pq.read_table(out / "steps.parquet").equals(run.steps(episodes="3:5"))
    assert pq.read_table(out / "episodes.parquet").equals(run.episodes)  # every episode


def one_line_error(result, status: int = 2, *words: str) -> str:
    assert result.returncode == status, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def test_export_bad_input_is_one_line(small, tmp_path):
    out = tmp_path / "out"
    one_line_error(cli("export", tmp_path / "none.mcap", "--parquet", out), 2, "no such file")
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    one_line_error(cli("export", text, "--parquet", out), 2, "not an MCAP file")
    damaged = tmp_path / "damaged" / "s30.mcap"
    damaged.parent.mkdir()
    data = bytearray(small.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    one_line_error(cli("export", damaged, "--parquet", out), 2, "damaged")
    cut = tmp_path / "cut" / "s30.mcap"
    cut.parent.mkdir()
    cut.write_bytes(small.read_bytes()[: small.stat().st_size * 2 // 3])
    one_line_error(cli("export", cut, "--parquet", out), 2, "cut short", "--partial")
    for bad in ("x:y", "7:3", "-2:"):
        one_line_error(cli("export", small, "--parquet", out, f"--episodes={bad}"), 2,
                       "--episodes")
    one_line_error(cli("export", small, "--parquet", out, "--episodes", "500:600"), 2,
                   "no steps of those episodes", "0 to 30")  # (greedy 30)
    one_line_error(cli("export", small, "--parquet", small), 2, "is a file")
    assert not out.exists() or not any(out.iterdir())  # nothing written by any of them

    done = cli("export", cut, "--parquet", out, "--partial")
    assert done.returncode == 0, done.stderr
    assert "cut short" in done.stdout
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        run = asmq.open(cut)
    assert any("cut short" in str(w.message) for w in said)
    assert run.truncated == [cut] and not run.finished
    assert pq.read_table(out / "steps.parquet").num_rows == run.step_count() > 0
    assert pq.read_table(out / "episodes.parquet").num_rows == run.episodes.num_rows


def test_export_to_a_folder_that_takes_no_file_is_one_line(small, tmp_path):
    with read_only_folder(tmp_path / "ro") as folder:
        one_line_error(cli("export", small, "--parquet", folder), 2, "not writable")
        one_line_error(cli("export", small, "--parquet", folder / "below"), 2,
                       "not writable")


def test_a_disk_that_fills_as_it_writes_is_one_line_and_changes_no_file(small, tmp_path,
                                                                        monkeypatch):
    import errno

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    out = tmp_path / "out"
    assert cli("export", small, "--parquet", out, "--episodes", "3").returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(pq.ParquetWriter, "write_table", full)
    one_line_error(cli("export", small, "--parquet", out), 1, "cannot write",
                   "No space left")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the last export's


def test_open_bad_input_is_a_value_error(small, tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        asmq.open(tmp_path / "none.mcap")
    data = bytearray(small.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged = tmp_path / "s30.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="damaged"):
        asmq.open(damaged)


def test_a_file_changed_after_it_was_opened_is_refused(small, tmp_path):
    copy = tmp_path / "s30.mcap"
    shutil.copy(small, copy)
    run = asmq.open(copy)
    evals = {b.seq: b for b in run.recording.eval_steps}
    last = run.blocks()[-1]
    first = next(b for b in run.blocks() if last.chunk not in (b.chunk, evals[b.seq].chunk))
    data = bytearray(copy.read_bytes())
    data[last.chunk + 100] ^= 0xFF  # inside the chunk of the last block
    copy.write_bytes(bytes(data))
    # a block in another chunk (and its eval block too) reads as it was
    assert run.steps(episodes=first.episode, greedy=first.greedy).num_rows == first.steps
    with pytest.raises(ValueError, match="damaged"):
        run.steps(episodes=last.episode, greedy=last.greedy)


def test_the_notebook_example_runs_on_the_sample():
    """examples/analyse_run.py, as docs/notebooks.md shows it (pyarrow alone here; with
    pandas it takes the data-frame branches)."""
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "analyse_run.py")],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.startswith("<asmq run sample: 45 episodes (+9 greedy)")
    assert re.search(r"episode \d+: every task in \d+ steps \(T\* \d+\)", done.stdout)
