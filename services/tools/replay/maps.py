"""The field map: each episode's path, visits and sprays; the current field and the fields
finished so far; the fields' task numbers, as many as fit (`fitted_labels`).

Per episode (`map/path`, `map/visits`, `map/sprays`): one row, at the episode (learning
episodes on `episode` too, so that the map on that timeline shows them) and at its
origin on `episode_step`, so that every step of the episode shows its whole path. An
episode with per-step rows gets its path in order, in strips shaded from light (first
steps) to dark (last steps); one without gets each distinct move once (a converged
policy flies the same cells again and again), in one shade. Per task change, in the
episodes with per-step rows: `map/task` (the current field) and `map/done` (the field just
finished: the map shows the episode's rows up to the cursor).
"""

from __future__ import annotations

import numpy as np

import asmq.services.tools.replay.columns as col
from asmq.services.tools.replay.layout import (
    GREEDY_PATH_COLOR,
    PATH_COLOR,
    PATH_STRIP,
    episode_origin,
)
from asmq.services.tools.replay.source import Block

MAP_EPISODES = 2048  # episodes per chunk of the per-episode rows
MAP_POINTS = 1 << 20  # ... or path points
TASK_ROWS = 4096  # rows per chunk of the task marks

# What a label takes on screen, for `fitted_labels`: the viewer draws a point's label
# centred below it in its body font (about 7 px a digit) on a background 6 px wider each
# side; the map of a paper-size farm (9 x 9 cells) opens at about 30 px a cell.
CELL_PX = 30.0
CHAR_PX = {",": 3.5}  # ... other characters: DIGIT_PX
DIGIT_PX = 7.0
LABEL_GAP_PX = 4.0  # between two labels' texts


def map_xy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(right, -forward): forward is drawn up."""
    xy = np.empty((len(x), 2), dtype=np.float32)
    xy[:, 0] = x
    xy[:, 1] = y
    xy[:, 1] *= -1
    return xy


def shades(color, n: int, light: float = 0.8) -> np.ndarray:
    """n shades of `color`, from mostly white (first) to the colour itself (last)."""
    t = np.linspace(light, 0.0, n) if n > 1 else np.zeros(1)
    c = np.asarray(color, dtype=np.float64)
    out = np.empty((n, 4), dtype=np.uint8)
    out[:, :3] = np.round(c + (255 - c) * t[:, None])
    out[:, 3] = 255
    return out


def ordered_strips(x: np.ndarray, y: np.ndarray, color, strip: int = PATH_STRIP):
    """The path in order, as strips of `strip` moves, broken where it jumps (a recharge, a
    task done or a crash sends the UAV back to the base); a shorter strip repeats its last
    point. Returns (strips (k, strip + 1, 2) float32, colours (k, 4) uint8)."""
    xy = map_xy(x, y)
    if len(xy) < 2:
        return np.zeros((0, strip + 1, 2), np.float32), np.zeros((0, 4), np.uint8)
    jumps = np.abs(np.diff(x.astype(np.int64))) + np.abs(np.diff(y.astype(np.int64))) > 1
    # each strip's first point: every `strip` moves within a stretch without jumps
    stretch = np.concatenate([[0], np.cumsum(jumps)])  # the stretch each point is in
    starts_of_stretch = np.concatenate([[0], np.flatnonzero(jumps) + 1])
    into = np.arange(len(xy)) - starts_of_stretch[stretch]
    ends_of_stretch = np.concatenate([starts_of_stretch[1:] - 1, [len(xy) - 1]])
    first = np.flatnonzero((into % strip == 0) & (np.arange(len(xy)) < ends_of_stretch[stretch]))
    idx = first[:, None] + np.arange(strip + 1)[None, :]
    idx = np.minimum(idx, ends_of_stretch[stretch[first]][:, None])
    order = first / max(1, len(xy) - 1)
    palette = shades(color, 64)
    return xy[idx], palette[np.minimum(63, (order * 63).astype(np.int64))]


def distinct_moves(x: np.ndarray, y: np.ndarray, color):
    """Each distinct move of the path once, as two-point strips in one shade:
    (strips (k, 2, 2) float32, colours (k, 4) uint8)."""
    x, y = x.astype(np.int64), y.astype(np.int64)
    moved = np.abs(np.diff(x)) + np.abs(np.diff(y)) == 1
    span = int(max(x.max(initial=0), y.max(initial=0))) + 2
    key = np.unique(((x[:-1][moved] * span + y[:-1][moved]) * span + x[1:][moved]) * span
                    + y[1:][moved])
    y1, key = key % span, key // span
    x1, key = key % span, key // span
    y0, x0 = key % span, key // span
    ends = np.stack([map_xy(x0, y0), map_xy(x1, y1)], axis=1)
    return ends, np.tile(shades(color, 3)[1], (len(ends), 1))


def visit_radii(counts: np.ndarray) -> np.ndarray:
    """A visited cell's dot grows with its count: 2 UI points for one visit, +3 a decade
    (negative radii are UI points in Rerun)."""
    return -(2.0 + 3.0 * np.log10(np.maximum(counts, 1))).astype(np.float32)


def cell_counts(x: np.ndarray, y: np.ndarray):
    """(cells as map positions, how many steps were spent on each)."""
    x, y = x.astype(np.int64), y.astype(np.int64)
    span = int(max(x.max(initial=0), y.max(initial=0))) + 1
    keys, counts = np.unique(x * span + y, return_counts=True)
    return map_xy(keys // span, keys % span), counts


def label_px(text: str) -> float:
    return sum(CHAR_PX.get(c, DIGIT_PX) for c in text)


def label_forms(tasks: list[int]) -> list[str]:
    """A cell's labels, each narrower than the one before: every task number (`1,16,21,
    30,44`), the first ones and how many more (`1,16,+3`, `1,+4`), the first and a `+`."""
    forms = [",".join(map(str, tasks))]
    candidates = [",".join(map(str, tasks[:m])) + f",+{len(tasks) - m}"
                  for m in range(len(tasks) - 1, 0, -1)]
    for form in candidates + ([f"{tasks[0]}+"] if len(tasks) > 1 else []):
        if label_px(form) < label_px(forms[-1]):
            forms.append(form)
    return forms


def fitted_labels(cells: np.ndarray, tasks: list[list[int]],
                  cell_px: float = CELL_PX) -> list[str]:
    """Each cell's label: its task numbers, shortened (`1,16,+3`, then `1+`) until no two
    labels of a row overlap at `cell_px` a cell (a label hangs below its cell, less than a
    cell tall: only labels of one row can meet). The full lists go on the cells' hover."""
    forms = [label_forms(t) for t in tasks]
    at = [0] * len(tasks)  # each cell's form

    def width(i: int) -> float:
        return label_px(forms[i][at[i]])

    rows: dict[float, list[int]] = {}
    for i, (_, y) in enumerate(cells.tolist()):
        rows.setdefault(y, []).append(i)
    for members in rows.values():
        members.sort(key=lambda i: cells[i, 0])
        changed = True
        while changed:
            changed = False
            for a, b in zip(members, members[1:]):
                room = (cells[b, 0] - cells[a, 0]) * cell_px - LABEL_GAP_PX
                if (width(a) + width(b)) / 2 <= room:
                    continue
                # the wider one that can still be shortened, one form shorter
                for i in sorted((a, b), key=lambda i: -width(i)):
                    if at[i] + 1 < len(forms[i]):
                        at[i] += 1
                        changed = True
                        break
    return [f[k] for f, k in zip(forms, at)]


class TaskMarks:
    """`map/task`, the current task's field, and `map/done`, the field just finished: a
    row wherever the task changes (episodes with per-step rows only)."""

    def __init__(self, rr_rec, base: str, fields: np.ndarray, stride: int):
        self.rec = rr_rec
        self.base = base
        self.fields = fields  # (tasks, 2): (right, -forward)
        self.stride = stride
        self.last: tuple[int, bool, int] | None = None
        self.pending: list[tuple[int, int, int, int]] = []  # episode, at, task, done

    def add(self, block: Block) -> None:
        task = block.records["task"].astype(np.int64)
        if not len(task):
            return
        before = np.empty(len(task), dtype=np.int64)
        before[1:] = task[:-1]
        same = self.last is not None and self.last[:2] == (block.episode, block.greedy)
        before[0] = self.last[2] if same else -1
        offset = episode_origin(block.episode, block.greedy, self.stride)
        for i in np.flatnonzero(task != before):
            done = int(task[i]) - 1 if before[i] >= 0 and task[i] == before[i] + 1 else -1
            self.pending.append((block.episode, offset + block.first_step + int(i),
                                 int(task[i]), done))
        self.last = (block.episode, block.greedy, int(task[-1]))
        if len(self.pending) >= TASK_ROWS:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        rows = np.array(self.pending, dtype=np.int64)
        self.pending = []
        times = col.timelines(episode_step=rows[:, 1])
        tasks = rows[:, 2]
        valid = tasks < len(self.fields)  # task == len(tasks): every task done, no field
        self.rec.send_columns(f"{self.base}/map/task", times,
                              col.points(self.fields[tasks[valid]], valid.astype(np.int64)),
                              strict=True)
        done = rows[:, 3]
        finished = (done >= 0) & (done < len(self.fields))
        if finished.any():
            self.rec.send_columns(
                f"{self.base}/map/done",
                col.timelines(episode_step=rows[finished, 1]),
                col.points(self.fields[done[finished]], np.ones(int(finished.sum()), np.int64)),
                strict=True)


class EpisodePaths:
    """Each episode's path, visits and sprays, gathered block by block; sent as columns,
    one row per episode, every MAP_EPISODES episodes (or MAP_POINTS points)."""

    def __init__(self, rr_rec, base: str, stride: int):
        self.rec = rr_rec
        self.base = base
        self.stride = stride
        self.key: tuple[int, bool] | None = None
        self.first = 0
        self.ordered = False
        self.drawn = True
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.done: dict[bool, list[tuple]] = {False: [], True: []}
        self.points = 0
        self.on_episode = None  # called with (episode, greedy, x, y) at each episode's end

    def add(self, block: Block, ordered: bool, drawn: bool = True) -> None:
        """`ordered`: the path in order (else its distinct moves); `drawn`: False logs an
        empty row for the episode (a live view thins what it sends)."""
        key = (block.episode, block.greedy)
        if key != self.key:
            self.end_episode()
            self.key, self.first, self.ordered = key, block.global_first, ordered
            self.drawn = drawn
        r = block.records
        self.parts.append((r["x"].astype(np.int16), r["y"].astype(np.int16),
                           r["action"].astype(np.int8)))
        if block.done:
            self.end_episode()

    def end_episode(self) -> None:
        if self.key is None or not self.parts:
            self.key, self.parts = None, []
            return
        (episode, greedy), parts = self.key, self.parts
        self.key, self.parts = None, []
        x, y, action = (np.concatenate([p[i] for p in parts]) for i in range(3))
        if self.on_episode is not None:
            self.on_episode(episode, greedy, x, y)
        if not self.drawn:
            none = np.zeros((0, 2), np.float32)
            self.done[greedy].append((episode, self.first, np.zeros((0, 2, 2), np.float32),
                                      np.zeros((0, 4), np.uint8), none, [], none,
                                      np.zeros(0, np.float32)))
            return
        color = GREEDY_PATH_COLOR if greedy else PATH_COLOR
        strips, colors = (ordered_strips if self.ordered else distinct_moves)(x, y, color)
        cells, counts = cell_counts(x, y)
        sprayed = action == 4
        sprays, _ = cell_counts(x[sprayed], y[sprayed]) if sprayed.any() else (
            np.zeros((0, 2), np.float32), None)
        self.done[greedy].append((episode, self.first, strips, colors, cells,
                                  [str(c) for c in counts.tolist()], sprays,
                                  visit_radii(counts)))
        self.points += sum(len(s) for s in strips) + len(cells)
        if sum(len(v) for v in self.done.values()) >= MAP_EPISODES or self.points >= MAP_POINTS:
            self.flush()

    def flush(self) -> None:
        import rerun as rr

        for greedy, rows in self.done.items():
            if not rows:
                continue
            at = {"step": np.array([r[1] for r in rows], np.int64),
                  "episode_step": np.array([episode_origin(r[0], greedy, self.stride)
                                            for r in rows], np.int64)}
            if not greedy:  # the map on `episode` shows the learning episode
                at["episode"] = np.array([r[0] for r in rows], np.int64)
            times = col.timelines(**at)
            for width in sorted({r[2].shape[1] for r in rows}):
                # rows of one strip length at a time (a numpy column is fast to convert);
                # the others get an empty row here and theirs in the other call
                mine = [r[2].shape[1] == width for r in rows]
                strips = np.concatenate([r[2] for r, m in zip(rows, mine) if m])
                colors = np.concatenate([r[3] for r, m in zip(rows, mine) if m])
                keep = np.flatnonzero(mine)
                path = rr.LineStrips2D.columns(strips=strips, colors=colors)
                self.rec.send_columns(
                    f"{self.base}/map/path",
                    col.timelines(**{name: v[keep] for name, v in at.items()}),
                    path.partition([len(rows[i][2]) for i in keep]), strict=True)
            self.rec.send_columns(
                f"{self.base}/map/visits", times,
                rr.Points2D.columns(positions=np.concatenate([r[4] for r in rows]),
                                    labels=[label for r in rows for label in r[5]],
                                    radii=np.concatenate([r[7] for r in rows])).partition(
                    [len(r[4]) for r in rows]), strict=True)
            self.rec.send_columns(
                f"{self.base}/map/sprays", times,
                col.points(np.concatenate([r[6] for r in rows]),
                           np.array([len(r[6]) for r in rows], dtype=np.int64)), strict=True)
            rows.clear()
        self.points = 0

    def finish(self) -> None:
        self.end_episode()
        self.flush()
