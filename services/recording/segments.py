"""Segments: a run resumed n times is n + 1 MCAP files, read as one recording.

Segment 0 of run RUN is `RUN.mcap`, segment n > 0 is `RUN.part{n}.mcap` beside it. A later
segment starts at its `start_seq` and supersedes whatever an earlier one holds from there
on (`effective_blocks`): the rule that verify, replay and figures share.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol, TypeVar

SEGMENT_NAME = re.compile(r"^(?P<run>.+?)(?:\.part(?P<n>\d+))?\.mcap$")


def segment_file_name(run_id: str, segment: int) -> str:
    return f"{run_id}.mcap" if segment == 0 else f"{run_id}.part{segment}.mcap"


def segment_paths(path: str | Path) -> list[Path]:
    """Every segment file of the run that `path` belongs to, in segment order.

    `recordings/RUN.mcap` (or `recordings/RUN.part2.mcap`) gives `RUN.mcap` (when it
    exists), then `RUN.part1.mcap`, `RUN.part2.mcap`, ... as found. `path` itself is in the
    list when it exists or nothing else does, so a missing file still reaches the reader and
    its error (a run whose first segment never got a file is read from its others)."""
    path = Path(path)
    match = SEGMENT_NAME.match(path.name)
    if not match:
        return [path]
    run = match.group("run")
    found: dict[int, Path] = {}
    base = path.with_name(f"{run}.mcap")
    if base.is_file():
        found[0] = base
    if path.parent.is_dir():
        for candidate in path.parent.glob(f"{glob_escape(run)}.part*.mcap"):
            m = SEGMENT_NAME.match(candidate.name)
            if m and m.group("run") == run and m.group("n") is not None:
                found[int(m.group("n"))] = candidate
    own = int(match.group("n") or 0)
    if path.exists() or not found:
        found.setdefault(own, path)
    return [found[n] for n in sorted(found)]


def recording_groups(files) -> list[list[Path]]:
    """The given files, each widened to every segment of its run, without repeats (so
    naming a run's first file, or all of its files, reads the run once)."""
    groups: list[list[Path]] = []
    seen: set[tuple[str, ...]] = set()
    for name in files:
        paths = segment_paths(name)
        key = tuple(str(p.resolve()) for p in paths)
        if key not in seen:
            seen.add(key)
            groups.append(paths)
    return groups


class _Block(Protocol):
    segment: int  # the file's position in segment order
    seq: int


B = TypeVar("B", bound=_Block)


def effective_blocks(blocks: Iterable[B], starts: list[int]) -> tuple[list[B], list[B], int]:
    """The supersede rule: segment i contributes the blocks with seq in [its start_seq,
    segment i + 1's start_seq); a later segment supersedes an earlier one from its
    `start_seq` on. `starts` holds each segment's start_seq, in segment order.

    Returns (kept, stray, superseded): the blocks that count, in the order given; the
    blocks before their own segment's start (a broken file); how many were superseded."""
    kept: list[B] = []
    stray: list[B] = []
    superseded = 0
    for b in blocks:
        lo = starts[b.segment]
        hi = starts[b.segment + 1] if b.segment + 1 < len(starts) else math.inf
        if b.seq < lo:
            stray.append(b)
        elif b.seq >= hi:
            superseded += 1
        else:
            kept.append(b)
    return kept, stray, superseded


def glob_escape(text: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", text)


def format_size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n} B"
