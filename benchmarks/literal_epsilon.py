"""The paper's ε read literally (docs/spec.md §4): "ε is set to 0.9", then "randomly
selects actions with a probability of 0.1". So 90 % random choices, then a switch to 10 %:
`learner.exploit_schedule = [[0, 0.1], [S, 0.9, "step"]]`. Does the switch itself make
Figure 6's "rapid drop between 2,750 and 2,800", and what do Figures 4 and 7 look like?

Each reading (literal `asm`, and `asm-bootstrap`'s defaults) runs 10,000 episodes with the
switch at S = 1,500, 2,750 and 5,000, on five worlds (seed k in world k: the paired 0, 1, 2
and the fresh 5 and 11), beside the exploration study's linear ramp of 5,300 episodes
(0.0 -> 0.9) on the same worlds; one `asmq train --summary` per run:

    python benchmarks/literal_epsilon.py run --out /tmp/asmq-literal          # ~12 min here
    python benchmarks/literal_epsilon.py report --out /tmp/asmq-literal \\
        --figures docs/figures/exploration                                   # tables + PNGs

The figures of a run are those of `exploration_schedule.py` (same drop, width and window
definitions); the report adds where they fall relative to the switch.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

from exploration_schedule import FIGURE_WINDOW, READINGS, _curves, analyse, finish, fmt, paper_axes

LEARNERS = {"asm-bootstrap": "boot t1 untried=t2", "asm": "asm"}  # our name -> the study's
SWITCHES = (1500, 2750, 5000)
RAMP = 5300  # the exploration study's headline ramp, for comparison
WORLDS = (0, 1, 2, 5, 11)
COLOURS = {1500: "tab:blue", 2750: "tab:red", 5000: "tab:green"}


class Schedule(NamedTuple):
    setting: str  # the `--set` value
    end: int  # the episode of the switch, or the ramp's end ("S" in the report)
    switch: bool
    label: str  # in the figures' legends
    colour: str


def schedules() -> dict[str, Schedule]:
    """Each schedule by its name in the report and the summaries' file names."""
    out = {f"switch {s}": Schedule(f"learner.exploit_schedule=[[0,0.1],[{s},0.9,step]]", s,
                                   True, f"ε 0.9 -> 0.1 at {s}", COLOURS[s]) for s in SWITCHES}
    out[f"ramp {RAMP}"] = Schedule(f"learner.exploit_schedule=[[0,0.0],[{RAMP},0.9]]", RAMP,
                                   False, f"linear ramp ε 1.0 -> 0.1 over {RAMP:,}", "tab:gray")
    return out


def summary_path(out: Path, learner: str, schedule: str, world: int) -> Path:
    return out / f"{learner}__{schedule.replace(' ', '')}__w{world}.json"


def cmd_run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for world in args.worlds:
        for learner in args.learners:
            for schedule, plan in schedules().items():
                summary = summary_path(out, learner, schedule, world)
                if summary.exists():
                    continue
                cmd = ["asmq", "train", *READINGS[LEARNERS[learner]], "--set", plan.setting,
                       "--episodes", str(args.episodes), "--seed", str(world),
                       "--set", f"dataset_seed={world}", "--greedy-every", "100",
                       "--quiet", "--summary", str(summary)]
                print(" ".join(cmd), flush=True)
                started = time.perf_counter()
                done = subprocess.run(["nice", "-n", "10", *cmd], capture_output=True, text=True)
                print(f"  rc {done.returncode}, {time.perf_counter() - started:.0f} s", flush=True)
                if done.returncode:
                    print(done.stderr[-2000:], file=sys.stderr)
                    return 1
    return 0


def total_score(r: dict, a: int, b: int) -> float | None:
    part = [avg * steps for avg, steps in zip(r["avg"][a:b], r["steps"][a:b])]
    return sum(part) / len(part) if part else None


def since(value, switch):
    return None if value is None or switch is None else value - switch


def cmd_report(args) -> int:
    out = Path(args.out)
    runs = {}
    for learner in LEARNERS:
        for schedule in schedules():
            for world in WORLDS:
                path = summary_path(out, learner, schedule, world)
                if path.exists():
                    runs[(learner, schedule, world)] = analyse(path)
    if not runs:
        print(f"no summaries in {out}", file=sys.stderr)
        return 2
    print(f"{len(runs)} runs from {out}. S: the switch (or the ramp's end); drop: the first "
          "episode whose mean steps over the last 50 is below cap/2; takes: that mean from "
          "0.9 cap to 0.25 cap; total score: mean of the learning episodes in the range\n")
    print("| learner | schedule | world | T* | first below cap (- S) | its next 20: median steps | "
          "drop (- S) | takes | total score 2,800-2,900 | total score last 500 | "
          "avg score 5,000-5,500 | avg score last 500 | last greedy steps / T* |")
    print("|" + " --- |" * 13)
    for (learner, schedule, world), r in runs.items():
        switch = schedules()[schedule].end
        print(f"| {learner} | {schedule} | {world} | {r['t_star']} | "
              f"{fmt(r['below_cap'])} ({fmt(since(r['below_cap'], switch), '+d')}) | "
              f"{fmt(r['jump'], ',.0f')} | {fmt(r['drop'])} ({fmt(since(r['drop'], switch), '+d')}) | "
              f"{fmt(r['width'])} | {fmt(total_score(r, 2800, 2900), ',.0f')} | "
              f"{fmt(total_score(r, len(r['steps']) - 500, len(r['steps'])), ',.0f')} | "
              f"{fmt(r['avg_5000'], '.3f')} | {fmt(r['avg_end'], '.3f')} | "
              f"{fmt(r['last_greedy'], '.3f')} |")
    if args.figures:
        figures(runs, Path(args.figures))
    return 0


def figures(runs: dict, folder: Path) -> None:
    """Per learner, the paper's axes with one colour per schedule (world 0 solid, the others
    faint), the switch as a dotted line."""
    folder.mkdir(parents=True, exist_ok=True)
    for learner in [name for name in LEARNERS if any(k[0] == name for k in runs)]:
        fig, axes = paper_axes()
        for (name, schedule, world), r in runs.items():
            if name != learner:
                continue
            plan = schedules()[schedule]
            _curves(axes, r, color=plan.colour, lw=0.9 if world == 0 else 0.5,
                    alpha=0.95 if world == 0 else 0.25, label=plan.label if world == 0 else None)
            if plan.switch and world == 0:
                for ax in axes:
                    ax.axvline(plan.end, color=plan.colour, ls=":", lw=0.8)
        finish(fig, axes, f"{learner}: the paper's ε read literally (a switch, dotted) against a "
               f"linear ramp; world 0 solid, 1, 2, 5, 11 faint; mean of {FIGURE_WINDOW} episodes",
               folder / f"literal_{learner}.png", {1: "center right", 3: "best"})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run the missing `asmq train`s")
    run.add_argument("--out", required=True)
    run.add_argument("--episodes", type=int, default=10000)
    run.add_argument("--worlds", type=int, nargs="+", default=list(WORLDS))
    run.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=list(LEARNERS))
    rep = sub.add_parser("report", help="the table (markdown) and, with --figures, the PNGs")
    rep.add_argument("--out", required=True)
    rep.add_argument("--figures", help="folder for the PNGs")
    args = parser.parse_args(argv)
    os.environ.setdefault("PYTHONHASHSEED", "0")
    return cmd_run(args) if args.cmd == "run" else cmd_report(args)


if __name__ == "__main__":
    sys.exit(main())
