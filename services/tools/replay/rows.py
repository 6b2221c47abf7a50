"""Consecutive step blocks as one set of per-step columns, with their three timelines."""

from __future__ import annotations

import numpy as np

from asmq.services.tools.replay.columns import timelines
from asmq.services.tools.replay.layout import episode_origin
from asmq.services.tools.replay.source import Block


class Rows:
    """The per-step columns of a run of consecutive blocks, concatenated."""

    def __init__(self, blocks: list[Block], stride: int):
        cat = np.concatenate
        self.blocks = blocks
        self.cache: dict[str, np.ndarray] = {}
        self.n = sum(b.steps for b in blocks)
        self.episode = cat([np.full(b.steps, b.episode, dtype=np.int64) for b in blocks])
        self.greedy = cat([np.full(b.steps, b.greedy, dtype=bool) for b in blocks])
        step_in_episode = self.column("step").astype(np.int64)
        self.episode_step = episode_origin(self.episode, self.greedy, stride) + step_in_episode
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
        """The per-step rows' timeline: `episode_step` alone (on `episode`, where the
        viewer opens, the per-step panels stay empty instead of showing one step of each
        episode; the global `step` would cost more for what episode_step orders already)."""
        if idx is None:
            return timelines(episode_step=self.episode_step)
        return timelines(episode_step=self.episode_step[idx])

    def column(self, name: str) -> np.ndarray:
        """One record field over every step (contiguous; computed once)."""
        out = self.cache.get(name)
        if out is None:
            out = self.cache[name] = np.concatenate([b.records[name] for b in self.blocks])
        return out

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

