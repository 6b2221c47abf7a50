"""The compiled step-block encoder: the same bytes as the readable one, and a round trip
through the decoder gives the records back exactly."""

import numpy as np
import pytest

from asmq.records import empty_records
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import decode_step_block, encode_step_block
from asmq.training import make_learner
from tests.conftest import short_battery_config
from tests.reference_codec import encode_step_block_reference


def blocks_of(algo: str, sizes=(1024, 333, 1)):
    learner = make_learner(short_battery_config(**{"learner.algo": algo}))
    for episode in range(4):
        learner.start_episode(greedy=episode == 3)  # greedy: nodes of -1 too
        size = sizes[episode % len(sizes)]
        while not learner.episode_done:
            yield learner.run_block(size).copy()
        learner.finish_episode()


@pytest.mark.parametrize("algo", ["q", "asm", "asm-bootstrap"])
def test_the_compiled_encoder_writes_the_reference_bytes(algo):
    for i, block in enumerate(blocks_of(algo)):
        args = (block, 1000 + i, 7, i % 2 == 0, 5 * i, i % 3 == 0)
        payload = encode_step_block(*args)
        assert payload == encode_step_block_reference(*args)
        msg, records = decode_step_block(payload)
        assert msg.seq == 1000 + i and msg.steps == len(block)
        for name in block.dtype.names:
            if name in ("episode", "step"):
                continue
            assert records[name].tobytes() == block[name].tobytes(), name


def test_edge_values_and_empty_blocks():
    records = empty_records(5)
    records["node"] = [-1, 0, 127, 128, 2**31 - 1]
    records["history_length"] = [0, 1, 16383, 16384, 2**31 - 1]
    records["reward"] = [-1, 0, 1, -1, 1]
    records["energy_key"] = [0, 127, 128, 32767, 5]
    records["t1"] = np.nan
    records["t2"] = np.nan
    records["t1"][1] = [0.0, -0.0, 1e-45, -1.5, np.inf, 3.0]
    records["t2"][1] = [np.float32(0.1)] * 6
    records["q"][4] = [-np.inf, 1.0, -0.0, 2.0, 3.0, 4.0]
    for block in (records, records[:0], records[1:2], records[::2]):
        payload = encode_step_block(block, 3, 2, False, 9, True)
        assert payload == encode_step_block_reference(block, 3, 2, False, 9, True)
        msg = pb.StepBlock.FromString(payload)
        assert list(msg.node) == block["node"].tolist()
        assert list(msg.reward) == block["reward"].tolist()
        _, back = decode_step_block(payload)
        for name in ("q", "t1", "t2", "node", "history_length", "reward"):
            assert back[name].tobytes() == block[name].tobytes(), name


def test_the_tabled_flag_is_t1_first_value_not_nan_whatever_its_bits():
    """The compiled pass reads t1[0]'s bits: infinities, zeros of both signs and
    subnormals are tabled; a NaN of either sign or any payload is not."""
    values = np.array([np.inf, -np.inf, 0.0, -0.0, 1e-45, -1e-45, 3.5], dtype=np.float32)
    nans = np.array([0x7FC00000, 0xFFC00000, 0x7F800001, 0xFFFFFFFF, 0x7F840000],
                    dtype=np.uint32).view(np.float32)
    records = empty_records(len(values) + len(nans))
    records["t1"] = np.nan
    records["t2"] = np.nan
    records["t1"][: len(values), 0] = values
    records["t1"][len(values):, 0] = nans
    payload = encode_step_block(records, 1, 0, False, 0, False)
    assert payload == encode_step_block_reference(records, 1, 0, False, 0, False)
    assert list(pb.StepBlock.FromString(payload).tabled) == [True] * len(values) + \
        [False] * len(nans)


def test_only_step_records_are_taken():
    with pytest.raises((TypeError, ValueError, KeyError)):
        encode_step_block(np.zeros(3, dtype=[("node", np.int32)]), 0, 0, False, 0, False)


def test_q_travels_for_the_guided_steps_only_unless_another_step_has_a_value():
    """An unguided state's Q is 0 for every action, so a block carries Q(s, .) for its
    guided steps only; should an unguided step hold anything else (a -0, say), the block
    carries every step's, as blocks did before. Either way it reads back bit for bit."""
    records = empty_records(6)
    records["t1"] = np.nan
    records["t2"] = np.nan
    records["guided"] = [True, False, True, False, False, False]
    records["q"][[0, 2]] = np.random.default_rng(0).normal(size=(2, 6))
    negative_zero = records.copy()
    negative_zero["q"][3, 1] = -0.0
    for block, q_values in ((records, 2 * 6), (negative_zero, 6 * 6)):
        payload = encode_step_block(block, 3, 2, False, 9, True)
        assert payload == encode_step_block_reference(block, 3, 2, False, 9, True)
        assert len(pb.StepBlock.FromString(payload).q) == q_values
        _, back = decode_step_block(payload)
        assert back["q"].tobytes() == block["q"].tobytes()


def test_t2_travels_for_the_tabled_steps_whose_table_is_not_all_zero():
    """Most T2 tables are +0 for every action: `t2_zero` marks those tabled steps and t2
    leaves them out (a -0 is a value, and travels); a block with none of them has no
    `t2_zero` at all, as blocks had before. Each reads back bit for bit, and a `t2_zero`
    on a step with no table is refused."""
    records = empty_records(5)
    records["t1"] = np.nan
    records["t2"] = np.nan
    records["t1"][:4] = 1.0  # steps 0-3 tabled
    records["t2"][:4] = 0.0
    records["t2"][1] = [0.5, 0, 0, 0, 0, 0]
    records["t2"][3, 2] = -0.0
    for block, zero in ((records, [True, False, True, False, False]),
                        (records[[1, 3, 4]], None)):
        payload = encode_step_block(block, 3, 2, False, 9, True)
        assert payload == encode_step_block_reference(block, 3, 2, False, 9, True)
        msg = pb.StepBlock.FromString(payload)
        assert (list(msg.t2_zero) or None) == zero
        assert len(msg.t2) == 6 * 2
        _, back = decode_step_block(payload)
        assert back["t2"].tobytes() == block["t2"].tobytes()
    msg = pb.StepBlock.FromString(encode_step_block(records, 3, 2, False, 9, True))
    msg.t2_zero[4] = True
    with pytest.raises(ValueError, match="t2_zero"):
        decode_step_block(msg.SerializeToString())
