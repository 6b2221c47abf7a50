"""What is logged once per run (static): series names and colours, the map's base and
fields, the action-value panel's axes and labels, the actions' names and colours."""

from __future__ import annotations

import functools

import numpy as np

from asmq.services.tools.replay.layout import (
    ACTION_COLORS,
    ACTION_NAMES,
    ACTIONS,
    BAND,
    FLAG_LANES,
    GREEDY_PATH_COLOR,
    GREEDY_SERIES,
    LEARNER_SERIES,
    MARK_ROWS,
    OPTIMAL_CLASS,
    OPTIMAL_COLOR,
    PATH_COLOR,
    RECHARGE_COLOR,
    SCORE_SERIES,
    SPRAY_COLOR,
    TABLE_COLORS,
    TABLE_TITLES,
    TABLES,
    baseline,
)


def dataset_fields(dataset: dict | None) -> np.ndarray:
    """Each task's field as a map position (right, -forward)."""
    tasks = (dataset or {}).get("tasks") or []
    return np.array([[t.get("right", 0), -t.get("forward", 0)] for t in tasks],
                    dtype=np.float32).reshape(-1, 2)


def log_static(rr_rec, base: str, label: str, color, dataset: dict | None,
               per_step: bool = True) -> np.ndarray:
    """Styles, names and the static map of one run; returns the fields' map positions."""
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    labels = dict((n, lab) for _, n, lab in SCORE_SERIES + LEARNER_SERIES)
    for _, name, _ in SCORE_SERIES + LEARNER_SERIES:
        log(f"{base}/episodes/{name}", rr.SeriesLines(colors=color, names=label), static=True)
    greedy_color = tuple(int(c * 0.55) for c in color)  # a darker shade of the run's colour
    for name in GREEDY_SERIES:
        log(f"{base}/greedy/{name}",
            rr.SeriesPoints(colors=greedy_color, markers="diamond", marker_sizes=4.0,
                            names=f"{label} greedy"), static=True)
    for name in ("optimal_steps",):  # T* beside the steps: its own name
        log(f"{base}/episodes/{name}", rr.SeriesLines(
            colors=tuple(int(c * 0.5 + 127) for c in color), names=f"{label} {labels[name]}",
            widths=2.0), static=True)
    # the actions, by class id: the UAV, the marks of the action taken, sprays, recharges
    log(base, rr.AnnotationContext([
        rr.ClassDescription(info=(k, name, c))
        for k, (name, c) in enumerate(zip(ACTION_NAMES, ACTION_COLORS))
    ] + [rr.ClassDescription(info=(OPTIMAL_CLASS, "in Π*", OPTIMAL_COLOR))]), static=True)
    _log_map(rr_rec, base, dataset)
    if per_step:
        _log_step_styles(rr_rec, base)
        _log_value_axes(rr_rec, base)
    return dataset_fields(dataset)


def _log_map(rr_rec, base: str, dataset: dict | None) -> None:
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    log(f"{base}/map/task", rr.Points2D.from_fields(
        colors=(255, 193, 7), radii=rr.Radius.ui_points(11.0), draw_order=1.0), static=True)
    for prefix, path_color, width in (("", PATH_COLOR, 1.0), ("greedy_", GREEDY_PATH_COLOR, 2.0)):
        log(f"{base}/map/{prefix}path", rr.LineStrips2D.from_fields(
            colors=path_color, radii=rr.Radius.ui_points(width), draw_order=2.0), static=True)
        log(f"{base}/map/{prefix}trail", [
            *rr.Arrows2D.from_fields(colors=path_color, radii=rr.Radius.ui_points(width + 0.5),
                                     draw_order=3.0).as_component_batches(),
            *rr.Points2D.from_fields(radii=rr.Radius.ui_points(4.5), show_labels=False,
                                     draw_order=4.0).as_component_batches()],
            static=True)
        log(f"{base}/map/{prefix}sprays", rr.Points2D.from_fields(
            colors=SPRAY_COLOR, radii=rr.Radius.ui_points(5.0), draw_order=4.0), static=True)
        log(f"{base}/map/{prefix}recharges", rr.Points2D.from_fields(
            colors=RECHARGE_COLOR, radii=rr.Radius.ui_points(4.0), draw_order=4.0),
            static=True)
    # the base's label sits below-left of it, away from the recharge marks on the base
    log(f"{base}/map/base", rr.Points2D([[0.0, 0.0]], colors=(0, 0, 0),
                                        radii=rr.Radius.ui_points(8.0), draw_order=0.0),
        static=True)
    log(f"{base}/map/base_label", rr.Points2D([[-0.45, 0.45]], labels="base",
                                              radii=0.0, colors=(0, 0, 0)), static=True)
    fields = dataset_fields(dataset)
    if len(fields):
        labels = [f"{k}" for k in range(len(fields))]  # task k, in the dataset's order
        log(f"{base}/map/fields", rr.Points2D(fields, labels=labels, colors=(120, 144, 156),
                                              radii=rr.Radius.ui_points(6.0), draw_order=0.5),
            static=True)


def _log_step_styles(rr_rec, base: str) -> None:
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    # steps/state: the UAV on the map, the lanes in their plot
    log(f"{base}/steps/state", rr.Points2D.from_fields(
        radii=rr.Radius.ui_points(7.0), show_labels=False, draw_order=10.0), static=True)
    log(f"{base}/steps/state", rr.SeriesLines(
        colors=[(90, 90, 90), (52, 168, 83), (251, 140, 0), (66, 133, 244), (31, 119, 180)],
        names=[name for name, _ in FLAG_LANES]), static=True)
    log(f"{base}/steps/tables", rr.SeriesPoints(
        colors=[(52, 168, 83), (251, 140, 0)], names=["|S_ene|", "|S_pos|"],
        markers=["circle", "square"], marker_sizes=[2.0, 2.0]), static=True)


def _log_value_axes(rr_rec, base: str) -> None:
    """The action-value panel's fixed parts: each band's zero line, title, action names
    and arrow origins; the rows of marks (the action taken, Π*) above the bands."""
    import rerun as rr

    log = functools.partial(rr_rec.log, strict=True)
    x = np.arange(6, dtype=np.float32)
    for name, tables in (("q", ("q",)), ("tables", ("t1", "t2"))):
        origins = np.concatenate([np.stack([x, np.full(6, baseline(t), np.float32)], axis=1)
                                  for t in tables])
        log(f"{base}/steps/{name}", rr.Arrows2D.from_fields(
            origins=origins, colors=[TABLE_COLORS[t] for t in tables for _ in range(6)],
            radii=0.09), static=True)
        # the decade marks: positions static, labels per row
        log(f"{base}/steps/{name}_scale", rr.Points2D.from_fields(
            positions=[[6.1, baseline(t) - BAND / 2 + 0.35] for t in tables], radii=0.0,
            colors=[TABLE_COLORS[t] for t in tables], show_labels=True), static=True)
    for table in TABLES:
        y0 = baseline(table)
        log(f"{base}/values/{table}/zero", rr.LineStrips2D(
            [[[-0.5, y0], [5.5, y0]]], colors=(160, 160, 160), radii=0.015), static=True)
        log(f"{base}/values/{table}/title", rr.Points2D(
            [[-1.3, y0 - BAND / 2 + 0.35]], labels=TABLE_TITLES[table], radii=0.0,
            colors=TABLE_COLORS[table]), static=True)
        log(f"{base}/values/{table}/actions", rr.Points2D(
            np.stack([x, np.full(6, y0 + 0.3, np.float32)], axis=1), labels=list(ACTIONS),
            radii=0.0, colors=(90, 90, 90)), static=True)
    log(f"{base}/values/marks", rr.Points2D(
        [[-1.3, MARK_ROWS["taken"]], [-1.3, MARK_ROWS["optimal"]]], labels=["a", "Π*"],
        radii=0.0, colors=(60, 60, 60)), static=True)
    log(f"{base}/steps/marks", rr.Points2D.from_fields(radii=0.2, show_labels=False),
        static=True)
