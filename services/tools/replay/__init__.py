"""`asmq replay FILE... [-o out.rrd] [--spawn | --serve-web [--port N]]`: MCAP -> Rerun.

Reads each run's recording (every segment of it: given `RUN.mcap`, also `RUN.part1.mcap`,
...; a later segment supersedes an earlier one from its `start_seq` on, as in `asmq
verify`; a truncated file is read up to the truncation) and writes one Rerun recording
(.rrd) holding every run given, each under its own entity tree, with a blueprint stored in
the file so that the viewer opens on a useful layout.

Timelines (int64 sequences; every scalar is float64, as `rerun rrd verify` wants):
  `episode`       the episode number (a greedy episode k is the frozen policy after k
                  learning episodes: it shares k with learning episode k)
  `step`          the global step index across the run (all episodes, greedy ones included,
                  in block order); a per-episode row sits at its episode's first step
  `episode_step`  the step within the episode (on the per-step rows; a per-episode value
                  has no step within its episode)

Entity tree, per run (`runs/{run}`: the run id, `_` for anything but letters, digits and
`_.-`, with `-2`, `-3`, ... when two inputs share an id):
  episodes/{total_score, average_score, total_steps, optimal_steps (T*), tasks_completed,
            crashes, history_nodes, guided_steps, random_steps}  Scalars, per learning episode
  greedy/{total_score, average_score, total_steps, tasks_completed, crashes}
                                                 Scalars, per greedy episode
  map/base, map/fields                  Points2D, static: the base at the origin, each
                                        task's field at (right, forward), labelled k
  map/task                              Points2D: the current task's field, a row wherever
                                        the task changes
  map/path, map/greedy_path             LineStrips2D, a row per episode: the UAV's path
                                        (broken where it jumps back to base)
  map/sprays, map/recharges,            Points2D, a row per episode: where it sprayed (p)
  map/greedy_sprays, map/greedy_recharges                   and recharged (e)
  map/uav                               Points2D per step: the UAV's position, its class
                                        the action taken there (the map's AnnotationContext
                                        labels and colours them)
  steps/q                               BarChart: Q(s, .) over f b l r p e
  steps/t1, steps/t2                    BarChart: the temporary tables from S_ene and S_pos,
                                        on the steps whose state was not guided (an empty
                                        row clears the chart on a guided step)
  steps/flags                           Scalars per step, three series: guided, random,
                                        optimal (the action is in the evaluator's optimal
                                        set), 0 or 1
  steps/score                           Scalars per step: E(s, a)

A bar chart shows the latest row at the time cursor, so its rows are logged only at the steps
where it changes (Q(s, .) is all zeros on every unguided step): what the viewer shows at any
step is the same as with a row on every step, for a fraction of the file.

The map is drawn with forward pointing up: 2-D views draw y downward, so the positions are
stored as (right, -forward).

Blueprint: on the left a grid of the per-episode curves, every run's series in the same
views (learning episodes as lines, greedy ones as diamonds); then one column per run (tabs
beyond three runs): the field map, Q(s, .), T1 and T2, and E(s, a) and the flags in a
window of STEP_WINDOW steps either side of the time cursor. The time panel opens on the
`episode` timeline; switch it to `step` to follow one step at a time.

Everything is logged columnar (`send_columns`), block by block as the recording is read:
bar charts in chunks of about 4096 rows, the per-step scalars and points in chunks of about
16384, the map one row per episode. Memory stays flat however long the run is: a few chunks,
one episode's path and a bounded backlog of the file writer. `--steps` picks which episodes
get per-step rows (`all`, `greedy`, `none`; `auto`, the default, is `all` up to 2 M steps
and `greedy` beyond); they are most of the file, about 60 bytes a step.
"""

from __future__ import annotations

import functools
import math
import os
import re
import subprocess
import sys
import time
import uuid
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from asmq.services.recording.errors import RecordingError
from asmq.services.recording.reader import Recording, read_recording
from asmq.services.recording.segments import segment_paths

CHUNK_ROWS = 4096  # rows per chunk of the per-episode series and the task marks
BAR_ROWS = 4096  # rows per BarChart chunk (rerun rrd verify slows down as they grow)
SERIES_ROWS = 16384  # rows per chunk of the per-step scalars and points
MAP_EPISODES = 256  # episodes per chunk of the map's paths and marks
MAP_POINTS = 1 << 18  # ... or path points
FLUSH_STEPS = 1048576  # per-step rows sent between two waits for the file writer
AUTO_ALL_STEPS = 2_000_000  # --steps auto: per-step rows for every episode up to this
STEP_MODES = ("auto", "all", "greedy", "none")
DEFAULT_WEB_PORT = 9090
STEP_WINDOW = 300  # steps the per-step plot shows around the time cursor

# one colour per run (the per-episode curves of several runs share their views)
RUN_COLORS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
Q_COLOR, T1_COLOR, T2_COLOR = (66, 133, 244), (52, 168, 83), (251, 140, 0)
PATH_COLOR, GREEDY_PATH_COLOR = (66, 133, 244), (230, 81, 0)
SPRAY_COLOR, RECHARGE_COLOR = (46, 160, 67), (220, 50, 50)
ACTION_COLORS = ((33, 33, 33), (97, 97, 97), (123, 31, 162), (0, 137, 123), SPRAY_COLOR,
                 RECHARGE_COLOR)

# (field of the message, entity name, series label)
SCORE_SERIES = (
    ("total_score", "total_score", "total score"),
    ("average_score", "average_score", "average score"),
    ("total_steps", "total_steps", "steps"),
    ("optimal_steps", "optimal_steps", "T*"),
    ("tasks_completed", "tasks_completed", "tasks"),
    ("crashes", "crashes", "crashes"),
)
LEARNER_SERIES = (
    ("history_nodes", "history_nodes", "history tree nodes"),
    ("guided_steps", "guided_steps", "guided steps"),
    ("random_steps", "random_steps", "random steps"),
)
GREEDY_SERIES = ("total_score", "average_score", "total_steps", "tasks_completed", "crashes")

# per-episode views: (title, [(subtree, entity)]) -- every run's entities go in each view
EPISODE_VIEWS = (
    ("Total score E per episode", [("episodes", "total_score"), ("greedy", "total_score")]),
    ("Average score per episode", [("episodes", "average_score"), ("greedy", "average_score")]),
    ("Tasks completed", [("episodes", "tasks_completed"), ("greedy", "tasks_completed")]),
    ("Steps per episode and T*",
     [("episodes", "total_steps"), ("episodes", "optimal_steps"), ("greedy", "total_steps")]),
    ("Crashes", [("episodes", "crashes"), ("greedy", "crashes")]),
    ("History tree size", [("episodes", "history_nodes")]),
    ("Guided and random steps", [("episodes", "guided_steps"), ("episodes", "random_steps")]),
)


def add_arguments(p) -> None:
    p.description = (
        "Read one or more runs' MCAP recordings (every segment of each run) and "
        "write a Rerun recording: per-episode curves, the field map with the UAV's path, "
        "and per step Q(s, .), the temporary table T1/T2, the guided / random / optimal "
        "flags and E(s, a), on the timelines episode, step and episode_step. Several runs "
        "go side by side, one entity tree each (runs/{run}/...)."
    )
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="a run's .mcap file; its other segments are found next to it")
    p.add_argument("-o", "--output", metavar="OUT.rrd",
                   help="where to write (default: next to the first FILE, RUN.rrd)")
    p.add_argument("--steps", choices=STEP_MODES, default="auto",
                   help="which episodes get per-step rows (bar charts, flags, E, position): "
                   "all, greedy ones only, none; auto (default): all up to "
                   f"{AUTO_ALL_STEPS:,} steps, else greedy. Per-step rows cost about 60 B "
                   "a step in the file")
    view = p.add_mutually_exclusive_group()
    view.add_argument("--spawn", action="store_true",
                      help="open the native viewer on the written file")
    view.add_argument("--serve-web", action="store_true",
                      help="serve the web viewer on 127.0.0.1 until Ctrl-C")
    p.add_argument("--port", type=int, metavar="N",
                   help=f"web viewer port with --serve-web (default {DEFAULT_WEB_PORT}; "
                   "the gRPC port is N+1)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_replay)


# -- inputs -------------------------------------------------------------------------------


def group_runs(files: Iterable[str | Path]) -> list[list[Path]]:
    """The inputs as runs: each file with its sibling segments, a run given twice once."""
    runs: list[list[Path]] = []
    seen: set[tuple[str, ...]] = set()
    for f in files:
        paths = segment_paths(f)
        key = tuple(sorted(str(p.resolve()) for p in paths))
        if key not in seen:
            seen.add(key)
            runs.append(paths)
    return runs


def default_output(first: str | Path) -> Path:
    """`dir/RUN.rrd` for `dir/RUN.mcap` (or `dir/RUN.part2.mcap`)."""
    first = Path(first)
    match = re.match(r"^(?P<run>.+?)(?:\.part\d+)?\.mcap$", first.name)
    return first.with_name(match.group("run") + ".rrd") if match else first.with_suffix(".rrd")


def _check_output(out: Path, inputs: list[Path]) -> None:
    from asmq.services.cli.common import UsageError

    if out.suffix != ".rrd":
        raise UsageError(f"output {out} must end in .rrd")
    if not out.parent.is_dir():
        raise UsageError(f"cannot write {out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise UsageError(f"cannot write {out}: it is a folder")
    if any(out.resolve() == p.resolve() for p in inputs if p.exists()):
        raise UsageError(f"output {out} is one of the inputs")


# -- arrow columns --------------------------------------------------------------------------


class _Arrow:
    """A ready arrow array, as a component batch for `rr.ComponentColumn`."""

    __slots__ = ("array",)

    def __init__(self, array):
        self.array = array

    def as_arrow_array(self):
        return self.array


class _Types:
    """The arrow types Rerun 0.41 uses for the components built here by hand."""

    _cache: _Types | None = None

    def __init__(self):
        import rerun as rr

        tensor = rr.BarChart(np.zeros(6, np.float32)).as_component_batches()[0]
        self.tensor = tensor.as_arrow_array().type
        self.tensor_descriptor = rr.BarChart.descriptor_values()
        points = rr.Points2D([[0.0, 0.0]])
        self.vec2 = next(
            b for b in points.as_component_batches()
            if b.component_descriptor() == rr.Points2D.descriptor_positions()
        ).as_arrow_array().type
        self.positions_descriptor = rr.Points2D.descriptor_positions()
        self.scalars_descriptor = rr.Scalars.descriptor_scalars()
        self.class_ids_descriptor = rr.Points2D.descriptor_class_ids()
        self.strips_descriptor = rr.LineStrips2D.descriptor_strips()
        self.strip2 = next(
            b for b in rr.LineStrips2D([[[0.0, 0.0], [1.0, 1.0]]]).as_component_batches()
            if b.component_descriptor() == self.strips_descriptor
        ).as_arrow_array().type
        union = self.tensor.field("buffer").type
        names = [union.field(i).name for i in range(union.num_fields)]
        self.f32_code = list(union.type_codes)[names.index("F32")]
        self.union_children_empty = [
            _empty_array(union.field(i).type) for i in range(union.num_fields)
        ]
        self.f32_index = names.index("F32")
        self.fixed: dict[tuple[int, int], tuple] = {}  # tensor_array's parts, by (n, k)

    @classmethod
    def get(cls) -> _Types:
        if cls._cache is None:
            cls._cache = cls()
        return cls._cache


def _empty_array(type_):
    import pyarrow as pa

    return pa.nulls(0, type_) if pa.types.is_null(type_) else pa.array([], type=type_)


def tensor_array(values: np.ndarray):
    """`(n, k)` float32 values as n Rerun TensorData structs of shape [k] (the BarChart
    values component), built straight in arrow: `rr.BarChart.columns()` cannot batch."""
    import pyarrow as pa

    t = _Types.get()
    values = np.ascontiguousarray(values, dtype=np.float32)
    n, k = values.shape
    shape_f, names_f, buffer_f = (t.tensor.field(i) for i in range(3))
    fixed = t.fixed.get((n, k))
    if fixed is None:  # what depends on n and k alone: the same for most chunks
        fixed = (
            pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32)),
                                     pa.array(np.full(n, k, np.uint64)), type=shape_f.type),
            pa.nulls(n, names_f.type),
            pa.array(np.arange(0, n * k + 1, k, dtype=np.int32)),
            [None, pa.py_buffer(np.full(n, t.f32_code, np.int8)),
             pa.py_buffer(np.arange(n, dtype=np.int32))],
        )
        if len(t.fixed) > 64:
            t.fixed.clear()
        t.fixed[(n, k)] = fixed
    shape, names, f32_offsets, buffers = fixed
    union = buffer_f.type
    f32 = pa.ListArray.from_arrays(f32_offsets, pa.array(values.reshape(-1), type=pa.float32()),
                                   type=union.field(t.f32_index).type)
    children = list(t.union_children_empty)
    children[t.f32_index] = f32
    buffer = pa.Array.from_buffers(union, n, buffers, children=children)
    return pa.StructArray.from_arrays([shape, names, buffer], fields=[shape_f, names_f, buffer_f])


def vec2_array(xy: np.ndarray):
    import pyarrow as pa

    t = _Types.get()
    flat = pa.array(np.ascontiguousarray(xy, dtype=np.float32).reshape(-1), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, type=t.vec2)


def _offsets(lengths: np.ndarray) -> np.ndarray:
    out = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=out[1:])
    return out


def scalar_column(values: np.ndarray, width: int = 1):
    """Rows of `width` float64 scalars (several series in one entity when width > 1)."""
    import pyarrow as pa
    import rerun as rr

    values = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    n = len(values) // width
    return rr.ComponentColumn(
        _Types.get().scalars_descriptor, _Arrow(pa.array(values, type=pa.float64())),
        offsets=np.arange(0, n * width + 1, width, dtype=np.int32),
    )


def _timelines(**columns: np.ndarray):
    import rerun as rr

    return [rr.TimeColumn(name, sequence=np.asarray(v, dtype=np.int64))
            for name, v in columns.items()]


# -- reading ------------------------------------------------------------------------------


def _effective_keys(blocks, starts: list[int]) -> list[tuple[int, int]]:
    """(segment, seq) of the blocks each segment contributes: seq in [its start_seq, the
    next segment's) -- a later segment supersedes an earlier one (services.verify)."""
    kept = []
    for b in blocks:
        lo = starts[b.segment]
        hi = starts[b.segment + 1] if b.segment + 1 < len(starts) else math.inf
        if lo <= b.seq < hi:
            kept.append((b.segment, b.seq))
    return kept


# -- protobuf wire decoding -----------------------------------------------------------------
#
# A StepBlock is a handful of header varints and packed repeated columns. Reading the columns
# straight off the wire (floats are raw little-endian float32, bools one byte each, integers
# packed varints) is several times faster than protobuf objects -> numpy, and replay reads
# every block. Anything unexpected (an unpacked or repeated column, a bad length) falls back
# to the protobuf library, which also gives the error for a message that does not decode.

MAX_FIELD = 64


def _varint(data: bytes, pos: int, end: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise ValueError("truncated varint")
        b = data[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def _packed_varints(raw: np.ndarray, n: int, zigzag: bool) -> np.ndarray:
    """The n packed varints in `raw` (uint8) as int64, vectorised."""
    if len(raw) == n:  # every value fits one byte (the usual case)
        if n and raw.max() >= 0x80:
            raise ValueError("bad varints")
        u = raw.astype(np.uint64)
    else:
        ends = np.flatnonzero(raw < 0x80)
        if len(ends) != n or ends[-1] != len(raw) - 1:
            raise ValueError("bad varints")
        starts = np.empty(n, dtype=np.int64)
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
        lengths = ends - starts + 1
        if lengths.max() > 10:
            raise ValueError("bad varints")
        within = np.arange(len(raw)) - np.repeat(starts, lengths)
        parts = (raw & 0x7F).astype(np.uint64) << (7 * within).astype(np.uint64)
        u = np.add.reduceat(parts, starts)  # disjoint bits: the sum is their OR
    if zigzag:
        return (u >> np.uint64(1)).view(np.int64) ^ -(u & np.uint64(1)).view(np.int64)
    # (a negative int32 is written as 64-bit two's complement: the int64 view is right)
    return u.view(np.int64)


class _Wire:
    """One message's fields, read off the wire; ValueError: let protobuf decode it."""

    __slots__ = ("buf", "scalars", "fields")

    def __init__(self, data: bytes):
        self.buf = np.frombuffer(data, dtype=np.uint8)
        self.scalars: dict[int, int] = {}
        self.fields: dict[int, tuple[int, int]] = {}
        pos, end = 0, len(data)
        while pos < end:
            tag = data[pos]  # one byte for the fields up to 15, the usual case
            if tag < 0x80:
                pos += 1
            else:
                tag, pos = _varint(data, pos, end)
            number, wire = tag >> 3, tag & 7
            if number in self.scalars or number in self.fields:
                raise ValueError("a field occurs twice")
            if wire == 0:
                self.scalars[number], pos = _varint(data, pos, end)
            elif wire == 2:
                if pos + 1 < end and data[pos] < 0x80:  # lengths below 128
                    length = data[pos]
                    pos += 1
                elif pos + 2 < end and data[pos + 1] < 0x80:  # ... and below 16384
                    length = (data[pos] & 0x7F) | data[pos + 1] << 7
                    pos += 2
                else:
                    length, pos = _varint(data, pos, end)
                if pos + length > end:
                    raise ValueError("truncated field")
                self.fields[number] = (pos, length)
                pos += length
            else:  # an unpacked float column, or something this reader does not know
                raise ValueError("unexpected wire type")

    def ints(self, number: int, n: int, zigzag: bool = False) -> np.ndarray:
        return _packed_varints(self._bytes(number, None, n), n, zigzag)

    def bools(self, number: int, n: int) -> np.ndarray:
        raw = self._bytes(number, n, n)
        if n and raw.max() > 1:
            raise ValueError(f"field {number} is not packed bools")
        return raw.view(bool)

    def floats(self, number: int, n: int) -> np.ndarray:
        # a read-only view of the message (the columns are concatenated, so copied, later)
        return self._bytes(number, 4 * n, n).view("<f4")

    def _bytes(self, number: int, size: int | None, n: int) -> np.ndarray:
        where = self.fields.get(number)
        if where is None:
            if n:
                raise ValueError(f"field {number} missing")
            return np.zeros(0, dtype=np.uint8)
        start, length = where
        if size is not None and length != size:
            raise ValueError(f"field {number} holds {length} bytes, not {size}")
        return self.buf[start: start + length]


def _numbers(message) -> dict[str, int]:
    return {f.name: f.number for f in message.DESCRIPTOR.fields}


@dataclass
class Block:
    """The columns of one step block that replay uses (and its eval block, if any)."""

    seq: int
    episode: int
    greedy: bool
    first_step: int
    done: bool
    action: np.ndarray
    guided: np.ndarray
    random: np.ndarray
    x: np.ndarray
    y: np.ndarray
    task: np.ndarray
    q: np.ndarray  # (n, 6)
    tabled: np.ndarray
    t1: np.ndarray  # (tabled steps, 6)
    t2: np.ndarray
    global_first: int = 0  # the global step index of its first step
    score: np.ndarray | None = None  # E(s, a), float64; None without an eval block
    optimal: np.ndarray | None = None  # float64 0/1

    @property
    def steps(self) -> int:
        return len(self.action)


def decode_block(data: bytes) -> Block:
    """The replay columns of one StepBlock payload."""
    from asmq.schemas import asmq_v1_pb2 as pb

    f = _STEP_FIELDS or _STEP_FIELDS.update(_numbers(pb.StepBlock)) or _STEP_FIELDS
    try:
        w = _Wire(data)
        sc = w.scalars
        n = int(sc.get(f["steps"], 0))
        tabled = w.bools(f["tabled"], n)
        k = int(tabled.sum())
        return Block(
            seq=sc.get(f["seq"], 0), episode=sc.get(f["episode"], 0),
            greedy=bool(sc.get(f["greedy"], 0)), first_step=sc.get(f["first_step"], 0),
            done=bool(sc.get(f["episode_done"], 0)),
            action=w.ints(f["action"], n), guided=w.bools(f["guided"], n),
            random=w.bools(f["random"], n), x=w.ints(f["x"], n), y=w.ints(f["y"], n),
            task=w.ints(f["task"], n), q=w.floats(f["q"], 6 * n).reshape(n, 6), tabled=tabled,
            t1=w.floats(f["t1"], 6 * k).reshape(k, 6), t2=w.floats(f["t2"], 6 * k).reshape(k, 6),
        )
    except ValueError:
        pass
    try:
        m = pb.StepBlock.FromString(data)
    except Exception as exc:  # google.protobuf.message.DecodeError
        raise RecordingError(f"a step block does not decode ({exc})") from None
    n = m.steps
    block = Block(
        seq=m.seq, episode=m.episode, greedy=m.greedy, first_step=m.first_step,
        done=m.episode_done, action=np.array(m.action, dtype=np.int64),
        guided=np.array(m.guided, dtype=bool), random=np.array(m.random, dtype=bool),
        x=np.array(m.x, dtype=np.int64), y=np.array(m.y, dtype=np.int64),
        task=np.array(m.task, dtype=np.int64), q=np.array(m.q, dtype=np.float32),
        tabled=np.array(m.tabled, dtype=bool), t1=np.array(m.t1, dtype=np.float32),
        t2=np.array(m.t2, dtype=np.float32),
    )
    k = int(block.tabled.sum())
    sizes = (len(block.action), len(block.guided), len(block.random), len(block.x),
             len(block.y), len(block.task), len(block.tabled))
    if set(sizes) != {n} or block.q.size != 6 * n or block.t1.size != 6 * k or (
        block.t2.size != 6 * k
    ):
        raise RecordingError(f"step block {m.seq}: its columns do not hold {n} steps")
    block.q, block.t1, block.t2 = (a.reshape(-1, 6) for a in (block.q, block.t1, block.t2))
    return block


def decode_eval(data: bytes) -> tuple[int, int, np.ndarray, np.ndarray] | None:
    """(seq, steps, E(s, a), optimal mask) of one EvalStepBlock payload; None if it is
    inconsistent (the steps it scores then go without E)."""
    from asmq.schemas import asmq_v1_pb2 as pb

    f = _EVAL_FIELDS or _EVAL_FIELDS.update(_numbers(pb.EvalStepBlock)) or _EVAL_FIELDS
    try:
        w = _Wire(data)
        n = w.scalars.get(f["steps"], 0)
        return (w.scalars.get(f["seq"], 0), n, w.ints(f["score"], n, zigzag=True),
                w.ints(f["optimal_mask"], n))
    except ValueError:
        pass
    try:
        e = pb.EvalStepBlock.FromString(data)
    except Exception as exc:
        raise RecordingError(f"an eval block does not decode ({exc})") from None
    if len(e.score) != e.steps or len(e.optimal_mask) != e.steps:
        return None
    return (e.seq, e.steps, np.array(e.score, dtype=np.int64),
            np.array(e.optimal_mask, dtype=np.int64))


_STEP_FIELDS: dict[str, int] = {}
_EVAL_FIELDS: dict[str, int] = {}

PENDING_BLOCKS = 64  # eval blocks read ahead of their step blocks, at most


class RunReader:
    """One run's recording, read block by block with its eval blocks alongside."""

    def __init__(self, rec: Recording):
        self.rec = rec
        starts = [f.config.start_seq for f in rec.files]
        keys = _effective_keys(rec.steps, starts)
        sizes = {(b.segment, b.seq): b.steps for b in rec.steps}
        self.offsets: dict[tuple[int, int], int] = {}
        total = 0
        for k in keys:
            self.offsets[k] = total
            total += sizes[k]
        self.total_steps = total
        self.eval_keys = set(_effective_keys(rec.eval_steps, starts))
        # the global index of each episode's first step, for the per-episode rows
        self.episode_first: dict[tuple[int, bool], int] = {}
        for b in rec.steps:
            k = (b.segment, b.seq)
            if k in self.offsets:
                self.episode_first.setdefault((b.episode, b.greedy), self.offsets[k])

    def blocks(self) -> Iterator[Block]:
        """The effective step blocks in order, each with its eval block's columns.

        The evaluator can lag the trainer by any number of blocks, so the eval blocks are
        read by a second reader over the same files, advanced in step with the first:
        memory holds one block at a time whatever the lag."""
        evals = self.rec.iter_raw("/eval/steps")
        early: dict[tuple[int, int], tuple] = {}  # eval blocks read past the step reader
        exhausted = False
        for raw in self.rec.iter_raw("/steps"):
            block = decode_block(raw.data)
            key = (raw.segment, block.seq)
            if key not in self.offsets:
                continue  # superseded by a later segment
            block.global_first = self.offsets[key]
            ev = early.pop(key, None)
            while ev is None and not exhausted and key in self.eval_keys:
                try:
                    e_raw = next(evals)
                except StopIteration:
                    exhausted = True
                    break
                e = decode_eval(e_raw.data)
                if e is None:
                    continue
                e_key = (e_raw.segment, e[0])
                if e_key == key:
                    ev = e
                elif e_key > key and e_key in self.eval_keys:
                    early[e_key] = e  # (its step block is missing, or comes out of order)
                    if len(early) >= PENDING_BLOCKS:
                        break
            for stale in [k for k in early if k < key]:
                del early[stale]
            if ev is not None:
                _attach(block, ev)
            yield block


def _attach(block: Block, ev) -> None:
    _, n, score, mask = ev
    if n == block.steps:
        block.score = score.astype(np.float64)
        block.optimal = ((mask >> block.action) & 1).astype(np.float64)


def _latest(messages, key=lambda m: (m.episode, m.greedy)):
    """One message per (episode, greedy), the last one read (a later segment wins)."""
    out = {}
    for m in messages:
        out[key(m)] = m
    return [out[k] for k in sorted(out)]


# -- logging ------------------------------------------------------------------------------


@dataclass
class Stats:
    runs: list[str] = field(default_factory=list)
    steps: int = 0  # steps read
    step_rows: int = 0  # steps logged with per-step rows
    episodes: int = 0
    greedy_episodes: int = 0
    truncated: list[Path] = field(default_factory=list)
    seconds: float = 0.0
    bytes: int = 0
    modes: dict[str, str] = field(default_factory=dict)


class _Rows:
    """The per-step columns of a run of consecutive blocks, concatenated."""

    def __init__(self, blocks: list[Block]):
        cat = np.concatenate
        self.blocks = blocks
        self.step = cat([b.global_first + np.arange(b.steps) for b in blocks])
        self.episode = cat([np.full(b.steps, b.episode) for b in blocks])
        self.episode_step = cat([b.first_step + np.arange(b.steps) for b in blocks])
        self.n = len(self.step)

    def times(self, idx=None):
        if idx is None:
            return _timelines(step=self.step, episode=self.episode,
                              episode_step=self.episode_step)
        return _timelines(step=self.step[idx], episode=self.episode[idx],
                          episode_step=self.episode_step[idx])

    def column(self, name: str) -> np.ndarray:
        return np.concatenate([getattr(b, name) for b in self.blocks])

    def optional(self, name: str) -> np.ndarray:
        return np.concatenate([
            getattr(b, name) if getattr(b, name) is not None else np.full(b.steps, np.nan)
            for b in self.blocks
        ])


def _rows_equal(values: np.ndarray) -> np.ndarray:
    """Whether each row of a (n, 6) float32 array is bitwise the row before (n - 1)."""
    words = np.ascontiguousarray(values, dtype=np.float32).view(np.uint64)  # (n, 3)
    same = words[1:, 0] == words[:-1, 0]
    same &= words[1:, 1] == words[:-1, 1]
    same &= words[1:, 2] == words[:-1, 2]
    return same


def _expand(values: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Rows for the present steps -> one row per step (zeros where absent)."""
    if len(values) == len(present):
        return values
    out = np.zeros((len(present), values.shape[1]), dtype=values.dtype)
    out[present] = values
    return out


class _StepBuffer:
    """Per-step rows of one run: the bar charts in chunks of about BAR_ROWS rows (`rerun
    rrd verify` slows down with BarChart chunk size), the scalars and the UAV's point in
    chunks of about SERIES_ROWS (fewer, bigger chunks are cheaper to write and to load)."""

    def __init__(self, rr_rec, base: str):
        self.rec = rr_rec
        self.base = base
        self.bars: list[Block] = []
        self.bar_rows = 0
        self.series: list[Block] = []
        self.series_rows = 0
        self.last: dict[str, tuple[bool, np.ndarray | None]] = {}  # each chart's last row

    def add(self, block: Block) -> None:
        self.bars.append(block)
        self.bar_rows += block.steps
        self.series.append(block)
        self.series_rows += block.steps
        if self.bar_rows >= BAR_ROWS:
            self.flush_bars()
        if self.series_rows >= SERIES_ROWS:
            self.flush_series()

    def flush(self) -> None:
        self.flush_bars()
        self.flush_series()

    def flush_bars(self) -> None:
        if not self.bars:
            return
        import rerun as rr

        rows, self.bars, self.bar_rows = _Rows(self.bars), [], 0
        send, base, t = self.rec.send_columns, self.base, _Types.get()
        tabled = rows.column("tabled")
        q = rows.column("q")
        for name, present, values in (
            ("q", np.ones(rows.n, dtype=bool), q),
            ("t1", tabled, _expand(rows.column("t1"), tabled)),
            ("t2", tabled, _expand(rows.column("t2"), tabled)),
        ):
            # A bar chart shows the latest row at the time cursor, so a row is logged only
            # where the chart changes: Q(s, .) is all zeros on every unguided step, T1/T2 are
            # absent on every guided one (an empty row clears the chart there).
            changed = np.empty(rows.n, dtype=bool)
            last_present, last = self.last.get(name, (False, None))
            changed[0] = present[0] != last_present or (
                present[0] and not np.array_equal(values[0], last))
            same = _rows_equal(values)  # (bitwise: -0.0 and 0.0 differ, NaN equals NaN)
            changed[1:] = (present[1:] != present[:-1]) | (present[1:] & ~same)
            self.last[name] = (bool(present[-1]), values[-1].copy())
            if not changed.any():
                continue
            idx = np.flatnonzero(changed)
            shown = present[idx]
            send(f"{base}/steps/{name}", rows.times(idx),
                 [rr.ComponentColumn(t.tensor_descriptor,
                                     _Arrow(tensor_array(values[idx[shown]])),
                                     offsets=_offsets(shown.astype(np.int32)))], strict=True)

    def flush_series(self) -> None:
        if not self.series:
            return
        import pyarrow as pa
        import rerun as rr

        rows, self.series, self.series_rows = _Rows(self.series), [], 0
        send, base, t = self.rec.send_columns, self.base, _Types.get()
        n = rows.n
        times = rows.times()
        flags = np.empty((n, 3))
        flags[:, 0] = rows.column("guided")
        flags[:, 1] = rows.column("random")
        flags[:, 2] = rows.optional("optimal")
        send(f"{base}/steps/flags", times, [scalar_column(flags, 3)], strict=True)
        send(f"{base}/steps/score", times, [scalar_column(rows.optional("score"))],
             strict=True)
        xy = np.empty((n, 2), dtype=np.float32)
        xy[:, 0] = rows.column("x")
        xy[:, 1] = rows.column("y")
        xy[:, 1] *= -1
        ones = np.arange(n + 1, dtype=np.int32)
        action = pa.array(rows.column("action").astype(np.uint16), type=pa.uint16())
        send(f"{base}/map/uav", times,
             [rr.ComponentColumn(t.positions_descriptor, _Arrow(vec2_array(xy)), offsets=ones),
              rr.ComponentColumn(t.class_ids_descriptor, _Arrow(action), offsets=ones)],
             strict=True)


class _TaskMarks:
    """`map/task`: the current task's field, one row wherever the task changes."""

    def __init__(self, rr_rec, base: str, fields: np.ndarray):
        self.rec = rr_rec
        self.base = base
        self.fields = fields  # (tasks, 2): (right, -forward)
        self.last: tuple[int, bool, int] | None = None
        self.pending: list[tuple[int, int, int, int]] = []  # (step, episode, ep_step, task)

    def add(self, block: Block) -> None:
        task = block.task
        change = np.empty(len(task), dtype=bool)
        change[1:] = task[1:] != task[:-1]
        change[0] = self.last != (block.episode, block.greedy, int(task[0]))
        for i in np.flatnonzero(change):
            self.pending.append((block.global_first + int(i), block.episode,
                                 block.first_step + int(i), int(task[i])))
        self.last = (block.episode, block.greedy, int(task[-1]))
        if len(self.pending) >= CHUNK_ROWS:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        import rerun as rr

        rows = np.array(self.pending, dtype=np.int64)
        self.pending = []
        tasks = rows[:, 3]
        valid = tasks < len(self.fields)  # task == len(tasks): every task done, no field
        xy = self.fields[tasks[valid]]
        self.rec.send_columns(
            f"{self.base}/map/task",
            _timelines(step=rows[:, 0], episode=rows[:, 1], episode_step=rows[:, 2]),
            [rr.ComponentColumn(_Types.get().positions_descriptor, _Arrow(vec2_array(xy)),
                                offsets=_offsets(valid.astype(np.int32)))],
        )


class _EpisodeMap:
    """Each episode's path, sprays and recharges; sent as columns, one row per episode,
    every MAP_EPISODES episodes (or MAP_POINTS points)."""

    def __init__(self, rr_rec, base: str):
        self.rec = rr_rec
        self.base = base
        self.key: tuple[int, bool] | None = None
        self.first = 0
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        # per prefix ("" or "greedy_"): finished episodes waiting to be sent
        self.done: dict[str, list[tuple]] = {"": [], "greedy_": []}
        self.points = 0

    def add(self, block: Block) -> None:
        key = (block.episode, block.greedy)
        if key != self.key:
            self.end_episode()
            self.key, self.first = key, block.global_first
        self.parts.append((block.x, block.y, block.action))
        if block.done:
            self.end_episode()

    def end_episode(self) -> None:
        if self.key is None or not self.parts:
            self.key, self.parts = None, []
            return
        (episode, greedy), parts = self.key, self.parts
        self.key, self.parts = None, []
        if len(parts) == 1:
            x, y, action = parts[0]
        else:
            x, y, action = (np.concatenate([p[i] for p in parts]) for i in range(3))
        # drop repeats (sprays, moves into a wall), break the path where it jumps to base
        keep = np.ones(len(x), dtype=bool)
        keep[1:] = (x[1:] != x[:-1]) | (y[1:] != y[:-1])
        px, py = x[keep], y[keep]
        starts = np.flatnonzero(np.abs(np.diff(px)) + np.abs(np.diff(py)) > 1) + 1
        lengths = np.diff(np.concatenate(([0], starts, [len(px)])))
        long = lengths > 1  # a strip of one point draws nothing
        if not long.all():
            drop = np.repeat(~long, lengths)
            px, py, lengths = px[~drop], py[~drop], lengths[long]
        span = int(max(x.max(initial=0), y.max(initial=0))) + 1
        marks = []
        for act in (4, 5):  # sprays, recharges: each place once
            at = action == act
            keys = np.unique(x[at] * span + y[at]) if at.any() else np.zeros(0, np.int64)
            marks.append(np.stack([keys // span, keys % span], axis=1))
        self.done["greedy_" if greedy else ""].append(
            (episode, self.first, np.stack([px, py], axis=1), lengths, marks[0], marks[1]))
        self.points += len(px)
        if sum(len(v) for v in self.done.values()) >= MAP_EPISODES or self.points >= MAP_POINTS:
            self.flush()

    def flush(self) -> None:
        import pyarrow as pa
        import rerun as rr

        t = _Types.get()
        for prefix, rows in self.done.items():
            if not rows:
                continue
            times = _timelines(episode=[r[0] for r in rows], step=[r[1] for r in rows])

            def points(arrays):
                xy = np.concatenate(arrays).astype(np.float32)
                xy[:, 1] *= -1  # forward is drawn up
                return vec2_array(xy)

            lengths = [r[3] for r in rows]
            strips = pa.ListArray.from_arrays(
                pa.array(_offsets(np.concatenate(lengths))), points([r[2] for r in rows]),
                type=t.strip2)
            self.rec.send_columns(
                f"{self.base}/map/{prefix}path", times,
                [rr.ComponentColumn(t.strips_descriptor, _Arrow(strips),
                                    offsets=_offsets(np.array([len(v) for v in lengths])))],
                strict=True)
            for i, name in ((4, "sprays"), (5, "recharges")):
                self.rec.send_columns(
                    f"{self.base}/map/{prefix}{name}", times,
                    [rr.ComponentColumn(t.positions_descriptor, _Arrow(points([r[i] for r in rows])),
                                        offsets=_offsets(np.array([len(r[i]) for r in rows])))],
                    strict=True)
            rows.clear()
        self.points = 0

    def finish(self) -> None:
        self.end_episode()
        self.flush()


def _log_step_styles(rr_rec, base: str) -> None:
    """Names and colours of the per-step entities."""
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    log(f"{base}/steps/flags", rr.SeriesLines(
        colors=[(52, 168, 83), (251, 140, 0), (156, 39, 176)],
        names=["guided", "random", "optimal"]), static=True)
    log(f"{base}/steps/score", rr.SeriesPoints(colors=(31, 119, 180), names="E(s, a)",
                                               markers="circle", marker_sizes=2.0), static=True)
    for name, c in (("q", Q_COLOR), ("t1", T1_COLOR), ("t2", T2_COLOR)):
        log(f"{base}/steps/{name}",
            [rr.components.ColorBatch([c]).described(rr.BarChart.descriptor_color())],
            static=True)
    # the UAV's point carries the action taken there as its class: labelled and coloured
    log(f"{base}/map", rr.AnnotationContext([
        rr.ClassDescription(info=(k, name, color))
        for k, (name, color) in enumerate(zip(
            ("forward", "back", "left", "right", "spray", "recharge"), ACTION_COLORS))
    ]), static=True)
    log(f"{base}/map/uav", rr.Points2D.from_fields(
        radii=rr.Radius.ui_points(6.0), show_labels=True), static=True)


def _log_static(rr_rec, base: str, run: str, color, dataset: dict | None,
                per_step: bool = True) -> np.ndarray:
    """Styles, names and the static map; returns the fields as map positions."""
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    for _, name, label in SCORE_SERIES + LEARNER_SERIES:
        log(f"{base}/episodes/{name}", rr.SeriesLines(colors=color, names=f"{run} {label}"),
            static=True)
    greedy_color = tuple(int(c * 0.55) for c in color)  # a darker shade of the run's colour
    for name in GREEDY_SERIES:
        label = dict((n, lab) for _, n, lab in SCORE_SERIES)[name]
        log(f"{base}/greedy/{name}",
            rr.SeriesPoints(colors=greedy_color, markers="diamond", marker_sizes=5.0,
                            names=f"{run} greedy {label}"),
            static=True)
    if per_step:
        _log_step_styles(rr_rec, base)
    log(f"{base}/map/task", rr.Points2D.from_fields(
        colors=(255, 193, 7), radii=rr.Radius.ui_points(12.0)), static=True)
    for prefix, path_color, width in (("", PATH_COLOR, 1.0), ("greedy_", GREEDY_PATH_COLOR, 2.0)):
        log(f"{base}/map/{prefix}path", rr.LineStrips2D.from_fields(
            colors=path_color, radii=rr.Radius.ui_points(width)), static=True)
        log(f"{base}/map/{prefix}sprays", rr.Points2D.from_fields(
            colors=SPRAY_COLOR, radii=rr.Radius.ui_points(5.0)), static=True)
        log(f"{base}/map/{prefix}recharges", rr.Points2D.from_fields(
            colors=RECHARGE_COLOR, radii=rr.Radius.ui_points(4.0)), static=True)
    log(f"{base}/map/base", rr.Points2D([[0.0, 0.0]], colors=(0, 0, 0), labels="base",
                                        radii=rr.Radius.ui_points(8.0)), static=True)
    tasks = (dataset or {}).get("tasks") or []
    fields = np.array([[t.get("right", 0), -t.get("forward", 0)] for t in tasks],
                      dtype=np.float32).reshape(-1, 2)
    if len(fields):
        labels = [f"{k}" for k in range(len(tasks))]  # task k, in the dataset's order
        log(f"{base}/map/fields", rr.Points2D(fields, labels=labels, colors=(120, 144, 156),
                                              radii=rr.Radius.ui_points(7.0)), static=True)
    return fields


def _log_episodes(rr_rec, base: str, reader: RunReader, stats: Stats) -> None:
    """The per-episode series, each as one column per entity."""
    rec = reader.rec
    scores = _latest(rec.scores)
    learners = _latest(rec.episodes)

    def first_step(m):
        return reader.episode_first.get((m.episode, m.greedy), 0)

    def send(path, msgs, attr):
        for lo in range(0, len(msgs), CHUNK_ROWS):
            part = msgs[lo: lo + CHUNK_ROWS]
            rr_rec.send_columns(
                path,
                _timelines(episode=[m.episode for m in part], step=[first_step(m) for m in part]),
                [scalar_column(np.array([getattr(m, attr) for m in part], dtype=np.float64))],
            )

    learning = [m for m in scores if not m.greedy]
    greedy = [m for m in scores if m.greedy]
    for attr, name, _ in SCORE_SERIES:
        send(f"{base}/episodes/{name}", learning, attr)
    for attr in GREEDY_SERIES:
        send(f"{base}/greedy/{attr}", greedy, attr)
    learner_rows = [m for m in learners if not m.greedy]
    for attr, name, _ in LEARNER_SERIES:
        send(f"{base}/episodes/{name}", learner_rows, attr)
    stats.episodes += len({m.episode for m in learning} | {m.episode for m in learner_rows})
    stats.greedy_episodes += len(greedy)


def _step_mode(mode: str, total_steps: int) -> str:
    if mode == "auto":
        return "all" if total_steps <= AUTO_ALL_STEPS else "greedy"
    return mode


def _map_bounds(dataset: dict | None):
    """The map's visual bounds: the base and every field, with a margin."""
    import rerun.blueprint as rrb

    tasks = (dataset or {}).get("tasks") or []
    right = max([t.get("right", 0) for t in tasks] + [1])
    forward = max([t.get("forward", 0) for t in tasks] + [1])
    return rrb.VisualBounds2D(x_range=[-1.5, right + 1.5], y_range=[-forward - 1.5, 1.5])


def build_blueprint(bases: list[tuple[str, str]], datasets: list[dict | None] | None = None):
    """The layout: per-episode curves of every run on the left, then per run its map, its
    Q / T1 / T2 bar charts and its per-step plot. Time panel on the `episode` timeline."""
    import rerun.blueprint as rrb

    datasets = datasets or [None] * len(bases)

    def contents(pairs):
        return [f"+ /{base}/{sub}/{name}" for _, base in bases for sub, name in pairs]

    everything = [rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(),
                                       end=rrb.TimeRangeBoundary.infinite())
                  for t in ("episode", "step")]
    curves = rrb.Grid(
        *[rrb.TimeSeriesView(name=title, origin="/", contents=contents(pairs),
                             time_ranges=everything,
                             axis_x=rrb.TimeAxis(view_range=rrb.TimeRange(
                                 start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.infinite())),
                             plot_legend=rrb.PlotLegend(corner="LeftTop"))
          for title, pairs in EPISODE_VIEWS],
        grid_columns=2, name="Per episode",
    )
    window = [
        rrb.VisibleTimeRange("step", start=rrb.TimeRangeBoundary.cursor_relative(
            seq=-STEP_WINDOW), end=rrb.TimeRangeBoundary.cursor_relative(seq=STEP_WINDOW)),
        rrb.VisibleTimeRange("episode_step", start=rrb.TimeRangeBoundary.cursor_relative(
            seq=-STEP_WINDOW), end=rrb.TimeRangeBoundary.cursor_relative(seq=STEP_WINDOW)),
        rrb.VisibleTimeRange("episode", start=rrb.TimeRangeBoundary.cursor_relative(),
                             end=rrb.TimeRangeBoundary.cursor_relative()),
    ]
    # the per-step plots show a window around the time cursor, on their own x axis (the
    # per-episode curves share theirs)
    per_step = dict(time_ranges=window, axis_x=rrb.TimeAxis(link="Independent"),
                    plot_legend=rrb.PlotLegend(corner="LeftTop"))
    columns = []
    for (run, base), dataset in zip(bases, datasets):
        columns.append(rrb.Vertical(
            rrb.Spatial2DView(name=f"{run}: field map", origin=f"/{base}/map",
                              visual_bounds=_map_bounds(dataset)),
            rrb.BarChartView(name=f"{run}: Q(s, ·) f b l r p e",
                             contents=[f"+ /{base}/steps/q"]),
            rrb.Horizontal(
                rrb.BarChartView(name=f"{run}: T1 (S_ene)", contents=[f"+ /{base}/steps/t1"]),
                rrb.BarChartView(name=f"{run}: T2 (S_pos)", contents=[f"+ /{base}/steps/t2"]),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name=f"{run}: E(s, a) per step",
                                   contents=[f"+ /{base}/steps/score"], **per_step),
                rrb.TimeSeriesView(name=f"{run}: guided / random / optimal",
                                   contents=[f"+ /{base}/steps/flags"], **per_step),
            ),
            row_shares=[3, 2, 2, 2],
            name=run,
        ))
    right = columns[0] if len(columns) == 1 else (
        rrb.Horizontal(*columns, name="Runs") if len(columns) <= 3 else rrb.Tabs(*columns,
                                                                               name="Runs"))
    return rrb.Blueprint(
        rrb.Horizontal(curves, right, column_shares=[2, 3 if len(columns) > 1 else 2]),
        rrb.TimePanel(timeline="episode"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )


def _run_names(recordings: list[Recording]) -> list[str]:
    """Each run's name in the entity tree: its id, with anything but letters, digits and
    `_.-` as `_`, and `-2`, `-3`, ... for a name taken already."""
    names, used = [], set()
    for rec in recordings:
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", rec.run_id or "run")
        k, candidate = 1, name
        while candidate in used:
            k += 1
            candidate = f"{name}-{k}"
        used.add(candidate)
        names.append(candidate)
    return names


def replay(runs: list[list[Path]] | list[Recording], out: str | Path, steps: str = "auto",
           recordings: list[Recording] | None = None) -> Stats:
    """Write the .rrd of some runs (each a list of segment paths). Returns the figures."""
    import rerun as rr

    started = time.perf_counter()
    if recordings is None:
        recordings = [r if isinstance(r, Recording) else read_recording(r) for r in runs]
    out = Path(out)
    stats = Stats()
    names = _run_names(recordings)
    bases = [(name, f"runs/{name}") for name in names]
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    rr_rec = rr.RecordingStream("asmq", recording_id=str(uuid.uuid4()), send_properties=True)
    rr_rec.set_log_time_enabled(False)
    rr_rec.set_log_tick_enabled(False)
    datasets = [rec.dataset() for rec in recordings]
    rr_rec.save(tmp, default_blueprint=build_blueprint(bases, datasets))
    try:
        rr_rec.send_recording_name("asmq replay: " + ", ".join(names))
        for rec, name, (_, base), dataset in zip(recordings, names, bases, datasets):
            stats.runs.append(name)
            stats.truncated += rec.truncated
            reader = RunReader(rec)
            mode = _step_mode(steps, reader.total_steps)
            stats.modes[name] = mode
            color = RUN_COLORS[(len(stats.runs) - 1) % len(RUN_COLORS)]
            fields = _log_static(rr_rec, base, name, color, dataset,
                                 per_step=mode != "none")
            _log_episodes(rr_rec, base, reader, stats)
            buffer = _StepBuffer(rr_rec, base)
            marks = _TaskMarks(rr_rec, base, fields)
            maps = _EpisodeMap(rr_rec, base)
            unflushed = 0
            for block in reader.blocks():
                stats.steps += block.steps
                marks.add(block)
                maps.add(block)
                if mode == "all" or (mode == "greedy" and block.greedy):
                    buffer.add(block)
                    stats.step_rows += block.steps
                    unflushed += block.steps
                    if unflushed >= FLUSH_STEPS:
                        # wait for the file writer now and then, so that what it has yet to
                        # write stays bounded when it falls behind
                        rr_rec.flush()
                        unflushed = 0
            buffer.flush()
            marks.flush()
            maps.finish()
        rr_rec.flush()
        rr_rec.disconnect()
        os.replace(tmp, out)
    except BaseException:
        try:
            rr_rec.disconnect()
        finally:
            tmp.unlink(missing_ok=True)
        raise
    stats.seconds = time.perf_counter() - started
    stats.bytes = out.stat().st_size
    return stats


# -- the command --------------------------------------------------------------------------


def _rerun_command() -> list[str]:
    return [sys.executable, "-m", "rerun_cli"]


def cmd_replay(args) -> int:
    from asmq.services.cli.common import UsageError
    from asmq.services.recording.segments import format_size

    if args.port is not None and not args.serve_web:
        raise UsageError("--port goes with --serve-web")
    if args.port is not None and not 1 <= args.port <= 65534:
        raise UsageError(f"--port must be in 1..65534, got {args.port}")
    runs = group_runs(args.files)
    inputs = [p for run in runs for p in run]
    out = Path(args.output) if args.output else default_output(args.files[0])
    _check_output(out, inputs)
    recordings = []
    try:
        for paths in runs:
            recordings.append(read_recording(paths))
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    try:
        stats = replay(runs, out, steps=args.steps, recordings=recordings)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    if not args.quiet:
        for path in stats.truncated:
            print(f"note: {path} is truncated (its writer was killed); replayed up to there",
                  file=sys.stderr)
        chosen = set(stats.modes.values())
        modes = chosen.pop() if len(chosen) == 1 else ", ".join(
            f"{run} {m}" for run, m in stats.modes.items())
        print(
            f"wrote {out} ({format_size(stats.bytes)}): {len(stats.runs)} "
            f"run{'s' if len(stats.runs) != 1 else ''}, {stats.steps:,} steps "
            f"({stats.step_rows:,} with per-step rows: {modes}), "
            f"{stats.episodes:,} episodes (+{stats.greedy_episodes} greedy), "
            f"{stats.steps / max(stats.seconds, 1e-9):,.0f} steps/s"
        )
    if args.spawn:
        # the viewer's own gRPC server listens on 127.0.0.1 only
        viewer = subprocess.Popen([*_rerun_command(), "--bind", "127.0.0.1", str(out)],
                                  start_new_session=True, stdin=subprocess.DEVNULL)
        if not args.quiet:
            print(f"viewer started (pid {viewer.pid})")
        return 0
    if args.serve_web:
        return serve_web(out, args.port or DEFAULT_WEB_PORT, quiet=args.quiet)
    return 0


def serve_web(path: Path, port: int, quiet: bool = False) -> int:
    """Serve `path` in the web viewer on 127.0.0.1:port (gRPC on port + 1) until Ctrl-C."""
    from urllib.parse import quote

    grpc = port + 1
    # the server drops the oldest data beyond its memory limit (1 GiB by default)
    limit_mib = max(1024, 4 * (path.stat().st_size >> 20))
    cmd = [*_rerun_command(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
           str(port), "--port", str(grpc), "--server-memory-limit", f"{limit_mib}MiB",
           str(path)]
    if not quiet:
        url = quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        print(f"web viewer: http://127.0.0.1:{port}/?url={url} (Ctrl-C to stop)", flush=True)
    server = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
    try:
        return server.wait()
    except KeyboardInterrupt:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
        return 0
