"""Step records <-> protobuf messages, fast enough for millions of steps a second.

A packed repeated protobuf field is, on the wire, a tag, a length and the values back to
back: raw little-endian floats for `float`, varints for `uint32` / `int32`, zigzag
varints for `sint32`, one byte each for `bool`. So a column is encoded here in one go
(numpy for floats and bools, a compiled varint loop for integers) and the block message is
the protobuf-serialised scalar header followed by those column fields: the result is an
ordinary `asmq.v1.StepBlock` that any protobuf reader (Foxglove, Rerun, ours) parses.

Decoding is the same idea backwards, and this module holds the one wire decoder of the
project: `decode_step_block` reads the columns straight off the wire (`Wire`: floats as raw
little-endian float32; the packed varint and bool columns by one compiled pass, `unpack_varints`,
straight into the bytes of `STEP_DTYPE` records, from the field table
`asmq.records.STEP_FIELDS`). A value that its record field cannot hold (a uint32 task
of 70,000 in an int16) is an error, never a silent wrap. Anything unexpected (an unpacked
or repeated column, a bad length) falls back to the protobuf library, which also gives the
error for a message that does not decode.
"""

from __future__ import annotations

import functools
import sys
import threading

import numba
import numpy as np
from numba import literal_unroll

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)
from asmq.records import FLOAT_WIRES, STEP_DTYPE, STEP_FIELDS, VARINT_FIELDS, StepField
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.wire import (
    BlockHeader,
    Wire,
    block_header,
    put_column,
    put_uvarint,
    unpack_varints,
)

# The integer and bool columns, as packed varints (a packed bool is one byte 0/1, the same
# as a varint), from the one field table of the step record.
STEP_COLUMNS = tuple((f.name, f.name, f.wire) for f in VARINT_FIELDS)
_FIELD_NUMBER = {f.name: f.number for f in pb.StepBlock.DESCRIPTOR.fields}


_STEP_NUMBERS = np.array([_FIELD_NUMBER[proto] for _, proto, _ in STEP_COLUMNS])
_STEP_ZIGZAG = np.array([kind == "sint32" for _, _, kind in STEP_COLUMNS])


def encode_step_block(records: np.ndarray, seq: int, episode: int, greedy: bool,
                      first_step: int, episode_done: bool, first_unix_ns: int = 0,
                      last_unix_ns: int = 0) -> bytes:
    """One `StepBlock` from consecutive step records of one episode (the times: when the
    trainer started and finished the block, on the run's clock): the protobuf header,
    then every column written by one compiled pass (`_columns`), one copy out."""
    header = pb.StepBlock(seq=seq, episode=episode, greedy=greedy, first_step=first_step,
                          episode_done=episode_done, steps=len(records),
                          first_unix_ns=first_unix_ns,
                          last_unix_ns=last_unix_ns).SerializeToString()
    if records.dtype != STEP_DTYPE:
        raise TypeError(f"step records ({STEP_DTYPE.itemsize}-byte STEP_DTYPE) only, "
                        f"not {records.dtype}")
    n = len(records)
    columns = np.empty((len(STEP_COLUMNS), n), dtype=np.int32)  # every record field fits
    q, t1, t2 = (np.empty((n, 6), dtype=np.float32) for _ in range(3))
    if n:
        _gather(records, columns, q, t1, t2)
    q, t1, t2 = q.view(np.uint32), t1.view(np.uint32), t2.view(np.uint32)  # the floats' bits
    out = _scratch(len(header) + n * _MAX_STEP_BYTES + 16 * (len(STEP_COLUMNS) + 4))
    out[: len(header)] = np.frombuffer(header, dtype=np.uint8)
    size = _columns(columns, _STEP_NUMBERS, _STEP_ZIGZAG, _GUIDED_ROW, q, _bytes(q), t1,
                    _bytes(t1), t2, _bytes(t2), np.empty(n, dtype=np.uint8), _FLOAT_NUMBERS,
                    out, len(header))
    return out[:size].tobytes()


_FLOAT_NUMBERS = np.array([_FIELD_NUMBER[name]
                           for name in ("q", "tabled", "t1", "t2", "t2_zero")])
_GUIDED_ROW = [name for name, _, _ in STEP_COLUMNS].index("guided")
# At most: 10 bytes per varint (a negative int32), 6 floats each of q, t1, t2, two flags.
_MAX_STEP_BYTES = 10 * len(STEP_COLUMNS) + 3 * 24 + 2
_local = threading.local()
if sys.byteorder != "little":  # the wire's floats are little-endian, as memory is here
    raise ImportError("asmq.schemas.codec writes floats as they lie in memory: little-endian only")


def _scratch(size: int) -> np.ndarray:
    """This thread's output buffer, grown as needed (the result is copied out of it)."""
    buf = getattr(_local, "buf", None)
    if buf is None or len(buf) < size:
        buf = _local.buf = np.empty(max(size, 1 << 16), dtype=np.uint8)
    return buf


_COLUMN_NAMES = tuple(name for name, _, _ in STEP_COLUMNS)


@numba.njit(cache=True, _nrt=False)
def _gather(records, columns, q, t1, t2):
    """The records' varint fields into int32 columns (STEP_COLUMNS order) and their
    three tables into float32[n, 6] each, in one pass over the records: each ~120-byte
    record is read once (20 numpy casts, one per field, read every record 20 times and
    cost ~2.5x as much). The floats are moved, not computed on: their bits stay."""
    for i in range(len(records)):
        record = records[i]
        c = 0
        for name in literal_unroll(_COLUMN_NAMES):
            columns[c, i] = record[name]
            c += 1
        for j in range(6):
            q[i, j] = record["q"][j]
            t1[i, j] = record["t1"][j]
            t2[i, j] = record["t2"][j]


def _bytes(bits: np.ndarray) -> np.ndarray:
    """A table's bits as bytes, step after step: its wire form (little-endian)."""
    return bits.view(np.uint8).reshape(-1)


@numba.njit(cache=True, inline="always")
def _put_tables(out, pos, number, table, rows, flags):
    """The float field `number` of `rows` steps, from a table's bytes (uint8[n * 24]), at
    out[pos:]: every step's if `rows` is n, else those whose flag (flags[i]) is set."""
    n = len(table) // 24
    pos = put_uvarint(out, pos, np.uint64(number << 3 | 2))
    pos = put_uvarint(out, pos, np.uint64(24 * rows))
    body = out[pos : pos + 24 * rows]  # indexed from 0: no wraparound checks, so vectorised
    if rows == n:
        for k in range(24 * n):
            body[k] = table[k]
        return pos + 24 * n
    k = 0
    for i in range(n):
        if flags[i]:
            row = table[24 * i : 24 * i + 24]
            for j in range(24):
                body[k + j] = row[j]
            k += 24
    return pos + k


@numba.njit(cache=True, _nrt=False)
def _columns(columns, numbers, zigzag, guided_row, q_bits, q, t1_bits, t1, t2_bits, t2,
             t2_rows, float_numbers, out, pos):
    """The StepBlock fields of a block from out[pos]: the varint columns (int32[c, n]),
    then q (only the guided steps, the others' Q being 0; every step's if one of the others
    has a value that is not +0), tabled, t1 (only the tabled steps), t2_zero (the tabled
    steps whose T2 is +0 for every action) and t2 (the other tabled steps), from the
    tables' bits (uint32[n, 6]) and bytes (uint8[n * 24]); t2_rows: n bytes of scratch. A
    field with no values is left out, as protobuf leaves out an empty packed field."""
    n_cols, n = columns.shape
    if n == 0:
        return pos
    for c in range(n_cols):
        pos = put_column(out, pos, numbers[c], columns[c], zigzag[c])
    guided = columns[guided_row]
    n_guided = 0
    zero = True  # every unguided step's Q is +0
    for i in range(n):
        n_guided += guided[i] != 0
        if not guided[i]:
            for j in range(6):
                zero &= q_bits[i, j] == 0
    if not zero:
        n_guided = n
    if n_guided:
        pos = _put_tables(out, pos, float_numbers[0], q, n_guided, guided)
    # tabled: t1[0] is not NaN (not: an exponent of all ones and a mantissa that is not 0)
    pos = put_uvarint(out, pos, np.uint64(float_numbers[1] << 3 | 2))
    pos = put_uvarint(out, pos, np.uint64(n))
    flags = out[pos : pos + n]
    n_tabled = 0
    for i in range(n):
        bits = t1_bits[i, 0]
        tabled = not ((bits & 0x7F800000) == 0x7F800000 and (bits & 0x7FFFFF) != 0)
        flags[i] = np.uint8(tabled)
        n_tabled += tabled
    pos += n
    if not n_tabled:
        return pos
    pos = _put_tables(out, pos, float_numbers[2], t1, n_tabled, flags)
    n_t2 = 0
    for i in range(n):
        t2_rows[i] = flags[i]
        if flags[i]:
            nonzero = 0
            for j in range(6):
                nonzero |= t2_bits[i, j]
            t2_rows[i] = nonzero != 0
        n_t2 += t2_rows[i]
    if n_t2 < n_tabled:  # t2_zero: tabled, not in t2
        pos = put_uvarint(out, pos, np.uint64(float_numbers[4] << 3 | 2))
        pos = put_uvarint(out, pos, np.uint64(n))
        for i in range(n):
            out[pos + i] = flags[i] & (t2_rows[i] ^ 1)
        pos += n
    if n_t2:
        pos = _put_tables(out, pos, float_numbers[3], t2, n_t2, t2_rows)
    return pos


# (record field, field number, kind) of every StepBlock column, from the field table
_STEP_WIRE = tuple((f.name, _FIELD_NUMBER[f.name], f.wire, f.width)
                   for f in STEP_FIELDS if f.column)
_HEADER = {name: _FIELD_NUMBER[name]
           for name in ("seq", "episode", "greedy", "first_step", "steps", "episode_done",
                        "first_unix_ns", "last_unix_ns")}


def _fill_records(header: BlockHeader, dtype: np.dtype = STEP_DTYPE) -> np.ndarray:
    n = header.steps
    records = np.zeros(n, dtype=dtype)
    if "episode" in dtype.names:
        records["episode"] = header.episode
        records["step"] = np.arange(header.first_step, header.first_step + n)
    return records


def _decode_fast(payload: bytes, fields=None,
                 dtype: np.dtype = STEP_DTYPE) -> tuple[BlockHeader, np.ndarray]:
    """Every column checked (its count, its varints, its values' range); the ones in
    `fields` (all: None) and in `dtype` written into records of `dtype`."""
    w = Wire(payload)
    header = block_header(w.scalars, _HEADER)
    n = header.steps
    # the flags, one byte a step (as written; else protobuf decodes the block): the steps
    # are there, before room is made for them
    flags = {wire: _flags(w, name, n)
             for name, wire in (("tabled", "tabled-float"), ("guided", "guided-float"))}
    flags["nonzero-tabled-float"] = _nonzero_tabled(
        flags["tabled-float"], w.raw(_FIELD_NUMBER["t2_zero"], n, 0) if n else None)
    records = _fill_records(header, dtype)
    kept = None if fields is None else frozenset(fields)
    names, numbers, zigzag, low, high, offsets, widths = _varint_columns(kept, dtype)
    where = [w.fields.get(number, (0, 0)) for number in numbers]
    if n and any(size == 0 for _, size in where):
        raise ValueError("a column is missing")
    bad = unpack_varints(w.buf, np.array([p for p, _ in where], dtype=np.int64),
                         np.array([size for _, size in where], dtype=np.int64), zigzag, low,
                         high, records.view(np.uint8).reshape(n, dtype.itemsize), offsets,
                         widths)
    if bad >= 0:
        raise ValueError(f"column {names[bad]} does not hold {n} values in range")
    # (the flags were checked with the varint columns: n values, each 0 or 1)
    for name, number, width, wire in _FLOAT_WIRE:
        present = _float_rows(flags[wire], wire, w.fields.get(number, (0, 0))[1] // 4, width)
        rows = n if present is None else np.count_nonzero(present)
        values = w.floats(number, width * rows).reshape(rows, width)
        if (kept is not None and name not in kept) or name not in dtype.names:
            continue
        _fill_table(records[name], values, present, wire, flags["tabled-float"])
    return header, records


def _flags(w: Wire, name: str, n: int) -> np.ndarray:
    """A bool column's n bytes as bools, unchecked (`unpack_varints` checks them)."""
    try:
        return w.raw(_FIELD_NUMBER[name], n, n).view(bool)
    except ValueError:
        raise ValueError(f"column {name} does not hold {n} packed bools") from None


def _nonzero_tabled(tabled: np.ndarray, t2_zero: np.ndarray | None) -> np.ndarray:
    """The steps that t2 holds values for: the tabled ones, less those that `t2_zero` (n
    bytes, or none in a block with no such step, as in blocks written before) marks."""
    if t2_zero is None or not len(t2_zero):
        return tabled
    rows = np.empty(len(tabled), dtype=np.uint8)
    bad = _t2_rows(tabled.view(np.uint8), t2_zero, rows)
    if bad:
        raise ValueError(f"column t2_zero does not hold {len(tabled)} packed bools"
                         if bad == 1 else "column t2_zero marks a step with no table")
    return rows.view(bool)


@numba.njit(cache=True)
def _t2_rows(tabled, zero, rows):
    """rows = tabled and not zero (uint8 each); 1 if a zero byte is over 1, 2 if it marks
    a step with no table, else 0."""
    for i in range(len(rows)):
        if zero[i] > 1:
            return 1
        if zero[i] > tabled[i]:
            return 2
        rows[i] = tabled[i] & (zero[i] ^ 1)
    return 0


def _float_rows(flags: np.ndarray, wire: str, values: int, width: int) -> np.ndarray | None:
    """Which steps a float column holds values for (None: every step): t1 the tabled steps,
    t2 those of them not t2_zero; q the guided ones (an unguided step's Q is 0), or every
    step's, as a block holds when an unguided step has some other value (-0, say) and as
    blocks were written before."""
    if wire == "guided-float" and values == width * len(flags):
        return None
    return flags


def _fill_table(column: np.ndarray, values: np.ndarray, present: np.ndarray | None,
                wire: str, tabled: np.ndarray) -> None:
    """A float column of the records from its values (for the steps `present`, None: all):
    NaN for the steps with no table, 0 for the unguided steps' Q and for T2 where t2_zero."""
    if present is None:
        column[:] = values
        return
    column[:] = 0 if wire == "guided-float" else np.nan
    if wire == "nonzero-tabled-float":
        column[tabled] = 0
    if len(values):
        column[present] = values


@functools.cache
def _varint_columns(fields: frozenset | None, dtype: np.dtype) -> tuple:
    """What `unpack_varints` needs to know of every varint and bool column: names, field
    numbers, zigzag, the values allowed, and where it goes in a record of `dtype` (width
    0: checked, not kept, for the columns outside `fields` or `dtype`)."""
    columns = (*VARINT_FIELDS, _TABLED_FLAG)
    kept = [f is not _TABLED_FLAG and (fields is None or f.name in fields)
            and f.name in dtype.names for f in columns]
    ranges = [_RANGES[f.name] for f in columns]
    return ([f.name for f in columns], [_FIELD_NUMBER[f.name] for f in columns],
            np.array([f.wire == "sint32" for f in columns]),
            np.array([low for low, _ in ranges], dtype=np.int64),
            np.array([high for _, high in ranges], dtype=np.int64),
            np.array([dtype.fields[f.name][1] if keep else 0
                      for keep, f in zip(kept, columns)], dtype=np.int64),
            np.array([dtype[f.name].itemsize if keep else 0
                      for keep, f in zip(kept, columns)], dtype=np.int64))


# The codec's own column: checked with the others, kept in no record (t1 says it).
_TABLED_FLAG = StepField("tabled", np.bool_, "bool", "a temporary table was built")


def _value_range(field) -> tuple[int, int]:
    """The values a column may hold: its record dtype's (bools 0 or 1)."""
    if field.wire == "bool":
        return 0, 1
    info = np.iinfo(field.dtype)
    return int(info.min), int(info.max)


_RANGES = {f.name: _value_range(f) for f in (*VARINT_FIELDS, _TABLED_FLAG)}
# (name, field number, width) of the float columns
_FLOAT_WIRE = tuple((f.name, _FIELD_NUMBER[f.name], f.width, f.wire)
                    for f in STEP_FIELDS if f.wire in FLOAT_WIRES)


def _decode_protobuf(payload: bytes) -> tuple[BlockHeader, np.ndarray]:
    msg = pb.StepBlock.FromString(payload)
    header = BlockHeader(msg.seq, msg.episode, msg.greedy, msg.first_step, msg.steps,
                         msg.episode_done, msg.first_unix_ns, msg.last_unix_ns)
    n = msg.steps
    flags = {}
    for name, wire in (("tabled", "tabled-float"), ("guided", "guided-float")):
        flags[wire] = np.array(getattr(msg, name), dtype=bool)
        if len(flags[wire]) != n:  # steps that are there, before room is made
            raise ValueError(f"step block {msg.seq}: column {name} has "
                             f"{len(flags[wire])} values, expected {n}")
    if len(msg.t2_zero) not in (0, n):
        raise ValueError(f"step block {msg.seq}: column t2_zero has {len(msg.t2_zero)} "
                         f"values, expected {n} or none")
    flags["nonzero-tabled-float"] = _nonzero_tabled(
        flags["tabled-float"], np.array(msg.t2_zero, dtype=np.uint8))
    records = _fill_records(header)
    for name, _, wire, width in _STEP_WIRE:
        values = np.array(getattr(msg, name))
        present = _float_rows(flags[wire], wire, len(values), width) \
            if wire in FLOAT_WIRES else None
        rows = n if present is None else int(present.sum())
        if len(values) != rows * width:
            raise ValueError(f"step block {msg.seq}: column {name} has {len(values)} values, "
                             f"expected {rows * width}")
        if width > 1:
            values = values.astype(np.float32).reshape(rows, width)
        elif len(values) and name in _RANGES:
            low, high = _RANGES[name]
            if values.min() < low or values.max() > high:
                raise ValueError(f"step block {msg.seq}: column {name} holds values out of "
                                 f"range {low}..{high}")
        if wire in FLOAT_WIRES:
            _fill_table(records[name], values, present, wire, flags["tabled-float"])
        else:
            records[name] = values
    return header, records


def decode_step_block(payload: bytes, fields=None) -> tuple[BlockHeader, np.ndarray]:
    """The block's header and its steps as `STEP_DTYPE` records (episode and step filled
    in; t1/t2 NaN where no table was built). `fields`: keep only these columns (the
    others stay zero; every column is checked all the same). ValueError if it does not
    decode."""
    try:
        return _decode_fast(payload, fields)
    except ValueError as fast:  # protobuf decides; its refusal keeps the fast path's why
        return _decode_checked_protobuf(payload, fast)


def decode_step_columns(payload: bytes, names: tuple[str, ...]) -> tuple[BlockHeader,
                                                                       np.ndarray]:
    """As `decode_step_block`, every column checked, but only the columns `names` kept,
    in records of their own dtype (`columns_dtype`): what a consumer that reads a few
    columns needs (the evaluator, the recorder's checks), at a fraction of the cost."""
    dtype = columns_dtype(names)
    try:
        return _decode_fast(payload, names, dtype)
    except ValueError as fast:
        header, full = _decode_checked_protobuf(payload, fast)
    records = np.zeros(len(full), dtype=dtype)
    for name in names:
        records[name] = full[name]
    return header, records


@functools.cache
def columns_dtype(names: tuple[str, ...]) -> np.dtype:
    """The step record's dtype cut to `names`, packed."""
    return np.dtype([(name, STEP_DTYPE.fields[name][0]) for name in names])


def _decode_checked_protobuf(payload: bytes, fast: ValueError) -> tuple[BlockHeader, np.ndarray]:
    """The protobuf library's decoding, after the fast path refused `payload` (`fast`):
    what it finds wrong, with the fast path's reason beside it."""
    try:
        return _decode_protobuf(payload)
    except ValueError:
        raise
    except Exception as exc:  # google.protobuf.message.DecodeError
        raise ValueError(f"a step block does not decode ({exc}; {fast})") from None
