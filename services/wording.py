"""How counts and sets of numbers are written in the one-line reports of the services
(`asmq verify`, the recorder's and the evaluator's gap warnings): "1,024 blocks",
"3-7, 12"."""

from __future__ import annotations

MAX_LISTED = 8  # ranges written out; the rest are counted


def plural(n: int, word: str) -> str:
    return f"{n:,} {word}" + ("" if n == 1 else "s")


def to_ranges(values: list[int]) -> list[tuple[int, int]]:
    """Sorted values as (first, last) runs of consecutive numbers."""
    out: list[tuple[int, int]] = []
    for v in values:
        if out and v == out[-1][1] + 1:
            out[-1] = (out[-1][0], v)
        elif not out or v != out[-1][1]:
            out.append((v, v))
    return out


def format_ranges(spans: list[tuple[int, int]]) -> str:
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in spans[:MAX_LISTED]]
    if len(spans) > MAX_LISTED:
        text.append(f"... ({len(spans) - MAX_LISTED} more ranges)")
    return ", ".join(text)


def ranges(values) -> str:
    """1, 2, 3, 7 -> '1-3, 7' (the first MAX_LISTED ranges)."""
    return format_ranges(to_ranges(sorted(values)))
