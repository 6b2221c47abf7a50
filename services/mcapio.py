"""Recordings: one MCAP file per run segment, written bytes in / bytes out, read back as one.

Writer (`RecordingWriter`): zstd chunks, protobuf schemas (each schema's data is a
`FileDescriptorSet` holding `asmq_v1.proto`), one channel per topic (`/steps`, ...), the
payloads exactly as they travelled on Zenoh. The run config is also MCAP metadata
(`asmq.run`) and the dataset an attachment (`dataset.json`), so a file is self-contained.
A background thread closes the chunk being filled at least every `flush_interval` seconds,
so a killed writer loses at most about that much; `close()` writes the summary.

Reader (`read_recording`): the stream (non-seeking) reader, so a file whose writer was
killed (no summary, a truncated last chunk) reads up to the truncation, which is
remembered. One pass collects the small messages and an index of the step blocks; the
blocks themselves are read again, lazily, by `Recording.iter_step_blocks()`.

Segment n > 0 of a run is written to `{run_id}.part{n}.mcap` next to `{run_id}.mcap`.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from google.protobuf import descriptor_pb2
from mcap.records import Attachment, Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from schemas import asmq_v1_pb2 as pb

MESSAGE_ENCODING = "protobuf"
METADATA_NAME = "asmq.run"
DATASET_ATTACHMENT = "dataset.json"
FLUSH_INTERVAL_S = 0.5
CHUNK_SIZE = 1 << 20

# MCAP topic -> protobuf message class (the Zenoh key below the run, with a leading slash).
TOPIC_TYPES: dict[str, type] = {
    "/config": pb.RunConfig,
    "/steps": pb.StepBlock,
    "/episodes": pb.LearnerEpisode,
    "/eval/steps": pb.EvalStepBlock,
    "/eval/episodes": pb.EpisodeScore,
    "/end": pb.RunEnd,
    "/eval/end": pb.EvalEnd,
}

_SEGMENT_NAME = re.compile(r"^(?P<run>.+?)(?:\.part(?P<n>\d+))?\.mcap$")


class RecordingError(ValueError):
    """A recording that cannot be read or written, worded as one line for the user."""


def segment_file_name(run_id: str, segment: int) -> str:
    return f"{run_id}.mcap" if segment == 0 else f"{run_id}.part{segment}.mcap"


def segment_paths(path: str | Path) -> list[Path]:
    """Every segment file of the run that `path` belongs to, in segment order.

    `recordings/RUN.mcap` (or `recordings/RUN.part2.mcap`) gives `RUN.mcap` (when it
    exists), then `RUN.part1.mcap`, `RUN.part2.mcap`, ... as found. `path` itself is always
    in the list, so a missing file still reaches the reader and its error."""
    path = Path(path)
    match = _SEGMENT_NAME.match(path.name)
    if not match:
        return [path]
    run = match.group("run")
    found: dict[int, Path] = {}
    base = path.with_name(f"{run}.mcap")
    if base.is_file():
        found[0] = base
    if path.parent.is_dir():
        for candidate in path.parent.glob(f"{glob_escape(run)}.part*.mcap"):
            m = _SEGMENT_NAME.match(candidate.name)
            if m and m.group("run") == run and m.group("n") is not None:
                found[int(m.group("n"))] = candidate
    own = int(match.group("n") or 0)
    found.setdefault(own, path)
    return [found[n] for n in sorted(found)]


def recording_groups(files) -> list[list[Path]]:
    """The given files, each widened to every segment of its run, without repeats (so
    naming a run's first file, or all of its files, reads the run once)."""
    groups: list[list[Path]] = []
    seen: set[tuple[str, ...]] = set()
    for name in files:
        paths = segment_paths(name)
        key = tuple(str(p.resolve()) for p in paths)
        if key not in seen:
            seen.add(key)
            groups.append(paths)
    return groups


def glob_escape(text: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", text)


def file_descriptor_set() -> bytes:
    """The schema data of every channel: a FileDescriptorSet holding asmq_v1.proto."""
    fds = descriptor_pb2.FileDescriptorSet()
    pb.DESCRIPTOR.CopyToProto(fds.file.add())
    return fds.SerializeToString()


# -- writing ------------------------------------------------------------------------------


class RecordingWriter:
    """One segment's MCAP file. Thread-safe; flushes a chunk at least every
    `flush_interval` seconds while messages come in."""

    def __init__(
        self,
        path: str | Path,
        run_config: pb.RunConfig | bytes,
        flush_interval: float = FLUSH_INTERVAL_S,
        chunk_size: int = CHUNK_SIZE,
    ):
        if isinstance(run_config, (bytes, bytearray, memoryview)):
            config_bytes = bytes(run_config)
            config = pb.RunConfig.FromString(config_bytes)
        else:
            config = run_config
            config_bytes = config.SerializeToString()
        self.path = Path(path)
        self.config = config
        try:
            self._file = open(self.path, "xb")  # never overwrite a recording
        except FileExistsError:
            raise RecordingError(f"{self.path} already exists; refusing to overwrite it") from None
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc.strerror}") from None
        self._lock = threading.Lock()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._schema_data = file_descriptor_set()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._last_time = 0
        self._dirty = False
        self._closed = False
        self._interval = flush_interval
        self._last_flush = time.monotonic()
        self.messages = 0
        self.bytes_in = 0
        self._writer.start(profile="asmq", library=f"asmq {config.asmq_version}".strip())
        now = time.time_ns()
        self._writer.add_metadata(
            METADATA_NAME,
            {
                "run_id": config.run_id,
                "segment": str(config.segment),
                "start_episode": str(config.start_episode),
                "start_seq": str(config.start_seq),
                "greedy_every": str(config.greedy_every),
                "asmq_version": config.asmq_version,
                "created_unix_ns": str(config.created_unix_ns),
                "config_json": config.config_json,
            },
        )
        self._writer.add_attachment(
            create_time=config.created_unix_ns or now,
            log_time=now,
            name=DATASET_ATTACHMENT,
            media_type="application/json",
            data=config.dataset_json.encode(),
        )
        # The config travels as the first message too, exactly as it was received.
        self._write_locked("/config", config_bytes, now)
        self._writer.flush()
        self._dirty = False
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, args=(flush_interval,), name="mcap-flush", daemon=True
        )
        self._flusher.start()

    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            if topic not in TOPIC_TYPES:
                raise ValueError(
                    f"unknown topic {topic!r}; expected one of {', '.join(TOPIC_TYPES)}"
                )
            name = TOPIC_TYPES[topic].DESCRIPTOR.full_name
            schema = self._schemas.get(name)
            if schema is None:
                schema = self._writer.register_schema(name, MESSAGE_ENCODING, self._schema_data)
                self._schemas[name] = schema
            channel = self._writer.register_channel(topic, MESSAGE_ENCODING, schema)
            self._channels[topic] = channel
            self._sequence[topic] = 0
        return channel

    def _write_locked(self, topic: str, payload: bytes, log_time_ns: int | None) -> None:
        channel = self._channel(topic)
        # log times never go backwards (the wall clock can), so every timeline stays sorted
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        t = max(t, self._last_time)
        self._last_time = t
        seq = self._sequence[topic]
        self._sequence[topic] = seq + 1
        self._writer.add_message(
            channel, log_time=t, data=payload, publish_time=t, sequence=seq & 0xFFFFFFFF
        )
        self._dirty = True
        self.messages += 1
        self.bytes_in += len(payload)

    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Append one message to `topic` (e.g. "/steps"), the payload as it came."""
        with self._lock:
            if self._closed:
                raise RecordingError(f"{self.path} is closed")
            self._write_locked(topic, bytes(payload), log_time_ns)
            # Under steady traffic the writer flushes here; the thread covers quiet times.
            if time.monotonic() - self._last_flush >= self._interval:
                self._flush_locked()

    def _flush_locked(self) -> None:
        if not self._closed and self._dirty:
            self._writer.flush()
            self._dirty = False
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        """Close the chunk being filled and hand it to the OS."""
        with self._lock:
            self._flush_locked()

    def _flush_loop(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self.flush()

    def close(self) -> None:
        """Finish the file: last chunk, indexes and summary."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        if self._flusher is not threading.current_thread():
            self._flusher.join()
        self._writer.finish()
        self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- reading ------------------------------------------------------------------------------


class RawMessage(NamedTuple):
    topic: str
    log_time: int
    data: bytes
    segment: int  # position of the file in Recording.paths


class BlockInfo(NamedTuple):
    """The header of a step (or eval step) block and its number of steps."""

    seq: int
    episode: int
    greedy: bool
    first_step: int
    steps: int
    episode_done: bool  # always False for eval blocks
    segment: int  # position of the file in Recording.paths


@dataclass
class SegmentFile:
    path: Path
    config: pb.RunConfig | None = None
    metadata: dict[str, str] = field(default_factory=dict)
    dataset_json: str | None = None
    messages: int = 0
    size_bytes: int = 0
    truncated: bool = False
    problem: str | None = None  # why reading stopped early
    run_end: pb.RunEnd | None = None  # this file's end messages (the last one, if several)
    eval_end: pb.EvalEnd | None = None


@dataclass
class Recording:
    """One run, read from its segment files (in segment order)."""

    files: list[SegmentFile]
    steps: list[BlockInfo]  # step block headers, in file order
    eval_steps: list[BlockInfo]
    episodes: list[pb.LearnerEpisode]
    scores: list[pb.EpisodeScore]
    ends: list[pb.RunEnd]
    eval_ends: list[pb.EvalEnd]
    unknown_topics: dict[str, int]

    @property
    def paths(self) -> list[Path]:
        return [f.path for f in self.files]

    @property
    def configs(self) -> list[pb.RunConfig]:
        return [f.config for f in self.files if f.config is not None]

    @property
    def run_id(self) -> str:
        for f in self.files:
            if f.config is not None:
                return f.config.run_id
            if "run_id" in f.metadata:
                return f.metadata["run_id"]
        return self.files[0].path.name.split(".")[0]

    @property
    def dataset_json(self) -> str | None:
        for f in self.files:
            if f.dataset_json is not None:
                return f.dataset_json
            if f.config is not None and f.config.dataset_json:
                return f.config.dataset_json
        return None

    def dataset(self) -> dict | None:
        text = self.dataset_json
        return json.loads(text) if text else None

    @property
    def run_end(self) -> pb.RunEnd | None:
        """The last segment's end message (its totals cover every segment)."""
        return self.ends[-1] if self.ends else None

    @property
    def eval_end(self) -> pb.EvalEnd | None:
        return self.eval_ends[-1] if self.eval_ends else None

    @property
    def truncated(self) -> list[Path]:
        return [f.path for f in self.files if f.truncated]

    @property
    def total_steps(self) -> int:
        return sum(b.steps for b in self.steps)

    def iter_raw(self, topics: Iterable[str] | str | None = None) -> Iterator[RawMessage]:
        """Every message (optionally of some topics), in file order, as stored."""
        wanted = {topics} if isinstance(topics, str) else (set(topics) if topics else None)
        for i, f in enumerate(self.files):
            for topic, msg in _iter_messages(f.path):
                if wanted is None or topic in wanted:
                    yield RawMessage(topic, msg.log_time, msg.data, i)

    def iter_step_blocks(self, decode: bool = True):
        """Each StepBlock in file order: (message, STEP_DTYPE records) with `decode`, else
        the message alone. One block in memory at a time."""
        if decode:
            from schemas.codec import decode_step_block

            for raw in self.iter_raw("/steps"):
                yield decode_step_block(raw.data)
        else:
            for raw in self.iter_raw("/steps"):
                yield pb.StepBlock.FromString(raw.data)

    def iter_eval_blocks(self) -> Iterator[pb.EvalStepBlock]:
        for raw in self.iter_raw("/eval/steps"):
            yield pb.EvalStepBlock.FromString(raw.data)

    def step_records(self):
        """Every step of the run as one STEP_DTYPE array (holds them all in memory)."""
        from asmq.records import empty_records

        out = empty_records(self.total_steps)
        n = 0
        for _, records in self.iter_step_blocks():
            out[n : n + len(records)] = records
            n += len(records)
        return out[:n] if n != len(out) else out


def _check_file(path: Path) -> int:
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if path.is_dir():
        raise RecordingError(f"{path}: is a folder, not an MCAP file")
    size = path.stat().st_size
    if size == 0:
        raise RecordingError(f"{path}: empty file, not an MCAP recording")
    with open(path, "rb") as fh:
        magic = fh.read(8)
    if magic != b"\x89MCAP0\r\n":
        raise RecordingError(f"{path}: not an MCAP file")
    return size


def _iter_records(path: Path, state: SegmentFile | None = None):
    """The file's records in order, stopping cleanly at a truncation (noted in `state`)."""
    with open(path, "rb") as fh:
        it = StreamReader(fh, record_size_limit=1 << 31).records
        while True:
            try:
                record = next(it)
            except StopIteration:
                break
            except Exception as exc:  # EndOfFile, a short chunk zstd cannot finish, ...
                if state is not None:
                    state.problem = type(exc).__name__ + (f": {exc}" if str(exc) else "")
                break
            yield record
            if isinstance(record, Footer):
                return
    if state is not None:  # the stream ended before the footer: the writer did not finish
        state.truncated = True


def _iter_messages(path: Path, state: SegmentFile | None = None):
    channels: dict[int, str] = {}
    for record in _iter_records(path, state):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            yield channels.get(record.channel_id, f"?channel{record.channel_id}"), record
        elif state is not None:
            if isinstance(record, Metadata) and record.name == METADATA_NAME:
                state.metadata = dict(record.metadata)
            elif isinstance(record, Attachment) and record.name == DATASET_ATTACHMENT:
                state.dataset_json = record.data.decode("utf-8", errors="replace")


def _read_file(path: Path, index: int, rec: Recording) -> SegmentFile:
    state = SegmentFile(path=path, size_bytes=_check_file(path))
    for topic, msg in _iter_messages(path, state):
        state.messages += 1
        data = msg.data
        try:
            if topic == "/steps":
                b = pb.StepBlockHeader.FromString(data)
                rec.steps.append(
                    BlockInfo(b.seq, b.episode, b.greedy, b.first_step, b.steps, b.episode_done,
                              index)
                )
            elif topic == "/eval/steps":
                e = pb.EvalStepBlockHeader.FromString(data)
                rec.eval_steps.append(
                    BlockInfo(e.seq, e.episode, e.greedy, e.first_step, e.steps, False, index)
                )
            elif topic == "/config":
                if state.config is None:
                    state.config = pb.RunConfig.FromString(data)
            elif topic == "/episodes":
                rec.episodes.append(pb.LearnerEpisode.FromString(data))
            elif topic == "/eval/episodes":
                rec.scores.append(pb.EpisodeScore.FromString(data))
            elif topic == "/end":
                state.run_end = pb.RunEnd.FromString(data)
                rec.ends.append(state.run_end)
            elif topic == "/eval/end":
                state.eval_end = pb.EvalEnd.FromString(data)
                rec.eval_ends.append(state.eval_end)
            else:
                rec.unknown_topics[topic] = rec.unknown_topics.get(topic, 0) + 1
        except Exception as exc:  # google.protobuf.message.DecodeError
            raise RecordingError(f"{path}: a {topic} message does not decode ({exc})") from None
    if state.config is None and state.metadata:
        # No /config message survived: rebuild what the metadata holds.
        m = state.metadata
        state.config = pb.RunConfig(
            run_id=m.get("run_id", ""),
            config_json=m.get("config_json", ""),
            dataset_json=state.dataset_json or "",
            asmq_version=m.get("asmq_version", ""),
            created_unix_ns=int(m.get("created_unix_ns", 0) or 0),
            segment=int(m.get("segment", 0) or 0),
            start_episode=int(m.get("start_episode", 0) or 0),
            start_seq=int(m.get("start_seq", 0) or 0),
            greedy_every=int(m.get("greedy_every", 0) or 0),
        )
    if state.config is None:
        if state.truncated:
            raise RecordingError(f"{path}: truncated before its run config (writer was killed)")
        raise RecordingError(f"{path}: no run config in this file, not an asmq recording")
    return state


def read_recording(paths: str | Path | Iterable[str | Path]) -> Recording:
    """Read the segment files of one run as one recording, ordered by segment."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise RecordingError("no recording given")
    for p in paths:
        _check_file(p)
    # Segment order first (from each file's config), then read for real.
    order = []
    for p in paths:
        seg = _peek_segment(p)
        order.append((seg, str(p), p))
    order.sort()
    rec = Recording(
        files=[],
        steps=[],
        eval_steps=[],
        episodes=[],
        scores=[],
        ends=[],
        eval_ends=[],
        unknown_topics={},
    )
    for index, (_, _, p) in enumerate(order):
        rec.files.append(_read_file(p, index, rec))
    runs = {f.config.run_id for f in rec.files}
    if len(runs) > 1:
        raise RecordingError(f"these files belong to different runs: {', '.join(sorted(runs))}")
    segments = [f.config.segment for f in rec.files]
    if len(set(segments)) != len(segments):
        raise RecordingError(f"two files hold the same segment of run {rec.run_id}")
    return rec


def _peek_segment(path: Path) -> int:
    """The segment number of a file from its first records (metadata or /config)."""
    channels: dict[int, str] = {}
    for record in _iter_records(path):
        if isinstance(record, Metadata) and record.name == METADATA_NAME:
            return int(record.metadata.get("segment", 0) or 0)
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        if isinstance(record, Message) and channels.get(record.channel_id) == "/config":
            try:
                return pb.RunConfig.FromString(record.data).segment
            except Exception:
                return 0
    m = _SEGMENT_NAME.match(path.name)
    return int(m.group("n") or 0) if m else 0


def format_size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n} B"
