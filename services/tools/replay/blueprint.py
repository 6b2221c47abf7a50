"""The blueprint: what the viewer opens on.

Left, the per-episode curves of every run (each run's series in the same views; learning
episodes as lines, greedy ones as dark diamonds). Then one column per run (tabs beyond
three runs): the field map, the action-value panel (Q, T1, T2 over f b l r p e, the action
taken and Π*), and per step E(s, a), the flags and the similar sets' sizes in a window
around the time cursor. Titles are short: the panel, then the run's short label. Legends
(with several runs) name the runs' colours in the first curve only (with several runs), and are off elsewhere:
nothing covers the data. The lanes' plot is titled "flags, E": greedy, guided, random,
tabled and E(s, a), top to bottom; "|S|" plots |S_ene| and |S_pos|.
The time panel opens on `episode_step`: the curves sit there at their episodes, so a click
on an episode and the arrow keys reach its steps.
"""

from __future__ import annotations

from asmq.services.tools.replay.layout import BAND, MARK_ROWS, STEP_WINDOW, TABLES

# (title, [(subtree, entity)], legend corner: where the curve usually leaves room)
EPISODE_VIEWS = (
    ("total score E", [("episodes", "total_score"), ("greedy", "total_score")], "LeftTop"),
    ("average score", [("episodes", "average_score"), ("greedy", "average_score")],
     "RightBottom"),
    ("tasks done", [("episodes", "tasks_completed"), ("greedy", "tasks_completed")],
     "LeftTop"),
    ("steps and T*", [("episodes", "total_steps"), ("episodes", "optimal_steps"),
                      ("greedy", "total_steps")], "RightTop"),
    ("crashes", [("episodes", "crashes"), ("greedy", "crashes")], "RightTop"),
    ("history tree nodes", [("episodes", "history_nodes")], "LeftTop"),
    ("guided and random steps", [("episodes", "guided_steps"), ("episodes", "random_steps")],
     "LeftTop"),
)


def _map_bounds(dataset: dict | None):
    import rerun.blueprint as rrb

    tasks = (dataset or {}).get("tasks") or []
    right = max([t.get("right", 0) for t in tasks] + [1])
    forward = max([t.get("forward", 0) for t in tasks] + [1])
    return rrb.VisualBounds2D(x_range=[-1.5, right + 1.5], y_range=[-forward - 1.5, 1.5])


def _ranges(episode_step: tuple[int, int], step: tuple[int, int], episode=(0, 0)):
    import rerun.blueprint as rrb

    def around(timeline, lo, hi):
        return rrb.VisibleTimeRange(
            timeline, start=rrb.TimeRangeBoundary.cursor_relative(seq=lo),
            end=rrb.TimeRangeBoundary.cursor_relative(seq=hi))

    return [around("episode_step", *episode_step), around("step", *step),
            around("episode", *episode)]


def build_blueprint(runs: list[tuple[str, str]], datasets: list[dict | None] | None = None,
                    max_steps: int = 6000):
    """`runs`: (short label, entity base) per run."""
    import rerun.blueprint as rrb

    datasets = datasets or [None] * len(runs)
    everything = [rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(),
                                       end=rrb.TimeRangeBoundary.infinite())
                  for t in ("episode", "step", "episode_step")]
    full_axis = rrb.TimeAxis(view_range=rrb.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))
    curves = rrb.Grid(
        *[rrb.TimeSeriesView(name=title, origin="/",
                             contents=[f"+ /{base}/{sub}/{name}" for _, base in runs
                                       for sub, name in pairs],
                             time_ranges=everything, axis_x=full_axis,
                             # the first view names the runs' colours (several runs only);
                             # the others leave the data uncovered
                             plot_legend=rrb.PlotLegend(corner=corner,
                                                        visible=len(runs) > 1 and i == 0))
          for i, (title, pairs, corner) in enumerate(EPISODE_VIEWS)],
        grid_columns=2, name="per episode",
    )
    window = _ranges((-STEP_WINDOW, STEP_WINDOW), (-STEP_WINDOW, STEP_WINDOW))
    per_step = dict(time_ranges=window, axis_x=rrb.TimeAxis(link="Independent"),
                    plot_legend=rrb.PlotLegend(visible=False))
    latest = rrb.VisibleTimeRanges(_ranges((0, 0), (0, 0)))
    columns = []
    for (label, base), dataset in zip(runs, datasets):
        values = [f"+ /{base}/steps/{name}" for name in (
            "q", "tables", "q_scale", "tables_scale", "marks")] + [f"+ /{base}/values/**"]
        columns.append(rrb.Vertical(
            rrb.Spatial2DView(
                name=f"map · {label}", origin=f"/{base}/map",
                contents=["+ $origin/**", f"+ /{base}/steps/state"],
                visual_bounds=_map_bounds(dataset),
                # the path so far: the episode's trail up to the cursor on episode_step
                time_ranges=_ranges((-max_steps, 0), (0, 0)),
                overrides={f"/{base}/steps/state": latest, f"/{base}/map/task": latest}),
            rrb.Spatial2DView(
                name=f"Q · T1 · T2 over f b l r p e · {label}", origin=f"/{base}",
                contents=values,
                visual_bounds=rrb.VisualBounds2D(
                    x_range=[-2.3, 7.0], y_range=[MARK_ROWS["taken"] - 0.7, len(TABLES) * BAND])),
            rrb.Horizontal(
                rrb.TimeSeriesView(name=f"flags, E · {label}",
                                   contents=[f"+ /{base}/steps/state"], **per_step),
                rrb.TimeSeriesView(name=f"|S| · {label}",
                                   contents=[f"+ /{base}/steps/tables"], **per_step),
            ),
            row_shares=[3, 4, 2],
            name=label,
        ))
    right = columns[0] if len(columns) == 1 else (
        rrb.Horizontal(*columns, name="runs") if len(columns) <= 3
        else rrb.Tabs(*columns, name="runs"))
    return rrb.Blueprint(
        rrb.Horizontal(curves, right, column_shares=[2, 3 if len(columns) > 1 else 2]),
        rrb.TimePanel(timeline="episode_step"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )
