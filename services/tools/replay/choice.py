"""Which episodes get per-step rows (`--steps`).

Per-step rows are most of a recording (tens of bytes a step; a paper run has a million
steps and more), so by default (`auto`) only the episodes that matter get them: every
greedy episode (at most AUTO_GREEDY of them, spread over the run, beyond), and of the
learning episodes the first that does every task, the last one and AUTO_LEARNING spread
evenly over the run. Every episode's summary, path, visits and sprays are logged always.
`all`, `greedy` (every greedy episode) and `none` say it outright.

A live view cannot know what is to come: its `auto` takes every greedy episode up to
LIVE_GREEDY, then every tenth, and the learning episodes 0, 1, 2, 4, 8, ... and every
LIVE_EVERY-th.
"""

from __future__ import annotations

import numpy as np

from asmq.services import flags

STEP_MODES = flags.STEP_MODES
AUTO_GREEDY = 100
AUTO_LEARNING = 16
LIVE_GREEDY = 50
LIVE_EVERY = 200


def spread(keys: list, count: int) -> set:
    """`count` of `keys` (sorted), evenly spread, the first and the last among them."""
    if len(keys) <= count:
        return set(keys)
    return {keys[int(i)] for i in np.linspace(0, len(keys) - 1, count).round()}


class StepChoice:
    """`wants(episode, greedy)`: whether that episode gets per-step rows."""

    def __init__(self, mode: str, chosen: set[tuple[int, bool]] | None = None):
        self.mode = mode
        self.chosen = chosen  # auto in a replay: the episodes, chosen ahead
        self.greedy_seen: dict[int, bool] = {}  # live auto: greedy episode -> its choice

    @classmethod
    def for_replay(cls, mode: str, scores, tasks: int, greedy_episodes: list[int],
                   learning_episodes: list[int]) -> StepChoice:
        """`scores`: the run's EpisodeScore messages; `tasks`: how many tasks it has."""
        if mode != "auto":
            return cls(mode)
        first_done = sorted(s.episode for s in scores
                            if not s.greedy and s.tasks_completed >= tasks > 0)
        first_greedy_done = sorted(s.episode for s in scores
                                   if s.greedy and s.tasks_completed >= tasks > 0)
        keep_learning = spread(sorted(set(learning_episodes)), AUTO_LEARNING)
        keep_greedy = spread(sorted(set(greedy_episodes)), AUTO_GREEDY)
        keep_learning |= set(first_done[:1])
        keep_greedy |= set(first_greedy_done[:1])
        chosen = {(e, False) for e in keep_learning} | {(e, True) for e in keep_greedy}
        return cls(mode, chosen)

    def wants(self, episode: int, greedy: bool) -> bool:
        if self.mode == "all":
            return True
        if self.mode == "none":
            return False
        if self.mode == "greedy":
            return greedy
        if self.chosen is not None:
            return (episode, greedy) in self.chosen
        # auto, live
        if greedy:
            if episode not in self.greedy_seen:
                rank = len(self.greedy_seen)
                self.greedy_seen[episode] = rank < LIVE_GREEDY or rank % 10 == 0
            return self.greedy_seen[episode]
        return episode & (episode - 1) == 0 or episode % LIVE_EVERY == 0

    def describe(self) -> str:
        if self.chosen is None:
            return self.mode
        greedy = sum(1 for _, g in self.chosen if g)
        return f"auto: {greedy} greedy and {len(self.chosen) - greedy} learning episodes"
