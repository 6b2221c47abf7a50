"""The field map: the UAV per step, the path so far, the current field, each episode's path.

Per step (on `episode` and `episode_step`; the UAV itself is `steps/state`):
`map/trail` / `map/greedy_trail` (an arrow per move, a point per spray and recharge: the
map view shows the episode's rows up to the cursor, the path so far). Per task change:
`map/task`. Per episode, for the episodes without per-step rows only (on `episode` and
`step`): the whole path as arrows, its sprays and its recharges.
"""

from __future__ import annotations

import numpy as np

import asmq.services.tools.replay.columns as col
import asmq.services.tools.replay.kernels as kernels
from asmq.services.tools.replay.layout import episode_origin
from asmq.services.tools.replay.rows import Rows
from asmq.services.tools.replay.source import Block

MAP_EPISODES = 256  # episodes per chunk of the per-episode paths and marks
MAP_POINTS = 1 << 18  # ... or path points
TASK_ROWS = 4096  # rows per chunk of the task marks


def map_xy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(right, -forward): forward is drawn up."""
    xy = np.empty((len(x), 2), dtype=np.float32)
    xy[:, 0] = x
    xy[:, 1] = y
    xy[:, 1] *= -1
    return xy


class StepMap:
    """The map's per-step rows: the trail, the sprays and recharges."""

    def __init__(self, rr_rec, base: str, stride: int):
        self.rec = rr_rec
        self.base = base
        self.stride = stride
        self.last: tuple[tuple[int, bool], tuple[float, float]] | None = None  # episode, xy

    def send(self, rows: Rows) -> None:
        import rerun as rr

        x, y, action = rows.column("x"), rows.column("y"), rows.column("action")
        first_key = (int(rows.episode[0]), bool(rows.greedy[0]))
        start = self.last[1] if self.last is not None and self.last[0] == first_key else (
            np.nan, np.nan)  # the trail goes on from the chunk before, within an episode
        self.last = ((int(rows.episode[-1]), bool(rows.greedy[-1])),
                     (float(x[-1]), -float(y[-1])))
        for greedy, name in ((False, "trail"), (True, "greedy_trail")):
            at, arrow_lengths, origins, vectors, point_lengths, xy, classes = (
                kernels.trail_rows(x, y, action, rows.greedy, rows.new_episode, greedy,
                                   *start))
            if not len(at):
                continue
            columns = [*rr.Arrows2D.columns(origins=origins, vectors=vectors
                                            ).partition(arrow_lengths),
                       *rr.Points2D.columns(positions=xy, class_ids=classes
                                            ).partition(point_lengths)]
            self.rec.send_columns(f"{self.base}/map/{name}", rows.times(at), columns,
                                  strict=True)


class TaskMarks:
    """`map/task`: the current task's field, one row wherever the task changes."""

    def __init__(self, rr_rec, base: str, fields: np.ndarray, stride: int):
        self.rec = rr_rec
        self.base = base
        self.fields = fields  # (tasks, 2): (right, -forward)
        self.stride = stride
        self.last: tuple[int, bool, int] | None = None
        self.pending: list[tuple[int, int, int]] = []  # (episode, episode_step, task)

    def add(self, block: Block) -> None:
        task = block.records["task"].astype(np.int64)
        if not len(task):
            return
        change = np.empty(len(task), dtype=bool)
        change[1:] = task[1:] != task[:-1]
        change[0] = self.last != (block.episode, block.greedy, int(task[0]))
        offset = episode_origin(block.episode, block.greedy, self.stride)
        for i in np.flatnonzero(change):
            self.pending.append((block.episode, offset + block.first_step + int(i),
                                 int(task[i])))
        self.last = (block.episode, block.greedy, int(task[-1]))
        if len(self.pending) >= TASK_ROWS:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        rows = np.array(self.pending, dtype=np.int64)
        self.pending = []
        tasks = rows[:, 2]
        valid = tasks < len(self.fields)  # task == len(tasks): every task done, no field
        xy = self.fields[tasks[valid]]
        self.rec.send_columns(
            f"{self.base}/map/task",
            col.timelines(episode=rows[:, 0], episode_step=rows[:, 1]),
            col.points(xy, valid.astype(np.int64)), strict=True)


class EpisodePaths:
    """Each episode's path, sprays and recharges; sent as columns, one row per episode,
    every MAP_EPISODES episodes (or MAP_POINTS points)."""

    def __init__(self, rr_rec, base: str, stride: int):
        self.rec = rr_rec
        self.base = base
        self.stride = stride
        self.key: tuple[int, bool] | None = None
        self.first = 0
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.done: dict[str, list[tuple]] = {"": [], "greedy_": []}
        self.points = 0

    def add(self, block: Block) -> None:
        key = (block.episode, block.greedy)
        if key != self.key:
            self.end_episode()
            self.key, self.first = key, block.global_first
        r = block.records
        self.parts.append((r["x"].astype(np.int64), r["y"].astype(np.int64),
                           r["action"].astype(np.int64)))
        if block.done:
            self.end_episode()

    def end_episode(self) -> None:
        if self.key is None or not self.parts:
            self.key, self.parts = None, []
            return
        (episode, greedy), parts = self.key, self.parts
        self.key, self.parts = None, []
        x, y, action = (np.concatenate([p[i] for p in parts]) for i in range(3))
        # an arrow per move (a jump back to the base is a recharge, a task done or a crash),
        # each distinct move once: the UAV flies the same cells again and again
        moved = np.abs(np.diff(x)) + np.abs(np.diff(y)) == 1
        span = int(max(x.max(initial=0), y.max(initial=0))) + 2
        key = np.unique(((x[:-1][moved] * span + y[:-1][moved]) * span + x[1:][moved]) * span
                        + y[1:][moved])
        y1, key = key % span, key // span
        x1, key = key % span, key // span
        y0, x0 = key % span, key // span
        start = map_xy(x0, y0)
        end = map_xy(x1, y1)
        marks = []
        for act in (4, 5):  # sprays, recharges: each place once
            at = action == act
            keys = np.unique(x[at] * span + y[at]) if at.any() else np.zeros(0, np.int64)
            marks.append(map_xy(keys // span, keys % span))
        self.done["greedy_" if greedy else ""].append(
            (episode, self.first, start, end - start, marks[0], marks[1]))
        self.points += len(start)
        if sum(len(v) for v in self.done.values()) >= MAP_EPISODES or self.points >= MAP_POINTS:
            self.flush()

    def flush(self) -> None:
        for prefix, rows in self.done.items():
            if not rows:
                continue
            greedy = bool(prefix)
            times = col.timelines(episode=[r[0] for r in rows], step=[r[1] for r in rows],
                                  episode_step=[episode_origin(r[0], greedy, self.stride)
                                                for r in rows])
            import rerun as rr

            arrows = rr.Arrows2D.columns(origins=np.concatenate([r[2] for r in rows]),
                                         vectors=np.concatenate([r[3] for r in rows]))
            self.rec.send_columns(f"{self.base}/map/{prefix}path", times,
                                  arrows.partition([len(r[2]) for r in rows]), strict=True)
            for i, name in ((4, "sprays"), (5, "recharges")):
                self.rec.send_columns(
                    f"{self.base}/map/{prefix}{name}", times,
                    col.points(np.concatenate([r[i] for r in rows]),
                               np.array([len(r[i]) for r in rows], dtype=np.int64)),
                    strict=True)
            rows.clear()
        self.points = 0

    def finish(self) -> None:
        self.end_episode()
        self.flush()
