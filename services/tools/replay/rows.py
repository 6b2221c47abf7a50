"""Consecutive step blocks as one set of per-step columns, with their three timelines."""

from __future__ import annotations

import numpy as np

from asmq.services.tools.replay.columns import timelines
from asmq.services.tools.replay.source import Block


class Rows:
    """The per-step columns of a run of consecutive blocks, concatenated."""

    def __init__(self, blocks: list[Block], stride: int):
        cat = np.concatenate
        self.blocks = blocks
        self.records = blocks[0].records if len(blocks) == 1 else cat(
            [b.records for b in blocks])
        self.n = len(self.records)
        self.step = cat([b.global_first + np.arange(b.steps, dtype=np.int64) for b in blocks])
        self.episode = cat([np.full(b.steps, b.episode, dtype=np.int64) for b in blocks])
        self.greedy = cat([np.full(b.steps, b.greedy, dtype=bool) for b in blocks])
        step_in_episode = self.records["step"].astype(np.int64)
        self.episode_step = self.episode * stride + self.greedy * (stride // 2) + step_in_episode
        # where a new episode starts (what a row deduplicated against the row before must
        # not reach across)
        self.new_episode = np.zeros(self.n, dtype=bool)
        at = 0
        for b in blocks:
            if b.first_step == 0:
                self.new_episode[at] = True
            at += b.steps
        if self.n:
            self.new_episode[0] = True

    def times(self, idx=None) -> list:
        if idx is None:
            return timelines(step=self.step, episode=self.episode,
                             episode_step=self.episode_step)
        return timelines(step=self.step[idx], episode=self.episode[idx],
                         episode_step=self.episode_step[idx])

    def column(self, name: str) -> np.ndarray:
        return self.records[name]

    def optional(self, name: str) -> np.ndarray:
        """An eval column per step, NaN where the block was not scored."""
        return np.concatenate([
            getattr(b, name).astype(np.float64) if getattr(b, name) is not None
            else np.full(b.steps, np.nan) for b in self.blocks
        ])

    def optimal_mask(self) -> np.ndarray:
        """Π*(s) as bits per step, -1 where the block was not scored."""
        return np.concatenate([
            b.optimal_mask if b.optimal_mask is not None else np.full(b.steps, -1, np.int64)
            for b in self.blocks
        ])


def changed_rows(values: np.ndarray, present: np.ndarray, new_episode: np.ndarray) -> np.ndarray:
    """Where a latest-at row must be logged: the value (or its presence) differs from the
    step before, or an episode starts. `values` (n, k): compared bitwise."""
    n = len(present)
    changed = np.ones(n, dtype=bool)
    if n > 1:
        v = np.ascontiguousarray(values)
        same = np.all(v[1:] == v[:-1], axis=1) if v.ndim == 2 else v[1:] == v[:-1]
        if v.dtype.kind == "f":  # NaN rows (absent tables) count as equal
            both_nan = np.all(np.isnan(v[1:]) & np.isnan(v[:-1]), axis=1) if v.ndim == 2 \
                else np.isnan(v[1:]) & np.isnan(v[:-1])
            same |= both_nan
        changed[1:] = (present[1:] != present[:-1]) | (present[1:] & ~same)
    changed |= new_episode
    return changed
