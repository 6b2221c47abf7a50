"""The readable definition of a `StepBlock`'s bytes, which the tests hold the compiled
encoder (`asmq.schemas.codec.encode_step_block`) to: the protobuf header, then each column
as protobuf writes a packed repeated field (tag, length, values), in plain Python and
numpy, sharing no code with the encoder it checks."""

from __future__ import annotations

import numpy as np

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import STEP_COLUMNS

FIELD_NUMBER = {f.name: f.number for f in pb.StepBlock.DESCRIPTOR.fields}


def varint(value: int) -> bytes:
    """One non-negative varint."""
    out = bytearray()
    while value >= 0x80:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def field(name: str, payload: bytes) -> bytes:
    """A length-delimited field (a packed repeated field on the wire); none when empty,
    as protobuf leaves out an empty packed field."""
    if not payload:
        return b""
    return varint(FIELD_NUMBER[name] << 3 | 2) + varint(len(payload)) + payload


def packed_ints(values: np.ndarray, kind: str) -> bytes:
    """Integers as protobuf packs them: int32 as 64-bit two's complement, sint32 zigzag."""
    out = []
    for v in values.tolist():
        if kind == "sint32":
            v = (v << 1) ^ (v >> 63)
        out.append(varint(v & 0xFFFFFFFFFFFFFFFF))
    return b"".join(out)


def floats(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def encode_step_block_reference(records: np.ndarray, seq: int, episode: int, greedy: bool,
                                first_step: int, episode_done: bool, first_unix_ns: int = 0,
                                last_unix_ns: int = 0) -> bytes:
    header = pb.StepBlock(seq=seq, episode=episode, greedy=greedy, first_step=first_step,
                          episode_done=episode_done, steps=len(records),
                          first_unix_ns=first_unix_ns,
                          last_unix_ns=last_unix_ns).SerializeToString()
    tabled = ~np.isnan(records["t1"][:, 0])
    q = records["q"]
    if not q.view(np.uint32)[~records["guided"]].any():  # every unguided step's Q is 0
        q = q[records["guided"]]
    t2_zero = tabled & ~records["t2"].view(np.uint32).any(axis=1)  # +0 for every action
    return b"".join((
        header,
        *(field(proto, packed_ints(records[name].astype(np.int64), kind))
          for name, proto, kind in STEP_COLUMNS),
        field("q", floats(q)),
        field("tabled", tabled.astype(np.uint8).tobytes()),
        field("t1", floats(records["t1"][tabled])),
        field("t2_zero", t2_zero.astype(np.uint8).tobytes() if t2_zero.any() else b""),
        field("t2", floats(records["t2"][tabled & ~t2_zero])),
    ))
