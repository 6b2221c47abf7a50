"""The blueprint: what the viewer opens on.

Left, the per-episode curves of every run on the `episode` timeline (episode numbers on
the x axis; each run's series in the same views, learning episodes as lines, greedy ones
as dark diamonds; every plot has its legend), in two tabs of four: the scores (total
score, tasks, steps and T*, average score), the learner (crashes, history tree, guided and
random steps, the exploration schedule). Then one column per run (tabs beyond three
runs): the field map and the action-value panel (Q, T1, T2 over f b l r p e on one log
scale, the action taken and Π*), the policy-formation panel (greedy episodes' paths side by
side), and per step the lanes of flags with E(s, a) and the similar sets' sizes in a window
around the time cursor, and Q, T1 and T2 at the cursor as numbers. The time panel opens
paused on `episode`, the episode worth a look (`write.key_episode`) selected: Rerun 0.41's
blueprint cannot place the cursor.

A replay knows its data before the blueprint is written, so the curves' y axes are set to
the data's real range (a plot of 0s and one 1 reads 0 to 1; tasks done 0 to the task
count); a live view's axes fit themselves, but tasks done's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from asmq.services.tools.replay.layout import (
    BAND,
    EXPLOIT_SERIES,
    FLAG_LANES,
    MARK_ROW,
    SET_SERIES,
    STEP_WINDOW,
    TABLES,
)

# (title, [(subtree, entity)], legend corner: where the curve usually leaves room)
EPISODE_VIEWS = (
    ("total score E", [("episodes", "total_score"), ("greedy", "total_score")], "RightBottom"),
    ("tasks done", [("episodes", "tasks_completed"), ("greedy", "tasks_completed"),
                    ("episodes", "all_tasks")], "RightBottom"),
    ("steps and T*", [("episodes", "total_steps"), ("episodes", "optimal_steps"),
                      ("greedy", "total_steps")], "RightTop"),
    ("average score", [("episodes", "average_score"), ("greedy", "average_score")],
     "RightBottom"),
    ("crashes", [("episodes", "crashes"), ("greedy", "crashes")], "RightTop"),
    ("history tree nodes", [("episodes", "history_nodes")], "LeftTop"),
    ("guided and random steps", [("episodes", "guided_steps"), ("episodes", "random_steps")],
     "RightTop"),
    ("exploration: P(greedy choice)", [("episodes", EXPLOIT_SERIES[0])], "RightBottom"),
)


@dataclass
class RunView:
    """One run in the blueprint: its short label, entity base, dataset; the real range of
    each curve view's data (title -> (low, high); none: the axis fits itself); how many
    small maps its policy panel has."""

    label: str
    base: str
    dataset: dict | None = None
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    panels: int = 12


def axis_range(low: float, high: float) -> tuple[float, float]:
    """A y range that shows [low, high] whole: from 0 when the data are >= 0, a margin
    above, and at least 1 tall (a plot of 0s and one 1 reads 0 to 1)."""
    low = min(0.0, low)
    span = max(high - low, 1.0)
    return (low - 0.04 * span if low < 0 else 0.0, high + 0.06 * span)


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


def _curves(runs: list[RunView]):
    import rerun.blueprint as rrb

    everything = [rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(),
                                       end=rrb.TimeRangeBoundary.infinite())
                  for t in ("episode", "step", "episode_step")]
    views = []
    for title, pairs, corner in EPISODE_VIEWS:
        known = [r.ranges[title] for r in runs if title in r.ranges]
        axis = None
        if known and len(known) == len(runs):
            axis = rrb.ScalarAxis(range=axis_range(min(k[0] for k in known),
                                                   max(k[1] for k in known)))
        views.append(rrb.TimeSeriesView(
            name=title, origin="/",
            contents=[f"+ /{r.base}/{sub}/{name}" for r in runs for sub, name in pairs],
            time_ranges=everything, axis_y=axis,
            plot_legend=rrb.PlotLegend(corner=corner, visible=True)))
    # two tabs of four plots, each plot the column's whole width: a plot narrower than about
    # 600 px labels no episode on its axis (the viewer labels multiples of 10^k only)
    half = len(views) // 2
    return rrb.Tabs(rrb.Vertical(*views[:half], name="scores per episode"),
                    rrb.Vertical(*views[half:], name="learner per episode"),
                    name="per episode")


def _run_column(run: RunView, max_steps: int, policy_bounds, note: str | None = None):
    import rerun as rr
    import rerun.blueprint as rrb

    base = run.base
    state = f"/{base}/steps/state"
    latest = rrb.VisibleTimeRanges(_ranges((0, 0), (0, 0)))
    window = _ranges((-STEP_WINDOW, STEP_WINDOW), (-STEP_WINDOW, STEP_WINDOW))

    lanes = len(FLAG_LANES)

    def series(visible: list[bool], legend: bool = True):
        """A plot of some of the state's scalars (the others hidden)."""
        return dict(time_ranges=window, axis_x=rrb.TimeAxis(link="Independent"),
                    plot_legend=rrb.PlotLegend(corner="RightTop", visible=legend),
                    contents=[f"+ {state}"],
                    overrides={state: [rr.SeriesLines.from_fields(
                        visible_series=visible).visualizer()]})

    the_map = rrb.Spatial2DView(
        name=f"map · {run.label}", origin=f"/{base}/map",
        contents=["+ $origin/**", f"+ {state}"], visual_bounds=_map_bounds(run.dataset),
        # the episode's rows: its path, visits, sprays (at its origin) and the fields
        # finished up to the cursor; the UAV and the current field at the cursor
        time_ranges=_ranges((-max_steps, 0), (0, 0)),
        overrides={state: [latest, rr.Points2D.from_fields().visualizer()],
                   f"/{base}/map/task": latest})
    values = rrb.Spatial2DView(
        name=f"Q · T1 · T2 (log scale) · {run.label}", origin=f"/{base}",
        contents=[f"+ {state}", f"+ /{base}/steps/q", f"+ /{base}/values/**"],
        # below the bands, room for the marks' two lines of legend
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-2.0, 6.6], y_range=[MARK_ROW - 0.7, len(TABLES) * BAND + 2.0]),
        overrides={state: [rr.Arrows2D.from_fields().visualizer(),
                           rr.Boxes2D.from_fields().visualizer()]})
    policy = rrb.Spatial2DView(
        name=f"policy forming: greedy episodes · {run.label}" + (f" · {note}" if note else ""),
        origin=f"/{base}/policy",
        visual_bounds=rrb.VisualBounds2D(x_range=policy_bounds[0], y_range=policy_bounds[1]))
    # each lane named with its height in the title (the y axis numbers them): a legend
    # lists the entity's hidden series too, and was cut after four of the lanes
    flags = rrb.TimeSeriesView(
        name="lanes " + " · ".join(f"{h} {n}" for n, h in FLAG_LANES) + f" · {run.label}",
        **series([True] * lanes + [False] * len(SET_SERIES), False))
    sets = rrb.TimeSeriesView(name=f"|S_ene| (teal), |S_pos| (pink) · {run.label}",
                              **series([False] * lanes + [True] * len(SET_SERIES), False))
    numbers = rrb.TextDocumentView(
        name=f"Q · T1 · T2 at the cursor · {run.label}", origin=state,
        contents=[f"+ {state}"],
        format_options=rrb.archetypes.TextDocumentFormat(monospace=True, word_wrap=True))
    # the lanes wide enough for their title, which names all five
    return rrb.Vertical(
        rrb.Horizontal(the_map, values, column_shares=[3, 2]),
        policy,
        rrb.Horizontal(flags, sets, numbers, column_shares=[5, 2, 3]),
        row_shares=[4, 4, 2], name=run.label)


def build_blueprint(runs: list[RunView], max_steps: int = 6000, live: bool = False,
                    highlight: int | None = None, note: str | None = None):
    """`highlight`: an episode the time panel marks (a selection on `episode`); `note`:
    a line in the policy panel's title (a live view says there what it thinned)."""
    import rerun.blueprint as rrb

    from asmq.services.tools.replay.policy import panel_bounds

    columns = [_run_column(r, max_steps, panel_bounds(r.dataset, r.panels), note) for r in runs]
    right = columns[0] if len(columns) == 1 else (
        rrb.Horizontal(*columns, name="runs") if len(columns) <= 3
        else rrb.Tabs(*columns, name="runs"))
    return rrb.Blueprint(
        rrb.Horizontal(_curves(runs), right, column_shares=[2, 3 if len(columns) > 1 else 2]),
        rrb.TimePanel(timeline="episode", play_state="following" if live else "paused",
                      time_selection=None if highlight is None else
                      rrb.components.AbsoluteTimeRange(highlight, highlight + 1)),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )
