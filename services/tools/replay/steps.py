"""Per-step rows: the UAV, the lanes of flags with E(s, a), the similar sets' sizes, T1 and
T2, the marks of the action taken and of Π*, and Q, T1 and T2 as numbers (`numbers`; all
in one row per step: `steps/state`), and Q(s, .) where it changes (`steps/q`).

Rows cost: the writer and the viewer pay per entity row (its row id and its times), so
what every step has shares one entity, and each view draws the part it is for (the
blueprint names the visualizer: the map draws the UAV, the action-value panel the bars and
the marks, each plot its own scalars). Every table is drawn on one log scale (`layout`:
LOG_MIN to LOG_MAX, static decade lines), so a T2 of 1e-17 is a stub beside a T1 of 1e-3,
and a bar's length reads off the decade lines.
"""

from __future__ import annotations

import numpy as np

import asmq.services.tools.replay.columns as col
import asmq.services.tools.replay.kernels as kernels
from asmq.services.tools.replay.layout import (
    BAR,
    E_LEVELS,
    FLAG_HEIGHT,
    FLAG_LANES,
    LOG_MAX,
    LOG_MIN,
    LOG_STEPS,
    MARK_CLASSES,
)
from asmq.services.tools.replay.numbers import step_texts
from asmq.services.tools.replay.rows import Rows
from asmq.services.tools.replay.source import Block

# kernels.state_rows writes the lanes in this order
assert [name for name, _ in FLAG_LANES] == ["greedy", "guided", "random", "tabled", "E(s,a)"]
LANE_Y = np.array([lane for _, lane in FLAG_LANES], dtype=np.float64)
E_KEYS = np.array(list(E_LEVELS), dtype=np.float64)
E_Y = np.array(list(E_LEVELS.values()), dtype=np.float64)
SCALE = (float(LOG_MIN), float(LOG_MAX), float(LOG_STEPS), float(BAR))
CLASSES = np.array(MARK_CLASSES, dtype=np.uint16)
MARK_SIZE = np.array([0.2, 0.12], dtype=np.float32)  # half the size of a mark
Q_ROWS = 4096  # rows of steps/q gathered before they are sent (a chunk)


class StepPanels:
    """The per-step entities of one run, from chunks of rows."""

    def __init__(self, rr_rec, base: str, stride: int):
        self.rec = rr_rec
        self.base = base
        self.stride = stride
        # (episode, episode_step, lengths, values) of the rows gathered, per entity
        self.pending: dict[str, list[tuple]] = {"q": [], "state": []}  # "state": clears
        self.pending_rows = 0

    def send(self, rows: Rows) -> None:
        self._q(rows)
        self._state(rows)

    def flush(self) -> None:
        """Send the gathered rows of Q(s, .) and the empty rows of the state."""
        import rerun as rr

        for name, parts in self.pending.items():
            if not parts:
                continue
            episode, at, lengths, values = (np.concatenate([p[i] for p in parts])
                                            for i in range(4))
            times = col.timelines(episode_step=at)
            if name == "q":
                columns = col.arrows(values.reshape(-1, 2), lengths)
            else:  # empty rows: no UAV, no lanes, no bars, no marks
                columns = [
                    *rr.Points2D.columns(positions=np.zeros((0, 2), np.float32)).partition(lengths),
                    *rr.Scalars.columns(scalars=np.zeros(0)).partition(lengths),
                    *rr.Arrows2D.columns(vectors=np.zeros((0, 2), np.float32)).partition(lengths),
                    *rr.Boxes2D.columns(half_sizes=np.zeros((0, 2), np.float32)
                                        ).partition(lengths),
                    *rr.TextDocument.columns(text=np.zeros(0, dtype=str)).partition(lengths)]
            self._send(f"steps/{name}", times, columns)
            parts.clear()
        self.pending_rows = 0

    def _gather(self, name: str, rows: Rows, idx, lengths, values) -> None:
        self.pending[name].append((rows.episode[idx], rows.episode_step[idx], lengths, values))
        self.pending_rows += len(idx)
        if self.pending_rows >= Q_ROWS:
            self.flush()

    def clear(self, block: Block) -> None:
        """A block without per-step rows: an empty row at its first step, so that nothing
        of an earlier episode stays on screen (gathered, and sent in one chunk)."""
        one = Rows([block], self.stride)
        zero = np.zeros(1, dtype=np.int64)
        self._gather("q", one, np.array([0]), zero, np.zeros((0, 2), np.float32))
        self._gather("state", one, np.array([0]), zero, np.zeros((0, 2), np.float32))

    def _send(self, name: str, times, columns) -> None:
        self.rec.send_columns(f"{self.base}/{name}", times, columns, strict=True)

    def _q(self, rows: Rows) -> None:
        """Q(s, .): a row where it changes; an empty row where s is not guided (Q all
        zero)."""
        q = np.ascontiguousarray(rows.column("q"), dtype=np.float32)
        idx, lengths, vectors = kernels.q_rows(q, np.any(q != 0, axis=1), rows.new_episode,
                                               *SCALE)
        self._gather("q", rows, idx, lengths, vectors)

    def _state(self, rows: Rows) -> None:
        import rerun as rr

        action = rows.column("action").astype(np.int64)
        t1 = np.ascontiguousarray(rows.column("t1"), dtype=np.float32)
        t2 = np.ascontiguousarray(rows.column("t2"), dtype=np.float32)
        score, mask = rows.optional("score"), rows.optimal_mask()
        positions, scalars, arrow_lengths, vectors, boxes = kernels.state_rows(
            rows.column("x"), rows.column("y"), action,
            rows.greedy, rows.column("guided"), rows.column("random"), t1, t2,
            score, mask, rows.column("ene_size"),
            rows.column("pos_size"), LANE_Y, FLAG_HEIGHT, E_KEYS, E_Y, *SCALE, CLASSES)
        texts = step_texts(rows.column("q"), t1, t2)
        columns = [
            *rr.Points2D.columns(positions=positions),
            *col.scalars(scalars, scalars.shape[1]),
            *rr.Arrows2D.columns(vectors=vectors).partition(arrow_lengths),
            # the marks' sizes on every row (the same values: they compress to nothing), so
            # that where the state has no row (the `episode` timeline) no mark is drawn
            *rr.Boxes2D.columns(class_ids=boxes, half_sizes=np.broadcast_to(
                MARK_SIZE, (rows.n * 6, 2))).partition(np.full(rows.n, 6)),
            # the numbers behind the bars (`numbers`), for the text view
            *rr.TextDocument.columns(text=texts),
        ]
        self._send("steps/state", rows.times(), columns)
