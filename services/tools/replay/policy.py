"""The policy-formation panel: the paths of some greedy episodes side by side, each over a
small copy of the map (the fields' extent and WANDER cells more: the part of a path
beyond is cut off), titled, so that one picture shows the policy forming.

Greedy episode k is the policy frozen after k learning episodes; the panel shows up to
PANELS of them: the first, the last, the first that does every task, and between them
episodes spaced on a log scale of the episode number (a policy forms early); a run
without greedy episodes shows its learning episodes instead. Each small map has the
fields (finished ones dark: the episode's tasks done), the path in order (light to dark)
and a title above it, clear of the path: `g60: 1,420 = 3.29 T*` (greedy episode 60 did
every task in 1,420 steps, 3.29 times the episode's optimal T*) or `g10: 0/80 tasks` (it
did not; `e...`: a learning episode). Static entities
(`policy/fields`, `policy/paths`, `policy/labels`), logged again whenever the choice
changes (a live view, now and then).
"""

from __future__ import annotations

import numpy as np

from asmq.services.tools.replay.layout import (
    DONE_COLOR,
    FIELD_COLOR,
    GREEDY_PATH_COLOR,
    PATH_COLOR,
)
from asmq.services.tools.replay.maps import map_xy, ordered_strips

PANELS = 12  # small maps at most
COLUMNS = 6
KEPT = 512  # paths kept in memory at most (beyond, every other one is dropped ...)
EARLY = 64  # ... but the first EARLY
GAP = 3.0  # between two small maps, in cells
WANDER = 2  # cells a small map has beyond the fields, up and right; a path is cut off there
# (an early policy can fly far off: drawn whole, it ran into the next map and its title)
# a title's point, in cells above its map's top row: the viewer draws a label's text from
# 5 px below its point, about 17 px tall (1.3 cells at the ~13 px a cell the panel gets)
TITLE = 2.6


class PolicyPanel:
    def __init__(self, rr_rec, base: str, fields: np.ndarray, tasks: int):
        self.rec = rr_rec
        self.base = base
        self.fields = fields  # (tasks, 2) map positions
        self.tasks = tasks
        # (episode, greedy) -> (x int8, y int8); scores: (episode, greedy) -> (tasks, steps,
        # T*: the episode's optimal steps, 0 where unknown)
        self.paths: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray]] = {}
        self.scores: dict[tuple[int, bool], tuple[int, int, int]] = {}
        self.shown: list[tuple[int, bool]] = []
        self.width, self.height = map_box(fields)

    def add(self, episode: int, greedy: bool, x: np.ndarray, y: np.ndarray) -> None:
        has_greedy = any(g for _, g in self.paths)
        if not greedy and has_greedy:
            return
        if greedy and not has_greedy:  # greedy episodes after all: learning ones go
            self.paths = {}
        self.paths[(episode, greedy)] = (x.astype(np.int16), y.astype(np.int16))
        if len(self.paths) > KEPT:  # every other one goes; the first EARLY, the last and
            # the first that does every task stay
            keys = sorted(self.paths)
            keep = set(keys[:EARLY]) | set(keys[EARLY::2]) | {keys[-1]} | set(
                self.key_episodes(keys))
            self.paths = {k: v for k, v in self.paths.items() if k in keep}

    def score(self, episode: int, greedy: bool, tasks: int, steps: int,
              optimal: int = 0) -> None:
        """An episode's tasks done, steps and T* (its optimal steps: the title's ratio)."""
        self.scores[(episode, greedy)] = (tasks, steps, optimal)

    def title(self, key: tuple[int, bool], steps_seen: int) -> str:
        """`g60: 2,372 = 3.29 T*`, `g60: 2,372` (no T*), or `g10: 0/80 tasks`."""
        episode, greedy = key
        tasks, steps, optimal = self.scores.get(key, (-1, steps_seen, 0))
        what = "g" if greedy else "e"
        if 0 <= tasks < self.tasks:
            return f"{what}{episode}: {tasks}/{self.tasks} tasks"
        ratio = f" = {steps / optimal:.2f} T*" if optimal > 0 else ""
        return f"{what}{episode}: {steps:,}{ratio}"

    def key_episodes(self, keys) -> list[tuple[int, bool]]:
        done = [k for k in keys if self.scores.get(k, (0, 0, 0))[0] >= self.tasks > 0]
        return done[:1]

    def choose(self) -> list[tuple[int, bool]]:
        """PANELS of the episodes kept: the first, the last, the first that does every
        task, and between them the nearest to episode numbers spaced evenly on a log scale
        (a policy forms early: a run of 1,000 episodes shows 10, 15, 23, 35, 53, ...)."""
        keys = sorted(self.paths)
        if len(keys) <= PANELS:
            return keys
        pick = {keys[0], keys[-1], *self.key_episodes(keys)}
        episodes = np.array([e for e, _ in keys], dtype=np.float64)
        first, last = max(episodes[0], 1.0), max(episodes[-1], 2.0)
        for count in range(PANELS, 4 * PANELS):  # more targets until PANELS distinct ones
            targets = np.geomspace(first, last, count)
            chosen = set(pick)
            for t in targets:
                chosen.add(keys[int(np.abs(episodes - t).argmin())])
                if len(chosen) >= PANELS:
                    break
            if len(chosen) >= PANELS:
                break
        return sorted(chosen)

    def log(self, force: bool = False) -> bool:
        """Log the panel (static) if its choice changed; True if it did."""
        import rerun as rr

        chosen = self.choose()
        if not chosen or (chosen == self.shown and not force):
            return False
        self.shown = chosen
        fields, field_colors, strips, colors, label_at, labels = [], [], [], [], [], []
        for i, key in enumerate(chosen):
            greedy = key[1]
            offset = np.array([(i % COLUMNS) * (self.width + GAP),
                               (i // COLUMNS) * row_pitch(self.height)], np.float32)
            x, y = self.paths[key]
            steps_seen = len(x)
            inside = (x <= self.width - 1) & (y <= self.height - 1)  # (x, y >= 0)
            x, y = x[inside], y[inside]  # a cut-off part leaves a jump: the strips break
            tasks = self.scores.get(key, (-1, 0, 0))[0]
            fields.append(self.fields + offset)
            done = np.arange(len(self.fields)) < max(tasks, 0)
            field_colors.append(np.where(done[:, None], DONE_COLOR, FIELD_COLOR))
            part, shade = ordered_strips(x, y, GREEDY_PATH_COLOR if greedy else PATH_COLOR)
            strips += [s + offset for s in part]
            colors.append(shade)
            # above the map's top row (forward = height - 1): the text hangs below its point
            label_at.append(map_xy(np.array([self.width / 2 - 0.5]),
                                   np.array([self.height - 1 + TITLE]))[0] + offset)
            labels.append(self.title(key, steps_seen))
        log = rr_rec_log(self.rec)
        log(f"{self.base}/policy/fields", rr.Points2D(
            np.concatenate(fields), colors=np.concatenate(field_colors),
            radii=rr.Radius.ui_points(2.5)), static=True)
        log(f"{self.base}/policy/paths", rr.LineStrips2D(
            strips, colors=np.concatenate(colors), radii=rr.Radius.ui_points(1.0)),
            static=True)
        log(f"{self.base}/policy/labels", rr.Points2D(
            np.array(label_at, np.float32), labels=labels, radii=0.0, colors=(40, 40, 40)),
            static=True)
        return True

def map_box(fields: np.ndarray) -> tuple[float, float]:
    """A small map's (width, height) in cells: the fields' extent and WANDER more."""
    width = float(max(1.0, fields[:, 0].max(initial=0.0)) + 1 + WANDER)
    height = float(max(1.0, -fields[:, 1].min(initial=0.0)) + 1 + WANDER)
    return width, height


def row_pitch(height: float) -> float:
    """From one row of small maps to the next: a map, its title above and a gap."""
    return height + GAP + 1.0


def rr_rec_log(rec):
    import functools

    return functools.partial(rec.log, strict=True)


def panel_bounds(dataset: dict | None, count: int = PANELS):
    """The policy panel's extent for `count` small maps: (x_range, y_range)."""
    from asmq.services.tools.replay.styles import dataset_fields

    width, height = map_box(dataset_fields(dataset))
    count = max(1, min(count, PANELS))
    rows = -(-count // COLUMNS)
    cols = min(count, COLUMNS)
    # the top: the first row's titles (their points TITLE above the top row, text below)
    return ([-1.0, cols * (width + GAP) - GAP + 0.5],
            [-(height - 1) - TITLE - 0.6, (rows - 1) * row_pitch(height) + 1.0])
