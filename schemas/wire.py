"""The protobuf wire format, read by hand: a message's top-level fields (`Wire`) and packed
varint columns (`unpack_varints`, one compiled pass that checks each value as it goes).

Why by hand: a step block is a few dozen packed columns of a thousand values each, and
the protobuf library turns each value into a Python int before numpy sees it. Reading the
bytes directly is several times faster, and `asmq.schemas.codec` falls back to protobuf
for anything this reader does not expect, so nothing valid is refused.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)

U7 = np.uint64(7)
U127 = np.uint64(0x7F)
U128 = np.uint64(0x80)


@numba.njit(cache=True, inline="always")
def put_uvarint(out, pos, u):
    """The varint of `u` (uint64) at out[pos:]; returns the position after it."""
    while u >= U128:
        out[pos] = np.uint8((u & U127) | U128)
        u >>= U7
        pos += 1
    out[pos] = np.uint8(u)
    return pos + 1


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


def block_header(scalars: dict[int, int], numbers: dict[str, int]) -> BlockHeader:
    """A block's header from its varint scalars (`Wire.scalars`) and its message's field
    numbers by name."""
    get = scalars.get
    return BlockHeader(get(numbers["seq"], 0), get(numbers["episode"], 0),
                       bool(get(numbers["greedy"], 0)), get(numbers["first_step"], 0),
                       get(numbers["steps"], 0), bool(get(numbers.get("episode_done", -1), 0)),
                       get(numbers.get("first_unix_ns", -1), 0),
                       get(numbers.get("last_unix_ns", -1), 0))


@numba.njit(cache=True, inline="always")
def put_column(out, pos, number, column, zz):
    """One packed varint field (tag, length, values) of an integer column of one value or
    more at out[pos:]. Most columns hold only one-byte values, which a vectorised min and
    max find: their length is the count and their body one pass of byte stores. Any other
    column is sized by a first pass, so its body too is written where it stays."""
    n = len(column)
    pos = put_uvarint(out, pos, np.uint64(number << 3 | 2))
    low = high = column[0]
    for i in range(1, n):
        low, high = min(low, column[i]), max(high, column[i])
    if (-64 <= low and high < 64) if zz else (0 <= low and high < 0x80):
        pos = put_uvarint(out, pos, np.uint64(n))
        body = out[pos : pos + n]  # indexed from 0: no wraparound checks, so vectorised
        if zz:
            for i in range(n):
                v = np.int64(column[i])
                body[i] = np.uint8((v << 1) ^ (v >> 63))
        else:
            for i in range(n):
                body[i] = np.uint8(column[i])
        return pos + n
    size = 0
    for i in range(n):
        v = np.int64(column[i])
        u = np.uint64((v << 1) ^ (v >> 63) if zz else v)
        size += 1
        while u >= U128:
            u >>= U7
            size += 1
    pos = put_uvarint(out, pos, np.uint64(size))
    for i in range(n):
        v = np.int64(column[i])
        pos = put_uvarint(out, pos, np.uint64((v << 1) ^ (v >> 63) if zz else v))
    return pos


MAX_FIELDS = 64  # top-level fields a message of ours holds at most (a StepBlock: 34)
TOO_MANY = -2


@numba.njit(cache=True, inline="always")
def _uvarint(buf, pos, end):
    """(value, position after it) of the varint at buf[pos:], position -1 where it is
    truncated or does not fit 64 bits."""
    value = np.uint64(0)
    for k in range(10):
        if pos >= end:
            return value, -1
        b = np.uint64(buf[pos])
        pos += 1
        if k == 9 and b > 1:
            return value, -1
        value |= (b & U127) << np.uint64(7 * k)
        if b < U128:
            return value, pos
    return value, -1


@numba.njit(cache=True)
def _scan_fields(buf, table):
    """A message's top-level fields in order: table[k] = (field number, wire type 0 or 2,
    the value or where the bytes start, their length). Returns how many, -1 for a
    truncated varint or field or another wire type, TOO_MANY past the table's rows. One
    compiled pass: in Python it took a fifth of a step block's check."""
    pos, end, k = 0, len(buf), 0
    while pos < end:
        tag, pos = _uvarint(buf, pos, end)
        if pos < 0:
            return -1
        if k == len(table):
            return TOO_MANY
        wire = tag & np.uint64(7)
        table[k, 0] = tag >> np.uint64(3)
        table[k, 1] = wire
        if wire == 0:
            table[k, 2], pos = _uvarint(buf, pos, end)
            table[k, 3] = 0
            if pos < 0:
                return -1
        elif wire == 2:
            length, pos = _uvarint(buf, pos, end)
            if pos < 0 or length > np.uint64(end - pos):
                return -1
            table[k, 2] = pos
            table[k, 3] = length
            pos += np.int64(length)
        else:  # an unpacked float column, or something this reader does not know
            return -1
        k += 1
    return k


def packed_varints(raw: np.ndarray, n: int, zigzag: bool = False) -> np.ndarray:
    """The n packed varints in `raw` (uint8) as int64 (one compiled pass, `unpack_varints`)."""
    out = np.empty(n, dtype=np.int64)
    bad = unpack_varints(raw, _ZERO, np.array([len(raw)]), np.array([zigzag]), _INT64_LOW,
                  _INT64_HIGH, out.view(np.uint8).reshape(n, 8), _ZERO, _EIGHT)
    if bad >= 0:
        raise ValueError("bad varints")
    return out


_ZERO, _EIGHT = np.zeros(1, dtype=np.int64), np.array([8])
SHORT_VARINTS_BELOW = 1 << 28  # every varint of four bytes or fewer
_INT64_LOW, _INT64_HIGH = np.array([np.iinfo(np.int64).min]), np.array([np.iinfo(np.int64).max])


@numba.njit(cache=True, inline="always")
def _one_byte_column(buf, pos, n, hi, zz, rows, off, width):
    """A column of n values in n bytes (the usual case): well formed only if no byte has a
    continuation bit, so the largest byte (a vectorised max) checks the varints and, where
    the values are the bytes themselves (not zigzag), their range too; then the values are
    copied, byte by byte."""
    column = buf[pos : pos + n]
    largest = column.max()
    if largest >= 0x80 or (not zz and largest > hi):
        return False
    if zz:
        for i in range(n):
            u = np.int64(column[i])
            v = (u >> 1) ^ -(u & 1)
            for j in range(width):
                rows[i, off + j] = np.uint8((v >> (8 * j)) & 0xFF)
    elif width:
        for i in range(n):
            rows[i, off] = column[i]
        for j in range(1, width):
            for i in range(n):
                rows[i, off + j] = 0
    return True


@numba.njit(cache=True, inline="always")
def _short_varints(buf, pos, end, n):
    """Whether buf[pos:end] holds exactly n varints of at most four bytes each (values
    below 2**28): n bytes without a continuation bit, the last byte among them, and no
    four continuation bits in a row. Two vectorised passes; for a column that is checked
    and not kept, it needs no value decoded."""
    column = buf[pos:end]
    size = end - pos
    if size == 0 or column[size - 1] >= 0x80:
        return False
    ends = 0
    for k in range(size):
        ends += np.int64(column[k] < 0x80)
    if ends != n:
        return False
    run = np.uint8(0)
    for k in range(size - 3):
        run |= column[k] & column[k + 1] & column[k + 2] & column[k + 3]
    return run < 0x80


@numba.njit(cache=True)
def unpack_varints(buf, starts, sizes, zigzag, low, high, rows, offsets, widths):
    """Packed varint field c (buf[starts[c]:][:sizes[c]]) into bytes offsets[c] to
    offsets[c] + widths[c] of each row of `rows` (uint8[n, row size]: a record array's
    bytes; width 0: checked, not kept), little-endian, for every c: exactly n well-formed
    varints (at most 10 bytes, the last one ended), each within low[c]..high[c]. Returns
    the first column that breaks this, or -1. (A negative int32 is written as 64-bit
    two's complement: its int64 is right.)"""
    n = rows.shape[0]
    for c in range(len(starts)):
        pos, end = starts[c], starts[c] + sizes[c]
        off, width, lo, hi, zz = offsets[c], widths[c], low[c], high[c], zigzag[c]
        if end - pos == n and n and (lo <= -64 and hi >= 63 if zz else lo <= 0):
            if not _one_byte_column(buf, pos, n, hi, zz, rows, off, width):
                return c
            continue
        if not width and not zz and lo <= 0 and hi >= SHORT_VARINTS_BELOW - 1 \
                and _short_varints(buf, pos, end, n):
            continue  # checked: n values, each in 0..2**28 - 1
        i = 0
        while pos < end:
            if i == n:
                return c
            u = np.uint64(buf[pos])
            pos += 1
            if u >= U128:  # more than one byte (most values are one)
                u &= U127
                shift = np.uint64(0)
                while True:
                    shift += U7
                    if pos == end or shift > np.uint64(63):
                        return c
                    b = np.uint64(buf[pos])
                    pos += 1
                    u |= (b & U127) << shift
                    if b < U128:
                        break
            v = np.int64(u >> np.uint64(1)) ^ -np.int64(u & np.uint64(1)) if zz else np.int64(u)
            if v < lo or v > hi:
                return c
            for j in range(width):
                rows[i, off + j] = np.uint8((v >> (8 * j)) & 0xFF)
            i += 1
        if i != n:
            return c
    return -1


class Wire:
    """One message's top-level fields, read off the wire: varint scalars by number, and
    where each length-delimited field lies. ValueError for anything it does not expect
    (the caller then lets protobuf decode the message)."""

    __slots__ = ("buf", "scalars", "fields")

    def __init__(self, data: bytes):
        self.buf = np.frombuffer(data, dtype=np.uint8)
        self.scalars: dict[int, int] = {}
        self.fields: dict[int, tuple[int, int]] = {}
        table = np.empty((MAX_FIELDS, 4), dtype=np.uint64)
        k = _scan_fields(self.buf, table)
        if k < 0:
            raise ValueError("more fields than a message of ours has" if k == TOO_MANY
                             else "a truncated field or varint, or an unexpected wire type")
        for number, wire, value, length in table[:k].tolist():
            if number in self.scalars or number in self.fields:
                raise ValueError("a field occurs twice")
            if wire == 0:
                self.scalars[number] = value
            else:
                self.fields[number] = (value, length)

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
