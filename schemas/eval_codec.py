"""EvalStepBlocks <-> bytes: the evaluator's E(s, a), Π* and C* columns, written and checked
off the wire as `asmq.schemas.codec` does StepBlocks (the same column writer and varint
check, `asmq.schemas.wire`), with protobuf as the reference and fallback."""

from __future__ import annotations

import numba
import numpy as np

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.wire import BlockHeader, Wire, block_header, put_column, unpack_varints


def encode_eval_block(seq: int, episode: int, greedy: bool, first_step: int,
                      scores: np.ndarray, optimal: np.ndarray, remaining: np.ndarray,
                      first_unix_ns: int = 0, last_unix_ns: int = 0) -> bytes:
    header = pb.EvalStepBlock(seq=seq, episode=episode, greedy=greedy, first_step=first_step,
                              steps=len(scores), first_unix_ns=first_unix_ns,
                              last_unix_ns=last_unix_ns).SerializeToString()
    n = len(scores)
    out = np.empty(len(header) + 30 * n + 32, dtype=np.uint8)
    out[: len(header)] = np.frombuffer(header, dtype=np.uint8)
    size = _eval_fields(np.asarray(scores, dtype=np.int64), np.asarray(optimal, dtype=np.int64),
                        np.asarray(remaining, dtype=np.int64), _EVAL_NUMBERS, out, len(header))
    return out[:size].tobytes()


@numba.njit(cache=True, _nrt=False)
def _eval_fields(scores, optimal, remaining, numbers, out, pos):
    """The three EvalStepBlock columns (score zigzag) at out[pos:], as `codec._columns`
    writes a StepBlock's; none for an empty block."""
    if len(scores) == 0:
        return pos
    pos = put_column(out, pos, numbers[0], scores, True)
    pos = put_column(out, pos, numbers[1], optimal, False)
    return put_column(out, pos, numbers[2], remaining, False)


_EVAL_FIELDS = {f.name: f.number for f in pb.EvalStepBlock.DESCRIPTOR.fields}
_EVAL_NUMBERS = np.array([_EVAL_FIELDS[n] for n in ("score", "optimal_mask", "remaining")])
_EVAL_ZIGZAG = np.array([True, False, False])


def decode_eval_block(payload: bytes) -> pb.EvalStepBlock:
    return pb.EvalStepBlock.FromString(payload)


def check_eval_columns(payload: bytes) -> BlockHeader:
    """The header of one EvalStepBlock whose columns each hold `steps` well-formed values
    that fit their fields, read off the wire by one compiled pass (what the recorder needs
    to write it as it came). ValueError if it does not decode or its columns do not."""
    try:
        w = Wire(payload)
        header = block_header(w.scalars, _EVAL_FIELDS)
        where = [w.fields.get(number, (0, 0)) for number in _EVAL_NUMBERS]
        if header.steps and not any(size == 0 for _, size in where) and unpack_varints(
                w.buf, np.array([p for p, _ in where], dtype=np.int64),
                np.array([size for _, size in where], dtype=np.int64), _EVAL_ZIGZAG,
                _EVAL_LOW, _EVAL_HIGH, np.empty((header.steps, 0), dtype=np.uint8),
                _EVAL_NONE, _EVAL_NONE) < 0:
            return header
        fast = None  # the wire reader's columns are not what it expects: protobuf decides
    except ValueError as exc:
        fast = exc
    e = _by_protobuf(payload, fast)
    for name in ("score", "optimal_mask", "remaining"):
        if len(getattr(e, name)) != e.steps:
            raise ValueError(f"column {name} has {len(getattr(e, name))} values for "
                             f"{e.steps} steps")
    return _header(e)


# the eval columns' values: sint32, uint32, uint32; checked, not kept
_EVAL_LOW = np.array([-2**31, 0, 0], dtype=np.int64)
_EVAL_HIGH = np.array([2**31 - 1, 2**32 - 1, 2**32 - 1], dtype=np.int64)
_EVAL_NONE = np.zeros(3, dtype=np.int64)


def decode_eval_columns(payload: bytes) -> tuple[BlockHeader, np.ndarray, np.ndarray]:
    """(header, E(s, a), optimal mask) of one EvalStepBlock, both int64, read off the
    wire. ValueError if it does not decode or its columns do not hold `steps` values."""
    try:
        w = Wire(payload)
        header = block_header(w.scalars, _EVAL_FIELDS)
        n = header.steps
        return (header, w.ints(_EVAL_FIELDS["score"], n, zigzag=True),
                w.ints(_EVAL_FIELDS["optimal_mask"], n))
    except ValueError as fast:
        e = _by_protobuf(payload, fast)
    if len(e.score) != e.steps or len(e.optimal_mask) != e.steps:
        raise ValueError(f"eval block {e.seq}: its columns do not hold {e.steps} steps")
    return (_header(e), np.array(e.score, dtype=np.int64),
            np.array(e.optimal_mask, dtype=np.int64))


def decode_eval_steps(payload: bytes) -> tuple[BlockHeader, np.ndarray, np.ndarray,
                                               np.ndarray]:
    """`decode_eval_columns` and the third column: (header, E(s, a), optimal mask, C*(s)),
    all int64. ValueError if it does not decode or its columns do not hold `steps`
    values."""
    try:
        w = Wire(payload)
        header = block_header(w.scalars, _EVAL_FIELDS)
        n = header.steps
        return (header, w.ints(_EVAL_FIELDS["score"], n, zigzag=True),
                w.ints(_EVAL_FIELDS["optimal_mask"], n), w.ints(_EVAL_FIELDS["remaining"], n))
    except ValueError as fast:
        e = _by_protobuf(payload, fast)
    if not len(e.score) == len(e.optimal_mask) == len(e.remaining) == e.steps:
        raise ValueError(f"eval block {e.seq}: its columns do not hold {e.steps} steps")
    return (_header(e), np.array(e.score, dtype=np.int64),
            np.array(e.optimal_mask, dtype=np.int64), np.array(e.remaining, dtype=np.int64))


def _by_protobuf(payload: bytes, fast: ValueError | None) -> pb.EvalStepBlock:
    """The fallback for what the wire reader does not expect (`fast`: why it did not);
    ValueError with both reasons if it does not decode."""
    try:
        return pb.EvalStepBlock.FromString(payload)
    except Exception as exc:
        why = f"{exc}; {fast}" if fast is not None else str(exc)
        raise ValueError(f"an eval block does not decode ({why})") from None


def _header(e: pb.EvalStepBlock) -> BlockHeader:
    """The header of a block the protobuf library decoded, its times included."""
    return BlockHeader(e.seq, e.episode, e.greedy, e.first_step, e.steps,
                       first_unix_ns=e.first_unix_ns, last_unix_ns=e.last_unix_ns)
