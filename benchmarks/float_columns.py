"""What re-coding asm-bootstrap's T1 and T2 columns could save on disk, losslessly.

    python benchmarks/float_columns.py                  # records 300 paper episodes first
    python benchmarks/float_columns.py --recording recordings/RUN.mcap

Per column, bytes per recorded step after zstd (level 3, 32,768 steps at a time, about
the recorder's 1 MiB chunks): as the recording stores them (little-endian float32, row
by row), byte-shuffled (all first bytes, then all second bytes, ...), each row XORed with
the previous row of the same similarity key (T1: the energy key, T2: the task and
position keys) and then shuffled, and the share of values that are 0. T1 is the mean Q
over S_ene and T2 over S_pos, both real float32 that change at almost every visit of
their key (a new state joins the set at nearly every learning step), so their mantissas
carry real information.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import zstandard

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_services import paper_recording, recording_file  # noqa: E402

CHUNK = 1 << 15


def compressed(rows: np.ndarray, keys: np.ndarray, code) -> int:
    """zstd bytes of `code(rows, keys)`, a chunk at a time."""
    z = zstandard.ZstdCompressor(level=3)
    return sum(len(z.compress(code(rows[i:i + CHUNK], keys[i:i + CHUNK]).tobytes()))
               for i in range(0, len(rows), CHUNK))


def stored(rows: np.ndarray, keys: np.ndarray) -> np.ndarray:
    return rows


def shuffled(rows: np.ndarray, keys: np.ndarray | None = None) -> np.ndarray:
    return np.ascontiguousarray(rows.view(np.uint8).reshape(-1, 4).T)


def xor_same_key(rows: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Each row XORed with the chunk's previous row of the same key, then shuffled."""
    bits = rows.view(np.uint32).copy()
    last: dict[int, int] = {}
    for i, k in enumerate(keys.tolist()):
        j = last.get(k)
        if j is not None:
            bits[i] = rows[i].view(np.uint32) ^ rows[j].view(np.uint32)
        last[k] = i
    return shuffled(bits)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=recording_file, help="an asm-bootstrap recording")
    parser.add_argument("--episodes", type=int, default=300)
    args = parser.parse_args()
    from asmq.services.recording.reader import read_recording

    with tempfile.TemporaryDirectory() as tmp:
        path = args.recording or paper_recording("asm-bootstrap", args.episodes, tmp, "floats")
        records = read_recording([path]).step_records()
        n = len(records)
        tabled = ~np.isnan(records["t1"][:, 0])
        keys = {
            "t1": records["energy_key"].astype(np.int64),
            "t2": (records["task_key"].astype(np.int64) * 512 + records["vertical_key"]) * 512
            + records["horizontal_key"],
        }
        print(f"{path.name}: {n:,} steps, {tabled.mean():.1%} with temporary tables, "
              f"file {path.stat().st_size / n:.2f} B/step")
        print(f"{'column':<7}{'stored':>8}{'shuffled':>10}{'xor key+shuffle':>17}{'zeros':>7}")
        total = {"stored": 0.0, "shuffled": 0.0, "xor": 0.0}
        for name in ("t1", "t2"):
            rows = np.ascontiguousarray(records[name][tabled])
            key = keys[name][tabled]
            sizes = {"stored": compressed(rows, key, stored),
                     "shuffled": compressed(rows, key, shuffled),
                     "xor": compressed(rows, key, xor_same_key)}
            for kind, size in sizes.items():
                total[kind] += size / n
            print(f"{name:<7}{sizes['stored'] / n:>8.2f}{sizes['shuffled'] / n:>10.2f}"
                  f"{sizes['xor'] / n:>17.2f}{(rows == 0).mean():>7.0%}")
        print(f"{'t1+t2':<7}{total['stored']:>8.2f}{total['shuffled']:>10.2f}"
              f"{total['xor']:>17.2f}")


if __name__ == "__main__":
    main()
