"""Damaged recordings: one byte changed, and what each reader says of the result.

    python benchmarks/bench_damage.py [--recording FILE] [--positions 16] [--xor 0xff] [-v]

Takes a complete recording (default: the sample, `recordings/sample.mcap`) and makes one
variant per place and XOR mask (`--xor 0x01,0xff`: two per place): the named places of its
MCAP structure (the leading and trailing magic, the header, the metadata, the attachment,
the first chunk's header fields, the middle of the largest chunk's compressed bytes, a
message index, the data end, the summary's schema, statistics and chunk index, the
footer's summary CRC), then `--positions` offsets spread evenly over the file. Each
variant is its own file in its own folder (so that no sibling segment is found), given to
`asmq verify`, `asmq replay` (to an .rrd beside it), `asmq figures` and
`examples/read_recording.py`, as a user runs them, at most `--jobs` at a time (default 2).

Every variant is damaged: a reader that exits 0 on one (verify: that says "ok") was
fooled. Prints, per tool, "damaged variants called ok: K of N", how many answers were
tracebacks, and how many refusals took more than one line on stderr; then, for the
variants called ok, which ones and whether the messages read back (mcap's own stream
reader, no CRC checks) changed. With `-v`, one row per variant.
"""

from __future__ import annotations

import argparse
import shutil
import struct
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ASMQ = [sys.executable, "-m", "asmq"]
EXAMPLE = ROOT / "examples" / "read_recording.py"
TOOLS = ("verify", "replay", "figures", "read_recording")
MAGIC = b"\x89MCAP0\r\n"


def layout(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of each top-level record, the footer last."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data) - len(MAGIC):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, length))
        pos += 9 + length
        if opcode == 0x02:  # footer
            break
    return out


def places(data: bytes, spread: int) -> list[tuple[str, int]]:
    """(name, offset) of each byte to change: the named places, then `spread` more."""
    from mcap.opcode import Opcode

    records = layout(data)
    first: dict[int, tuple[int, int]] = {}
    for pos, opcode, length in records:
        first.setdefault(opcode, (pos, length))
    named: list[tuple[str, int]] = [("leading magic", 3), ("trailing magic", len(data) - 3)]

    def at(opcode, name, delta):
        if opcode in first:
            pos, length = first[opcode]
            named.append((name, pos + min(delta, 9 + length - 1)))

    at(Opcode.HEADER, "header: profile", 9 + 4 + 1)
    at(Opcode.METADATA, "metadata: run config", first.get(Opcode.METADATA, (0, 0))[1] // 2)
    at(Opcode.ATTACHMENT, "attachment: dataset", first.get(Opcode.ATTACHMENT, (0, 0))[1] // 2)
    at(Opcode.CHUNK, "chunk: record length", 1)
    at(Opcode.CHUNK, "chunk: start time", 9 + 3)
    at(Opcode.CHUNK, "chunk: uncompressed size", 9 + 16)
    at(Opcode.CHUNK, "chunk: CRC", 9 + 24)
    chunks = [(length, pos) for pos, opcode, length in records if opcode == Opcode.CHUNK]
    if chunks:
        length, pos = max(chunks)
        named.append(("chunk: compressed bytes", pos + 9 + length // 2))
        named.append(("chunk: compressed bytes, near the end", pos + 9 + length - 5))
    at(Opcode.MESSAGE_INDEX, "message index: a time", 9 + 2 + 4 + 2)
    at(Opcode.DATA_END, "data end: CRC", 9)
    at(Opcode.SCHEMA, "summary: schema", first.get(Opcode.SCHEMA, (0, 0))[1] // 2)
    at(Opcode.STATISTICS, "summary: statistics", 9 + 2)
    at(Opcode.CHUNK_INDEX, "summary: chunk index offset", 9 + 16 + 1)
    at(Opcode.FOOTER, "footer: summary CRC", 9 + 16)
    step = len(data) / (spread + 1)
    named += [(f"spread {i + 1} of {spread}", int(step * (i + 1))) for i in range(spread)]
    return named


def messages(path: Path):
    """What mcap's stream reader, unchecked, reads: (topic, log time, data) per message, or
    the name of the error that stopped it."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    out, topics = [], {}
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, record_size_limit=1 << 31).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    out.append((topics.get(record.channel_id), record.log_time, record.data))
    except Exception as exc:  # what a reader without checks runs into
        return type(exc).__name__
    return out


@dataclass
class Variant:
    name: str
    offset: int
    xor: int
    folder: Path
    answers: dict[str, tuple[int, str, str]] = field(default_factory=dict)
    changed: str = ""

    @property
    def path(self) -> Path:
        return self.folder / "run.mcap"


def run_tool(tool: str, v: Variant, timeout: float) -> tuple[int, str, str]:
    if tool == "verify":
        cmd = [*ASMQ, "verify", str(v.path)]
    elif tool == "replay":
        cmd = [*ASMQ, "replay", str(v.path), "-o", str(v.folder / "run.rrd"), "--quiet"]
    elif tool == "figures":
        cmd = [*ASMQ, "figures", str(v.path), "--out", str(v.folder / "figures")]
    else:
        cmd = [sys.executable, str(EXAMPLE), str(v.path), "--json"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return -1, "", f"timed out after {timeout:.0f} s"
    return done.returncode, done.stdout, done.stderr


def called_ok(tool: str, answer: tuple[int, str, str]) -> bool:
    code, out, _ = answer
    if tool == "verify":
        return code == 0 and out.startswith("ok:")
    return code == 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", default=str(ROOT / "recordings" / "sample.mcap"),
                        help="a complete recording (default: the sample)")
    parser.add_argument("--positions", type=int, default=16,
                        help="offsets spread over the file, besides the named places")
    parser.add_argument("--xor", default="0xff",
                        help="the masks each changed byte is XORed with, comma-separated")
    parser.add_argument("--tools", default=",".join(TOOLS), help=f"of {', '.join(TOOLS)}")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per command")
    parser.add_argument("-v", "--verbose", action="store_true", help="one row per variant")
    args = parser.parse_args()
    source = Path(args.recording)
    try:
        data = source.read_bytes()
    except OSError as exc:
        raise SystemExit(f"--recording {source}: {exc.strerror}") from None
    if not data.startswith(MAGIC) or not data.endswith(MAGIC):
        raise SystemExit(f"--recording {source}: not a complete MCAP file")
    masks = [int(x, 0) for x in args.xor.split(",") if x.strip()]
    tools = [t for t in args.tools.split(",") if t]
    unknown = set(tools) - set(TOOLS)
    if unknown or not masks or any(not 0 < m < 256 for m in masks):
        raise SystemExit("--tools takes " + ", ".join(TOOLS) + "; --xor masks in 0x01..0xff")
    original = messages(source)
    with tempfile.TemporaryDirectory(prefix="bench-damage-") as tmp:
        variants = []
        for name, offset in places(data, args.positions):
            for mask in masks:
                folder = Path(tmp) / f"v{len(variants):03d}"
                folder.mkdir()
                v = Variant(name, offset, mask, folder)
                damaged = bytearray(data)
                damaged[offset] ^= mask
                v.path.write_bytes(damaged)
                got = messages(v.path)
                v.changed = ("unreadable" if isinstance(got, str) else
                             "messages changed" if got != original else "messages same")
                variants.append(v)
        jobs = [(tool, v) for v in variants for tool in tools]
        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            answers = pool.map(lambda job: run_tool(*job, args.timeout), jobs)
            for (tool, v), answer in zip(jobs, answers):
                v.answers[tool] = answer
        shutil.rmtree(tmp, ignore_errors=True)
    n = len(variants)
    print(f"{source} ({len(data):,} bytes): {n} variants ({len(variants) // len(masks)} "
          f"places x {len(masks)} mask{'s' if len(masks) > 1 else ''})")
    if args.verbose:
        print(f"{'offset':>9} {'xor':>4}  {'place':40} {'reader w/o checks':18} "
              + " ".join(f"{t:>14}" for t in tools))
        for v in variants:
            cells = []
            for tool in tools:
                code, _, err = v.answers[tool]
                cells.append(("OK " if called_ok(tool, v.answers[tool]) else "") + str(code)
                             + (" TB" if "Traceback" in err else ""))
            print(f"{v.offset:>9} {v.xor:#04x}  {v.name:40} {v.changed:18} "
                  + " ".join(f"{c:>14}" for c in cells))
    for tool in tools:
        fooled = [v for v in variants if called_ok(tool, v.answers[tool])]
        tracebacks = sum("Traceback" in v.answers[tool][2] for v in variants)
        long = sum(len(v.answers[tool][2].strip().splitlines()) > 1 for v in variants
                   if not called_ok(tool, v.answers[tool]))
        print(f"{tool:>14}: damaged variants called ok: {len(fooled)} of {n}; "
              f"tracebacks {tracebacks}; refusals of more than one line {long}")
        for v in fooled:
            print(f"{'':16}called ok: {v.name} (byte {v.offset:,} ^ {v.xor:#04x}; "
                  f"{v.changed})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
