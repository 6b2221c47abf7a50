"""The Rerun recording's shape: timelines, entity names, series, colours, run labels.

Replay (`asmq replay`), the live view (`asmq watch --viewer / --rrd`) and the external
loader (`rerun-loader-asmq`) write the same shape, so one blueprint fits all three.

Timelines (int64 sequences; every scalar is float64, as `rerun rrd verify` wants):
  `episode`       the episode number (a greedy episode k is the frozen policy after k
                  learning episodes: it shares k with learning episode k)
  `step`          on the per-episode rows: the global index (every episode, greedy ones
                  included, in block order) of the episode's first step, to plot the curves
                  against environment steps
  `episode_step`  one episode's steps, then the next one's: episode * STRIDE + step for a
                  learning episode, half a STRIDE less for a greedy one (greedy episode k
                  runs between learning episodes k - 1 and k). With STRIDE = 100000, read
                  1200042 as episode 12, step 42, and 1150042 as greedy episode 12, step 42.
                  The per-episode curves sit at episode * STRIDE too, so on this
                  one timeline (the one the viewer opens on) a click on an episode's point,
                  then the arrow keys, walk that episode's steps.

Entity tree, per run (`runs/{run}`; see `run_names`):
  episodes/{...}   Scalars per learning episode (SCORE_SERIES, LEARNER_SERIES)
  greedy/{...}     Scalars per greedy episode (GREEDY_SERIES)
  map/base, map/fields                 Points2D, static: the base at the origin, each task's
                                       field at (right, -forward), labelled by its index
  map/task                             Points2D: the current task's field (per task change)
  map/trail, map/greedy_trail          per step that moved, an arrow (Arrows2D) from where it
                                       was; per spray or recharge, a point (Points2D, class
                                       = the action): the map shows the episode's rows up
                                       to the cursor, the path so far
  map/path, map/greedy_path, map/sprays, map/recharges (and greedy_ ones)   per episode,
                                       only for episodes without per-step rows (--steps)
  values/*                             static: the action-value panel's axes and labels
  steps/q, steps/tables                Arrows2D where the table changes (an empty row where
                                       it does not exist): Q(s, .), and T1 with T2, six
                                       values each over f b l r p e, each table scaled to
                                       its largest |value|, whose decade
                                       steps/{q,tables}_scale label
  steps/marks                          Points2D: the action taken (class = the action) and
                                       Π* (class 6, one mark per optimal action)
  steps/state                          per step: the UAV (Points2D, class = the action
                                       taken; drawn on the map) and Scalars, one lane each:
                                       greedy episode, guided, random, tabled, and E(s, a)
                                       at three levels (drawn in the lanes' plot)
  (steps/tables also holds Scalars on each tabled step: |S_ene|, |S_pos|)

Per-step rows carry `episode` and `episode_step`; per-episode rows all three timelines.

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
GREEDY_SERIES = ("total_score", "average_score", "total_steps", "tasks_completed", "crashes")

# the per-step lanes, top to bottom: (name, lane); a flag that is set draws FLAG_HEIGHT
# above its lane, E(s, a) at one of three levels (+1: the action is in Π*)
FLAG_LANES = (("greedy", 4), ("guided", 3), ("random", 2), ("tabled", 1), ("E(s,a)", 0))
FLAG_HEIGHT = 0.7
E_LEVELS = {1: 0.7, -1: 0.35, -50: 0.0}
OPTIMAL_CLASS = 6  # the class id of a Π* mark (0-5 are the actions)

# the action-value panel: one band per table, top to bottom (T1 and T2 share an entity)
TABLES = ("q", "t1", "t2")
TABLE_TITLES = {"q": "Q(s,·)", "t1": "T1 S_ene", "t2": "T2 S_pos"}
BAND = 2.6  # band height, in the panel's units (an action is 1 wide)
BAR = 1.0  # the largest |value| of a row draws this long
MARK_ROWS = {"taken": -1.4, "optimal": -0.6}  # y of the rows of marks above the bands

PER_EPISODE = [f"episodes/{name}" for _, name, _ in SCORE_SERIES + LEARNER_SERIES]
PER_GREEDY = [f"greedy/{name}" for name in GREEDY_SERIES]
# (and map/path & co. for the episodes without per-step rows)
MAP_ENTITIES = ["map/base", "map/fields", "map/task", "map/trail", "map/greedy_trail"]
STEP_ENTITIES = ["steps/q", "steps/tables", "steps/q_scale", "steps/tables_scale",
                 "steps/marks", "steps/state"]


def baseline(table: str) -> float:
    """The y of a table's zero line in the action-value panel (y grows downward)."""
    return TABLES.index(table) * BAND + BAND / 2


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
