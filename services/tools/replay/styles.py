"""What is logged once per run (static): series names and colours, the map's base and
fields, the action-value panel's axes, decades and labels, the actions' names and
colours."""

from __future__ import annotations

import functools

import numpy as np

from asmq.services.tools.replay.layout import (
    ACTION_COLORS,
    ACTION_NAMES,
    ACTIONS,
    ALL_TASKS_SERIES,
    BAND,
    BAR,
    DECADE_LINES,
    DONE_COLOR,
    EMPTY_CLASS,
    EXPLOIT_SERIES,
    FIELD_COLOR,
    FLAG_LANES,
    GREEDY_SERIES,
    LEARNER_SERIES,
    LOG_MAX,
    LOG_MIN,
    MARK_ROW,
    OPTIMAL_CLASS,
    OPTIMAL_COLOR,
    SCORE_SERIES,
    SET_SERIES,
    SPRAY_COLOR,
    TABLE_COLORS,
    TABLE_TITLES,
    TABLES,
    TAKEN_CLASS,
    TAKEN_OPTIMAL_CLASS,
    TASK_COLOR,
    baseline,
)
from asmq.services.tools.replay.maps import fitted_labels

UAV_COLOR = (216, 27, 96)
FIELD_LABEL_COLOR = (84, 110, 122)  # the task numbers: darker than the dots, to read
LANE_COLORS = [(90, 90, 90), (52, 168, 83), (251, 140, 0), (66, 133, 244), (31, 119, 180),
               (0, 121, 107), (194, 24, 91)]


# the decade lines that are labelled (positive, then negative values): the others are
# 1e-5 apart
LABELLED_DECADES = ((0, 1), (-10, 1))


def task_count(dataset: dict | None) -> int:
    """How many tasks the run's dataset has (0 without one)."""
    return len((dataset or {}).get("tasks") or [])


def dataset_fields(dataset: dict | None) -> np.ndarray:
    """Each task's field as a map position (right, -forward)."""
    tasks = (dataset or {}).get("tasks") or []
    return np.array([[t.get("right", 0), -t.get("forward", 0)] for t in tasks],
                    dtype=np.float32).reshape(-1, 2)


def cell_tasks(fields: np.ndarray) -> tuple[np.ndarray, list[list[int]]]:
    """The distinct cells of the fields and each one's task numbers (several tasks can
    share a cell: 3, 17 and 45)."""
    cells: dict[tuple[float, float], list[int]] = {}
    for k, (x, y) in enumerate(fields.tolist()):
        cells.setdefault((x, y), []).append(k)
    positions = np.array(list(cells), dtype=np.float32).reshape(-1, 2)
    return positions, list(cells.values())


def log_static(rr_rec, base: str, label: str, color, dataset: dict | None,
               per_step: bool = True, several: bool = False) -> np.ndarray:
    """Styles, names and the static map of one run; returns the fields' map positions.
    `several`: more than one run in the recording (the series names say which)."""
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    prefix = f"{label} " if several else ""
    # each series named for the legend: the learning episodes' curve is "learning" beside
    # the greedy episodes' diamonds; the second series of a plot has its own name and shade
    names = {"optimal_steps": "T*", "guided_steps": "guided", "random_steps": "random",
             EXPLOIT_SERIES[0]: EXPLOIT_SERIES[1]}
    darker = tuple(int(c * 0.5) for c in color)
    lighter = tuple(int(c * 0.5 + 127) for c in color)
    series = [name for _, name, _ in SCORE_SERIES + LEARNER_SERIES] + [EXPLOIT_SERIES[0]]
    for name in series:
        log(f"{base}/episodes/{name}", rr.SeriesLines(
            colors={"optimal_steps": lighter, "random_steps": darker}.get(name, color),
            names=prefix + names.get(name, "learning"),
            widths=2.0 if name == "optimal_steps" else 1.0, aggregation_policy="MinMax"),
            static=True)
    tasks = len(dataset_fields(dataset))
    if tasks:  # the task count's line beside the tasks done
        log(f"{base}/episodes/{ALL_TASKS_SERIES[0]}", rr.SeriesLines(
            colors=(150, 150, 150), names=prefix + ALL_TASKS_SERIES[1].format(tasks),
            widths=1.0), static=True)
    greedy_color = tuple(int(c * 0.55) for c in color)  # a darker shade of the run's colour
    for name in GREEDY_SERIES:
        log(f"{base}/greedy/{name}",
            rr.SeriesPoints(colors=greedy_color, markers="diamond", marker_sizes=4.0,
                            names=f"{prefix}greedy"), static=True)
    # the actions, by class id: the UAV, the marks of the action taken; Π*; an empty mark.
    # A mark shows its class's label below it: Π* and the action taken read as words at
    # no cost per step (the labels are here, once), short enough for a column of the panel
    log(base, rr.AnnotationContext([
        rr.ClassDescription(info=(k, name, c))
        for k, (name, c) in enumerate(zip(ACTION_NAMES, ACTION_COLORS))
    ] + [rr.ClassDescription(info=(OPTIMAL_CLASS, "Π*", OPTIMAL_COLOR)),
         rr.ClassDescription(info=rr.AnnotationInfo(id=EMPTY_CLASS, color=(236, 239, 241))),
         rr.ClassDescription(info=(TAKEN_CLASS, "a", (211, 47, 47))),
         rr.ClassDescription(info=(TAKEN_OPTIMAL_CLASS, "a Π*", (46, 125, 50)))]),
        static=True)
    _log_map(rr_rec, base, dataset)
    if per_step:
        _log_step_styles(rr_rec, base)
        _log_value_axes(rr_rec, base)
    return dataset_fields(dataset)


def _log_map(rr_rec, base: str, dataset: dict | None) -> None:
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    log(f"{base}/map/task", rr.Points2D.from_fields(
        colors=TASK_COLOR, radii=rr.Radius.ui_points(11.0), draw_order=1.0), static=True)
    log(f"{base}/map/done", rr.Points2D.from_fields(
        colors=DONE_COLOR, radii=rr.Radius.ui_points(8.0), draw_order=1.5), static=True)
    log(f"{base}/map/path", rr.LineStrips2D.from_fields(
        radii=rr.Radius.ui_points(1.5), draw_order=2.0), static=True)
    # each visited cell: a dot that grows with its count (hover it for the count)
    log(f"{base}/map/visits", rr.Points2D.from_fields(
        colors=(96, 125, 139, 150), show_labels=False, draw_order=2.5), static=True)
    log(f"{base}/map/sprays", rr.Points2D.from_fields(
        colors=SPRAY_COLOR, radii=rr.Radius.ui_points(3.5), draw_order=4.0), static=True)
    # the base's label sits below-left of it
    log(f"{base}/map/base", rr.Points2D([[0.0, 0.0]], colors=(0, 0, 0),
                                        radii=rr.Radius.ui_points(8.0), draw_order=0.0),
        static=True)
    log(f"{base}/map/base_label", rr.Points2D([[-0.45, 0.45]], labels="base",
                                              radii=0.0, colors=(0, 0, 0)), static=True)
    fields = dataset_fields(dataset)
    if len(fields):
        # each cell: a dot whose hover lists all its tasks, and a label with as many of
        # them as fit beside its neighbours' (`1,16,+3`): full lists ran into grey blobs
        cells, tasks = cell_tasks(fields)
        log(f"{base}/map/fields", rr.Points2D(
            cells, labels=[",".join(map(str, t)) for t in tasks], colors=FIELD_COLOR,
            radii=rr.Radius.ui_points(6.0), draw_order=0.5, show_labels=False), static=True)
        shown = fitted_labels(cells, tasks)
        log(f"{base}/map/field_labels", rr.Points2D(
            cells, labels=shown, radii=0.0, colors=FIELD_LABEL_COLOR, draw_order=0.6,
            show_labels=True), static=True)


def _log_step_styles(rr_rec, base: str) -> None:
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    x = np.arange(6, dtype=np.float32)
    # steps/state: the UAV on the map, the lanes and set sizes in their plots, T1 and T2's
    # bars and the marks in the action-value panel
    origins = np.concatenate([np.stack([x, np.full(6, baseline(t), np.float32)], axis=1)
                              for t in ("t1", "t2")])
    centers = np.stack([x, np.full(6, MARK_ROW, np.float32)], axis=1)
    log(f"{base}/steps/state", [
        *rr.Points2D.from_fields(radii=rr.Radius.ui_points(8.0), colors=UAV_COLOR,
                                 show_labels=False, draw_order=10.0).as_component_batches(),
        *rr.Arrows2D.from_fields(origins=origins,
                                 colors=[TABLE_COLORS[t] for t in ("t1", "t2") for _ in x],
                                 radii=0.12).as_component_batches(),
        *rr.Boxes2D.from_fields(centers=centers, radii=0.12,
                                show_labels=True).as_component_batches(),
        *rr.SeriesLines.from_fields(
            colors=LANE_COLORS, names=[name for name, _ in FLAG_LANES] + list(SET_SERIES)
        ).as_component_batches()], static=True)
    log(f"{base}/steps/q", rr.Arrows2D.from_fields(
        origins=np.stack([x, np.full(6, baseline("q"), np.float32)], axis=1),
        colors=TABLE_COLORS["q"], radii=0.12), static=True)


def _log_value_axes(rr_rec, base: str) -> None:
    """The action-value panel's fixed parts: each band's decade lines (labelled), title and
    action names; the labels of the rows of marks above the bands."""
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    x = np.arange(6, dtype=np.float32)
    span = LOG_MAX - LOG_MIN
    for table in TABLES:
        y0 = baseline(table)
        lines, labels, at = [[[-0.5, y0], [5.5, y0]]], [], []
        for d in DECADE_LINES:
            h = (d - LOG_MIN) / span * BAR
            for sign in (1, -1):
                lines.append([[-0.5, y0 - sign * h], [5.5, y0 - sign * h]])
        for d, sign in LABELLED_DECADES:
            h = (d - LOG_MIN) / span * BAR
            labels.append(("-" if sign < 0 else "") + (f"1e{d}" if d else "1"))
            at.append([5.55, y0 - sign * h])
        log(f"{base}/values/{table}/decades", rr.LineStrips2D(
            lines, colors=[(150, 150, 150)] + [(225, 225, 225)] * (len(lines) - 1),
            radii=0.012), static=True)
        log(f"{base}/values/{table}/decade_labels", rr.Points2D(
            at, labels=labels, radii=0.0, colors=(150, 150, 150)), static=True)
        log(f"{base}/values/{table}/title", rr.Points2D(
            [[-1.3, y0 - BAND / 2 + 0.35]], labels=TABLE_TITLES[table], radii=0.0,
            colors=TABLE_COLORS[table]), static=True)
        log(f"{base}/values/{table}/actions", rr.Points2D(
            np.stack([x - 0.25, np.full(6, y0 + 0.3, np.float32)], axis=1), labels=list(ACTIONS),
            radii=0.0, colors=(90, 90, 90)), static=True)
    log(f"{base}/values/marks", rr.Points2D(
        [[-1.3, MARK_ROW], [2.5, len(TABLES) * BAND - 0.15]],
        # two short lines: one line of it ran past a narrow panel's edges
        labels=["a, Π*", "marks: green a (taken) ∈ Π*, red a ∉ Π*,\n"
                         "amber other Π*; a bar down: < 0"],
        radii=0.0, colors=(60, 60, 60)), static=True)

