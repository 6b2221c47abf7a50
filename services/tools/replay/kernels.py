"""The per-step rows, compiled: which steps get a row, and what each row holds.

A replay turns millions of steps into Rerun columns; done with numpy, each chunk of rows
took a dozen whole-array passes and temporaries. These make one pass each and write the
columns' flat arrays directly; `steps.StepPanels` sends them.
"""

from __future__ import annotations

import math

import numba
import numpy as np

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)


@numba.njit(cache=True)
def _bar(value, log_min, log_max, steps, bar):
    """A value's signed bar length on the shared log scale (`layout.bar_length`), as a
    y offset (up is -y)."""
    a = abs(value)
    if not a > 0:
        return np.float32(0.0)
    frac = (math.log10(max(a, 10.0 ** (log_min - 1))) - log_min) / (log_max - log_min)
    frac = min(1.0, max(0.0, frac))
    length = round(frac * steps) * (bar / steps)
    return np.float32(-length if value > 0 else length)


@numba.njit(cache=True)
def _differs(values, i, j) -> bool:
    """Rows i and j of `values` differ bitwise (the NaN of an absent table equals itself)."""
    a = values[i].view(np.uint32)
    b = values[j].view(np.uint32)
    for c in range(len(a)):
        if a[c] != b[c]:
            return True
    return False


@numba.njit(cache=True)
def q_rows(values, present, new_episode, log_min, log_max, steps, bar):
    """Rows of a table of six (`values`: (n, 6) float32) where it appears, disappears,
    changes, or an episode starts. Returns (idx, lengths, vectors): the rows' step
    indices, their vectors' counts (6, or 0 for an empty row) and the vectors ((sum, 2)
    float32, (0, bar length))."""
    n = values.shape[0]
    idx = np.empty(n, np.int64)
    lengths = np.empty(n, np.int64)
    vectors = np.zeros((n * 6, 2), np.float32)
    m = used = 0
    for i in range(n):
        p = present[i]
        if i == 0 or new_episode[i] or p != present[i - 1]:
            changed = True
        else:
            changed = p and _differs(values, i, i - 1)
        if not changed:
            continue
        idx[m] = i
        lengths[m] = 6 if p else 0
        if p:
            for a in range(6):
                vectors[used + a, 1] = _bar(values[i, a], log_min, log_max, steps, bar)
            used += 6
        m += 1
    return idx[:m], lengths[:m], vectors[:used]


@numba.njit(cache=True)
def state_rows(x, y, action, greedy, guided, random, t1, t2, score, mask, ene, pos, lanes,
               height, e_keys, e_levels, log_min, log_max, steps, bar, classes):
    """One row per step. Returns (positions (n, 2) float32: the UAV at (right, -forward);
    scalars (n, 7) float64: the lanes top to bottom (greedy, guided, random and tabled
    drawn `height` above their lane when set, E(s, a) at the level of its value, NaN
    where not scored), then |S_ene| and |S_pos| (NaN where untabled); arrow_lengths (n,): 12
    where tabled, else 0; vectors (sum, 2) float32: T1's six bars then T2's; box_classes
    (n * 6,) uint16: a mark per action, of class `classes[k]` with k = 1 if it is in Π*
    (`mask`; -1: not scored, none is) + 2 if it is the action taken."""
    n = len(x)
    positions = np.empty((n, 2), np.float32)
    scalars = np.empty((n, 7), np.float64)
    arrow_lengths = np.empty(n, np.int64)
    vectors = np.zeros((n * 12, 2), np.float32)
    boxes = np.empty(n * 6, np.uint16)
    used = 0
    for i in range(n):
        positions[i, 0] = x[i]
        positions[i, 1] = -np.float32(y[i])
        tabled = not np.isnan(t1[i, 0])
        scalars[i, 0] = lanes[0] + height * greedy[i]
        scalars[i, 1] = lanes[1] + height * guided[i]
        scalars[i, 2] = lanes[2] + height * random[i]
        scalars[i, 3] = lanes[3] + height * tabled
        level = np.nan
        for j in range(len(e_keys)):
            if score[i] == e_keys[j]:
                level = e_levels[j]
        scalars[i, 4] = lanes[4] + level
        scalars[i, 5] = ene[i] if tabled else np.nan
        scalars[i, 6] = pos[i] if tabled else np.nan
        if tabled:
            arrow_lengths[i] = 12
            for a in range(6):
                vectors[used + a, 1] = _bar(t1[i, a], log_min, log_max, steps, bar)
                vectors[used + 6 + a, 1] = _bar(t2[i, a], log_min, log_max, steps, bar)
            used += 12
        else:
            arrow_lengths[i] = 0
        bits = mask[i]
        for a in range(6):
            k = (1 if bits >= 0 and (bits >> a) & 1 else 0) + (2 if a == action[i] else 0)
            boxes[6 * i + a] = classes[k]
    return positions, scalars, arrow_lengths, vectors[:used], boxes

