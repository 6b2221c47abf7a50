"""Step records <-> protobuf messages, fast enough for millions of steps a second.

A packed repeated protobuf field is, on the wire, a tag, a length and the values back to
back: raw little-endian floats for `float`, varints for `uint32` / `int32`, zigzag
varints for `sint32`, one byte each for `bool`. So a column is encoded here in one go
(numpy for floats and bools, a compiled varint loop for integers) and the block message is
the protobuf-serialised scalar header followed by those column fields: the result is an
ordinary `asmq.v1.StepBlock` that any protobuf reader (Foxglove, Rerun, ours) parses.

Decoding is the same idea backwards, and this module holds the one wire decoder of the
project: `decode_step_block` reads the columns straight off the wire (`Wire`: floats as raw
little-endian float32, bools one byte each, integers packed varints, decoded vectorised)
into `STEP_DTYPE` records, column by column from the field table `asmq.records.STEP_FIELDS`.
Anything unexpected (an unpacked or repeated column, a bad length) falls back to the
protobuf library, which also gives the error for a message that does not decode.
"""

from __future__ import annotations

import sys
import threading
from typing import NamedTuple

import numba
import numpy as np

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)
from asmq.records import STEP_DTYPE, STEP_FIELDS, VARINT_FIELDS
from asmq.schemas import asmq_v1_pb2 as pb

# The integer and bool columns, as packed varints (a packed bool is one byte 0/1, the same
# as a varint), from the one field table of the step record.
STEP_COLUMNS = tuple((f.name, f.name, f.wire) for f in VARINT_FIELDS)
_FIELD_NUMBER = {f.name: f.number for f in pb.StepBlock.DESCRIPTOR.fields}


@numba.njit(cache=True)
def _put_varint(out, n, u):
    while u >= 0x80:
        out[n] = np.uint8((u & np.uint64(0x7F)) | np.uint64(0x80))
        u >>= np.uint64(7)
        n += 1
    out[n] = np.uint8(u)
    return n + 1


@numba.njit(cache=True)
def _packed_fields(columns, numbers, zigzag):
    """Every row of `columns` (int64, one column per row) as a packed varint field: tag,
    length, values. Signed values are written as protobuf writes int32 (64-bit two's
    complement) unless the field is zigzag (sint32)."""
    n_cols, n = columns.shape
    out = np.empty(n_cols * (n * 10 + 20), dtype=np.uint8)
    body = np.empty(n * 10, dtype=np.uint8)
    pos = 0
    for c in range(n_cols):
        size = 0
        for i in range(n):
            v = columns[c, i]
            u = np.uint64((v << 1) ^ (v >> 63)) if zigzag[c] else np.uint64(v)
            size = _put_varint(body, size, u)
        if size == 0:
            continue
        pos = _put_varint(out, pos, np.uint64(numbers[c] << 3 | 2))
        pos = _put_varint(out, pos, np.uint64(size))
        out[pos : pos + size] = body[:size]
        pos += size
    return out[:pos]


def _varint(value: int) -> bytes:
    """One non-negative varint (a tag or a length)."""
    out = bytearray()
    while value >= 0x80:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _field(name: str, payload: bytes) -> bytes:
    """A length-delimited field: what a packed repeated field looks like on the wire."""
    if not payload:
        return b""
    tag = _varint(_FIELD_NUMBER[name] << 3 | 2)
    return tag + _varint(len(payload)) + payload


def _floats(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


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
    n = len(records)
    columns = np.empty((len(STEP_COLUMNS), n), dtype=np.int64)
    for row, (name, _, _) in enumerate(STEP_COLUMNS):
        columns[row] = records[name]
    out = _scratch(len(header) + n * _MAX_STEP_BYTES + 16 * (len(STEP_COLUMNS) + 4))
    out[: len(header)] = np.frombuffer(header, dtype=np.uint8)
    size = _columns(columns, _STEP_NUMBERS, _STEP_ZIGZAG, _table_bits(records, "q"),
                    _table_bits(records, "t1"), _table_bits(records, "t2"), _FLOAT_NUMBERS,
                    out, len(header))
    return out[:size].tobytes()


def encode_step_block_reference(records: np.ndarray, seq: int, episode: int, greedy: bool,
                                first_step: int, episode_done: bool, first_unix_ns: int = 0,
                                last_unix_ns: int = 0) -> bytes:
    """The same bytes as `encode_step_block`, from numpy and protobuf pieces (slower:
    kept as the readable definition the tests hold the compiled pass to)."""
    header = pb.StepBlock(seq=seq, episode=episode, greedy=greedy, first_step=first_step,
                          episode_done=episode_done, steps=len(records),
                          first_unix_ns=first_unix_ns,
                          last_unix_ns=last_unix_ns).SerializeToString()
    columns = np.empty((len(STEP_COLUMNS), len(records)), dtype=np.int64)
    for row, (name, _, _) in enumerate(STEP_COLUMNS):
        columns[row] = records[name]
    tabled = ~np.isnan(records["t1"][:, 0])
    return b"".join((
        header,
        _packed_fields(columns, _STEP_NUMBERS, _STEP_ZIGZAG).tobytes(),
        _field("q", _floats(records["q"])),
        _field("tabled", tabled.astype(np.uint8).tobytes()),
        _field("t1", _floats(records["t1"][tabled])),
        _field("t2", _floats(records["t2"][tabled])),
    ))


_FLOAT_NUMBERS = np.array([_FIELD_NUMBER[name] for name in ("q", "tabled", "t1", "t2")])
# At most: 10 bytes per varint (a negative int32), 6 floats each of q, t1, t2, one flag.
_MAX_STEP_BYTES = 10 * len(STEP_COLUMNS) + 3 * 24 + 1
_local = threading.local()
if sys.byteorder != "little":  # the wire's floats are little-endian, as memory is here
    raise ImportError("asmq.schemas.codec writes floats as they lie in memory: little-endian only")


def _scratch(size: int) -> np.ndarray:
    """This thread's output buffer, grown as needed (the result is copied out of it)."""
    buf = getattr(_local, "buf", None)
    if buf is None or len(buf) < size:
        buf = _local.buf = np.empty(max(size, 1 << 16), dtype=np.uint8)
    return buf


def _table_bits(records: np.ndarray, name: str) -> np.ndarray:
    """A 6-per-step float column as contiguous uint32[n, 6] (the floats' bits)."""
    return np.ascontiguousarray(records[name]).view(np.uint32)


_U7 = np.uint64(7)
_U127 = np.uint64(0x7F)
_U128 = np.uint64(0x80)


@numba.njit(cache=True, inline="always")
def _put_uvarint(out, pos, u):
    while u >= _U128:
        out[pos] = np.uint8((u & _U127) | _U128)
        u >>= _U7
        pos += 1
    out[pos] = np.uint8(u)
    return pos + 1


@numba.njit(cache=True, inline="always")
def _length_prefix(out, start, end, reserved):
    """Turn out[start + reserved : end] (a field's body, written after `reserved` spare
    bytes) into length + body at out[start:], returning the new end."""
    size = end - start - reserved
    n_len = 1
    while size >> (7 * n_len):
        n_len += 1
    if n_len != reserved:  # move the body down (forward: the ranges overlap)
        for j in range(size):
            out[start + n_len + j] = out[start + reserved + j]
    _put_uvarint(out, start, np.uint64(size))
    return start + n_len + size


@numba.njit(cache=True, inline="always")
def _put_floats(out, pos, bits, i):
    """Row i of uint32[n, 6] as six little-endian floats at out[pos:]."""
    for j in range(6):
        b = bits[i, j]
        out[pos] = np.uint8(b & 0xFF)
        out[pos + 1] = np.uint8((b >> 8) & 0xFF)
        out[pos + 2] = np.uint8((b >> 16) & 0xFF)
        out[pos + 3] = np.uint8(b >> 24)
        pos += 4
    return pos


@numba.njit(cache=True, _nrt=False)
def _columns(columns, numbers, zigzag, q, t1, t2, float_numbers, out, pos):
    """The StepBlock fields of a block from out[pos]: the varint columns (int64[c, n]),
    then q, tabled, t1 and t2 (only tabled steps; uint32[n, 6] float bits). A field with
    no values is left out, as protobuf leaves out an empty packed field."""
    n_cols, n = columns.shape
    if n == 0:
        return pos
    reserved = 1
    while (n * 10) >> (7 * reserved):
        reserved += 1
    for c in range(n_cols):
        pos = _put_uvarint(out, pos, np.uint64(numbers[c] << 3 | 2))
        start = pos
        pos += reserved
        zz = zigzag[c]
        for i in range(n):
            v = columns[c, i]
            if zz:
                v = (v << 1) ^ (v >> 63)
            if 0 <= v < 0x80:  # most values: one byte
                out[pos] = np.uint8(v)
                pos += 1
            else:
                pos = _put_uvarint(out, pos, np.uint64(v))
        pos = _length_prefix(out, start, pos, reserved)
    pos = _put_uvarint(out, pos, np.uint64(float_numbers[0] << 3 | 2))
    pos = _put_uvarint(out, pos, np.uint64(24 * n))
    for i in range(n):
        pos = _put_floats(out, pos, q, i)
    # tabled: t1[0] is not NaN (not: an exponent of all ones and a mantissa that is not 0)
    pos = _put_uvarint(out, pos, np.uint64(float_numbers[1] << 3 | 2))
    pos = _put_uvarint(out, pos, np.uint64(n))
    flags = pos
    n_tabled = 0
    for i in range(n):
        bits = t1[i, 0]
        tabled = not ((bits & 0x7F800000) == 0x7F800000 and (bits & 0x7FFFFF) != 0)
        out[flags + i] = np.uint8(tabled)
        n_tabled += tabled
    pos += n
    if n_tabled:
        for f in range(2):
            table = t1 if f == 0 else t2
            pos = _put_uvarint(out, pos, np.uint64(float_numbers[2 + f] << 3 | 2))
            pos = _put_uvarint(out, pos, np.uint64(24 * n_tabled))
            for i in range(n):
                if out[flags + i]:
                    pos = _put_floats(out, pos, table, i)
    return pos


class BlockHeader(NamedTuple):
    """The scalar fields of a StepBlock (or an EvalStepBlock: `episode_done` False)."""

    seq: int
    episode: int
    greedy: bool
    first_step: int
    steps: int
    episode_done: bool = False
    first_unix_ns: int = 0  # run clock: the trainer started the block's first step
    last_unix_ns: int = 0  # ... and finished the block


# -- the wire decoder --------------------------------------------------------------------


def _read_varint(data: bytes, pos: int, end: int) -> tuple[int, int]:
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


def packed_varints(raw: np.ndarray, n: int, zigzag: bool = False) -> np.ndarray:
    """The n packed varints in `raw` (uint8) as int64, vectorised."""
    if len(raw) == n:  # every value fits one byte (the usual case)
        if n and raw.max() >= 0x80:
            raise ValueError("bad varints")
        u = raw.astype(np.uint64)
    else:
        ends = np.flatnonzero(raw < 0x80)
        if len(ends) != n or n == 0 or ends[-1] != len(raw) - 1:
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


class Wire:
    """One message's top-level fields, read off the wire: varint scalars by number, and
    where each length-delimited field lies. ValueError for anything it does not expect
    (the caller then lets protobuf decode the message)."""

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
                tag, pos = _read_varint(data, pos, end)
            number, wire = tag >> 3, tag & 7
            if number in self.scalars or number in self.fields:
                raise ValueError("a field occurs twice")
            if wire == 0:
                self.scalars[number], pos = _read_varint(data, pos, end)
            elif wire == 2:
                length, pos = _read_varint(data, pos, end)
                if pos + length > end:
                    raise ValueError("truncated field")
                self.fields[number] = (pos, length)
                pos += length
            else:  # an unpacked float column, or something this reader does not know
                raise ValueError("unexpected wire type")

    def ints(self, number: int, n: int, zigzag: bool = False) -> np.ndarray:
        return packed_varints(self.raw(number, None, n), n, zigzag)

    def bools(self, number: int, n: int) -> np.ndarray:
        raw = self.raw(number, n, n)
        if n and raw.max() > 1:
            raise ValueError(f"field {number} is not packed bools")
        return raw.view(bool)

    def floats(self, number: int, n: int) -> np.ndarray:
        """A read-only float32 view of the message's bytes."""
        return self.raw(number, 4 * n, n).view("<f4")

    def raw(self, number: int, size: int | None, n: int) -> np.ndarray:
        where = self.fields.get(number)
        if where is None:
            if n:
                raise ValueError(f"field {number} missing")
            return np.zeros(0, dtype=np.uint8)
        start, length = where
        if size is not None and length != size:
            raise ValueError(f"field {number} holds {length} bytes, not {size}")
        return self.buf[start : start + length]


# (record field, field number, kind) of every StepBlock column, from the field table
_STEP_WIRE = tuple((f.name, _FIELD_NUMBER[f.name], f.wire, f.width)
                   for f in STEP_FIELDS if f.column)
_HEADER = {name: _FIELD_NUMBER[name]
           for name in ("seq", "episode", "greedy", "first_step", "steps", "episode_done",
                        "first_unix_ns", "last_unix_ns")}
_TABLED = _FIELD_NUMBER["tabled"]


def _header(scalars: dict[int, int], numbers: dict[str, int]) -> BlockHeader:
    get = scalars.get
    return BlockHeader(get(numbers["seq"], 0), get(numbers["episode"], 0),
                       bool(get(numbers["greedy"], 0)), get(numbers["first_step"], 0),
                       get(numbers["steps"], 0), bool(get(numbers.get("episode_done", -1), 0)),
                       get(numbers.get("first_unix_ns", -1), 0),
                       get(numbers.get("last_unix_ns", -1), 0))


def _fill_records(header: BlockHeader) -> np.ndarray:
    n = header.steps
    records = np.zeros(n, dtype=STEP_DTYPE)
    records["episode"] = header.episode
    records["step"] = np.arange(header.first_step, header.first_step + n)
    return records


def _decode_fast(payload: bytes, fields=None) -> tuple[BlockHeader, np.ndarray]:
    w = Wire(payload)
    header = _header(w.scalars, _HEADER)
    n = header.steps
    records = _fill_records(header)
    tabled = w.bools(_TABLED, n)
    k = int(tabled.sum())
    for name, number, wire, width in _STEP_WIRE:
        if fields is not None and name not in fields:
            continue
        if wire == "bool":
            records[name] = w.bools(number, n)
        elif wire in ("int32", "uint32", "enum", "sint32"):
            records[name] = w.ints(number, n, zigzag=wire == "sint32")
        elif wire == "float":
            records[name] = w.floats(number, width * n).reshape(n, width)
        elif wire == "tabled-float":
            values = w.floats(number, width * k).reshape(k, width)
            column = records[name]
            column[:] = np.nan
            column[tabled] = values
        else:
            raise ValueError(f"unknown wire kind {wire}")
    return header, records


def _decode_protobuf(payload: bytes) -> tuple[BlockHeader, np.ndarray]:
    msg = pb.StepBlock.FromString(payload)
    header = BlockHeader(msg.seq, msg.episode, msg.greedy, msg.first_step, msg.steps,
                         msg.episode_done, msg.first_unix_ns, msg.last_unix_ns)
    n = msg.steps
    records = _fill_records(header)
    tabled = np.array(msg.tabled, dtype=bool)
    if len(tabled) != n:
        raise ValueError(f"step block {msg.seq}: column tabled has {len(tabled)} values, "
                         f"expected {n}")
    k = int(tabled.sum())
    for name, _, wire, width in _STEP_WIRE:
        values = np.array(getattr(msg, name))
        rows = k if wire == "tabled-float" else n
        if len(values) != rows * width:
            raise ValueError(f"step block {msg.seq}: column {name} has {len(values)} values, "
                             f"expected {rows * width}")
        if width > 1:
            values = values.astype(np.float32).reshape(rows, width)
        if wire == "tabled-float":
            records[name] = np.nan
            records[name][tabled] = values
        else:
            records[name] = values
    return header, records


def decode_step_block(payload: bytes, fields=None) -> tuple[BlockHeader, np.ndarray]:
    """The block's header and its steps as `STEP_DTYPE` records (episode and step filled
    in; t1/t2 NaN where no table was built). `fields`: decode only these columns (the
    others stay zero). ValueError if it does not decode."""
    try:
        return _decode_fast(payload, fields)
    except ValueError:
        pass
    try:
        return _decode_protobuf(payload)
    except ValueError:
        raise
    except Exception as exc:  # google.protobuf.message.DecodeError
        raise ValueError(f"a step block does not decode ({exc})") from None


def encode_eval_block(seq: int, episode: int, greedy: bool, first_step: int,
                      scores: np.ndarray, optimal: np.ndarray, remaining: np.ndarray,
                      first_unix_ns: int = 0, last_unix_ns: int = 0) -> bytes:
    header = pb.EvalStepBlock(seq=seq, episode=episode, greedy=greedy, first_step=first_step,
                              steps=len(scores), first_unix_ns=first_unix_ns,
                              last_unix_ns=last_unix_ns).SerializeToString()
    columns = np.stack([scores, optimal, remaining]).astype(np.int64)
    return header + _packed_fields(columns, _EVAL_NUMBERS, _EVAL_ZIGZAG).tobytes()


_EVAL_FIELDS = {f.name: f.number for f in pb.EvalStepBlock.DESCRIPTOR.fields}
_EVAL_NUMBERS = np.array([_EVAL_FIELDS[n] for n in ("score", "optimal_mask", "remaining")])
_EVAL_ZIGZAG = np.array([True, False, False])


def decode_eval_block(payload: bytes) -> pb.EvalStepBlock:
    return pb.EvalStepBlock.FromString(payload)


def decode_eval_columns(payload: bytes) -> tuple[BlockHeader, np.ndarray, np.ndarray]:
    """(header, E(s, a), optimal mask) of one EvalStepBlock, both int64, read off the
    wire. ValueError if it does not decode or its columns do not hold `steps` values."""
    try:
        w = Wire(payload)
        header = _header(w.scalars, _EVAL_FIELDS)
        n = header.steps
        return (header, w.ints(_EVAL_FIELDS["score"], n, zigzag=True),
                w.ints(_EVAL_FIELDS["optimal_mask"], n))
    except ValueError:
        pass
    try:
        e = pb.EvalStepBlock.FromString(payload)
    except Exception as exc:
        raise ValueError(f"an eval block does not decode ({exc})") from None
    if len(e.score) != e.steps or len(e.optimal_mask) != e.steps:
        raise ValueError(f"eval block {e.seq}: its columns do not hold {e.steps} steps")
    header = BlockHeader(e.seq, e.episode, e.greedy, e.first_step, e.steps)
    return (header, np.array(e.score, dtype=np.int64),
            np.array(e.optimal_mask, dtype=np.int64))
