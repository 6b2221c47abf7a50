"""The wire format: generated code is current, and blocks round-trip exactly."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from asmq.config import build_config
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import _decode_fast, decode_step_block, encode_step_block
from asmq.schemas.eval_codec import decode_eval_block, encode_eval_block
from asmq.training import make_learner
from tests.conftest import short_battery_config

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas"


def test_regenerating_the_protobuf_code_changes_nothing(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", f"-I{SCHEMAS}", f"--python_out={tmp_path}",
         f"--pyi_out={tmp_path}", str(SCHEMAS / "asmq_v1.proto")],
        check=True,
    )
    for name in ("asmq_v1_pb2.py", "asmq_v1_pb2.pyi"):
        assert (tmp_path / name).read_text() == (SCHEMAS / name).read_text(), name


def test_step_blocks_round_trip_every_field():
    trainer = make_learner(short_battery_config(**{"learner.algo": "asm", "seed": 11}))
    records = np.concatenate([trainer.run_episode().records for _ in range(4)])
    assert records["crashed"].any() and records["completed"].any() and (records["reward"] < 0).any()
    for start in range(0, len(records), 1024):
        block = records[start : start + 1024]
        episode = int(block["episode"][0])
        block = block[block["episode"] == episode]
        payload = encode_step_block(block, 7, episode, False, int(block["step"][0]), True)
        msg, back = decode_step_block(payload)
        assert (msg.seq, msg.episode, msg.episode_done) == (7, episode, True)
        # the fast path itself, not its protobuf fallback (which is ~3x slower)
        _, fast = _decode_fast(payload)
        for name in records.dtype.names:
            np.testing.assert_array_equal(back[name], block[name], err_msg=name)
            np.testing.assert_array_equal(fast[name], block[name], err_msg=name)


def test_encoded_block_is_an_ordinary_protobuf_message():
    """What any protobuf reader gets of a block: each column's values, Q(s, .) for the
    guided steps only (an unguided state's Q is 0), T1 and T2 for the tabled steps."""
    trainer = make_learner(build_config("small", overrides={"learner.algo": "asm"}))
    block = trainer.run_episode().records[:50].copy()
    block["guided"] = np.arange(50) % 3 == 0  # as a later episode's states are
    block["q"][block["guided"]] = np.random.default_rng(0).normal(size=(17, 6))
    msg = pb.StepBlock.FromString(encode_step_block(block, 1, 0, True, 0, False))
    assert list(msg.action) == block["action"].tolist()
    assert list(msg.node) == block["node"].tolist()
    assert np.array_equal(np.array(msg.q, dtype=np.float32).reshape(-1, 6),
                          block["q"][block["guided"]]) and msg.greedy
    assert not block["q"][~block["guided"]].any()
    # what the library writes, the fast decoder reads
    again = pb.StepBlock()
    again.CopyFrom(msg)
    _, back = _decode_fast(again.SerializeToString())
    np.testing.assert_array_equal(back["q"], block["q"])
    np.testing.assert_array_equal(back["action"], block["action"])


def test_greedy_nodes_and_negative_values_survive():
    block = np.zeros(3, dtype=make_learner(build_config("small")).run_episode().records.dtype)
    block["node"] = [-1, 5, -1]
    block["reward"] = [-1, 0, 1]
    block["t1"] = np.nan
    block["t2"] = np.nan
    _, back = decode_step_block(encode_step_block(block, 0, 0, True, 0, True))
    assert back["node"].tolist() == [-1, 5, -1] and back["reward"].tolist() == [-1, 0, 1]


def test_eval_blocks_round_trip():
    """The compiled encoder writes protobuf's own bytes, multi-byte values included."""
    scores = np.array([1, -1, -50, 1, -2**31])
    masks = np.array([3, 0, 32, 16, 63], dtype=np.uint8)
    remaining = np.array([10, 9, 9, 8, 2**32 - 1])
    payload = encode_eval_block(4, 2, False, 100, scores, masks, remaining, 7, 8)
    msg = decode_eval_block(payload)
    assert payload == pb.EvalStepBlock(
        seq=4, episode=2, first_step=100, steps=5, first_unix_ns=7, last_unix_ns=8,
        score=scores.tolist(), optimal_mask=masks.tolist(),
        remaining=remaining.tolist()).SerializeToString()
    assert (msg.seq, msg.episode, msg.first_step) == (4, 2, 100)
    assert list(msg.score) == scores.tolist() and list(msg.optimal_mask) == masks.tolist()
    assert list(msg.remaining) == remaining.tolist()
    assert encode_eval_block(4, 2, False, 100, scores[:0], masks[:0], remaining[:0]) == \
        pb.EvalStepBlock(seq=4, episode=2, first_step=100).SerializeToString()


PROTO_KIND = {"int32": "int32", "uint32": "uint32", "enum": "enum", "sint32": "sint32", "bool": "bool",
              "guided-float": "float", "tabled-float": "float", "nonzero-tabled-float": "float"}


def test_the_step_field_table_is_the_step_block_message():
    """Each column of asmq.records.STEP_FIELDS is a repeated StepBlock field of the same
    name and kind, and StepBlock has no column the table lacks (`tabled` and `t2_zero` are
    the codec's)."""
    from google.protobuf.descriptor import FieldDescriptor

    from asmq.records import STEP_DTYPE, STEP_FIELDS

    kinds = {v: k.lower().removeprefix("type_") for k, v in vars(FieldDescriptor).items()
             if k.startswith("TYPE_")}
    fields = pb.StepBlock.DESCRIPTOR.fields_by_name
    for f in STEP_FIELDS:
        assert f.name in STEP_DTYPE.names
        if not f.column:
            continue
        assert f.name in fields, f.name
        assert fields[f.name].is_repeated, f.name
        assert kinds[fields[f.name].type] == PROTO_KIND[f.wire], f.name
    repeated = {n for n, d in fields.items() if d.is_repeated}
    assert repeated - {f.name for f in STEP_FIELDS if f.column} == {"tabled", "t2_zero"}


def test_partial_views_use_the_full_messages_field_numbers():
    """The header and scoring views parse the same bytes: same name, same number and type."""
    for view, full in ((pb.StepBlockHeader, pb.StepBlock), (pb.StepBlockForScoring, pb.StepBlock),
                       (pb.EvalStepBlockHeader, pb.EvalStepBlock)):
        for name, field in view.DESCRIPTOR.fields_by_name.items():
            twin = full.DESCRIPTOR.fields_by_name[name]
            assert (field.number, field.type, field.is_repeated) == (twin.number, twin.type, twin.is_repeated), (
                f"{view.DESCRIPTOR.name}.{name}")


def test_action_as_an_enum_keeps_the_bytes_of_a_uint32():
    """`repeated Action action` is a packed varint like the `uint32` it was: a block encoded
    by the codec parses with a uint32 view of field 12 to the same values, and back."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    from asmq.records import STEP_DTYPE
    from asmq.schemas.codec import decode_step_block, encode_step_block

    proto = descriptor_pb2.FileDescriptorProto(name="old.proto", package="old", syntax="proto3")
    old = proto.message_type.add(name="Old")
    old.field.add(name="action", number=12, type=descriptor_pb2.FieldDescriptorProto.TYPE_UINT32,
                  label=descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED)
    pool = descriptor_pool.DescriptorPool()
    Old = message_factory.GetMessageClass(pool.Add(proto).message_types_by_name["Old"])
    records = np.zeros(7, dtype=STEP_DTYPE)
    records["action"] = [0, 1, 2, 3, 4, 5, 4]
    records["t1"] = np.nan
    payload = encode_step_block(records, 3, 1, False, 0, True)
    assert list(Old.FromString(payload).action) == [0, 1, 2, 3, 4, 5, 4]
    _, back = decode_step_block(payload)
    np.testing.assert_array_equal(back["action"], records["action"])
    assert pb.StepBlock(action=back["action"].tolist()).SerializeToString() == \
        Old(action=[0, 1, 2, 3, 4, 5, 4]).SerializeToString()


def test_the_wire_decoder_matches_protobuf():
    """decode_step_block reads the columns straight off the wire; protobuf itself is the
    reference, multi-byte varints, negative numbers and zigzag included."""
    import pytest

    from asmq.records import FLOAT_WIRES, STEP_FIELDS
    from asmq.schemas.codec import Wire
    from asmq.schemas.eval_codec import decode_eval_columns, decode_eval_steps

    rng = np.random.default_rng(1)
    n = 257
    m = pb.StepBlock(seq=300, episode=129, steps=n, first_step=4096, greedy=True,
                     episode_done=True)
    for f in STEP_FIELDS:
        if f.wire in ("uint32",):
            getattr(m, f.name).extend(rng.integers(0, 2**15, n).tolist())
        elif f.wire == "int32":
            getattr(m, f.name).extend(rng.integers(-1, 2**31, n).tolist())
        elif f.wire == "sint32":
            getattr(m, f.name).extend(rng.integers(-1, 2, n).tolist())
        elif f.wire == "bool":
            getattr(m, f.name).extend(rng.integers(0, 2, n).astype(bool).tolist())
    m.action[:] = rng.integers(0, 6, n).tolist()
    tabled = rng.integers(0, 2, n).astype(bool)
    m.tabled.extend(tabled.tolist())
    m.q.extend(rng.normal(size=6 * n).tolist())
    m.t1.extend(rng.normal(size=6 * int(tabled.sum())).tolist())
    m.t2.extend(rng.normal(size=6 * int(tabled.sum())).tolist())
    data = m.SerializeToString()
    Wire(data)  # the fast path reads it (no fallback)
    header, records = decode_step_block(data)
    assert tuple(header)[:6] == (300, 129, True, 4096, n, True)
    assert np.array_equal(records["step"], 4096 + np.arange(n))
    for f in STEP_FIELDS:
        if f.column and f.wire not in FLOAT_WIRES:
            assert np.array_equal(records[f.name], np.array(getattr(m, f.name))), f.name
    assert np.array_equal(records["q"], np.array(m.q, dtype=np.float32).reshape(n, 6))
    assert np.array_equal(records["t1"][tabled], np.array(m.t1, dtype=np.float32).reshape(-1, 6))
    assert np.isnan(records["t2"][~tabled]).all()
    e = pb.EvalStepBlock(seq=300, steps=n)
    e.score.extend(rng.integers(-2**31, 2**31, n).tolist())
    e.optimal_mask.extend(rng.integers(0, 64, n).tolist())
    head, score, mask = decode_eval_columns(e.SerializeToString())
    assert (head.seq, head.steps) == (300, n)
    assert np.array_equal(score, np.array(e.score)) and np.array_equal(mask, e.optimal_mask)
    # the three columns (asmq.open's steps): off the wire, and by protobuf where the wire
    # reader does not expect the message (a column in two parts, which protobuf joins)
    e.remaining.extend(rng.integers(0, 2**32, n).tolist())
    whole = e.SerializeToString()
    split = pb.EvalStepBlock(seq=300, steps=n, score=e.score, optimal_mask=e.optimal_mask,
                             remaining=e.remaining[:9]).SerializeToString() + \
        pb.EvalStepBlock(remaining=e.remaining[9:]).SerializeToString()
    with pytest.raises(ValueError):
        Wire(split)
    for payload in (whole, split):
        head, score, mask, remaining = decode_eval_steps(payload)
        assert (head.seq, head.steps) == (300, n) and np.array_equal(score, e.score)
        assert np.array_equal(mask, e.optimal_mask) and np.array_equal(remaining, e.remaining)
    short = pb.EvalStepBlock(seq=1, steps=2, score=[1, 1], optimal_mask=[1, 1], remaining=[3])
    with pytest.raises(ValueError):
        decode_eval_steps(short.SerializeToString())
    # a block with no steps, and a malformed one
    head, empty = decode_step_block(pb.StepBlock(seq=1).SerializeToString())
    assert len(empty) == 0 and head.seq == 1
    with pytest.raises(ValueError):
        decode_step_block(data[:-3])


def test_a_value_that_does_not_fit_its_field_is_refused_not_wrapped():
    """A uint32 on the wire that an int16 record field cannot hold (task 70,000 would
    read as 4,464) is a ValueError from the wire decoder and from its protobuf fallback;
    a bool byte of 2, from the wire decoder (protobuf reads it as true); a header that
    claims steps the message does not carry, before any room is made for them."""
    import pytest

    from asmq.records import VARINT_FIELDS

    def block(**columns):
        m = pb.StepBlock(seq=1, steps=2)
        for f in VARINT_FIELDS:
            getattr(m, f.name).extend([0, 0])
        m.q.extend([0.0] * 12)
        m.tabled.extend([False, False])
        for name, values in columns.items():
            getattr(m, name)[:] = values
        return m.SerializeToString()

    _, records = _decode_fast(block(task=[3, 32767]))
    assert records["task"].tolist() == [3, 32767]
    for decode in (_decode_fast, decode_step_block):
        with pytest.raises(ValueError, match="task"):
            decode(block(task=[70_000, 0]))
    for flag in ("guided", "tabled"):
        number = pb.StepBlock.DESCRIPTOR.fields_by_name[flag].number
        tag = number << 3 | 2  # the tag (a varint), then the length: two steps' bools
        field = (bytes([tag]) if tag < 0x80 else bytes([tag & 0x7F | 0x80, tag >> 7])) + b"\x02"
        two = block(**{flag: [True, True]}).replace(field + b"\x01\x01", field + b"\x02\x01")
        assert two != block(**{flag: [True, True]})
        with pytest.raises(ValueError, match=flag):
            _decode_fast(two)
    huge = pb.StepBlock.FromString(block())
    huge.steps = 2**32 - 1
    with pytest.raises(ValueError):
        decode_step_block(huge.SerializeToString())


def _read_varint(data: bytes, pos: int, end: int) -> tuple[int, int]:
    """One varint of at most ten bytes, as the encoding guide reads it."""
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


def _varints_by_the_book(data: bytes, n: int, zigzag: bool, low: int, high: int):
    """`unpack_varints` of one column, written from the protobuf encoding guide: the
    values, or None where it must refuse the column."""
    values, pos = [], 0
    while pos < len(data):
        try:
            u, pos = _read_varint(data, pos, len(data))
        except ValueError:
            return None
        values.append((u >> 1) ^ -(u & 1) if zigzag else u - (1 << 64) * (u >> 63))
    if len(values) != n or any(not low <= v <= high for v in values):
        return None
    return values


def _fields_by_the_book(data: bytes):
    """A message's top-level fields from the protobuf encoding guide, as `Wire` keeps
    them ({number: value}, {number: (start, length)}), or None where `Wire` must refuse
    it: a truncated varint or field, a varint past 64 bits, a wire type but 0 and 2, a
    field twice, more than 64 fields."""
    scalars, fields, pos, count = {}, {}, 0, 0

    def varint(pos):
        value = 0
        for k in range(10):
            if pos >= len(data) or (k == 9 and data[pos] > 1):
                return None, pos
            value |= (data[pos] & 0x7F) << 7 * k
            pos += 1
            if data[pos - 1] < 0x80:
                return value, pos
        return None, pos

    while pos < len(data):
        tag, pos = varint(pos)
        count += 1
        if tag is None or tag & 7 not in (0, 2) or count > 64:
            return None
        value, pos = varint(pos)
        if value is None or tag >> 3 in scalars or tag >> 3 in fields:
            return None
        if tag & 7 == 0:
            scalars[tag >> 3] = value
        elif pos + value > len(data):
            return None
        else:
            fields[tag >> 3] = (pos, value)
            pos += value
    return scalars, fields


@settings(max_examples=600, deadline=None)  # its first call may compile the scan
@given(st.one_of(
    st.binary(max_size=40),
    st.lists(st.tuples(st.integers(1, 40), st.sampled_from([0, 2, 5]),
                       st.integers(0, 2**64 - 1), st.binary(max_size=6)), max_size=70)))
@example(b"\x08" + b"\xff" * 9 + b"\x01")  # 2**64 - 1: the largest varint
@example(b"\x08" + b"\xff" * 9 + b"\x02")  # 2**64 - 1 + 2**63: past 64 bits
@example(b"\x08" + b"\x80" * 10 + b"\x00")  # eleven bytes
@example(b"\x12\x03ab")  # a field longer than what is left
def test_the_wire_reader_finds_the_fields_protobuf_would(parts):
    """`Wire` (a compiled scan) against the encoding guide, on random bytes and on
    messages of random fields (a scalar, a length-delimited field, an unknown wire type)."""
    import pytest

    from asmq.schemas.wire import Wire
    from tests.reference_codec import varint as _varint

    if isinstance(parts, bytes):
        data = parts
    else:
        out = bytearray()
        for number, wire, value, body in parts:
            out += _varint(number << 3 | wire)
            out += _varint(value) if wire == 0 else _varint(len(body)) + body
        data = bytes(out)
    expected = _fields_by_the_book(data)
    if expected is None:
        with pytest.raises(ValueError):
            Wire(data)
    else:
        w = Wire(data)
        assert (w.scalars, w.fields) == expected


@settings(max_examples=400, deadline=None)  # its first call may compile the decoder
@given(st.lists(st.one_of(st.integers(0, 0x7F), st.integers(0, 0xFF)), max_size=24),
       st.booleans(), st.integers(-70, 1),
       st.one_of(st.integers(0, 130), st.sampled_from([2**28 - 2, 2**28 - 1, 2**32 - 1])),
       st.integers(-1, 1), st.sampled_from([0, 1, 2, 4, 8]))
@example([0x81, 0x80, 0x01], False, 0, 2**32 - 1, -1, 0)  # one value, not two
@example([0xFF, 0xFF, 0xFF, 0xFF, 0x01], False, 0, 2**28 - 1, -4, 0)  # 2**28 + ..: too large
@example([0xFF, 0xFF, 0xFF, 0x7F, 0x05], False, 0, 2**28 - 1, -3, 0)  # 2**28 - 1, then 5
def test_the_wire_decoder_checks_short_varints_by_the_rules(
        data, zigzag, low, high, extra, width):
    """The consumers' check of a column of short varints (a StepBlock's usual column, often
    one byte a value): its values, written `width` bytes wide into a record and nowhere
    else, and its refusals are the varint rules' own, a byte with a continuation bit, a
    count that is off by one and a value out of range included; with a range as wide as a
    uint32's and no width, by the shortcut that decodes no value."""
    from asmq.schemas.wire import unpack_varints

    raw = bytes(data)
    n = max(0, len(raw) + extra)
    rows = np.full((n, 10), 0xAA, dtype=np.uint8)  # a record of 10 bytes, the field at 1
    bad = unpack_varints(np.frombuffer(raw, dtype=np.uint8), np.array([0]),
                         np.array([len(raw)]), np.array([zigzag]), np.array([low]),
                         np.array([high]), rows, np.array([1]), np.array([width]))
    want = _varints_by_the_book(raw, n, zigzag, low, high)
    assert (bad == -1) == (want is not None)
    if want is not None:
        written = np.zeros((n, 8), dtype=np.uint8)
        written[:, :width] = rows[:, 1 : 1 + width]
        if width:
            # the value's low `width` bytes, sign-extended back for the comparison
            shift = 64 - 8 * width
            got = (written.view(np.int64)[:, 0] << shift) >> shift
            assert got.tolist() == ((np.array(want, dtype=np.int64) << shift) >> shift).tolist()
        assert (rows[:, 0] == 0xAA).all() and (rows[:, 1 + width:] == 0xAA).all()


def _spelled_keys(path: Path) -> list[str]:
    """String literals in a module that spell a run key ("/steps", "eval/end", "alive/x")
    or hand one to `run_key`, docstrings and help texts left out."""
    import ast

    from asmq.schemas.topics import TOPICS

    keys = {t.key for t in TOPICS}
    tree = ast.parse(path.read_text())
    prose = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and \
                isinstance(body[0].value, ast.Constant):
            prose.add(id(body[0].value))  # a docstring
        if isinstance(node, ast.keyword) and node.arg in ("help", "description"):
            prose |= {id(n) for n in ast.walk(node.value)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                id(node) not in prose:
            text = node.value
            if (text.startswith("/") and text[1:] in keys) or ("/" in text and text in keys) \
                    or text.startswith("alive/"):
                found.append(f"{path}:{node.lineno}: {text!r}")
        if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(
                node.func, "attr", None)) == "run_key" and len(node.args) >= 3:
            topic = node.args[2]
            if isinstance(topic, ast.Constant) and topic.value != "**":
                found.append(f"{path}:{node.lineno}: run_key(..., {topic.value!r})")
    return found


def test_nothing_but_the_topic_table_spells_a_key():
    """Every key of a run comes from `asmq.schemas.topics` (its Topic rows, `alive_key`):
    a new topic is one row there, not a string in eight files."""
    root = Path(__file__).resolve().parents[1]
    modules = [p for folder in ("asmq", "services", "schemas") for p in (root / folder).rglob(
        "*.py") if p.name != "topics.py" and not p.name.endswith("_pb2.py")]
    found = [line for path in modules for line in _spelled_keys(path)]
    assert found == []


def test_the_key_check_sees_a_spelled_key(tmp_path):
    module = tmp_path / "m.py"
    module.write_text('"""A docstring may name /steps."""\n'
                      'x = "/eval/end"\ny = run_key(p, r, "steps")\n')
    assert [line.split(": ", 1)[1] for line in _spelled_keys(module)] == [
        "'/eval/end'", "run_key(..., 'steps')"]


def test_the_recorders_eval_block_check_reads_the_wire_as_protobuf_does():
    """`check_eval_columns`: the header of a well-formed EvalStepBlock, by the compiled
    pass or by protobuf itself (a block written unpacked); a column one value short, a
    varint cut short or a payload that is no message is a ValueError."""
    import pytest

    from asmq.schemas.eval_codec import check_eval_columns
    from tests.reference_codec import varint as _uvarint

    header = pb.EvalStepBlock(seq=4, episode=2, greedy=True, first_step=100, steps=3,
                              first_unix_ns=5, last_unix_ns=6).SerializeToString()

    def block(remaining=(9, 300, 0), packed=True) -> bytes:
        columns = ((10, [2, 1, 99]), (11, [3, 0, 32]), (12, list(remaining)))  # zigzag E
        if packed:
            return header + b"".join(bytes([number << 3 | 2]) + _uvarint(len(body)) + body
                                     for number, values in columns
                                     for body in [b"".join(map(_uvarint, values))])
        return header + b"".join(bytes([number << 3]) + _uvarint(v)
                                 for number, values in columns for v in values)

    assert block() == encode_eval_block(4, 2, True, 100, np.array([1, -1, -50]),
                                        np.array([3, 0, 32]), np.array([9, 300, 0]), 5, 6)
    assert tuple(check_eval_columns(block())) == (4, 2, True, 100, 3, False, 5, 6)
    assert tuple(check_eval_columns(block(packed=False))) == (4, 2, True, 100, 3, False, 5, 6)
    from asmq.schemas.eval_codec import decode_eval_columns, decode_eval_steps

    for decode in (decode_eval_columns, decode_eval_steps):  # by protobuf: the times kept
        unpacked, packed = decode(block(packed=False)), decode(block())
        assert tuple(unpacked[0]) == tuple(packed[0]) == (4, 2, True, 100, 3, False, 5, 6)
        assert all((u == p).all() for u, p in zip(unpacked[1:], packed[1:]))
    for bad in (block(remaining=(9, 300)), block()[:-1] + b"\x80", b"\xff\xff"):
        with pytest.raises(ValueError):
            check_eval_columns(bad)


@pytest.mark.parametrize("payload", [b"\x08", b"\x0a\xff", bytes(range(40))])
def test_a_block_no_reader_decodes_says_why_from_both(payload):
    """The fast path's reason survives the protobuf library's refusal (the one-line error
    a consumer logs names both)."""
    from asmq.schemas.codec import decode_step_block, decode_step_columns

    for decode in (decode_step_block, lambda p: decode_step_columns(p, ("task",))):
        with pytest.raises(ValueError) as refused:
            decode(payload)
        said = str(refused.value)
        assert said.startswith("a step block does not decode (Error parsing"), said
        assert "truncated field or varint" in said, said  # the fast path's why
