"""Per-step rows: the action-value panel (Q, T1 and T2, the action taken, Π*), the lanes
of flags with E(s, a), and the similar sets' sizes.

The action-value panel is drawn, not charted: a table is six arrows from a zero line over
f b l r p e (static origins; a row holds the vectors), scaled to the row's largest |value|
(T1 at 1e-6 and T2 at 0 look different: the one has bars, the other none), with that
value's decade written beside the band. A panel shows the latest row at the time cursor,
so its rows are logged only where they change, and an empty row where a table does not
exist at a step (Q on an unguided state, T1/T2 on a guided one): nothing stale. The lanes
get a row on every step, the set sizes on every tabled step.

Rows cost: the writer and the viewer pay per entity row, so what shares a time shares an
entity, and a view picks the archetype it draws: `steps/state` holds the UAV (Points2D,
drawn by the map) and the lanes (Scalars, drawn by the lanes' plot) of every step;
`steps/tables` T1 with T2 (twelve arrows) and the set sizes (Scalars); `steps/marks` the
action taken with Π*.
"""

from __future__ import annotations

import numpy as np

import asmq.services.tools.replay.columns as col
import asmq.services.tools.replay.kernels as kernels
from asmq.services.tools.replay.kernels import DECADE_CLASS, ZERO_CLASS
from asmq.services.tools.replay.layout import (
    BAR,
    E_LEVELS,
    FLAG_HEIGHT,
    FLAG_LANES,
    MARK_ROWS,
    OPTIMAL_CLASS,
)
from asmq.services.tools.replay.rows import Rows
from asmq.services.tools.replay.source import Block

# kernels.lane_values writes the lanes in this order
assert [name for name, _ in FLAG_LANES] == ["greedy", "guided", "random", "tabled", "E(s,a)"]
LANE_Y = np.array([lane for _, lane in FLAG_LANES], dtype=np.float64)
E_KEYS = np.array(list(E_LEVELS), dtype=np.float64)
E_Y = np.array(list(E_LEVELS.values()), dtype=np.float64)
DECADE_LABELS = {ZERO_CLASS: "0", **{DECADE_CLASS + d: f"~1e{d:+03d}" for d in range(-30, 31)}}


class StepPanels:
    """The per-step entities of one run (but the map's), from chunks of rows."""

    def __init__(self, rr_rec, base: str, stride: int):
        self.rec = rr_rec
        self.base = base
        self.stride = stride

    def send(self, rows: Rows) -> None:
        self._tables(rows)
        self._marks(rows)
        self._lanes(rows)

    def clear(self, block: Block) -> None:
        """A block without per-step rows (`--steps greedy`): an empty row at its first
        step, so that nothing of an earlier episode stays on screen."""
        import rerun as rr

        times = Rows([block], self.stride).times(np.array([0]))
        zero = np.zeros(1, dtype=np.int64)
        for name in ("q", "tables"):
            self._send(f"steps/{name}", times, col.arrows(np.zeros((0, 2)), zero))
            self._send(f"steps/{name}_scale", times,
                       rr.Points2D.columns(labels=[]).partition(zero))
        self._send("steps/marks", times, col.points(np.zeros((0, 2)), zero))

    def _send(self, name: str, times, columns) -> None:
        self.rec.send_columns(f"{self.base}/{name}", times, columns, strict=True)

    def _tables(self, rows: Rows) -> None:
        q = rows.column("q")
        self._table("q", q, np.any(q != 0, axis=1), rows)  # all zero: s is not guided
        both = np.concatenate([rows.column("t1"), rows.column("t2")], axis=1)  # (n, 12)
        tabled = ~np.isnan(both[:, 0])
        # T1/T2 change on almost every tabled step: a row on each (no comparison), which
        # also carries the similar sets' sizes
        sets = np.stack([rows.column("ene_size"), rows.column("pos_size")], axis=1)
        self._table("tables", both, tabled, rows, sets=sets)

    def _table(self, name: str, values: np.ndarray, present: np.ndarray, rows: Rows,
               sets: np.ndarray | None = None) -> None:
        """Rows of `values` ((n, 6k): k tables of six) where they change (with `sets`: on
        every step where present), each table of a row scaled to its own largest |value|;
        and their decades beside the bands."""
        import rerun as rr

        idx, lengths, vectors, label_idx, label_lengths, keys = kernels.table_rows(
            np.ascontiguousarray(values, dtype=np.float32), present, rows.new_episode,
            sets is not None, BAR)
        columns = list(col.arrows(vectors, lengths))
        if sets is not None:
            shown = idx[lengths > 0]
            columns += list(rr.Scalars.columns(
                scalars=sets[shown].astype(np.float64).reshape(-1)).partition(
                np.where(lengths > 0, sets.shape[1], 0)))
        self._send(f"steps/{name}", rows.times(idx), columns)
        labels = [DECADE_LABELS[c] for c in keys.tolist()]
        self._send(f"steps/{name}_scale", rows.times(label_idx),
                   rr.Points2D.columns(labels=labels).partition(label_lengths))

    def _marks(self, rows: Rows) -> None:
        """The action taken (class = the action) and Π* (class OPTIMAL_CLASS, one mark per
        optimal action), a row where either changes."""
        idx, counts, xy, classes = kernels.mark_rows(
            rows.column("action").astype(np.int64), rows.optimal_mask(), rows.new_episode,
            MARK_ROWS["taken"], MARK_ROWS["optimal"], OPTIMAL_CLASS)
        self._send("steps/marks", rows.times(idx), col.points(xy, counts, class_ids=classes))

    def _lanes(self, rows: Rows) -> None:
        """`steps/state`, every step: the UAV on the map (class = the action taken) and
        the lanes: greedy episode, guided, random, tabled, E(s, a) at three levels."""
        import rerun as rr

        flags = kernels.lane_values(
            LANE_Y, FLAG_HEIGHT, rows.greedy, rows.column("guided"), rows.column("random"),
            rows.column("t1"), rows.optional("score"), E_KEYS, E_Y)
        xy = np.empty((rows.n, 2), dtype=np.float32)
        xy[:, 0] = rows.column("x")
        xy[:, 1] = rows.column("y")
        xy[:, 1] *= -1  # forward is drawn up
        action = rows.column("action").astype(np.uint16)
        columns = [*rr.Points2D.columns(positions=xy, class_ids=action),
                   *col.scalars(flags, len(FLAG_LANES))]
        self._send("steps/state", rows.times(), columns)
