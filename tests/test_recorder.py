"""The recorder and `asmq verify`: real Zenoh on 127.0.0.1, real MCAP files, no mocks.

An in-test publisher plays the trainer and the evaluator: it runs a tabular learner on a small
config, encodes and scores the blocks with the real codec and oracle, and publishes them
with the transport's RELIABLE + BLOCK publishers; the recorder runs as a subprocess.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from asmq import __version__
from asmq.config import build_config
from asmq.dataset import generate_dataset
from asmq.metrics import Scorer
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import encode_step_block
from asmq.schemas.eval_codec import encode_eval_block
from asmq.schemas.topics import ACK, RECORDED, RECORDER_PROGRESS, STEPS
from asmq.services import transport
from asmq.services.cli import main as cli_main
from asmq.services.errors import RecordingError
from asmq.services.recording.reader import read_recording
from asmq.services.recording.segments import segment_paths
from asmq.training import make_learner

ROOT = Path(__file__).resolve().parents[1]
RUN_ID = "rec-test"
PREFIX = transport.DEFAULT_PREFIX
RERUN = Path(sys.executable).parent / "rerun"
ASMQ = [sys.executable, "-c", "import sys; from asmq.services.cli import main; sys.exit(main())"]


@functools.cache
def run_messages(block_steps: int, greedy_every: int = 2) -> tuple[tuple[str, bytes], ...]:
    """Every message a trainer + evaluator would publish for a 3-episode small run, in
    order, as (topic below the run, payload)."""
    config = build_config("small", overrides={"episodes": 3, "env.max_steps": 1000})
    dataset = generate_dataset(config)
    trainer = make_learner(config, dataset)
    scorer = Scorer.for_dataset(dataset)
    out = [
        (
            "config",
            pb.RunConfig(
                run_id=RUN_ID,
                config_json=config.model_dump_json(),
                dataset_json=json.dumps(dataset.to_dict()),
                asmq_version=__version__,
                created_unix_ns=time.time_ns(),
                segment=0,
                start_episode=0,
                start_seq=0,
                greedy_every=greedy_every,
            ).SerializeToString(),
        )
    ]
    seq = steps = greedy_episodes = 0

    def episode(greedy: bool) -> None:
        nonlocal seq, steps
        trainer.start_episode(greedy)
        first_seq, first_step, total_score = seq, 0, 0
        number = trainer.episode
        while not trainer.episode_done:
            block = trainer.run_block(block_steps)
            done = trainer.episode_done
            out.append(("steps", encode_step_block(block, seq, number, greedy, first_step, done)))
            scores, optimal = scorer.score_records(block)
            remaining = [0] * len(block)
            out.append(
                (
                    "eval/steps",
                    encode_eval_block(seq, number, greedy, first_step, scores, optimal, remaining),
                )
            )
            total_score += int(scores.sum())
            seq += 1
            steps += len(block)
            first_step += len(block)
        s = trainer.finish_episode()
        out.append(
            (
                "episodes",
                pb.LearnerEpisode(
                    episode=s.episode,
                    greedy=greedy,
                    total_steps=s.total_steps,
                    total_reward=s.total_reward,
                    tasks_completed=s.tasks_completed,
                    crashes=s.crashes,
                    guided_steps=s.guided_steps,
                    random_steps=s.random_steps,
                    history_nodes=s.history_nodes,
                    wall_seconds=s.wall_seconds,
                    first_seq=first_seq,
                    last_seq=seq - 1,
                ).SerializeToString(),
            )
        )
        out.append(
            (
                "eval/episodes",
                pb.EpisodeScore(
                    episode=s.episode,
                    greedy=greedy,
                    total_score=total_score,
                    total_steps=s.total_steps,
                    average_score=total_score / max(s.total_steps, 1),
                    tasks_completed=s.tasks_completed,
                    crashes=s.crashes,
                    optimal_steps=scorer.optimal_episode_steps,
                ).SerializeToString(),
            )
        )

    while trainer.episode < config.episodes:
        episode(False)
        if greedy_every and trainer.episode % greedy_every == 0:
            episode(True)
            greedy_episodes += 1
    out.append(
        (
            "end",
            pb.RunEnd(
                run_id=RUN_ID,
                episodes=trainer.episode,
                greedy_episodes=greedy_episodes,
                steps=steps,
                blocks=seq,
                segment=0,
            ).SerializeToString(),
        )
    )
    out.append(
        (
            "eval/end",
            pb.EvalEnd(blocks=seq, steps=steps, episodes=trainer.episode, run_id=RUN_ID,
                       segment=0).SerializeToString(),
        )
    )
    return tuple(out)


class FakeRun:
    """Trainer and evaluator in one session, listening on a free loopback port."""

    def __init__(self, messages):
        self.messages = messages
        self.port = transport.free_port()
        self.locator = f"tcp/127.0.0.1:{self.port}"
        self.session = transport.open_session(transport.Endpoints(listen=(self.locator,)))
        key = functools.partial(transport.run_key, PREFIX, RUN_ID)
        self.pubs = {t.key: transport.publisher(self.session, key(t.key)) for t in RECORDED}
        self.config = dict(messages)["config"]
        self.queryable = self.session.declare_queryable(
            key("config"), lambda query: query.reply(key("config"), self.config)
        )
        self.acks: dict[str, pb.Ack] = {}
        self.acked = threading.Event()
        self.ack_sub = self.session.declare_subscriber(key(ACK.key), self._on_ack)
        self.progress: pb.Ack | None = None  # the recorder's latest report
        self.progress_sub = self.session.declare_subscriber(
            key(RECORDER_PROGRESS.key),
            lambda sample: setattr(self, "progress", pb.Ack.FromString(sample.payload.to_bytes())))
        self.tokens = [
            self.session.liveliness().declare_token(key(f"alive/{role}"))
            for role in ("trainer", "evaluator")
        ]
        self.sent = 0

    def _on_ack(self, sample) -> None:
        ack = pb.Ack.FromString(sample.payload.to_bytes())
        self.acks[ack.role] = ack
        self.acked.set()

    def recorder(self, out: Path, *extra: str) -> subprocess.Popen:
        cmd = [
            *ASMQ,
            "recorder",
            "--connect",
            self.locator,
            "--run",
            RUN_ID,
            "--out",
            str(out),
            "--timeout",
            "10",
            *extra,
        ]
        return subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )

    def wait_for_recorder(self, proc: subprocess.Popen, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while "recorder" not in transport.alive_roles(self.session, PREFIX, RUN_ID):
            if proc.poll() is not None:
                out, err = proc.communicate()
                pytest.fail(f"recorder exited early ({proc.returncode}): {out}{err}")
            assert time.monotonic() < deadline, "the recorder never declared alive/recorder"
            time.sleep(0.05)

    def wait_until_on_disk(self, proc: subprocess.Popen, timeout: float = 20.0) -> None:
        """Until the recorder reports, after a flush, every step block sent so far (the
        messages sent end with a step block: the recorder handles them in order)."""
        sent = self.messages[: self.sent]
        assert sent[-1][0] == STEPS.key, "end what is sent with a step block"
        steps = sum(pb.StepBlockHeader.FromString(m).steps for t, m in sent if t == STEPS.key)
        deadline = time.monotonic() + timeout
        while self.progress is None or self.progress.steps < steps:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"the recorder never reported {steps} steps"
            time.sleep(0.05)

    def publish(self, count: int | None = None) -> None:
        """Publish the next `count` messages (all that are left by default)."""
        stop = len(self.messages) if count is None else min(self.sent + count, len(self.messages))
        for topic, payload in self.messages[self.sent : stop]:
            self.pubs[topic].put(payload)
        self.sent = stop

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def fake_runs():
    made = []

    def make(messages):
        run = FakeRun(messages)
        made.append(run)
        return run

    yield make
    for run in made:
        run.close()


def last_step_block_before(messages, n: int) -> int:
    """How many messages to send so that they end with the last step block among the first
    `n` (so the recorder's report of its steps says every one of them was handled)."""
    return max(i + 1 for i, (topic, _) in enumerate(messages[:n]) if topic == STEPS.key)


def finish(proc: subprocess.Popen, timeout: float = 20.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"recorder did not finish: {out}{err}")
    return proc.returncode, out, err


def by_topic(pairs) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for topic, payload in pairs:
        out.setdefault(topic, []).append(bytes(payload))
    return out


def recorded(path: Path) -> dict[str, list[bytes]]:
    rec = read_recording(segment_paths(path))
    return by_topic((m.topic.lstrip("/"), m.data) for m in rec.iter_raw())


def verify(capsys, *files) -> tuple[int, str]:
    capsys.readouterr()
    code = cli_main(["verify", *map(str, files)])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_everything_published_is_recorded_byte_for_byte(tmp_path, fake_runs, capsys):
    messages = run_messages(block_steps=128)
    run = fake_runs(messages)
    proc = run.recorder(tmp_path)
    run.wait_for_recorder(proc)
    run.publish()
    assert run.acked.wait(20), "no acknowledgement from the recorder"
    code, out, err = finish(proc)
    assert code == 0, out + err
    path = tmp_path / f"{RUN_ID}.mcap"
    ack = run.acks["recorder"]
    end = pb.RunEnd.FromString(dict(messages)["end"])
    assert (ack.role, ack.blocks, ack.steps, ack.path) == (
        "recorder",
        end.blocks,
        end.steps,
        str(path),
    )
    assert "no gaps" in out and "B/step" in out and str(path) in out

    assert recorded(path) == by_topic(messages)
    rec = read_recording(path)
    assert rec.truncated == []
    assert rec.configs[0].run_id == RUN_ID
    assert json.loads(rec.dataset_json) == json.loads(rec.configs[0].dataset_json)
    assert rec.files[0].metadata["run_id"] == RUN_ID
    assert rec.total_steps == end.steps == len(rec.step_records())
    first, records = next(rec.iter_step_blocks())
    assert (first.seq, len(records), int(records["step"][-1])) == (0, 128, 127)

    code, text = verify(capsys, path)
    assert code == 0, text
    assert text.strip() == (
        f"ok: {RUN_ID}, {end.steps:,} steps in {end.blocks} blocks, "
        f"3 episodes (+{end.greedy_episodes} greedy), 1 segment"
    )

    check = subprocess.run(
        [str(RERUN), "mcap", "check", str(path)], capture_output=True, text=True, timeout=60
    )
    assert check.returncode == 0, check.stdout + check.stderr
    assert "error" not in (check.stdout + check.stderr).lower()
    rows = check.stdout.split("─")[-1].strip().splitlines()
    topics = {row.split()[-2]: row.split()[0] for row in rows}
    assert set(topics) == {t.mcap_topic for t in RECORDED}, check.stdout
    assert set(topics.values()) == {"ok"}, check.stdout


def test_killed_recorder_keeps_what_was_flushed(tmp_path, fake_runs, capsys):
    messages = run_messages(block_steps=128)
    run = fake_runs(messages)
    proc = run.recorder(tmp_path)
    run.wait_for_recorder(proc)
    half = last_step_block_before(messages, len(messages) // 2)
    run.publish(half)
    run.wait_until_on_disk(proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    path = tmp_path / f"{RUN_ID}.mcap"

    rec = read_recording(path)
    assert rec.truncated == [path]
    assert recorded(path) == by_topic(messages[:half])

    code, text = verify(capsys, path)
    assert code == 1, text
    assert f"file cut short: {path} ends before its summary" in text
    assert "no end message: the run did not finish" in text
    assert text.strip().splitlines()[-1].startswith(f"not ok: {RUN_ID}")

    # A recording with a hole in it names the missing blocks.
    missing = {pb.StepBlock.FromString(p).seq for t, p in messages[:half] if t == "steps"}
    drop = sorted(missing)[2:4]
    holed = tuple(
        (t, p) for t, p in messages if not (t in ("steps", "eval/steps") and _seq(t, p) in drop)
    )
    run2 = fake_runs(holed)
    out2 = tmp_path / "holed"
    proc2 = run2.recorder(out2)
    run2.wait_for_recorder(proc2)
    run2.publish()
    code2, out, err = finish(proc2)
    assert code2 == 1, out + err
    assert f"missing step blocks {drop[0]}-{drop[1]} (2 blocks)" in err
    code, text = verify(capsys, out2 / f"{RUN_ID}.mcap")
    assert code == 1
    assert f"missing step blocks {drop[0]}-{drop[1]} (2 blocks)" in text


def _seq(topic: str, payload: bytes) -> int:
    cls = pb.StepBlock if topic == "steps" else pb.EvalStepBlock
    return cls.FromString(payload).seq


def test_throttled_recorder_loses_nothing(tmp_path, fake_runs, capsys):
    messages = run_messages(block_steps=32)
    blocks = sum(1 for t, _ in messages if t == "steps")
    assert blocks > 90
    run = fake_runs(messages)
    proc = run.recorder(tmp_path, "--throttle-ms", "20")
    run.wait_for_recorder(proc)
    started = time.monotonic()
    run.publish()
    assert run.acked.wait(30), "no acknowledgement from the throttled recorder"
    assert time.monotonic() - started >= blocks * 0.020
    code, out, err = finish(proc)
    assert code == 0, out + err
    path = tmp_path / f"{RUN_ID}.mcap"
    assert recorded(path) == by_topic(messages)
    code, text = verify(capsys, path)
    assert code == 0 and text.startswith(f"ok: {RUN_ID}"), text


def test_bad_input_is_one_line_and_exit_2(tmp_path, fake_runs, capsys):
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello, not a recording\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path, words in (
        (not_mcap, "not an MCAP file"),
        (tmp_path / "nope.mcap", "no such file"),
        (empty, "empty file"),
    ):
        code, text = verify(capsys, path)
        assert code == 2, text
        assert len(text.strip().splitlines()) == 1 and words in text, text
        with pytest.raises(RecordingError):
            read_recording(path)

    # An existing recording is never overwritten.
    existing = tmp_path / f"{RUN_ID}.mcap"
    existing.write_bytes(b"precious")
    run = fake_runs(run_messages(block_steps=128))
    proc = run.recorder(tmp_path)
    run.publish(1)  # the config (which the recorder may also have from the queryable first)
    code, out, err = finish(proc)
    assert code == 2, out + err
    assert len(err.strip().splitlines()) == 1 and "already exists" in err, err
    assert existing.read_bytes() == b"precious"


def test_segment_paths_find_every_part(tmp_path):
    for name in ("r.mcap", "r.part1.mcap", "r.part10.mcap", "r.part2.mcap", "rx.part1.mcap"):
        (tmp_path / name).write_bytes(b"")
    expected = [tmp_path / n for n in ("r.mcap", "r.part1.mcap", "r.part2.mcap", "r.part10.mcap")]
    assert segment_paths(tmp_path / "r.mcap") == expected
    assert segment_paths(tmp_path / "r.part2.mcap") == expected
    assert segment_paths(tmp_path / "other.mcap") == [tmp_path / "other.mcap"]


@pytest.mark.skipif(os.name != "posix", reason="signals")
def test_sigterm_finishes_the_file(tmp_path, fake_runs, capsys):
    messages = run_messages(block_steps=128)
    run = fake_runs(messages)
    proc = run.recorder(tmp_path)
    run.wait_for_recorder(proc)
    sent = last_step_block_before(messages, 10)
    run.publish(sent)
    run.wait_until_on_disk(proc)
    proc.send_signal(signal.SIGTERM)
    code, out, err = finish(proc)
    assert code == -signal.SIGTERM, out + err
    assert "was not complete" in err
    path = tmp_path / f"{RUN_ID}.mcap"
    rec = read_recording(path)
    assert rec.truncated == []  # finished with its summary
    assert recorded(path) == by_topic(messages[:sent])
    code, text = verify(capsys, path)
    assert code == 1 and "no end message" in text and "cut short" not in text


def test_the_zstd_level_is_the_writers_own(tmp_path):
    """`--zstd-level` reaches the chunks (mcap's writer takes no level: `writer._Zstd`):
    two writers in one process, level 1 and level 19, write the same messages; the files
    differ in size, and each reads back every payload as written."""
    from mcap.reader import make_reader

    from asmq.services.recording.writer import RecordingWriter

    messages = run_messages(block_steps=1000)
    config = dict(messages)["config"]
    writers = {level: RecordingWriter(tmp_path / f"{level}.mcap", config, zstd_level=level)
               for level in (1, 19)}
    for topic, payload in messages[1:]:  # interleaved: each writer keeps its own level
        for writer in writers.values():
            writer.write("/" + topic, payload)
    for writer in writers.values():
        writer.close()
    sizes = {level: (tmp_path / f"{level}.mcap").stat().st_size for level in writers}
    assert sizes[19] < sizes[1], sizes
    sent = [payload for topic, payload in messages[1:] if topic == STEPS.key]
    for level in writers:
        with open(tmp_path / f"{level}.mcap", "rb") as f:
            got = [m.data for _, channel, m in make_reader(f).iter_messages()
                   if channel.topic == STEPS.mcap_topic]
        assert got == sent
    with pytest.raises(RecordingError, match="zstd level 30"):
        RecordingWriter(tmp_path / "bad.mcap", config, zstd_level=30)


def test_the_chunks_crcs_are_zlibs_crc32(tmp_path):
    """The writer's CRCs come from ISA-L (`writer._Crc32`), not zlib: each chunk's
    `uncompressed_crc` is zlib's CRC-32 of its decompressed records, and mcap's own reader,
    checking every CRC, reads the file back whole."""
    import zlib

    import mcap.writer
    import zstandard
    from isal import isal_zlib
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from asmq.services.recording.writer import RecordingWriter

    assert mcap.writer.zlib.crc32 is isal_zlib.crc32
    messages = run_messages(block_steps=1000)
    writer = RecordingWriter(tmp_path / "crc.mcap", dict(messages)["config"], chunk_size=4096)
    for topic, payload in messages[1:]:
        writer.write("/" + topic, payload)
    writer.close()
    with open(tmp_path / "crc.mcap", "rb") as f:
        chunks = [r for r in StreamReader(f, skip_magic=False, emit_chunks=True).records
                  if isinstance(r, Chunk)]
    assert len(chunks) > 3
    for chunk in chunks:
        data = zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size)
        assert chunk.uncompressed_crc == zlib.crc32(data) != 0
    with open(tmp_path / "crc.mcap", "rb") as f:
        got = [m.data for _, channel, m in make_reader(f, validate_crcs=True).iter_messages()
               if channel.topic == STEPS.mcap_topic]
    assert got == [payload for topic, payload in messages[1:] if topic == STEPS.key]
