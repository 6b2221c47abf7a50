"""What one step block costs each process that handles it, per step (the stages of a recorded run).

    python benchmarks/bench_codec.py                  # blocks of 6,000 steps: one asm episode
    python benchmarks/bench_codec.py --block 1024 --algo asm-bootstrap --repeat 500

A block of `--block` steps from a paper-preset run of the learner (after 50 learning episodes),
each operation timed over `--repeat` calls and printed in ns per step: the trainer's
encoding, protobuf's own parse of the same bytes (what a generic reader pays, and what
the consumers' checks cost before they read the wire themselves), the full decode into
step records (replay, readers), the consumers' check (`trust.check_step_block`: every
column checked, the state columns kept and held to the world; beside it, the check as
protobuf did it before, without the world's limits), the evaluator's scoring
(Π* masks, as the evaluator sends them) and the encoding of its eval block, and the
recorder's zstd of about one MCAP chunk (1 MiB) of such blocks, at levels 1 and 3. The
process keeps its freed memory as the services do (`startup.keep_freed_memory`): without
it, each block's buffers are fresh pages, and their faults outweigh the work here.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import zstandard

from asmq.config import build_config
from asmq.metrics import Scorer
from asmq.records import VARINT_FIELDS
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import decode_step_block, encode_step_block
from asmq.schemas.eval_codec import encode_eval_block
from asmq.services import trust
from asmq.services.processes.startup import keep_freed_memory
from asmq.training import make_learner


def per_step(call, repeat: int, steps: int) -> float:
    call()
    started = time.perf_counter()
    for _ in range(repeat):
        call()
    return (time.perf_counter() - started) / repeat / steps * 1e9


def protobuf_check(payload: bytes) -> dict:
    """The consumers' check as it was before the wire decoder did it: protobuf's parse,
    each column's length, then the state columns as arrays (no range checks)."""
    msg = pb.StepBlock.FromString(payload)
    n = msg.steps
    for f in VARINT_FIELDS:
        if len(getattr(msg, f.name)) != n:
            raise ValueError(f.name)
    tabled = sum(msg.tabled)
    if len(msg.q) not in (6 * n, 6 * sum(msg.guided)) or len(msg.t1) != 6 * tabled or \
            len(msg.t2) != 6 * (tabled - sum(msg.t2_zero)):
        raise ValueError("floats")
    return {name: np.asarray(getattr(msg, name)) for name in trust.CHECKED_COLUMNS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="asm")
    parser.add_argument("--repeat", type=int, default=300)
    parser.add_argument("--block", type=int, default=6000, help="steps per block (6000)")
    args = parser.parse_args()
    keep_freed_memory()  # as each service does at start: freed buffers are not faulted in again
    BLOCK = args.block
    config = build_config("paper", overrides={"learner.algo": args.algo})
    learner = make_learner(config)
    for _ in range(50):
        learner.run_episode(copy_records=False)
    parts = []
    while sum(map(len, parts)) < BLOCK * (2 + (1 << 20) // (60 * BLOCK)):  # a converged learner's episodes are short
        parts.append(learner.run_episode().records)
    steps = np.concatenate(parts)
    block = steps[BLOCK : 2 * BLOCK]
    payload = encode_step_block(block, 1, 50, False, BLOCK, False)
    limits = trust.StepLimits(learner.world[2].astype("int64"),
                              learner.dataset.battery_actions, config.env.max_steps)
    checked = trust.check_step_block(payload, limits)
    scorer = Scorer.for_dataset(learner.dataset)
    blocks = max(1, (1 << 20) // len(payload))  # about one MCAP chunk
    chunk = b"".join(encode_step_block(steps[i * BLOCK : (i + 1) * BLOCK], i, 50, False, 0,
                                       False) for i in range(1, blocks + 1))
    zstd1, zstd3 = zstandard.ZstdCompressor(level=1), zstandard.ZstdCompressor(level=3)
    scores, optimal, remaining = scorer.score_columns(checked.records)
    rows = [
        ("trainer: encode_step_block", lambda: encode_step_block(block, 1, 50, False, BLOCK,
                                                                 False)),
        ("protobuf parse (StepBlock.FromString)", lambda: pb.StepBlock.FromString(payload)),
        ("decode_step_block (all columns)", lambda: decode_step_block(payload)),
        ("consumers: trust.check_step_block", lambda: trust.check_step_block(payload,
                                                                             limits)),
        ("  the same check done by protobuf", lambda: protobuf_check(payload)),
        ("evaluator: score the checked block", lambda: scorer.score_columns(checked.records)),
        ("evaluator: encode_eval_block", lambda: encode_eval_block(
            1, 50, False, 0, scores, optimal, remaining)),
        ("recorder: zstd level 1", lambda: zstd1.compress(chunk)),
        ("recorder: zstd level 3", lambda: zstd3.compress(chunk)),
    ]
    print(f"paper preset, {args.algo}, blocks of {BLOCK} steps, {len(payload) / BLOCK:.1f} "
          f"B/step on the wire; {args.repeat} calls each")
    for name, call in rows:
        n = blocks * BLOCK if name.startswith("recorder") else BLOCK
        print(f"  {name:<40} {per_step(call, args.repeat, n):7.1f} ns/step")
    for level, zstd in ((1, zstd1), (3, zstd3)):
        print(f"  zstd level {level}: {len(zstd.compress(chunk)) / (blocks * BLOCK):.2f} B/step "
              "of step blocks")


if __name__ == "__main__":
    main()
