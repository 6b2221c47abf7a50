"""Reading recordings: every segment of a run as one `Recording`.

Record by record from the start (`stream.RecordStream`), so a file whose writer was killed
(no summary, a truncated last chunk) or is still writing reads up to where it ends, which
is remembered; every CRC the writer wrote is checked on the way, and a file whose bytes
changed is refused, whatever reads it: one `DamagedRecording` naming the file and what is
damaged. One pass collects the small messages and an index of the step blocks; the blocks
themselves are read again, lazily (and checked again), by `Recording.iter_step_blocks()`
(the whole run, from the start of each file) or `Recording.read_blocks()` (some blocks, each
from its own chunk, which the index remembers).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from mcap.records import Attachment, Channel, Message, Metadata

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import (
    CONFIG,
    END,
    EPISODES,
    EVAL_END,
    EVAL_EPISODES,
    EVAL_STEPS,
    STEPS,
)
from asmq.services.errors import DamagedRecording, RecordingError
from asmq.services.recording.names import DATASET_ATTACHMENT, METADATA_NAME
from asmq.services.recording.segments import SEGMENT_NAME
from asmq.services.recording.stream import MAGIC, RecordStream

__all__ = ["BlockInfo", "DamagedRecording", "RawMessage", "Recording", "RecordingError",
           "SegmentFile", "read_recording"]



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
    chunk: int = -1  # byte offset in that file of the MCAP chunk holding it (-1: none)


@dataclass
class SegmentFile:
    path: Path
    config: pb.RunConfig | None = None
    metadata: dict[str, str] = field(default_factory=dict)
    dataset_json: str | None = None
    messages: int = 0
    size_bytes: int = 0
    truncated: bool = False  # the file ends before its footer (its writer killed, or writing)
    problem: str | None = None  # where it ends
    run_end: pb.RunEnd | None = None  # this file's end messages (the last one, if several)
    eval_end: pb.EvalEnd | None = None
    channels: dict[int, str] = field(default_factory=dict)  # channel id -> topic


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
    # segment files that hold nothing readable (empty, or cut before their run config: a
    # recorder killed as it began), left out when other segments of the run exist
    skipped: list[tuple[Path, str]] = field(default_factory=list)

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
            from asmq.schemas.codec import decode_step_block

            for raw in self.iter_raw(STEPS.mcap_topic):
                yield decode_step_block(raw.data)
        else:
            for raw in self.iter_raw(STEPS.mcap_topic):
                yield pb.StepBlock.FromString(raw.data)

    def iter_eval_blocks(self) -> Iterator[pb.EvalStepBlock]:
        for raw in self.iter_raw(EVAL_STEPS.mcap_topic):
            yield pb.EvalStepBlock.FromString(raw.data)

    def read_blocks(self, blocks: Iterable[BlockInfo], topic: str) -> Iterator[bytes]:
        """The stored payloads of `blocks` (headers of this recording's `steps`, or of its
        `eval_steps`, whose messages are on `topic`), in the order given: each read from
        the chunk that holds it, checked again as every chunk is (`RecordStream.chunk_at`),
        not by reading the files from their start. One chunk in memory at a time."""
        pending: list[BlockInfo] = []
        for b in blocks:
            if pending and (b.segment, b.chunk) != (pending[0].segment, pending[0].chunk):
                yield from self._from_chunk(pending, topic)
                pending = []
            pending.append(b)
        if pending:
            yield from self._from_chunk(pending, topic)

    def _from_chunk(self, blocks: list[BlockInfo], topic: str) -> Iterator[bytes]:
        """The payloads of `blocks`, all of one file and one chunk (-1: outside any chunk,
        found by reading the file from its start)."""
        f = self.files[blocks[0].segment]
        found: dict[int, list[bytes]] = {}
        wanted = {b.seq for b in blocks}
        if blocks[0].chunk < 0:
            messages = (m for t, m in _iter_messages(f.path) if t == topic)
        else:
            with open(f.path, "rb") as fh:
                records = RecordStream(f.path, fh).chunk_at(blocks[0].chunk)
            messages = (r for r in records if isinstance(r, Message)
                        and f.channels.get(r.channel_id) == topic)
        header = pb.EvalStepBlockHeader if topic == EVAL_STEPS.mcap_topic else pb.StepBlockHeader
        for msg in messages:
            seq = header.FromString(msg.data).seq  # (read, and checked, before: it decodes)
            if seq in wanted:
                found.setdefault(seq, []).append(msg.data)
        for b in blocks:
            if not found.get(b.seq):
                raise DamagedRecording(f"{f.path} is damaged: block {b.seq} of {topic} is "
                                       "not where it was when the file was read (the file "
                                       "changed since: read it again)")
            yield found[b.seq].pop(0)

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
        magic = fh.read(len(MAGIC))
        header = fh.read(1)
    if magic != MAGIC:
        # one byte off, and a header record after it: an MCAP file whose magic changed
        if len(magic) == len(MAGIC) and header == b"\x01" and \
                sum(a != b for a, b in zip(magic, MAGIC)) == 1:
            raise DamagedRecording(f"{path} is damaged: its leading magic is not MCAP's")
        raise RecordingError(f"{path}: not an MCAP file")
    return size


def _iter_records(path: Path, state: SegmentFile | None = None):
    """The file's records in order, checked (`stream.RecordStream`: DamagedRecording at
    damage), stopping cleanly where it is cut short (noted in `state`)."""
    for record, _ in _iter_placed(path, state):
        yield record


def _iter_placed(path: Path, state: SegmentFile | None = None):
    """`_iter_records`, each record with the byte offset of the chunk it came from (-1:
    none)."""
    with open(path, "rb") as fh:
        stream = RecordStream(path, fh)
        for record in stream.records():
            yield record, stream.chunk
    if state is not None and stream.truncated:  # the writer did not finish
        state.truncated, state.problem = True, stream.problem


def _iter_messages(path: Path, state: SegmentFile | None = None):
    for topic, msg, _ in _iter_located(path, state):
        yield topic, msg


def _iter_located(path: Path, state: SegmentFile | None = None):
    """(topic, Message, the offset of its chunk) of the file's messages, in order; its
    other records noted in `state`."""
    channels: dict[int, str] = {} if state is None else state.channels
    for record, chunk in _iter_placed(path, state):
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            yield channels.get(record.channel_id, f"?channel{record.channel_id}"), record, chunk
        elif state is not None:
            if isinstance(record, Metadata) and record.name == METADATA_NAME:
                state.metadata = dict(record.metadata)
            elif isinstance(record, Attachment) and record.name == DATASET_ATTACHMENT:
                state.dataset_json = record.data.decode("utf-8", errors="replace")


def _read_file(path: Path, index: int, rec: Recording) -> SegmentFile:
    state = SegmentFile(path=path, size_bytes=_check_file(path))
    for topic, msg, chunk in _iter_located(path, state):
        state.messages += 1
        data = msg.data
        try:
            if topic == STEPS.mcap_topic:
                b = pb.StepBlockHeader.FromString(data)
                rec.steps.append(
                    BlockInfo(b.seq, b.episode, b.greedy, b.first_step, b.steps, b.episode_done,
                              index, chunk)
                )
            elif topic == EVAL_STEPS.mcap_topic:
                e = pb.EvalStepBlockHeader.FromString(data)
                rec.eval_steps.append(
                    BlockInfo(e.seq, e.episode, e.greedy, e.first_step, e.steps, False, index,
                              chunk)
                )
            elif topic == CONFIG.mcap_topic:
                if state.config is None:
                    state.config = pb.RunConfig.FromString(data)
            elif topic == EPISODES.mcap_topic:
                rec.episodes.append(pb.LearnerEpisode.FromString(data))
            elif topic == EVAL_EPISODES.mcap_topic:
                rec.scores.append(pb.EpisodeScore.FromString(data))
            elif topic == END.mcap_topic:
                state.run_end = pb.RunEnd.FromString(data)
                rec.ends.append(state.run_end)
            elif topic == EVAL_END.mcap_topic:
                state.eval_end = pb.EvalEnd.FromString(data)
                rec.eval_ends.append(state.eval_end)
            else:
                rec.unknown_topics[topic] = rec.unknown_topics.get(topic, 0) + 1
        except Exception as exc:  # google.protobuf.message.DecodeError
            raise RecordingError(f"{path}: a {topic} message does not decode ({exc})") from None
    _match_metadata(state)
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
            raise NothingReadable(f"{path}: cut short before its run config (its recorder "
                                  "was killed, or its disk was full)")
        raise RecordingError(f"{path}: no run config in this file, not an asmq recording")
    return state


# The run config's fields that the writer also writes as the file's metadata (writer.py).
_METADATA_FIELDS = ("run_id", "segment", "start_episode", "start_seq", "greedy_every",
                    "asmq_version", "created_unix_ns", "config_json")


def _match_metadata(state: SegmentFile) -> None:
    """The metadata copy of the run config says what the /config message says (the file's
    CRCs do not cover the metadata record of a recording written before data CRCs)."""
    if state.config is None or not state.metadata:
        return
    for name in _METADATA_FIELDS:
        if name in state.metadata and state.metadata[name] != str(getattr(state.config, name)):
            raise DamagedRecording(f"{state.path} is damaged: its {METADATA_NAME} metadata "
                                   f"says another {name} than its run config")


class NothingReadable(RecordingError):
    """A segment file with nothing of the run in it: empty, or cut before its config."""


def _check_segment(path: Path) -> None:
    """`_check_file`, an empty file being a file with nothing readable."""
    if path.is_file() and path.stat().st_size == 0:
        raise NothingReadable(f"{path}: empty file (its recorder was killed as it began, or "
                              "its disk was full)")
    _check_file(path)


def read_recording(paths: str | Path | Iterable[str | Path]) -> Recording:
    """Read the segment files of one run as one recording, ordered by segment."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise RecordingError("no recording given")
    empty: list[tuple[Path, str]] = []
    for p in paths:
        try:
            _check_segment(p)
        except NothingReadable as exc:
            empty.append((p, str(exc)))
    if len(empty) == len(paths):
        raise RecordingError(empty[0][1])
    # Segment order first (from each file's config), then read for real.
    order = []
    for p in paths:
        if all(p != e for e, _ in empty):
            order.append((_peek_segment(p), str(p), p))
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
        skipped=empty,
    )
    for _, _, p in order:
        try:
            rec.files.append(_read_file(p, len(rec.files), rec))
        except NothingReadable as exc:
            rec.skipped.append((p, str(exc)))
    if not rec.files:
        raise RecordingError(rec.skipped[0][1])
    runs = {f.config.run_id for f in rec.files}
    if len(runs) > 1:
        raise RecordingError(f"these files belong to different runs: {', '.join(sorted(runs))}")
    segments = [f.config.segment for f in rec.files]
    if len(set(segments)) != len(segments):
        raise RecordingError(f"two files hold the same segment of run {rec.run_id}")
    return rec


def segment_owner(path: str | Path) -> tuple[str, int]:
    """(run id, segment) of a segment file from its run metadata (the writer puts it
    first); NothingReadable when the file holds none yet, RecordingError when it is no
    MCAP file or is damaged."""
    path = Path(path)
    _check_segment(path)
    for record in _iter_records(path):
        if isinstance(record, Metadata) and record.name == METADATA_NAME:
            return (record.metadata.get("run_id", ""),
                    int(record.metadata.get("segment", 0) or 0))
    raise NothingReadable(f"{path}: cut short before its run config")


def _peek_segment(path: Path) -> int:
    """The segment number of a file from its first records (metadata or /config)."""
    channels: dict[int, str] = {}
    for record in _iter_records(path):
        if isinstance(record, Metadata) and record.name == METADATA_NAME:
            return int(record.metadata.get("segment", 0) or 0)
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        if isinstance(record, Message) and channels.get(record.channel_id) == CONFIG.mcap_topic:
            try:
                return pb.RunConfig.FromString(record.data).segment
            except Exception:
                return 0
    m = SEGMENT_NAME.match(path.name)
    return int(m.group("n") or 0) if m else 0


def iter_file_messages(path: str | Path) -> Iterator[tuple[str, Message]]:
    """(topic, mcap Message) of one segment file in file order, as far as it reads: a
    recorder started again takes over what the one before it flushed."""
    yield from _iter_messages(Path(path), SegmentFile(path=Path(path), size_bytes=0))
