"""DRQN's replay: one ring of ticks per lane, with R2D2's stored recurrent state.

A tick is one symbol fed to a lane's LSTM (`asmq.learners.drqn_act` writes them). Each lane
keeps the last `capacity` ticks of its own stream, so a replayed segment is a stretch of one
lane's history, and every `segment` ticks the lane's LSTM state before that tick, from which
the networks restart the segment. `replay_capacity` is shared out evenly between the lanes.

A segment is `segment` ticks and one more (the target network's next state); it is cut
where the state was reset (an episode start or a crash): ticks after a reset are not the
continuation of the stored state.
"""

from __future__ import annotations

import numpy as np

ARRAYS = ("symbol", "reset", "action", "reward", "bootstrap", "h", "c")


class Replay:
    def __init__(self, lanes: int, replay_capacity: int, segment: int, hidden: int):
        self.segment = segment
        self.n_slots = replay_capacity // lanes // segment
        self.capacity = self.n_slots * segment  # ticks per lane
        shape = (lanes, self.capacity)
        self.symbol = np.zeros(shape, np.int64)
        self.reset = np.zeros(shape, np.bool_)
        self.action = np.full(shape, -1, np.int64)  # -1: not a state acted in
        self.reward = np.zeros(shape, np.float32)
        self.bootstrap = np.zeros(shape, np.bool_)
        self.h = np.zeros((lanes, self.n_slots, hidden), np.float32)
        self.c = np.zeros((lanes, self.n_slots, hidden), np.float32)
        self._offsets = np.arange(segment + 1)

    @property
    def arrays(self) -> tuple:
        """The arrays in the order the acting kernel takes them."""
        return tuple(getattr(self, name) for name in ARRAYS)

    def segments(self, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per lane, the first and last segment that can be replayed: all its seg + 1
        ticks written (`heads`: ticks each lane has written, ever) and none overwritten."""
        seg = self.segment
        lo = np.maximum(0, -(-(heads - self.capacity) // seg))
        hi = (heads - seg - 1) // seg
        return lo, hi

    def sample(self, heads: np.ndarray, batch: int, rng: np.random.Generator):
        """`batch` segments drawn uniformly over every lane's replayable ones, as arrays:
        symbols [B, seg + 1], the stored state h0, c0 [B, H], and per acted tick the
        action, reward, bootstrap flag and whether it counts (`acted`) [B, seg];
        None when nothing can be replayed yet."""
        lo, hi = self.segments(heads)
        counts = np.maximum(hi - lo + 1, 0)
        total = int(counts.sum())
        if total == 0:
            return None
        ends = np.cumsum(counts)
        draws = rng.integers(0, total, size=batch)
        lanes = np.searchsorted(ends, draws, side="right")
        slots = lo[lanes] + draws - (ends[lanes] - counts[lanes])
        ticks = (slots[:, None] * self.segment + self._offsets) % self.capacity  # [B, seg + 1]
        rows = lanes[:, None]
        # a tick belongs to the segment's run until the state is reset again
        run = np.ones(ticks.shape, np.bool_)
        run[:, 1:] = np.cumsum(self.reset[rows, ticks[:, 1:]], axis=1) == 0
        action = self.action[rows, ticks[:, :-1]]
        acted = (action >= 0) & run[:, :-1]
        bootstrap = self.bootstrap[rows, ticks[:, :-1]] & run[:, 1:]
        reward = self.reward[rows, ticks[:, :-1]]
        where = slots % self.n_slots
        return (self.symbol[rows, ticks], self.h[lanes, where], self.c[lanes, where],
                np.maximum(action, 0), reward, bootstrap, acted)

    def state(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).copy() for name in ARRAYS}

    def load(self, arrays) -> None:
        for name in ARRAYS:
            if arrays[name].shape != getattr(self, name).shape:
                raise ValueError("the state's replay differs in shape from this config's")
            getattr(self, name)[...] = arrays[name]
