"""`asmq figures FILE... [--out DIR]`: the paper's Figures 2-7 (§5.3) from recordings.

Each FILE is a run (its other segments are found next to it, as `asmq verify` does). The
figures are drawn from the evaluator's episode scores (`/eval/episodes`); where a resumed
run scored an episode twice, the later segment's score wins.

Written to DIR (default: the folder of the first recording), always under these names:

    total_score.png    total score per learning episode, one panel per algorithm (Figs 2-4)
    total_steps.png    total steps per learning episode, the step cap dotted (Fig 6)
    average_score.png  average score per learning episode, every run in one panel (Fig 7)
    step_cap.png       the same algorithm under different env.max_steps (Figs 4 vs 5)
    greedy.png         the greedy (frozen-policy) episodes' total score against T*
    figures.md         what each figure shows and one table row per run

Every figure draws each episode as a faint point and a moving average over it as a solid
line. `step_cap.png` needs two runs of one algorithm with different caps and `greedy.png`
greedy episodes; without them the figure is skipped (an old one removed) and `figures.md`
says why.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from asmq.services.errors import RecordingError, UsageError
from asmq.services.files import replace_atomically
from asmq.services.recording.reader import Recording, read_recording
from asmq.services.recording.segments import recording_groups
from asmq.services.tools.figure_groups import (
    colour_groups,
    drop_duplicates,
    group_label,
    learner_rank,
    seed_groups,
    warn_mixed_worlds,
)

FIGURES = ("total_score.png", "total_steps.png", "average_score.png", "step_cap.png", "greedy.png")
MARKDOWN = "figures.md"
TAIL_FRACTION = 0.10  # the table's "last 10 % of episodes"
MAX_WINDOW = 500
DPI = 100
AVERAGE_NOTE = (
    "average score = total score / total steps; meaningful only where the total "
    "score is > 0 (hollow points: total score <= 0)"
)


def add_arguments(p) -> None:
    p.description = (
        "Draw total score, total steps and average score per episode, the "
        "step-cap comparison and the greedy episodes' scores from one or more runs' "
        "recordings, and write figures.md with one row per run."
    )
    p.add_argument(
        "files",
        nargs="+",
        metavar="FILE",
        help="a run's .mcap file; its other segments are found next to it",
    )
    p.add_argument(
        "--out", metavar="DIR", help="where the figures go (default: the first recording's folder)"
    )
    p.set_defaults(func=cmd_figures)


# -- the data of one run -------------------------------------------------------------------


@dataclass
class Run:
    run_id: str
    path: Path
    algo: str
    seed: int
    cap: int
    tasks: int
    optimal_steps: int | None  # T*
    episode: np.ndarray  # learning episodes, in order
    total_score: np.ndarray
    total_steps: np.ndarray
    average_score: np.ndarray
    tasks_completed: np.ndarray
    greedy_episode: np.ndarray
    greedy_score: np.ndarray
    greedy_steps: np.ndarray
    greedy_tasks: np.ndarray
    label: str = ""
    color: str = ""
    world: str = ""  # the farm, the UAV and the dataset seed, as JSON: runs in one world
    config: str = ""  # the whole run config, as JSON: two runs with it are the same run

    @property
    def episodes(self) -> int:
        return len(self.episode)

    def first_all_tasks(self) -> int | None:
        done = np.flatnonzero(self.tasks_completed >= self.tasks)
        return int(self.episode[done[0]]) if len(done) else None

    def tail(self) -> slice:
        n = self.episodes
        k = max(1, math.ceil(n * TAIL_FRACTION)) if n else 0
        return slice(n - k, n)


def _int(value, default: int = 0) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return default


def load_run(rec: Recording) -> Run:
    path = rec.paths[0]
    try:
        config = json.loads(rec.configs[0].config_json or "{}")
    except (IndexError, json.JSONDecodeError):
        raise RecordingError(f"{path}: its run config is not readable JSON") from None
    scores = {(s.episode, s.greedy): s for s in rec.scores}  # later segment wins
    if not scores:
        raise RecordingError(
            f"{path}: no episode scores in this recording (was the evaluator running?)"
        )
    learning = sorted((s for (_, g), s in scores.items() if not g), key=lambda s: s.episode)
    greedy = sorted((s for (_, g), s in scores.items() if g), key=lambda s: s.episode)
    dataset = rec.dataset() or {}
    tasks = len(dataset.get("tasks") or []) or _int(config.get("farm", {}).get("tasks"))
    optimal = next((s.optimal_steps for s in scores.values() if s.optimal_steps), None)

    def column(rows, name, dtype):
        return np.array([getattr(s, name) for s in rows], dtype=dtype)

    world = json.dumps({k: config.get(k) for k in ("farm", "uav", "dataset_seed")},
                       sort_keys=True)
    return Run(
        world=world,
        config=json.dumps(config, sort_keys=True),
        run_id=rec.run_id,
        path=path,
        algo=str(config.get("learner", {}).get("algo", "?")),
        seed=_int(config.get("seed")),
        cap=_int(config.get("env", {}).get("max_steps")),
        tasks=tasks,
        optimal_steps=optimal,
        episode=column(learning, "episode", np.int64),
        total_score=column(learning, "total_score", np.int64),
        total_steps=column(learning, "total_steps", np.int64),
        average_score=column(learning, "average_score", np.float64),
        tasks_completed=column(learning, "tasks_completed", np.int64),
        greedy_episode=column(greedy, "episode", np.int64),
        greedy_score=column(greedy, "total_score", np.int64),
        greedy_steps=column(greedy, "total_steps", np.int64),
        greedy_tasks=column(greedy, "tasks_completed", np.int64),
    )


def _label_runs(runs: list[Run]) -> None:
    """'algo seed N', with the cap where the caps differ and the run id where still equal."""
    with_cap = len({r.cap for r in runs}) > 1
    for r in runs:
        r.label = f"{r.algo} seed {r.seed}" + (f", cap {r.cap}" if with_cap else "")
    counts: dict[str, int] = {}
    for r in runs:
        counts[r.label] = counts.get(r.label, 0) + 1
    for r in runs:
        if counts[r.label] > 1:
            r.label += f" ({r.run_id})"
    colour_groups(_algo_order(runs), runs)


def moving_average(values, window: int) -> np.ndarray:
    """Centred mean over `window` points (fewer at the ends), as floats: a jump shows where
    it happens, not `window` episodes late."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return values
    window = max(1, int(window))
    csum = np.concatenate([[0.0], np.cumsum(values)])
    idx = np.arange(len(values))
    lo = np.maximum(0, idx - window // 2)
    hi = np.minimum(len(values), idx + (window - 1) // 2 + 1)
    return (csum[hi] - csum[lo]) / (hi - lo)


def window_for(n: int) -> int:
    """The moving average's window for a curve of n episodes: about 5 %, at least 3."""
    return max(1, min(n, MAX_WINDOW, max(3, n // 20)))


def _algo_order(runs: list[Run]) -> list[str]:
    seen = list(dict.fromkeys(r.algo for r in runs))
    return sorted(seen, key=lambda a: (learner_rank(a), a))


def robust_limits(values: np.ndarray, spread: float = 3.0) -> tuple[float, float] | None:
    """y-limits that leave out outliers: the 1st to 99th percentile, padded, when the data
    reach more than `spread` times that range beyond it; else None (show everything)."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) < 20:
        return None
    lo, hi = np.percentile(values, [1, 99])
    width = max(hi - lo, 1e-9)
    if values.min() >= lo - spread * width and values.max() <= hi + spread * width:
        return None
    return lo - 0.1 * width, hi + 0.1 * width


# -- drawing ---------------------------------------------------------------------------------


def _figure(rows: int, cols: int = 1, height: float = 3.2, width: float = 10.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height * rows + 0.6), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


POINTS_Z, LINES_Z = 1, 3  # matplotlib draws lines and markers at 2 by default


def _curve(ax, x, y, run: Run, label: str | None = None, hollow=None) -> int:
    """Faint points for each episode (under every line: no run's cloud hides another's
    average) and the moving average as a solid line; the window."""
    w = window_for(len(y))
    if len(y) == 0:
        return w
    ax._asmq_values = np.concatenate([getattr(ax, "_asmq_values", np.empty(0)),
                                      np.asarray(y, dtype=np.float64)])
    if hollow is None:
        ax.plot(x, y, ".", color=run.color, alpha=0.35, markersize=4, zorder=POINTS_Z)
    else:
        filled = ~hollow
        ax.plot(x[filled], y[filled], ".", color=run.color, alpha=0.45, ms=5, zorder=POINTS_Z)
        ax.plot(
            x[hollow],
            y[hollow],
            "o",
            color=run.color,
            alpha=0.35,
            markersize=3.5,
            markerfacecolor="none",
            zorder=POINTS_Z,
        )
    ax.plot(
        x,
        moving_average(y, w),
        "-",
        color=run.color,
        linewidth=1.6,
        label=label if label is not None else run.label,
        zorder=LINES_Z,
    )
    return w


def _band(ax, group: list[Run], metric: str, label: str) -> int:
    """Several seeds of one setting: each episode faint, the mean of their moving averages
    as a line, and the band from the lowest to the highest of them."""
    if len(group) == 1:
        r = group[0]
        return _curve(ax, r.episode, getattr(r, metric), r, label=label,
                      hollow=r.total_score <= 0 if metric == "average_score" else None)
    n = min(r.episodes for r in group)
    if n == 0:
        return 1
    w = window_for(n)
    x = group[0].episode[:n]
    color = group[0].color
    curves = np.array([moving_average(getattr(r, metric)[:n], w) for r in group])
    values = np.concatenate([getattr(r, metric)[:n] for r in group]).astype(np.float64)
    ax._asmq_values = np.concatenate([getattr(ax, "_asmq_values", np.empty(0)), values])
    for r in group:
        ax.plot(x, getattr(r, metric)[:n], ".", color=color, alpha=0.15, ms=3, zorder=POINTS_Z)
    ax.fill_between(x, curves.min(axis=0), curves.max(axis=0), color=color, alpha=0.25,
                    linewidth=0, zorder=POINTS_Z)
    ax.plot(x, curves.mean(axis=0), "-", color=color, linewidth=1.6, label=label,
            zorder=LINES_Z)
    return w


def _finish(ax, title: str, xlabel: str, ylabel: str, window: int | None) -> None:
    """Title, labels, outliers clipped (and said so), the legend beside the axes."""
    values = getattr(ax, "_asmq_values", np.empty(0))
    limits = robust_limits(values)
    if limits is not None:
        outside = int(((values < limits[0]) | (values > limits[1])).sum())
        ax.set_ylim(*limits)
        title += (f"\n(y clipped to the 1st-99th percentile: {outside:,} "
                  f"point{'s' if outside != 1 else ''} outside)")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(
            fontsize=8,
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            borderaxespad=0.0,
            title=f"points: episodes\nlines: centred mean of {window}" if window else None,
            title_fontsize=7,
        )


def _save(fig, path: Path) -> None:
    png = io.BytesIO()
    fig.savefig(png, format="png", metadata={"Software": None})
    replace_atomically(path, png.getvalue())


def plot_per_algo(runs: list[Run], path: Path, metric: str, ylabel: str, title: str,
                  figure: str) -> None:
    algos = _algo_order(runs)
    with_cap = len({r.cap for r in runs}) > 1
    fig, axes = _figure(len(algos))
    for ax, algo in zip(axes[:, 0], algos):
        window = 1
        group = [r for r in runs if r.algo == algo]
        for seeds in seed_groups(group):
            window = max(window, _band(ax, seeds, metric, group_label(seeds, with_cap)))
        if metric == "total_steps":
            for cap in sorted({r.cap for r in group if r.cap}):
                ax.axhline(cap, color="0.4", linestyle=":", linewidth=1)
            ts = sorted({r.optimal_steps for r in group if r.optimal_steps})
            for t in ts:
                ax.axhline(t, color="0.4", linestyle="--", linewidth=1)
            note = " (dotted: step cap; dashed: T*)"
        else:
            note = ""
        _finish(ax, f"{figure}, {algo}: {title}{note}", "episode", ylabel, window)
    _save(fig, path)


def plot_average(runs: list[Run], path: Path) -> None:
    fig, axes = _figure(1, height=4.2)
    ax = axes[0, 0]
    window = 1
    with_cap = len({r.cap for r in runs}) > 1
    for seeds in seed_groups(runs):
        window = max(window, _band(ax, seeds, "average_score", group_label(seeds, with_cap)))
    ax.axhline(1.0, color="0.4", linestyle="--", linewidth=1)
    _finish(
        ax, "Fig. 7: average score per episode (dashed: the optimum, 1)", "episode",
        "average score", window
    )
    fig.text(0.01, 0.005, AVERAGE_NOTE.capitalize(), fontsize=8, ha="left", va="bottom")
    fig.get_layout_engine().set(rect=(0, 0.04, 1, 0.96))
    _save(fig, path)


def cap_groups(runs: list[Run]) -> dict[str, list[Run]]:
    """The algorithms run under two or more step caps, each with its runs (by cap, high first)."""
    out = {}
    for algo in _algo_order(runs):
        group = [r for r in runs if r.algo == algo]
        if len({r.cap for r in group}) > 1:
            out[algo] = sorted(group, key=lambda r: (-r.cap, r.seed, r.run_id))
    return out


def plot_step_cap(groups: dict[str, list[Run]], path: Path) -> None:
    from matplotlib.ticker import EngFormatter

    fig, axes = _figure(len(groups), 2, width=12.0)
    for (algo, group), (left, right) in zip(groups.items(), axes):
        wl = wr = 1
        for r in group:
            label = f"{r.label}" if f"cap {r.cap}" in r.label else f"{r.label}, cap {r.cap}"
            wl = max(wl, _curve(left, r.episode, r.total_score, r, label=label))
            steps = np.cumsum(r.total_steps)
            wr = max(wr, _curve(right, steps, r.total_score, r, label=label))
        caps = ", ".join(str(c) for c in sorted({r.cap for r in group}, reverse=True))
        _finish(left, f"Figs. 4-5, {algo}: total score per episode\n(step caps {caps})",
                "episode", "total score", wl)
        right.xaxis.set_major_formatter(EngFormatter(sep=""))  # 300k, not 300000 run on
        _finish(right, f"{algo}: the same against\nthe learning steps taken",
                "learning steps", "total score", wr)
    _save(fig, path)


def plot_greedy(runs: list[Run], path: Path) -> None:
    """Greedy episodes as docs/spec.md §3 judges them: tasks done, and steps / T* once every task is."""
    fig, axes = _figure(2, height=3.0)
    tasks_ax, ratio_ax = axes[:, 0]
    for r in runs:
        if not len(r.greedy_episode):
            continue
        tasks_ax.plot(r.greedy_episode, r.greedy_tasks, "o-", color=r.color, alpha=0.8,
                      markersize=3, linewidth=1, label=r.label)
        done = r.greedy_tasks >= r.tasks
        if r.optimal_steps and done.any():
            ratio = r.greedy_steps[done] / r.optimal_steps
            ratio_ax.plot(r.greedy_episode[done], ratio, "o-", color=r.color, alpha=0.8,
                          markersize=3, linewidth=1, label=r.label)
            ratio_ax._asmq_values = np.concatenate(
                [getattr(ratio_ax, "_asmq_values", np.empty(0)), ratio])
    from matplotlib.ticker import MaxNLocator

    ratio_ax.axhline(1.0, color="0.4", linestyle="--", linewidth=1)
    tasks = max(r.tasks for r in runs)
    if tasks:  # the axis ends at every task, drawn, in whole tasks
        tasks_ax.axhline(tasks, color="0.4", linestyle="--", linewidth=1)
        tasks_ax.set_ylim(-0.02 * tasks, tasks * 1.05)
    tasks_ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    if not ratio_ax.lines[1:]:  # only the dashed line: no greedy episode finished them all
        ratio_ax.set_ylim(0.9, 1.5), ratio_ax.set_xlim(tasks_ax.get_xlim())
        ratio_ax.text(0.5, 0.5, "no greedy episode has finished every task yet",
                      transform=ratio_ax.transAxes, ha="center", va="center", color="0.35")
    _finish(tasks_ax, f"Greedy episodes (no exploration, no updates): tasks completed "
            f"(dashed: all {tasks})", "learning episodes before it", "tasks", None)
    _finish(ratio_ax, "Greedy episodes that finish every task: steps / T* (dashed: optimal)",
            "learning episodes before it", "steps / T*", None)
    _save(fig, path)


# -- the table ------------------------------------------------------------------------------


def _fmt(value: float, digits: int) -> str:
    return f"{value:,.{digits}f}"


def run_row(r: Run) -> list[str]:
    tail = r.tail()
    first = r.first_all_tasks()
    if r.episodes:
        ts = r.total_score[tail]
        mean_score = _fmt(float(ts.mean()), 1)
        mean_steps = _fmt(float(r.total_steps[tail].mean()), 1)
        mean_avg = _fmt(float(r.average_score[tail].mean()), 3) + ("†" if (ts <= 0).any() else "")
    else:
        mean_score = mean_steps = mean_avg = "-"
    t_star = str(r.optimal_steps) if r.optimal_steps else "?"
    if len(r.greedy_episode):
        at, steps, tasks = (int(v[-1]) for v in (r.greedy_episode, r.greedy_steps,
                                                  r.greedy_tasks))
        if tasks >= r.tasks and r.optimal_steps:
            greedy = f"{steps / r.optimal_steps:.3f} (episode {at})"
        else:
            greedy = f"{tasks}/{r.tasks} tasks (episode {at})"
    else:
        greedy = f"no greedy episodes (T* {t_star})"
    return [
        r.run_id,
        r.algo,
        str(r.seed),
        str(r.cap),
        str(r.episodes),
        str(first) if first is not None else "none",
        mean_score,
        mean_steps,
        mean_avg,
        greedy,
    ]


TABLE_HEADER = [
    "run",
    "algo",
    "seed",
    "cap",
    "episodes",
    "first episode, all tasks done",
    "last 10 %: total score",
    "total steps",
    "average score",
    "last greedy: steps / T*",
]


def markdown(runs: list[Run], made: dict[str, str], skipped: dict[str, str]) -> str:
    lines = [
        "# Figures",
        "",
        "From " + ", ".join(f"`{r.path}`" for r in runs) + ".",
        "",
        "| file | paper | shows |",
        "|---|---|---|",
    ]
    for name in FIGURES:
        if name in made:
            lines.append(f"| `{name}` | {made[name]} |")
        else:
            lines.append(f"| `{name}` | skipped | {skipped[name]} |")
    lines += [
        "",
        "Each point is one episode's score from the evaluator (learning episodes unless "
        "said otherwise); the solid lines are a centred moving average over about 5 % "
        "of the episodes (at least 3); a colour per learner, lighter for each further seed. "
        "Where a few outliers would squash a panel, its y-axis is clipped to the 1st-99th "
        "percentile and the title says how many points lie outside. "
        f"In `average_score.png` the {AVERAGE_NOTE}.",
        "",
        "## Runs",
        "",
        f"Means over the last {TAIL_FRACTION:.0%} of each run's learning episodes; "
        "T* is the optimal episode's number of steps. The greedy column is the last greedy "
        "episode's steps / T* (1.000 is optimal), or its tasks when it did not finish them "
        "all; total scores are not compared with T* (docs/spec.md §3: TS is unbounded).",
        "",
        "| " + " | ".join(TABLE_HEADER) + " |",
        "|" + "---|" * len(TABLE_HEADER),
    ]
    for r in runs:
        lines.append("| " + " | ".join(run_row(r)) + " |")
    if any("†" in run_row(r)[8] for r in runs):
        lines += [
            "",
            "† some of these episodes have a total score <= 0, where the average "
            "score is not meaningful (§5.2).",
        ]
    return "\n".join(lines) + "\n"


# -- the command ----------------------------------------------------------------------------


def make_figures(runs: list[Run], out: Path) -> tuple[dict[str, str], dict[str, str]]:
    """Draw every figure that the runs allow into `out`; (made, skipped) by file name."""
    _label_runs(runs)
    made, skipped = {}, {}
    plot_per_algo(runs, out / "total_score.png", "total_score", "total score",
                  "total score per episode", "Figs. 2-4")
    made["total_score.png"] = "Figures 2, 3, 4 | total score per episode, one panel per algorithm"
    plot_per_algo(runs, out / "total_steps.png", "total_steps", "total steps",
                  "total steps per episode", "Fig. 6")
    made["total_steps.png"] = (
        "Figure 6 | total steps per episode, one panel per algorithm; dotted: step cap, dashed: T*"
    )
    plot_average(runs, out / "average_score.png")
    made["average_score.png"] = f"Figure 7 | every run in one panel; {AVERAGE_NOTE}"
    groups = cap_groups(runs)
    if groups:
        plot_step_cap(groups, out / "step_cap.png")
        made["step_cap.png"] = (
            "Figures 4 vs 5 | total score of "
            + ", ".join(groups)
            + " under different env.max_steps, "
            "per episode and per learning step"
        )
    else:
        caps = sorted({r.cap for r in runs})
        skipped["step_cap.png"] = (
            "no algorithm was run with two different env.max_steps (caps here: "
            + ", ".join(str(c) for c in caps)
            + ")"
        )
    if any(len(r.greedy_score) for r in runs):
        plot_greedy(runs, out / "greedy.png")
        made["greedy.png"] = ("- | greedy episodes: tasks completed, and steps / T* once "
                              "every task is done")
    else:
        skipped["greedy.png"] = "no greedy episodes in these recordings (--greedy-every 0)"
    for name in skipped:  # an old figure would not match this table
        (out / name).unlink(missing_ok=True)
    text = markdown(runs, made, skipped)
    replace_atomically(out / MARKDOWN, text.encode())
    return made, skipped


def cmd_figures(args) -> int:
    out = Path(args.out) if args.out else Path(args.files[0]).parent
    runs = []
    try:
        for paths in recording_groups(args.files):
            runs.append(load_run(read_recording(paths)))
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create it ({exc.strerror})") from None
    runs = drop_duplicates(runs)
    warn_mixed_worlds(runs)
    made, skipped = make_figures(runs, out)
    print(
        f"{len(runs)} run{'s' if len(runs) != 1 else ''}: wrote "
        + ", ".join(sorted(made))
        + f" and {MARKDOWN} to {out}"
    )
    for name, why in skipped.items():
        print(f"skipped {name}: {why}")
    return 0
