"""The per-step panels' rows, compiled: which steps get a row, and what each row holds.

A replay turns millions of steps into Rerun columns; done with numpy, each chunk of rows
took a dozen whole-array passes and temporaries (most of a replay's time). These make one
pass each and write the columns' flat arrays directly; `steps.StepPanels` and
`maps.StepMap` send them.
"""

from __future__ import annotations

import math

import numba
import numpy as np

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)

DECADE_CLASS = 1000  # class id 1000 + d: a table whose largest |value| is ~10^d
ZERO_CLASS = 1  # ... a table of zeros


@numba.njit(cache=True)
def _differs(values, i, j) -> bool:
    """Rows i and j of `values` differ bitwise (the NaN of an absent table equals itself,
    -0.0 differs from 0.0)."""
    a = values[i].view(np.uint32)
    b = values[j].view(np.uint32)
    for c in range(len(a)):
        if a[c] != b[c]:
            return True
    return False


@numba.njit(cache=True)
def table_rows(values, present, new_episode, every_present, bar):
    """Rows of k tables of six (`values`: (n, 6k) float32), each table scaled to its own
    largest |value| and drawn as six vectors (0, -bar * v / scale).

    A row where the table appears or disappears, where an episode starts, and where a
    present table changes (`every_present`: on every step where present). Returns
    (idx, lengths, vectors, label_idx, label_lengths, label_keys): the rows' step indices,
    their vectors' counts (6k, or 0 for an empty row), the vectors ((sum, 2) float32); and
    the rows of the tables' decades (a row where they change), their counts (k or 0) and
    their keys (DECADE_CLASS + decade, or ZERO_CLASS), flat."""
    n, width = values.shape
    k = width // 6
    idx = np.empty(n, np.int64)
    lengths = np.empty(n, np.int64)
    vectors = np.zeros((n * width, 2), np.float32)
    label_idx = np.empty(n, np.int64)
    label_lengths = np.empty(n, np.int64)
    label_keys = np.empty(n * k, np.int64)
    held = np.full(k, -1, np.int64)  # the decades shown, -1: none
    klass = np.empty(k, np.int64)
    m = used = lm = lkeys = 0
    for i in range(n):
        p = present[i]
        if i == 0 or new_episode[i] or p != present[i - 1]:
            changed = True
        elif every_present:
            changed = p
        else:
            changed = p and _differs(values, i, i - 1)
        if not changed:
            continue
        idx[m] = i
        if p:
            lengths[m] = width
            for t in range(k):
                scale = np.float32(0.0)
                for a in range(6):
                    scale = max(scale, abs(values[i, 6 * t + a]))
                safe = scale if scale > 0 else np.float32(1.0)
                for a in range(6):
                    vectors[used + 6 * t + a, 1] = values[i, 6 * t + a] / safe * -bar
                if scale > 0:
                    klass[t] = DECADE_CLASS + min(30, max(-30, math.floor(math.log10(scale))))
                else:
                    klass[t] = ZERO_CLASS
            used += width
        else:
            lengths[m] = 0
        m += 1
        # the decades: a row where they (or the table's presence) change, or an episode starts
        moved = i == 0 or new_episode[i] or p != present[i - 1]
        if p:
            for t in range(k):
                moved |= klass[t] != held[t]
                held[t] = klass[t]
        else:
            held[:] = -1
        if moved:
            label_idx[lm] = i
            label_lengths[lm] = k if p else 0
            if p:
                label_keys[lkeys:lkeys + k] = klass
                lkeys += k
            lm += 1
    return (idx[:m], lengths[:m], vectors[:used], label_idx[:lm], label_lengths[:lm],
            label_keys[:lkeys])


@numba.njit(cache=True)
def mark_rows(taken, mask, new_episode, taken_y, optimal_y, optimal_class):
    """The action taken (class = the action, at y `taken_y`) and Π* (one mark per optimal
    action, class `optimal_class`, at `optimal_y`; `mask` -1: not scored), a row where
    either changes or an episode starts. Returns (idx, counts, xy, classes)."""
    n = len(taken)
    idx = np.empty(n, np.int64)
    counts = np.empty(n, np.int64)
    xy = np.empty((7 * n, 2), np.float32)
    classes = np.empty(7 * n, np.int64)
    m = used = 0
    for i in range(n):
        if not (i == 0 or new_episode[i] or taken[i] != taken[i - 1]
                or mask[i] != mask[i - 1]):
            continue
        idx[m] = i
        xy[used, 0] = taken[i]
        xy[used, 1] = taken_y
        classes[used] = taken[i]
        count = 1
        bits = max(mask[i], 0)
        for a in range(6):
            if (bits >> a) & 1:
                xy[used + count, 0] = a
                xy[used + count, 1] = optimal_y
                classes[used + count] = optimal_class
                count += 1
        counts[m] = count
        used += count
        m += 1
    return idx[:m], counts[:m], xy[:used], classes[:used]


@numba.njit(cache=True)
def lane_values(lanes, height, greedy, guided, random, t1, score, e_keys, e_levels):
    """The lanes' scalars per step ((n, 5) float64, top to bottom): greedy, guided, random
    and tabled (T1 present) drawn `height` above their lane when set, and E(s, a) at the
    level of its value (`e_keys` -> `e_levels`; NaN where not scored)."""
    n = len(greedy)
    out = np.empty((n, 5), np.float64)
    for i in range(n):
        out[i, 0] = lanes[0] + height * greedy[i]
        out[i, 1] = lanes[1] + height * guided[i]
        out[i, 2] = lanes[2] + height * random[i]
        out[i, 3] = lanes[3] + height * (not np.isnan(t1[i, 0]))
        level = np.nan
        for j in range(len(e_keys)):
            if score[i] == e_keys[j]:
                level = e_levels[j]
        out[i, 4] = lanes[4] + level
    return out


@numba.njit(cache=True)
def trail_rows(x, y, action, greedy, new_episode, want_greedy, start_x, start_y):
    """The map's trail of the steps of one kind (`want_greedy`): an arrow from each step's
    position to the next one's where it moved by one cell (a jump back to the base is a
    recharge, a completed task or a crash; nothing reaches from one episode into the next),
    a point where it sprayed or recharged. Positions are (right, -forward); the position
    before step 0 is (start_x, start_y), NaN: none. Returns (idx, arrow_lengths, origins,
    vectors, point_lengths, positions, classes)."""
    n = len(x)
    idx = np.empty(n, np.int64)
    arrow_lengths = np.empty(n, np.int64)
    point_lengths = np.empty(n, np.int64)
    origins = np.empty((n, 2), np.float32)
    vectors = np.empty((n, 2), np.float32)
    positions = np.empty((n, 2), np.float32)
    classes = np.empty(n, np.uint16)
    m = arrows = points = 0
    for i in range(n):
        hx, hy = np.float32(x[i]), -np.float32(y[i])
        if i == 0:
            px, py = np.float32(start_x), np.float32(start_y)
            if np.isnan(px):
                px, py = hx, hy
        else:
            px, py = np.float32(x[i - 1]), -np.float32(y[i - 1])
        moved = abs(hx - px) + abs(hy - py) == 1 and not (i > 0 and new_episode[i])
        acted = action[i] == 4 or action[i] == 5
        if greedy[i] != want_greedy or not (moved or acted):
            continue
        idx[m] = i
        arrow_lengths[m] = moved
        point_lengths[m] = acted
        if moved:
            origins[arrows, 0], origins[arrows, 1] = px, py
            vectors[arrows, 0], vectors[arrows, 1] = hx - px, hy - py
            arrows += 1
        if acted:
            positions[points, 0], positions[points, 1] = hx, hy
            classes[points] = action[i]
            points += 1
        m += 1
    return (idx[:m], arrow_lengths[:m], origins[:arrows], vectors[:arrows],
            point_lengths[:m], positions[:points], classes[:points])
