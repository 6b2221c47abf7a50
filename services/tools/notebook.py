"""Runs as tables, for notebooks: what `asmq.open(path)` gives and `asmq export` writes.

`open_run(path)` reads every segment of the run once, as every reader does
(`recording.reader.read_recording`: each CRC checked; the small messages kept, and an index
of the step blocks that remembers the chunk each lies in) and gives a `Run`: its config,
its dataset, its episodes as one Arrow table, and the steps of the episodes asked for as
another, read only then, each block from its own chunk (`Recording.read_blocks`), decoded
by the project's codec and joined with its eval block by seq.

The episodes are the finished episodes `asmq verify` counts: those whose last block is
among the effective blocks (a later segment supersedes an earlier one from its start_seq
on, `segments.effective_blocks`), in the order they ran. Each row is the learner's summary
(`LearnerEpisode`) and the evaluator's score (`EpisodeScore`), joined on (episode, greedy),
a later segment's where two hold one (a replayed episode): a column per field of the two
messages, those of the score that the summary also has prefixed `eval_` (the evaluator's
count of the same thing), and `all_tasks` (every task done). A missing message is nulls.

The steps are one row per step: `episode`, `greedy`, `step` (within the episode), `seq`
(its block), the fields of the step record (`asmq.records.STEP_FIELDS`: q, t1 and t2 as
six float32s each, in action order f b l r p e) and the evaluator's `score` (E(s, a)),
`optimal_mask` (Π*(s) as bits over f b l r p e) and `remaining` (C*(s)); null where the
block has no eval block (a recording cut short before it).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable, Iterator
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
from google.protobuf.descriptor import FieldDescriptor

from asmq.records import STEP_FIELDS
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import EVAL_STEPS, STEPS
from asmq.services.errors import RecordingError
from asmq.services.recording.reader import BlockInfo, Recording, read_recording
from asmq.services.recording.segments import effective_blocks, segment_paths

__all__ = ["EVAL_COLUMNS", "STEP_COLUMNS", "Run", "episode_filter", "episode_schema", "open_run",
           "step_schema"]

KEY_COLUMNS = ("episode", "greedy")
# the evaluator's per-step columns, after the step record's
EVAL_COLUMNS = {"score": pa.int32(), "optimal_mask": pa.uint8(), "remaining": pa.uint32()}
_STEP_KEYS = ("episode", "greedy", "step", "seq")
_FIELDS = {f.name: f for f in STEP_FIELDS}
STEP_COLUMNS = (*_STEP_KEYS, *(f.name for f in STEP_FIELDS if f.name not in _STEP_KEYS),
                *EVAL_COLUMNS)

_PROTO_TYPES = {  # the FieldDescriptor types of the two messages' fields
    FieldDescriptor.TYPE_UINT32: pa.uint32(), FieldDescriptor.TYPE_INT32: pa.int32(),
    FieldDescriptor.TYPE_SINT32: pa.int32(), FieldDescriptor.TYPE_UINT64: pa.uint64(),
    FieldDescriptor.TYPE_INT64: pa.int64(), FieldDescriptor.TYPE_SINT64: pa.int64(),
    FieldDescriptor.TYPE_DOUBLE: pa.float64(), FieldDescriptor.TYPE_FLOAT: pa.float32(),
    FieldDescriptor.TYPE_BOOL: pa.bool_(),
}


def _message_columns(message, prefix_if: frozenset[str] = frozenset(), prefix: str = ""):
    """(column, field, arrow type) for each field of a message other than the keys: a
    repeated field a list, an optional one nullable, a name in `prefix_if` prefixed."""
    out = []
    for f in message.DESCRIPTOR.fields:
        if f.name in KEY_COLUMNS:
            continue
        kind = _PROTO_TYPES[f.type]
        if f.is_repeated:
            kind = pa.list_(pa.field("element", kind))  # (the child's name in Parquet)
        name = prefix + f.name if f.name in prefix_if else f.name
        out.append((name, f, kind))
    return out


_LEARNER = _message_columns(pb.LearnerEpisode)
_SCORE = _message_columns(pb.EpisodeScore, frozenset(c for c, _, _ in _LEARNER), "eval_")


def episode_schema(metadata: dict[str, str] | None = None) -> pa.Schema:
    # the key as the steps table has it (the step record's int32), so that the two join
    return pa.schema([("episode", pa.int32()), ("greedy", pa.bool_()),
                      *((name, kind) for name, _, kind in _LEARNER + _SCORE),
                      ("all_tasks", pa.bool_())], metadata=metadata)


def _step_type(name: str) -> pa.DataType:
    if name in EVAL_COLUMNS:
        return EVAL_COLUMNS[name]
    if name == "greedy":
        return pa.bool_()
    if name == "seq":
        return pa.uint64()
    f = _FIELDS[name]
    kind = pa.from_numpy_dtype(np.dtype(f.dtype))
    return pa.list_(pa.field("element", kind), f.width) if f.width > 1 else kind


def step_schema(columns: Iterable[str] | None = None,
                metadata: dict[str, str] | None = None) -> pa.Schema:
    """The steps table's columns: the keys, then `columns` (all: None) in table order."""
    names = _step_columns(columns)
    return pa.schema([(name, _step_type(name)) for name in names], metadata=metadata)


def _step_columns(columns: Iterable[str] | None) -> tuple[str, ...]:
    if columns is None:
        return STEP_COLUMNS
    if isinstance(columns, str):
        columns = [columns]
    asked = set(columns)
    unknown = asked - set(STEP_COLUMNS)
    if unknown:
        raise ValueError(f"no step column {', '.join(sorted(unknown))}; the columns are "
                         f"{', '.join(STEP_COLUMNS)}")
    return tuple(c for c in STEP_COLUMNS if c in _STEP_KEYS or c in asked)


def episode_filter(episodes) -> object | None:
    """What `Run.steps(episodes=...)` takes, as a container of episode numbers (None:
    every episode): an int, `range`, `slice`, "A:B" (`asmq replay --episodes`), or any
    iterable of ints (a list, a numpy array, a pandas or Arrow column)."""
    if episodes is None:
        return None
    if isinstance(episodes, bool):
        raise TypeError("episodes: an int, a range, a slice, 'A:B' or ints, not a bool")
    if isinstance(episodes, (int, np.integer)):
        return {int(episodes)}
    if isinstance(episodes, (range, _Span)):
        return episodes
    if isinstance(episodes, slice):
        if episodes.step not in (None, 1):
            raise ValueError("episodes: a slice with no step")
        return _Span(episodes.start, episodes.stop)
    if isinstance(episodes, str):
        from asmq.services.tools.replay.source import EpisodeRange

        span = EpisodeRange.parse(episodes)
        return _Span(span.start, span.stop)
    if isinstance(episodes, (pa.Array, pa.ChunkedArray)):
        episodes = episodes.to_pylist()
    try:
        return {int(e) for e in episodes}
    except (TypeError, ValueError):
        raise TypeError(f"episodes: an int, a range, a slice, 'A:B' or ints, not "
                        f"{type(episodes).__name__}") from None


class _Span:
    """Episodes in [start, stop), either end open (None)."""

    def __init__(self, start: int | None, stop: int | None):
        self.start, self.stop = start, stop

    def __contains__(self, episode: int) -> bool:
        return (self.start is None or episode >= self.start) and (
            self.stop is None or episode < self.stop)


class Run:
    """One run's recording, every segment of it, as tables (`open_run`)."""

    def __init__(self, rec: Recording):
        self.recording = rec  # the reader's `Recording`: every message and block header
        starts = [f.config.start_seq for f in rec.files]
        self._blocks = sorted(effective_blocks(rec.steps, starts)[0], key=lambda b: b.seq)
        self._evals = {b.seq: b for b in effective_blocks(rec.eval_steps, starts)[0]}

    # -- what the run is -----------------------------------------------------------------

    @property
    def run_id(self) -> str:
        return self.recording.run_id

    @property
    def paths(self) -> list[Path]:
        """Its segment files, in segment order."""
        return self.recording.paths

    @property
    def truncated(self) -> list[Path]:
        """The files cut short (a recorder killed, or still writing): read up to there."""
        return self.recording.truncated

    @cached_property
    def config(self) -> dict:
        """The run's config (`asmq.config.RunConfig` as a dict), as its last segment ran."""
        text = self.recording.files[-1].config.config_json
        return json.loads(text) if text else {}

    @cached_property
    def dataset(self) -> dict | None:
        """The task list it ran on (`asmq.dataset.Dataset.to_dict()`), if recorded."""
        return self.recording.dataset()

    @property
    def finished(self) -> bool:
        """Its end message is there and says it was not stopped early."""
        end = self.recording.run_end
        return end is not None and not end.interrupted

    @property
    def metadata(self) -> dict[str, str]:
        """What both tables carry in their schema (and the Parquet files in theirs)."""
        return {"asmq.run_id": self.run_id,
                "asmq.config": self.recording.files[-1].config.config_json}

    def __repr__(self) -> str:
        rows = self._finished()
        greedy = sum(1 for _, g in rows if g)
        state = ("finished" if self.finished else
                 "cut short" if self.truncated else "stopped")
        return (f"<asmq run {self.run_id}: {len(rows) - greedy:,} episodes "
                f"(+{greedy:,} greedy), {sum(b.steps for b in self._blocks):,} steps, "
                f"{len(self.paths)} segment{'s' * (len(self.paths) != 1)}, {state}>")

    # -- episodes ------------------------------------------------------------------------

    def _finished(self) -> list[tuple[int, bool]]:
        """(episode, greedy) of each finished episode, in the order they ran."""
        last: dict[tuple[int, bool], BlockInfo] = {}
        for b in self._blocks:
            last[(b.episode, b.greedy)] = b
        return [key for key, b in last.items() if b.episode_done]

    @cached_property
    def episodes(self) -> pa.Table:
        """One row per finished episode: the learner's summary and the evaluator's score."""
        keys = self._finished()
        summaries = _latest(self.recording.episodes)
        scores = _latest(self.recording.scores)
        columns: list[pa.Array] = [pa.array([e for e, _ in keys], pa.int32()),
                                   pa.array([g for _, g in keys], pa.bool_())]
        for table, fields in ((summaries, _LEARNER), (scores, _SCORE)):
            messages = [table.get(k) for k in keys]
            for _, f, kind in fields:
                columns.append(pa.array([_value(m, f) for m in messages], kind))
        done = [None if (m := scores.get(k)) is None else m.tasks_completed == m.tasks_total
                for k in keys]
        columns.append(pa.array(done, pa.bool_()))
        return pa.Table.from_arrays(columns, schema=episode_schema(self.metadata))

    # -- steps ---------------------------------------------------------------------------

    def blocks(self, episodes=None, greedy: bool | None = None) -> list[BlockInfo]:
        """The effective step blocks of the episodes chosen, in the order they ran."""
        wanted = episode_filter(episodes)
        return [b for b in self._blocks
                if (wanted is None or b.episode in wanted)
                and (greedy is None or b.greedy == bool(greedy))]

    def step_count(self, episodes=None, greedy: bool | None = None) -> int:
        """How many rows `steps` would give, from the block headers alone."""
        return sum(b.steps for b in self.blocks(episodes, greedy))

    def steps(self, episodes=None, greedy: bool | None = None,
              columns: Iterable[str] | None = None) -> pa.Table:
        """The steps of the episodes chosen (all: None; an int, a range, a slice, "A:B",
        or any iterable of episode numbers; learning and greedy alike unless `greedy`
        says which), one row each, in the order they ran; `columns`: only these (the keys
        always). Reads only those episodes' blocks; the whole run of a long one is a lot
        of memory (about 130 bytes a step): ask for episodes, or columns."""
        schema = step_schema(columns, self.metadata)
        return pa.Table.from_batches(list(self.step_batches(episodes, greedy, columns)),
                                     schema=schema)

    def step_batches(self, episodes=None, greedy: bool | None = None,
                     columns: Iterable[str] | None = None) -> Iterator[pa.RecordBatch]:
        """`steps` as one record batch per block, one block in memory at a time."""
        blocks = self.blocks(episodes, greedy)
        return self._batches(blocks, step_schema(columns, self.metadata))

    def _batches(self, blocks: list[BlockInfo], schema: pa.Schema) -> Iterator[pa.RecordBatch]:
        from asmq.schemas.codec import decode_step_block, decode_step_columns

        names = tuple(n for n in schema.names if n in _FIELDS)
        full = len(names) == len(_FIELDS)
        scored = [e for b in blocks if (e := self._evals.get(b.seq)) is not None]
        evals = self.recording.read_blocks(scored, EVAL_STEPS.mcap_topic) \
            if any(n in EVAL_COLUMNS for n in schema.names) else None
        payloads = self.recording.read_blocks(blocks, STEPS.mcap_topic)
        for b, payload in zip(blocks, payloads):
            try:
                header, records = decode_step_block(payload) if full else \
                    decode_step_columns(payload, names)
            except ValueError as exc:
                raise RecordingError(f"{self.paths[b.segment]}: step block {b.seq} does "
                                     f"not decode ({exc})") from None
            scores = None
            if evals is not None and b.seq in self._evals:
                scores = _eval_columns(next(evals), b, self.paths[b.segment])
            yield _batch(header, records, scores, schema)


def _latest(messages) -> dict[tuple[int, bool], object]:
    """One message per (episode, greedy): the last one read (a later segment's)."""
    return {(m.episode, m.greedy): m for m in messages}


def _value(message, field):
    if message is None:
        return None
    if field.is_repeated:
        return list(getattr(message, field.name))
    if field.has_presence and not message.HasField(field.name):
        return None
    return getattr(message, field.name)


def _eval_columns(payload: bytes, block: BlockInfo, path: Path):
    """The eval block's three columns, if it scores `block`'s steps (else None: nulls)."""
    from asmq.schemas.eval_codec import decode_eval_steps

    try:
        header, score, mask, remaining = decode_eval_steps(payload)
    except ValueError as exc:
        raise RecordingError(f"{path}: eval block {block.seq} does not decode ({exc})") \
            from None
    if (header.steps, header.episode, header.greedy, header.first_step) != (
            block.steps, block.episode, block.greedy, block.first_step):
        return None  # (asmq verify names it)
    return {"score": score, "optimal_mask": mask, "remaining": remaining}


def _batch(header, records: np.ndarray, scores: dict | None,
           schema: pa.Schema) -> pa.RecordBatch:
    n = len(records)
    arrays = []
    for field in schema:
        name = field.name
        if name == "greedy":
            arrays.append(pa.repeat(pa.scalar(bool(header.greedy)), n))
        elif name == "seq":
            arrays.append(pa.repeat(pa.scalar(header.seq, pa.uint64()), n))
        elif name in EVAL_COLUMNS:
            arrays.append(pa.nulls(n, field.type) if scores is None else
                          pa.array(scores[name].astype(field.type.to_pandas_dtype())))
        elif pa.types.is_fixed_size_list(field.type):
            values = pa.array(np.ascontiguousarray(records[name]).reshape(-1))
            arrays.append(pa.FixedSizeListArray.from_arrays(values, field.type.list_size))
        else:
            arrays.append(pa.array(np.ascontiguousarray(records[name])))
    return pa.RecordBatch.from_arrays(arrays, schema=schema)


def open_run(path: str | Path, warn: bool = True) -> Run:
    """The run that `path` (RUN.mcap, or any segment of it) belongs to, every segment read
    as one. RecordingError (a ValueError, one line) for a file that is missing, not a
    recording, or damaged; a file cut short reads up to where it ends (with a warning)."""
    rec = read_recording(segment_paths(path))
    if warn:
        for f in rec.files:
            if f.truncated:
                warnings.warn(f"{f.path} is cut short ({f.problem}: its recorder was killed, "
                              "or is still writing): read up to there", stacklevel=3)
    return Run(rec)
