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
from asmq.services.tools.replay.layout import (
    BAR,
    E_LEVELS,
    FLAG_HEIGHT,
    FLAG_LANES,
    MARK_ROWS,
    OPTIMAL_CLASS,
)
from asmq.services.tools.replay.rows import Rows, changed_rows
from asmq.services.tools.replay.source import Block

DECADE_CLASS = 1000  # class id 1000 + d: a table whose largest |value| is ~10^d
ZERO_CLASS = 1  # ... a table of zeros (apart from every decade key)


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

        if sets is None:
            changed = changed_rows(values, present, rows.new_episode)
        else:
            changed = present.copy()
            changed[1:] |= present[1:] != present[:-1]
            changed |= rows.new_episode
        idx = np.flatnonzero(changed)
        shown = present[idx]
        k = values.shape[1] // 6
        v = values[idx[shown]].reshape(-1, k, 6)
        scale = np.abs(v).max(axis=2)  # (rows, k), float32
        safe = np.where(scale > 0, scale, np.float32(1))
        vectors = np.zeros((len(v), k, 6, 2), dtype=np.float32)
        np.divide(v, safe[..., None], out=vectors[..., 1])
        vectors[..., 1] *= -BAR  # up is -y
        columns = list(col.arrows(vectors, np.where(shown, 6 * k, 0)))
        if sets is not None:
            columns += list(rr.Scalars.columns(
                scalars=sets[idx[shown]].astype(np.float64).reshape(-1)).partition(
                np.where(shown, sets.shape[1], 0)))
        self._send(f"steps/{name}", rows.times(idx), columns)
        # the decades (as keys of DECADE_LABELS), a row where they change
        with np.errstate(divide="ignore"):
            decade = np.floor(np.log10(scale))
        klass = np.where(np.isfinite(decade), DECADE_CLASS + np.clip(decade, -30, 30),
                         ZERO_CLASS).astype(np.int64)
        key = np.full((rows.n, k), -1, dtype=np.int64)
        key[idx[shown]] = klass
        held = np.maximum.accumulate(np.where(changed, np.arange(rows.n), 0))
        key = key[held]
        lidx = np.flatnonzero(changed_rows(key, present, rows.new_episode))
        has = present[lidx]
        labels = [DECADE_LABELS[c] for c in key[lidx][has].reshape(-1).tolist()]
        self._send(f"steps/{name}_scale", rows.times(lidx),
                   rr.Points2D.columns(labels=labels).partition(np.where(has, k, 0)))

    def _marks(self, rows: Rows) -> None:
        """The action taken (class = the action) and Π* (class OPTIMAL_CLASS, one mark per
        optimal action), a row where either changes."""
        mask = rows.optimal_mask()  # -1: not scored
        taken = rows.column("action").astype(np.int64)
        key = np.stack([taken, mask], axis=1)
        idx = np.flatnonzero(changed_rows(key, np.ones(rows.n, dtype=bool), rows.new_episode))
        m = np.maximum(mask[idx], 0)
        bits = ((m[:, None] >> np.arange(6)) & 1).astype(bool)
        counts = 1 + bits.sum(axis=1)
        n_marks = int(counts.sum())
        xy = np.empty((n_marks, 2), dtype=np.float32)
        classes = np.empty(n_marks, dtype=np.int64)
        starts = np.zeros(len(idx), dtype=np.int64)
        np.cumsum(counts[:-1], out=starts[1:])
        xy[starts, 0] = taken[idx]
        xy[starts, 1] = MARK_ROWS["taken"]
        classes[starts] = taken[idx]
        rest = np.ones(n_marks, dtype=bool)
        rest[starts] = False
        _, action = np.nonzero(bits)
        xy[rest, 0] = action
        xy[rest, 1] = MARK_ROWS["optimal"]
        classes[rest] = OPTIMAL_CLASS
        self._send("steps/marks", rows.times(idx), col.points(xy, counts, class_ids=classes))

    def _lanes(self, rows: Rows) -> None:
        """`steps/state`, every step: the UAV on the map (class = the action taken) and
        the lanes: greedy episode, guided, random, tabled, E(s, a) at three levels."""
        import rerun as rr

        n = rows.n
        score = rows.optional("score")
        e_lane = np.full(n, np.nan)
        for value, level in E_LEVELS.items():
            e_lane[score == value] = level
        tabled = ~np.isnan(rows.column("t1")[:, 0])
        flags = np.empty((n, len(FLAG_LANES)))
        for i, ((name, lane), values) in enumerate(zip(FLAG_LANES, (
            rows.greedy, rows.column("guided"), rows.column("random"), tabled, None,
        ))):
            if name == "E(s,a)":
                flags[:, i] = lane + e_lane
            else:
                flags[:, i] = lane + FLAG_HEIGHT * np.asarray(values, dtype=np.float64)
        xy = np.empty((n, 2), dtype=np.float32)
        xy[:, 0] = rows.column("x")
        xy[:, 1] = rows.column("y")
        xy[:, 1] *= -1  # forward is drawn up
        action = rows.column("action").astype(np.uint16)
        columns = [*rr.Points2D.columns(positions=xy, class_ids=action),
                   *col.scalars(flags, len(FLAG_LANES))]
        self._send("steps/state", rows.times(), columns)
