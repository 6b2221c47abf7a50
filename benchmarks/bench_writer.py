"""The recorder's write path on its own: a recording's messages written again, CPU per step.

    python benchmarks/bench_writer.py --rounds 6              # records 400 episodes first
    python benchmarks/bench_writer.py --recording FILE.mcap --table-logs 17 14

Reads the step blocks, eval blocks and episode summaries of a recording (one `asmq run` of
`--episodes` paper-preset `--algo` episodes, made first when no `--recording` is given) and writes
them again through `RecordingWriter` (mcap, zstd at the default level, the CRCs), as the
recorder does; for each of `--table-logs` (zstd's hash and chain log at the default level,
`writer.TABLE_LOG`; 0: zstd's own, 17 and 16), in turn, and prints CPU per recorded step and
bytes per step on disk. One process, warm caches: the stage alone, not a whole run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import zstandard
from mcap.reader import make_reader

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services.recording import writer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_services import paper_recording, recording_file  # noqa: E402

TOPICS = ("/steps", "/eval/steps", "/episodes", "/eval/episodes")
TABLED = writer._compressor


def read(path: Path) -> tuple[bytes, list, int]:
    """(run config, [(topic, payload, log time)], steps) of a recording."""
    config, messages = None, []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic == "/config":
                config = message.data
            elif channel.topic in TOPICS:
                messages.append((channel.topic, message.data, message.log_time))
    steps = sum(pb.StepBlockHeader.FromString(data).steps
                for topic, data, _ in messages if topic == "/steps")
    return config, messages, steps


def write_once(config: bytes, messages: list, steps: int, table_log: int,
               out: Path) -> tuple[float, float]:
    if table_log:
        writer.TABLE_LOG, writer._compressor = table_log, TABLED
    else:  # zstd's own tables
        writer._compressor = lambda level: zstandard.ZstdCompressor(level=level)
    writer._ZSTD._local.__dict__.pop("compressors", None)  # made again with these tables
    out.unlink(missing_ok=True)
    w = writer.RecordingWriter(out, config, flush_interval=1e9)
    start = time.process_time()
    for topic, payload, log_time in messages:
        w.write(topic, payload, log_time_ns=log_time)
    w.close()
    return (time.process_time() - start) / steps * 1e9, out.stat().st_size / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=recording_file)
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--algo", default="asm")
    parser.add_argument("--table-logs", type=int, nargs="+", default=[0, writer.TABLE_LOG],
                        help="0: zstd's own tables (hash log 17, chain log 16)")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = args.recording or paper_recording(args.algo, args.episodes, tmp, "bench-writer")
        config, messages, steps = read(path)
        rows: dict[int, list] = {log: [] for log in args.table_logs}
        for r in range(args.rounds):
            order = args.table_logs if r % 2 == 0 else args.table_logs[::-1]
            for log in order:
                rows[log].append(write_once(config, messages, steps, log, tmp / "again.mcap"))
                ns, size = rows[log][-1]
                print(f"round {r} table log {log:>2}: {ns:6.1f} ns/step CPU, {size:.3f} B/step",
                      flush=True)
    print(f"medians of {args.rounds} rounds, {steps:,} steps:")
    for log, got in rows.items():
        print(f"  table log {log:>2}: {statistics.median(n for n, _ in got):6.1f} ns/step CPU, "
              f"{statistics.median(s for _, s in got):.3f} B/step")


if __name__ == "__main__":
    main()
