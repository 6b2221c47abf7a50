"""Per-step rows: the action-value panel (Q, T1, T2, Π*, the action taken), E(s, a), the
flags and the similar sets' sizes.

The action-value panel is drawn, not charted: per table six arrows from a zero line over
f b l r p e (static origins; a row holds the six vectors), scaled to the row's largest
|value| (T1 at 1e-6 and T2 at 0 look different: the one has bars, the other none), with
that largest |value| written beside the band. A panel shows the latest row at the time
cursor, so its rows are logged only where they change, and an empty row where a table
does not exist at a step (Q on an unguided state, T1/T2 on a guided one): nothing stale.
The scalars (E, flags, set sizes) get a row on every step.
"""

from __future__ import annotations

import numpy as np

from asmq.services.tools.replay import columns as col
from asmq.services.tools.replay.layout import (
    BAR,
    FLAG_HEIGHT,
    FLAG_LANES,
    MARK_ROWS,
    TABLES,
)
from asmq.services.tools.replay.rows import Rows, changed_rows
from asmq.services.tools.replay.source import Block

def scale_label(value: float) -> str:
    return f"|max| {value:.2g}" if value else ""


class StepPanels:
    """The per-step entities of one run (but the map's), from chunks of rows."""

    def __init__(self, rr_rec, base: str, stride: int):
        self.rec = rr_rec
        self.base = base
        self.stride = stride
        self.labels: dict[float, str] = {}

    def clear(self, block: Block) -> None:
        """A block without per-step rows (`--steps greedy`): an empty row at its first
        step, so that nothing of an earlier episode stays on screen."""
        import rerun as rr

        rows = Rows([block], self.stride)
        times = rows.times(np.array([0]))
        zero = np.zeros(1, dtype=np.int64)
        for table in TABLES:
            self._send(f"steps/{table}", times, col.arrows(np.zeros((0, 2)), zero))
            self._send(f"steps/{table}_scale", times, rr.Points2D.columns(labels=[]).partition(zero))
        for name in ("optimal", "taken"):
            self._send(f"steps/{name}", times, col.points(np.zeros((0, 2)), zero))

    def send(self, rows: Rows) -> None:
        self._tables(rows)
        self._marks(rows)
        self._scalars(rows)

    def _send(self, name: str, times, columns) -> None:
        self.rec.send_columns(f"{self.base}/{name}", times, columns, strict=True)

    def _tables(self, rows: Rows) -> None:
        import rerun as rr

        for table in TABLES:
            values = rows.column(table)  # (n, 6) float32; NaN rows: no table here
            if table == "q":
                present = np.any(values != 0, axis=1)  # Q(s, .) all zero: s is not guided
            else:
                present = ~np.isnan(values[:, 0])
            changed = changed_rows(values, present, rows.new_episode)
            idx = np.flatnonzero(changed)
            shown = present[idx]
            v = values[idx[shown]].astype(np.float64)
            scale = np.abs(v).max(axis=1) if len(v) else np.zeros(0)
            safe = np.where(scale > 0, scale, 1.0)
            vectors = np.zeros((len(v), 6, 2), dtype=np.float32)
            vectors[:, :, 1] = -(v / safe[:, None]) * BAR  # up is -y
            lengths = np.where(shown, 6, 0)
            self._send(f"steps/{table}", rows.times(idx), col.arrows(vectors, lengths))
            # the largest |value| beside the band, rounded to 2 digits: a row where it changes
            full = np.full(rows.n, np.nan)
            full[idx[shown]] = scale
            held = np.maximum.accumulate(np.where(changed, np.arange(rows.n), 0))
            per_step = full[held]  # each step's largest |value| (NaN: no table)
            rounded = _two_digits(per_step)
            label_at = changed_rows(rounded, ~np.isnan(rounded), rows.new_episode)
            lidx = np.flatnonzero(label_at)
            texts = [self._label(x) for x in rounded[lidx] if not np.isnan(x)]
            has = ~np.isnan(rounded[lidx])
            self._send(f"steps/{table}_scale", rows.times(lidx),
                       rr.Points2D.columns(labels=texts).partition(has.astype(np.int64)))

    def _label(self, value: float) -> str:
        text = self.labels.get(value)
        if text is None:
            if len(self.labels) > 4096:
                self.labels.clear()
            text = self.labels[value] = scale_label(value)
        return text

    def _marks(self, rows: Rows) -> None:
        # Π*: one mark per optimal action, a row where the set changes
        mask = rows.optimal_mask()
        changed = changed_rows(mask, mask >= 0, rows.new_episode)
        idx = np.flatnonzero(changed)
        m = np.where(mask[idx] >= 0, mask[idx], 0)
        bits = ((m[:, None] >> np.arange(6)) & 1).astype(bool)
        counts = bits.sum(axis=1)
        _, action = np.nonzero(bits)
        xy = np.stack([action, np.full(len(action), MARK_ROWS["optimal"])], axis=1)
        self._send("steps/optimal", rows.times(idx), col.points(xy, counts))
        # the action taken, class = the action (coloured by the annotation context)
        taken = rows.column("action").astype(np.int64)
        changed = changed_rows(taken, np.ones(rows.n, dtype=bool), rows.new_episode)
        idx = np.flatnonzero(changed)
        xy = np.stack([taken[idx], np.full(len(idx), MARK_ROWS["taken"])], axis=1)
        self._send("steps/taken", rows.times(idx),
                   col.points(xy, np.ones(len(idx), dtype=np.int64), class_ids=taken[idx]))

    def _scalars(self, rows: Rows) -> None:
        times = rows.times()
        n = rows.n
        self._send("steps/score", times, col.scalars(rows.optional("score")))
        mask = rows.optimal_mask()
        action = rows.column("action").astype(np.int64)
        optimal = np.where(mask >= 0, (np.maximum(mask, 0) >> action) & 1, np.nan)
        tabled = ~np.isnan(rows.column("t1")[:, 0])
        flags = np.empty((n, len(FLAG_LANES)))
        for i, ((_, lane), values) in enumerate(zip(FLAG_LANES, (
            rows.greedy, rows.column("guided"), rows.column("random"), tabled, optimal,
        ))):
            flags[:, i] = lane + FLAG_HEIGHT * np.asarray(values, dtype=np.float64)
        self._send("steps/flags", times, col.scalars(flags, len(FLAG_LANES)))
        sets = np.empty((n, 2))
        sets[:, 0] = rows.column("ene_size")
        sets[:, 1] = rows.column("pos_size")
        sets[~tabled] = np.nan  # no similar sets on a guided state
        self._send("steps/sets", times, col.scalars(sets, 2))


def _two_digits(values: np.ndarray) -> np.ndarray:
    """Each value rounded to two significant digits (NaN and 0 kept)."""
    out = values.copy()
    ok = np.isfinite(values) & (values != 0)
    if ok.any():
        v = values[ok]
        e = np.floor(np.log10(np.abs(v))) - 1
        out[ok] = np.round(v / 10.0 ** e) * 10.0 ** e
    return out
