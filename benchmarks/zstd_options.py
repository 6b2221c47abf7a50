"""What else zstd could be asked to do with a recording's chunks, and what a sparser T1 would buy.

    python benchmarks/zstd_options.py                       # records 400 asm episodes first
    python benchmarks/zstd_options.py --recording FILE.mcap --rounds 6

The recorder spends about half its CPU in zstd (level 3, `writer.TABLE_LOG` tables). This
takes the step blocks of one recording, joins them into chunks of about the recorder's size
(1 MiB), and compresses every chunk with each set of parameters below, interleaved over
`--rounds` (CPU per step: the best and the median; bytes per step of compressed chunks).
Two more rows change the bytes instead of the compressor, as a different StepBlock layout
would (a simulation: the blocks are cut, not re-encoded, and no reader could read them):
T1 without its all-zero rows (a `t2_zero`-like flag), and T1 as its non-zero cells only
plus a six-bit mask a step (87 % of asm's T1 cells are +0). This is zstd alone, in one
process: a whole run decides (`bench_levers.py`). The T1-cells layout, built after these
figures, cost CPU in whole runs and 4 % more bytes (docs/core-results.md).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zstandard
from mcap.reader import make_reader

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.wire import Wire
from asmq.services.recording import writer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_services import paper_recording, recording_file  # noqa: E402

CHUNK_BYTES = 1 << 20
T1 = pb.StepBlock.DESCRIPTOR.fields_by_name["t1"].number
LEVEL = writer.ZSTD_LEVEL
FAST, DFAST = zstandard.STRATEGY_FAST, zstandard.STRATEGY_DFAST


def parameters() -> dict[str, zstandard.ZstdCompressionParameters]:
    at = zstandard.ZstdCompressionParameters.from_level
    log = writer.TABLE_LOG
    return {
        f"level 3, tables log {log} (the recorder's)": at(LEVEL, hash_log=log, chain_log=log),
        "level 3, zstd's own tables": at(LEVEL),
        "level 3, chain log 12": at(LEVEL, hash_log=log, chain_log=12),
        "level 3, min match 6": at(LEVEL, hash_log=log, chain_log=log, min_match=6),
        "level 2 (fast, hash log 16)": at(2),
        "level 1 (fast, hash log 14)": at(1),
        "fast, hash log 16, min match 5": at(LEVEL, strategy=FAST, hash_log=16, min_match=5),
    }


def step_blocks(path: Path) -> list[bytes]:
    try:
        with open(path, "rb") as f:
            blocks = [m.data for _, _, m in make_reader(f).iter_messages(topics=["/steps"])]
    except Exception as exc:  # mcap's own errors: not a (whole) recording
        raise SystemExit(f"{path}: not a readable recording ({exc})") from None
    if not blocks:
        raise SystemExit(f"{path}: no step blocks")
    return blocks


def without_zero_t1_rows(block: bytes) -> bytes:
    """The block with T1's all-zero rows cut out and a bit a row for them appended."""
    pos, size = Wire(block).fields[T1]
    rows = np.frombuffer(block, np.uint8)[pos:pos + size].view(np.uint32).reshape(-1, 6)
    zero = ~rows.any(axis=1)
    return block[:pos] + rows[~zero].tobytes() + np.packbits(zero).tobytes() + block[pos + size:]


def nonzero_t1_cells(block: bytes) -> bytes:
    """The block with T1 as its non-zero cells only and a byte a row naming them."""
    pos, size = Wire(block).fields[T1]
    rows = np.frombuffer(block, np.uint8)[pos:pos + size].view(np.uint32).reshape(-1, 6)
    set_cells = rows != 0
    mask = (set_cells * (1 << np.arange(6))).sum(axis=1).astype(np.uint8)
    return block[:pos] + rows[set_cells].tobytes() + mask.tobytes() + block[pos + size:]


def chunks(blocks: list[bytes]) -> list[bytes]:
    out, current, size = [], [], 0
    for block in blocks:
        current.append(block)
        size += len(block)
        if size >= CHUNK_BYTES:
            out.append(b"".join(current))
            current, size = [], 0
    return out + ([b"".join(current)] if current else [])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=recording_file)
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--algo", default="asm")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.recording or paper_recording(args.algo, args.episodes, tmp, "zstd-options")
        blocks = step_blocks(path)
    steps = sum(pb.StepBlockHeader.FromString(b).steps for b in blocks)
    recorder = next(iter(parameters().values()))
    cases = {name: (chunks(blocks), p) for name, p in parameters().items()}
    cases["T1's zero rows cut (layout)"] = (chunks([without_zero_t1_rows(b) for b in blocks]),
                                            recorder)
    cases["T1's non-zero cells only (layout)"] = (chunks([nonzero_t1_cells(b) for b in blocks]),
                                                  recorder)
    times: dict[str, list[float]] = {name: [] for name in cases}
    sizes: dict[str, int] = {}
    for r in range(args.rounds):
        for name in (list(cases) if r % 2 == 0 else list(cases)[::-1]):
            data, params = cases[name]
            compressor = zstandard.ZstdCompressor(compression_params=params)
            start = time.process_time()
            sizes[name] = sum(len(compressor.compress(chunk)) for chunk in data)
            times[name].append((time.process_time() - start) / steps * 1e9)
    print(f"{args.rounds} rounds, {steps:,} steps of {path.name}, chunks of ~1 MiB:")
    print(f"  {'':<42} {'raw B/step':>10} {'best ns':>8} {'median':>7} {'B/step':>7}")
    for name, (data, _) in cases.items():
        print(f"  {name:<42} {sum(map(len, data)) / steps:>10.2f} {min(times[name]):>8.1f} "
              f"{statistics.median(times[name]):>7.1f} {sizes[name] / steps:>7.2f}")


if __name__ == "__main__":
    main()
