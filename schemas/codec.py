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

import numba
import numpy as np

from asmq.records import STEP_DTYPE
from schemas import asmq_v1_pb2 as pb

# (record field, proto field name, kind): kind is how the column travels on the wire.
STEP_COLUMNS = (
    ("node", "node", "int32"),
    ("history_length", "history_length", "uint32"),
    ("action", "action", "uint32"),
    ("random", "random", "bool"),
    ("guided", "guided", "bool"),
    ("energy_key", "energy_key", "uint32"),
    ("vertical_key", "vertical_key", "uint32"),
    ("horizontal_key", "horizontal_key", "uint32"),
    ("task_key", "task_key", "uint32"),
    ("task", "task", "uint32"),
    ("y", "y", "uint32"),
    ("x", "x", "uint32"),
    ("sprays", "sprays", "uint32"),
    ("used", "used", "uint32"),
    ("reward", "reward", "sint32"),
    ("bootstrap", "bootstrap", "bool"),
    ("completed", "completed", "bool"),
    ("crashed", "crashed", "bool"),
    ("ene_size", "ene_size", "uint32"),
    ("pos_size", "pos_size", "uint32"),
)
_FIELD_NUMBER = {f.name: f.number for f in pb.StepBlock.DESCRIPTOR.fields}


@numba.njit(cache=True)
def _varints(values, zigzag):
    """Packed varint bytes of an int64 array (two's complement 64-bit for negatives, as
    protobuf writes int32; zigzag for sint32)."""
    out = np.empty(len(values) * 10, dtype=np.uint8)
    n = 0
    for i in range(len(values)):
        v = values[i]
        if zigzag:
            u = np.uint64((v << 1) ^ (v >> 63))
        else:
            u = np.uint64(v)
        while u >= 0x80:
            out[n] = np.uint8((u & np.uint64(0x7F)) | np.uint64(0x80))
            u >>= np.uint64(7)
            n += 1
        out[n] = np.uint8(u)
        n += 1
    return out[:n]


def _varint(value: int) -> bytes:
    return _varints(np.array([value], dtype=np.int64), False).tobytes()


def _field(name: str, payload: bytes) -> bytes:
    """A length-delimited field: what a packed repeated field looks like on the wire."""
    if not payload:
        return b""
    tag = _varint(_FIELD_NUMBER[name] << 3 | 2)
    return tag + _varint(len(payload)) + payload


def _column_bytes(values: np.ndarray, kind: str) -> bytes:
    if kind == "bool":
        return values.astype(np.uint8).tobytes()
    if kind == "float":
        return np.ascontiguousarray(values, dtype="<f4").tobytes()
    return _varints(values.astype(np.int64), kind == "sint32").tobytes()


def encode_step_block(records: np.ndarray, seq: int, episode: int, greedy: bool,
                      first_step: int, episode_done: bool) -> bytes:
    """One `StepBlock` from consecutive step records of one episode."""
    header = pb.StepBlock(seq=seq, episode=episode, greedy=greedy, first_step=first_step,
                          episode_done=episode_done).SerializeToString()
    parts = [header]
    for name, proto, kind in STEP_COLUMNS:
        parts.append(_field(proto, _column_bytes(records[name], kind)))
    tabled = ~np.isnan(records["t1"][:, 0])
    parts.append(_field("q", _column_bytes(records["q"], "float")))
    parts.append(_field("tabled", _column_bytes(tabled, "bool")))
    parts.append(_field("t1", _column_bytes(records["t1"][tabled], "float")))
    parts.append(_field("t2", _column_bytes(records["t2"][tabled], "float")))
    return b"".join(parts)


def decode_step_block(payload: bytes) -> tuple[pb.StepBlock, np.ndarray]:
    """The message and its steps as `STEP_DTYPE` records (episode and step filled in)."""
    msg = pb.StepBlock.FromString(payload)
    n = len(msg.action)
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
                      scores: np.ndarray, optimal: np.ndarray, remaining: np.ndarray) -> bytes:
    header = pb.EvalStepBlock(seq=seq, episode=episode, greedy=greedy,
                              first_step=first_step).SerializeToString()
    numbers = {f.name: f.number for f in pb.EvalStepBlock.DESCRIPTOR.fields}
    parts = [header]
    for name, values, zigzag in (("score", scores, True), ("optimal_mask", optimal, False),
                                 ("remaining", remaining, False)):
        payload = _varints(np.asarray(values, dtype=np.int64), zigzag).tobytes()
        if payload:
            parts.append(_varint(numbers[name] << 3 | 2) + _varint(len(payload)) + payload)
    return b"".join(parts)


def decode_eval_block(payload: bytes) -> pb.EvalStepBlock:
    return pb.EvalStepBlock.FromString(payload)
