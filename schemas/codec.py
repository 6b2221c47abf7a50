"""Step records <-> protobuf messages, fast enough for millions of steps a second.

A packed repeated protobuf field is, on the wire, a tag, a length and the values back to
back: raw little-endian floats for `float`, varints for `uint32` / `int32`, zigzag
varints for `sint32`, one byte each for `bool`. So a column is encoded here in one go
(numpy for floats and bools, a compiled varint loop for integers) and the block message is
the protobuf-serialised scalar header followed by those column fields: the result is an
ordinary `asmq.v1.StepBlock` that any protobuf reader (Foxglove, Rerun, ours) parses.
Decoding uses the protobuf library itself.
"""

from __future__ import annotations

import sys
import threading

import numba
import numpy as np

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)
from asmq.records import STEP_DTYPE, VARINT_FIELDS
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


def decode_step_block(payload: bytes) -> tuple[pb.StepBlock, np.ndarray]:
    """The message and its steps as `STEP_DTYPE` records (episode and step filled in)."""
    msg = pb.StepBlock.FromString(payload)
    n = msg.steps
    records = np.zeros(n, dtype=STEP_DTYPE)
    records["episode"] = msg.episode
    records["step"] = np.arange(msg.first_step, msg.first_step + n)
    for name, proto, _ in STEP_COLUMNS:
        column = getattr(msg, proto)
        if len(column) != n:
            raise ValueError(f"step block {msg.seq}: column {proto} has {len(column)} values, "
                             f"expected {n}")
        records[name] = column
    records["q"] = np.array(msg.q, dtype=np.float32).reshape(n, 6)
    tabled = np.array(msg.tabled, dtype=bool)
    records["t1"] = np.nan
    records["t2"] = np.nan
    records["t1"][tabled] = np.array(msg.t1, dtype=np.float32).reshape(-1, 6)
    records["t2"][tabled] = np.array(msg.t2, dtype=np.float32).reshape(-1, 6)
    return msg, records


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
