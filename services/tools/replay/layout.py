"""The Rerun recording's shape: timelines, entity names, series, colours, run labels.

Replay (`asmq replay`) and the live view (`asmq watch --viewer / --rrd`) write the same
shape, so one blueprint fits both.

Timelines (int64 sequences; every scalar is float64, as `rerun rrd verify` wants):
  `episode`       the episode number (a greedy episode k is the frozen policy after k
                  learning episodes: it shares k with learning episode k). The viewer opens
                  on it: the per-episode curves read episode numbers on their axis.
  `step`          on the per-episode rows: the global index (every episode, greedy ones
                  included, in block order) of the episode's first step, to plot the curves
                  against environment steps
  `episode_step`  one episode's steps, then the next one's: episode * STRIDE + step for a
                  learning episode, half a STRIDE less for a greedy one (greedy episode k
                  runs between learning episodes k - 1 and k). With STRIDE = 100000, read
                  1200042 as episode 12, step 42, and 1150042 as greedy episode 12, step 42.
                  The timeline to walk an episode's steps on.

Entity tree, per run (`runs/{run}`; see `run_names`):
  episodes/{...}   Scalars per learning episode (SCORE_SERIES, LEARNER_SERIES, and
                   `exploit`, the greedy-choice probability of the run config's schedule;
                   `all_tasks`, the task count, a line from the first to the latest)
  greedy/{...}     Scalars per greedy episode (GREEDY_SERIES)
  map/base, map/fields   Points2D, static: the base at the origin, the fields at (right,
                         -forward), each cell's label (on hover) the numbers of its tasks
  map/field_labels Points2D, static: each cell's task numbers shown, as many as fit
                   beside the next cell's (`1,16,+3`, `10+`; maps.fitted_labels)
  map/path         LineStrips2D per episode (on every timeline, at the episode's origin on
                   episode_step): its path in order, coloured from light (first step) to
                   dark (last); an episode without per-step rows gets its distinct moves
  map/visits       Points2D per episode: each cell it visited, labelled with the count
  map/sprays       Points2D per episode: each cell it sprayed
  map/task         Points2D where the task changes: the current task's field
  map/done         Points2D where a task is done: its field (the map shows the episode's
                   rows up to the cursor on episode_step: the fields finished so far)
  steps/state      one row per step: the UAV (Points2D; drawn by the map), the lanes
                   (Scalars: greedy, guided, random, tabled, E(s, a), then |S_ene|, |S_pos|;
                   each plot shows its own), T1 and T2 (Arrows2D, twelve bars on the shared
                   log scale, none where untabled), a mark per action (Boxes2D, class:
                   in Π*, taken, or both: its label says so) and the step's Q, T1 and
                   T2 as numbers (TextDocument: `numbers.step_texts`)
  steps/q          Arrows2D where Q(s, .) changes (none where s is not guided)
  values/*         static: the action-value panel's axes, decades and labels
  policy/*         static: the policy-formation panel, the paths of some greedy episodes
                   side by side over small copies of the map

Per-step rows (steps/*, map/task, map/done) carry `episode_step` only; per-episode rows
all three timelines (greedy episodes' paths: `step` and `episode_step` only, so that the
map on `episode` shows the learning episode).

The map is drawn with forward pointing up: 2-D views draw y downward, so positions are
stored as (right, -forward).
"""

from __future__ import annotations

import json
import re

ACTIONS = ("f", "b", "l", "r", "p", "e")
ACTION_NAMES = ("forward", "back", "left", "right", "spray", "recharge")

STRIDE = 100_000  # episode_step = episode * STRIDE (+ STRIDE // 2 when greedy) + step
STEP_WINDOW = 300  # steps the per-step plots show either side of the time cursor

# one colour per run (the per-episode curves of several runs share their views)
RUN_COLORS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
TABLE_COLORS = {"q": (66, 133, 244), "t1": (52, 168, 83), "t2": (251, 140, 0)}
PATH_COLOR, GREEDY_PATH_COLOR = (66, 133, 244), (230, 81, 0)
SPRAY_COLOR, RECHARGE_COLOR = (46, 160, 67), (220, 50, 50)
DONE_COLOR, FIELD_COLOR, TASK_COLOR = (21, 101, 192), (176, 190, 197), (255, 193, 7)
PATH_STRIP = 24  # steps per strip of a path (each strip has its shade)
OPTIMAL_COLOR = (255, 179, 0)
ACTION_COLORS = ((33, 33, 33), (97, 97, 97), (123, 31, 162), (0, 137, 123), SPRAY_COLOR,
                 RECHARGE_COLOR)

# (field of the message, entity name, series label)
SCORE_SERIES = (
    ("total_score", "total_score", "total score"),
    ("average_score", "average_score", "average score"),
    ("total_steps", "total_steps", "steps"),
    ("optimal_steps", "optimal_steps", "T*"),
    ("tasks_completed", "tasks_completed", "tasks"),
    ("crashes", "crashes", "crashes"),
)
LEARNER_SERIES = (
    ("history_nodes", "history_nodes", "tree nodes"),
    ("guided_steps", "guided_steps", "guided"),
    ("random_steps", "random_steps", "random"),
)
EXPLOIT_SERIES = ("exploit", "P(greedy choice)")  # from the run config, per learning episode
ALL_TASKS_SERIES = ("all_tasks", "all {} tasks")  # the task count, beside `tasks_completed`
GREEDY_SERIES = ("total_score", "average_score", "total_steps", "tasks_completed", "crashes")

# the per-step lanes, top to bottom: (name, lane); a flag that is set draws FLAG_HEIGHT
# above its lane, E(s, a) at one of three levels (+1: the action is in Π*)
FLAG_LANES = (("greedy", 4), ("guided", 3), ("random", 2), ("tabled", 1), ("E(s,a)", 0))
SET_SERIES = ("|S_ene|", "|S_pos|")  # after the lanes in steps/state
FLAG_HEIGHT = 0.7
E_LEVELS = {1: 0.7, -1: 0.35, -50: 0.0}
# the marks over f b l r p e, one per action, by class id (0-5 are the actions themselves)
EMPTY_CLASS, OPTIMAL_CLASS, TAKEN_CLASS, TAKEN_OPTIMAL_CLASS = 7, 6, 8, 9
MARK_CLASSES = (EMPTY_CLASS, OPTIMAL_CLASS, TAKEN_CLASS, TAKEN_OPTIMAL_CLASS)  # by k below
# k = 1 if the action is in Π* + 2 if it is the action taken

# the action-value panel: one band per table, top to bottom. Every bar is on one log
# scale: |value| 10^LOG_MIN (or less) draws nothing, 10^LOG_MAX (or more) BAR long; up for a
# positive value, down for a negative one.
TABLES = ("q", "t1", "t2")
TABLE_TITLES = {"q": "Q(s,·)", "t1": "T1 S_ene", "t2": "T2 S_pos"}
BAND = 3.4  # band height, in the panel's units (an action is 1 wide)
BAR = 1.5  # the longest bar (|value| >= 10^LOG_MAX)
LOG_MIN, LOG_MAX = -20, 0
LOG_STEPS = 50  # bar lengths are rounded to BAR / LOG_STEPS (0.4 of a decade)
DECADE_LINES = (0, -5, -10, -15)  # the decades drawn (and labelled) across each band
MARK_ROW = -1.1  # y of the row of marks above the bands (their labels below them)

PER_EPISODE = [f"episodes/{name}" for _, name, _ in SCORE_SERIES + LEARNER_SERIES] + [
    f"episodes/{EXPLOIT_SERIES[0]}", f"episodes/{ALL_TASKS_SERIES[0]}"]
PER_GREEDY = [f"greedy/{name}" for name in GREEDY_SERIES]
MAP_ENTITIES = ["map/base", "map/fields", "map/field_labels", "map/path", "map/visits",
                "map/sprays"]
STEP_MAP_ENTITIES = ["map/task", "map/done"]  # only with per-step rows
STEP_ENTITIES = ["steps/state", "steps/q"]
POLICY_ENTITIES = ["policy/fields", "policy/paths", "policy/labels"]


def baseline(table: str) -> float:
    """The y of a table's zero line in the action-value panel (y grows downward)."""
    return TABLES.index(table) * BAND + BAND / 2


def bar_length(values):
    """The signed length of a bar on the shared log scale (numpy arrays or floats)."""
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    mag = np.log10(np.maximum(np.abs(v), 10.0 ** (LOG_MIN - 1)))
    frac = np.clip((mag - LOG_MIN) / (LOG_MAX - LOG_MIN), 0.0, 1.0)
    return np.sign(v) * np.round(frac * LOG_STEPS) * (BAR / LOG_STEPS)


def episode_origin(episode, greedy, stride: int):
    """Where an episode's steps start on `episode_step`: episode * stride for a learning
    episode; half a stride before for a greedy one (greedy episode k, the policy frozen
    after k learning episodes, runs between learning episodes k - 1 and k). Works on
    numpy arrays too."""
    return episode * stride - greedy * (stride // 2)


def stride_for(max_steps: int) -> int:
    """STRIDE, or a larger power of ten when an episode can be longer than STRIDE / 4
    (the map's trail window, max_steps long, must not reach the episode before)."""
    stride = STRIDE
    while 4 * max_steps > stride:
        stride *= 10
    return stride


def max_steps_of(config_json: str | None, default: int = 6000) -> int:
    try:
        return int(json.loads(config_json or "{}").get("env", {}).get("max_steps", default))
    except (ValueError, AttributeError, TypeError):
        return default


def run_names(ids: list[str]) -> list[str]:
    """Each run's name in the entity tree: its id, with anything but letters, digits and
    `_.-` as `_`, and `-2`, `-3`, ... for a name taken already."""
    names, used = [], set()
    for run_id in ids:
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", run_id or "run")
        k, candidate = 1, name
        while candidate in used:
            k += 1
            candidate = f"{name}-{k}"
        used.add(candidate)
        names.append(candidate)
    return names


SHORT = 14  # characters of a run label in titles and legends


def short_labels(names: list[str]) -> list[str]:
    """Short, distinct run labels for panel titles and legends: the name when short,
    else its head and tail (`asm-boo…1135`), else `run 1`, `run 2`, ..."""

    def cut(name: str, head: int) -> str:
        if len(name) <= SHORT:
            return name
        return name[:head] + "…" + name[len(name) - (SHORT - 1 - head):]

    for head in (SHORT - 1, 8, 6, 4):
        labels = [cut(n, head) for n in names]
        if len(set(labels)) == len(labels):
            return labels
    return [f"run {i + 1}" for i in range(len(names))]
