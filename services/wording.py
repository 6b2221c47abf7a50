"""How counts and sets of numbers are written in the one-line reports of the services
(`asmq verify`, the recorder's and the evaluator's gap warnings): "1,024 blocks",
"3-7, 12"; and how an episode is judged in a few characters (`verdict`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from asmq.schemas import asmq_v1_pb2 as pb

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


def verdict(tasks: int, n_tasks: int, steps: int, optimal: int, frontier: int | None) -> str:
    """An episode in a few characters, as docs/spec.md §3 judges it: every task done and steps / T*,
    or the tasks done and the frontier task where the policy lost its way."""
    if n_tasks and tasks >= n_tasks and optimal:
        return f"{tasks}/{n_tasks} {steps / optimal:.3f}xT*"
    where = "" if frontier is None else f" frontier {frontier}"
    return f"{tasks}/{n_tasks or '?'}{where}"


def score_verdict(s: pb.EpisodeScore) -> str:
    """`verdict` of an evaluator's score (recordings from before tasks_total say '?')."""
    return verdict(s.tasks_completed, s.tasks_total, s.total_steps, s.optimal_steps,
                   s.frontier_task if s.HasField("frontier_task") else None)
