"""Does a schedule of exploration (docs/spec.md §4, "exploration over time") give the
paper's curve? Figures 4, 6 and 7: total steps at the 6,000 cap for ~2,700 episodes, a sharp
drop near 2,750-2,800, the average score rising from episode 5,000 to 10,000.

Each reading of the learner runs with the greedy-choice probability rising linearly from
`--start` (0.0: every choice random) to the paper's 0.9 over a ramp of N learning episodes,
10,000 episodes, on the three paired worlds (seed k in world k, as `asmq study paper
--worlds paired`), one `asmq train` per run, its `--summary` kept:

    python benchmarks/exploration_schedule.py run --out /tmp/asmq-explore      # ~1 h here
    python benchmarks/exploration_schedule.py report --out /tmp/asmq-explore \\
        --figures docs/figures/exploration                                  # table + PNGs

`run` skips a run whose summary exists, and prints each command it starts.
The drop, from the learning episodes' total steps (cap C):
- raw: the first episode whose steps are below C / 2;
- first below cap: the first episode under C (the first with every task done), and the
  median steps of the 20 episodes from it (how far the first jump goes);
- raw: the first episode whose steps are below C / 2;
- smoothed: the first episode e where the mean steps of episodes e-49..e is below C / 2;
- width: smoothed episodes from below 0.9 C to below 0.25 C (how long the whole fall takes).
The figures smooth over 10 episodes (`FIGURE_WINDOW`), so that a jump stays a jump.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

READINGS = {  # every reading written out, so a change of a learner's default moves none
    "asm": ["--algo", "asm", "--set", "learner.step_two=not-e",
            "--set", "learner.exploration=per-choice"],
    "asm step_two=all": ["--algo", "asm", "--set", "learner.step_two=all",
                         "--set", "learner.exploration=per-choice"],
    "asm per-step": ["--algo", "asm", "--set", "learner.step_two=not-e",
                     "--set", "learner.exploration=per-step"],
    "boot t1": ["--algo", "asm-bootstrap", "--set", "learner.step_one=t1",
                "--set", "learner.untried=zero"],
    "boot t1 untried=t2": ["--algo", "asm-bootstrap", "--set", "learner.step_one=t1",
                           "--set", "learner.untried=t2"],
    "boot task-cost untried=t2": ["--algo", "asm-bootstrap", "--set", "learner.step_one=task-cost",
                                  "--set", "learner.untried=t2"],
}
RAMPS = (0, 1000, 2500, 4400, 5300, 10000)
WORLDS = (0, 1, 2)
WINDOW = 50
FIGURE_WINDOW = 10


def run_name(reading: str, ramp: int, world: int) -> str:
    return f"{reading.replace(' ', '_').replace('=', '-')}__ramp{ramp}__w{world}"


def command(reading: str, ramp: int, world: int, args, summary: Path) -> list[str]:
    return ["asmq", "train", *READINGS[reading], "--episodes", str(args.episodes),
            "--seed", str(world), "--set", f"dataset_seed={world}",
            "--set", f"learner.exploit_start={args.start}", "--set", f"learner.exploit_ramp={ramp}",
            "--greedy-every", str(args.greedy_every), "--quiet", "--summary", str(summary)]


def cmd_run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for world in args.worlds:
        for reading in args.readings:
            for ramp in args.ramps:
                summary = out / f"{run_name(reading, ramp, world)}.json"
                if summary.exists():
                    continue
                cmd = command(reading, ramp, world, args, summary)
                print(" ".join(c if " " not in c else repr(c) for c in cmd), flush=True)
                started = time.perf_counter()
                done = subprocess.run(["nice", "-n", "10", *cmd], capture_output=True, text=True)
                print(f"  rc {done.returncode}, {time.perf_counter() - started:.0f} s: "
                      + done.stdout.strip().replace("\n", " | "), flush=True)
                if done.returncode:
                    print(done.stderr[-2000:], file=sys.stderr)
                    return 1
    return 0


# -- the report --------------------------------------------------------------------------
def smoothed(values: list[float], window: int = WINDOW) -> list[float]:
    """The trailing mean of the last `window` values (fewer at the start)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def first_below(values, limit) -> int | None:
    return next((i for i, v in enumerate(values) if v < limit), None)


def analyse(path: Path) -> dict:
    data = json.loads(path.read_text())
    config, rows = data["config"], data["episodes"]
    learning = [r for r in rows if not r["greedy"]]
    greedy = [r for r in rows if r["greedy"]]
    cap = config["env"]["max_steps"]
    steps = [r["total_steps"] for r in learning]
    avg = [r["average_score"] for r in learning]
    mean = smoothed(steps)
    raw = first_below(steps, cap / 2)
    drop = first_below(mean, cap / 2)
    hi, lo = first_below(mean, 0.9 * cap), first_below(mean, 0.25 * cap)
    below_cap = first_below(steps, cap)
    # the jump: the median steps of the 20 episodes from the first one below the cap
    jump = statistics.median(steps[below_cap:below_cap + 20]) if below_cap is not None else None
    n_tasks = max(r["tasks_completed"] for r in rows) if rows else 0
    finished = [g for g in greedy if g["steps_ratio"] is not None]
    last = greedy[-1] if greedy else None
    n = len(learning)

    def window_mean(a, b):
        part = avg[a:b]
        return statistics.fmean(part) if part else None

    return {
        "config": config, "steps": steps, "avg": avg, "tasks": [r["tasks_completed"] for r in learning],
        "greedy": greedy, "cap": cap, "t_star": learning[0]["optimal_steps"] if learning else None,
        "below_cap": below_cap, "jump": jump, "raw_drop": raw, "drop": drop, "hi": hi, "lo": lo,
        "width": (lo - hi) if hi is not None and lo is not None else None,
        "at_cap_before": (sum(s >= cap for s in steps[:drop]) / drop) if drop else None,
        "avg_5000": window_mean(5000, 5500), "avg_last": window_mean(n - n // 10, n),
        "avg_end": window_mean(n - 500, n),
        "steps_last": statistics.fmean(steps[n - n // 10:]) if n else None,
        "tasks_peak": max(smoothed([r["tasks_completed"] for r in learning])) if n else None,
        "tasks_last": statistics.fmean(r["tasks_completed"] for r in learning[n - n // 10:]) if n else None,
        "last_greedy": (last["steps_ratio"] if last and last["steps_ratio"] is not None
                        else (f"{last['tasks_completed']} tasks" if last else None)),
        "best_greedy": min((g["steps_ratio"] for g in finished), default=None),
        "n_tasks": n_tasks,
    }


def fmt(value, spec="") -> str:
    if value is None:
        return "-"
    return format(value, spec) if not isinstance(value, str) else value


def cmd_report(args) -> int:
    out = Path(args.out)
    runs = {}
    for reading in READINGS:
        for ramp in RAMPS:
            for world in args.worlds:
                path = out / f"{run_name(reading, ramp, world)}.json"
                if path.exists():
                    runs[(reading, ramp, world)] = analyse(path)
    if not runs:
        print(f"no summaries in {out}", file=sys.stderr)
        return 2
    print(f"{len(runs)} runs from {out}; drop: first episode below cap/2, raw and by the mean "
          f"of the last {WINDOW}; width: smoothed 0.9 cap -> 0.25 cap\n")
    print("| reading | ramp | world | T* | first below cap | its next 20: median steps | "
          "drop raw | drop smoothed | "
          "drop / ramp | smoothed 0.9 -> 0.25 cap (width) | at cap before drop | "
          "avg 5,000-5,500 | avg last 500 | tasks: most (mean of 50) | last 10 % | "
          "last greedy steps / T* | "
          "best greedy |")
    print("|" + " --- |" * 17)
    for (reading, ramp, world), r in runs.items():
        ratio = r["drop"] / ramp if r["drop"] is not None and ramp else None
        span = (f"{r['hi']} -> {r['lo']} ({r['width']})" if r["width"] is not None else "-")
        print(f"| {reading} | {ramp} | {world} | {r['t_star']} | {fmt(r['below_cap'])} | "
              f"{fmt(r['jump'], ',.0f')} | {fmt(r['raw_drop'])} | {fmt(r['drop'])} | "
              f"{fmt(ratio, '.2f')} | {span} | "
              f"{fmt(r['at_cap_before'], '.0%')} | {fmt(r['avg_5000'], '.3f')} | "
              f"{fmt(r['avg_end'], '.3f')} | {fmt(r['tasks_peak'], '.1f')} | "
              f"{fmt(r['tasks_last'], '.1f')} | "
              f"{fmt(r['last_greedy'], '.3f')} | {fmt(r['best_greedy'], '.3f')} |")
    if args.pooled:
        pooled(runs, args.worlds)
    if args.figures:
        figures(runs, Path(args.figures))
    return 0


def pooled(runs: dict, worlds=WORLDS) -> None:
    """One row per reading and ramp: each figure's range over the worlds (min-max)."""

    def span(values, spec=""):
        """'lo to hi' over the worlds; 'never' where none has one; a greedy episode that
        did not finish shows its tasks."""
        if all(v is None for v in values):
            return "never"
        if any(isinstance(v, str) for v in values):
            return ", ".join(dict.fromkeys("-" if v is None else
                                           (v if isinstance(v, str) else format(v, spec))
                                           for v in values))
        if any(v is None for v in values):
            return f"{sum(v is None for v in values)} of {len(values)} never"
        lo, hi = format(min(values), spec), format(max(values), spec)
        return lo if lo == hi else f"{lo} to {hi}"

    print("\n| reading | ramp | worlds | first below cap | drop (smoothed) | drop / ramp | "
          "0.9 -> 0.25 cap takes | avg 5,000-5,500 | avg last 500 | tasks: most (mean of 50) "
          "| last greedy steps / T* | best greedy |")
    print("|" + " --- |" * 12)
    for reading in READINGS:
        for ramp in RAMPS:
            mine = [runs[(reading, ramp, w)] for w in worlds if (reading, ramp, w) in runs]
            if not mine:
                continue
            ratio = [r["drop"] / ramp if r["drop"] is not None and ramp else None for r in mine]
            print(f"| {reading} | {ramp:,} | {len(mine)} | "
                  f"{span([r['below_cap'] for r in mine])} | {span([r['drop'] for r in mine])} | "
                  f"{span(ratio, '.2f') if ramp else '-'} | {span([r['width'] for r in mine])} | "
                  f"{span([r['avg_5000'] for r in mine], '.3f')} | "
                  f"{span([r['avg_end'] for r in mine], '.3f')} | "
                  f"{span([r['tasks_peak'] for r in mine], '.1f')} | "
                  f"{span([r['last_greedy'] for r in mine], '.3f')} | "
                  f"{span([r['best_greedy'] for r in mine], '.3f')} |")


COLOURS = {0: "tab:gray", 1000: "tab:blue", 2500: "tab:green", 4400: "tab:red",
           5300: "tab:purple", 10000: "tab:brown"}
PANELS = ("Figure 4's axes: total score", "Figure 6's axes: total steps",
          "Figure 7's axes: average score", "(not in the paper) tasks done, of 80")
HEADLINE_RAMP = 5300  # the ramp whose first all-task episode lands at the paper's ~2,700


def _paper_landmarks(axes) -> None:
    """What §5.3's text says of Figures 4, 6 and 7 (the figures' data are not published)."""
    axes[0].axvspan(2900, 3000, color="orange", alpha=0.35, label="paper: rapid rise 2,900-3,000")
    axes[1].plot([0, 2700], [6250, 6250], color="orange", lw=3, alpha=0.7,
                 label="paper: at 6,000 for 2,700 episodes")
    axes[1].axvspan(2750, 2800, color="orange", alpha=0.35, label="paper: rapid drop 2,750-2,800")
    axes[2].axvspan(5000, 10000, color="orange", alpha=0.12, label="paper: rising 5,000-10,000")
    for ax, title in zip(axes, PANELS):
        ax.set_xlim(0, 10000)
        ax.set_xlabel("episode")
        ax.set_title(title, fontsize=10)
    axes[1].set_ylim(0, 6500)
    axes[2].set_ylim(-0.6, 1.0)
    axes[2].axhline(0, color="k", lw=0.5)
    axes[3].set_ylim(0, 82)


def _curves(axes, r: dict, **style) -> None:
    score = [a * s for a, s in zip(r["avg"], r["steps"])]
    for ax, values in zip(axes, (score, r["steps"], r["avg"], r["tasks"])):
        ax.plot(range(len(values)), smoothed(values, FIGURE_WINDOW), **style)


def figures(runs: dict, folder: Path) -> None:
    """Per reading, the paper's axes (total score, total steps, average score against the
    episode, 0-10,000) and tasks done, one line per ramp (world 0 solid, worlds 1 and 2
    faint); and one figure of every reading at `HEADLINE_RAMP`. The paper's landmarks are
    shaded where §5.3's text puts them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    readings = sorted({k[0] for k in runs}, key=list(READINGS).index)
    for reading in readings:
        fig, axes = paper_axes()
        for (name, ramp, world), r in runs.items():
            if name == reading:
                _curves(axes, r, color=COLOURS.get(ramp, "k"), lw=0.9 if world == 0 else 0.5,
                        alpha=0.95 if world == 0 else 0.3,
                        label=f"ramp {ramp:,}" if world == 0 else None)
                if ramp and world == 0:
                    for ax in axes:
                        ax.axvline(ramp, color=COLOURS.get(ramp, "k"), ls=":", lw=0.8)
        finish(fig, axes, f"{reading}: exploit 0.0 -> 0.9 over the ramp (dotted line: its end); "
               f"world 0 solid, 1 and 2 faint; mean of {FIGURE_WINDOW} episodes",
               folder / f"{run_name(reading, 0, 0).split('__')[0]}.png",
               {1: "upper right", 3: "lower right"})
    fig, axes = paper_axes()
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, reading in enumerate(readings):
        for world in WORLDS:
            r = runs.get((reading, HEADLINE_RAMP, world))
            if r is not None:
                _curves(axes, r, color=colours[i % len(colours)], lw=0.8,
                        alpha=0.9 if world == 0 else 0.35, label=reading if world == 0 else None)
    for ax in axes:
        ax.axvline(HEADLINE_RAMP, color="k", ls=":", lw=0.8)
    finish(fig, axes, f"every reading, exploit 0.0 -> 0.9 over {HEADLINE_RAMP:,} episodes "
           f"(dotted); worlds 0 (solid), 1, 2 (faint); mean of {FIGURE_WINDOW} episodes",
           folder / f"readings_ramp{HEADLINE_RAMP}.png", {1: "upper right"})


def paper_axes():
    """A figure of the four panels `_curves` draws: (figure, its axes in order)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, grid = plt.subplots(2, 2, figsize=(13, 8.5))
    return fig, grid.ravel()


def finish(fig, axes, title: str, path: Path, legends: dict[int, str]) -> None:
    """The paper's landmarks, a legend in each panel of `legends` (panel -> its corner),
    the title; written to `path`."""
    import matplotlib.pyplot as plt

    _paper_landmarks(axes)
    for panel, corner in legends.items():
        axes[panel].legend(fontsize=7, loc=corner)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run the missing `asmq train`s")
    run.add_argument("--out", required=True)
    run.add_argument("--episodes", type=int, default=10000)
    run.add_argument("--start", type=float, default=0.0, help="exploit_start of the ramps")
    run.add_argument("--ramps", type=int, nargs="+", default=list(RAMPS))
    run.add_argument("--worlds", type=int, nargs="+", default=list(WORLDS))
    run.add_argument("--readings", nargs="+", default=list(READINGS), choices=list(READINGS))
    run.add_argument("--greedy-every", type=int, default=100)
    rep = sub.add_parser("report", help="the table (markdown) and, with --figures, the PNGs")
    rep.add_argument("--out", required=True)
    rep.add_argument("--figures", help="folder for the PNGs")
    rep.add_argument("--pooled", action="store_true", help="also one row per reading and ramp")
    rep.add_argument("--worlds", type=int, nargs="+", default=list(WORLDS),
                     help="the worlds to report (the figures draw worlds 0-2)")
    args = parser.parse_args(argv)
    os.environ.setdefault("PYTHONHASHSEED", "0")
    return cmd_run(args) if args.cmd == "run" else cmd_report(args)


if __name__ == "__main__":
    sys.exit(main())
