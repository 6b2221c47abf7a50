"""DRQN learning curves by wall-clock second and by environment step, config against config.

    python benchmarks/drqn_curves.py --seconds 120 --seeds 0 1 --config today \
        --config same-ratio --config ratio8 --config ratio4      # built-in configs by name
    python benchmarks/drqn_curves.py --seconds 60 --seeds 0 1 \\
        --config today:envs=1,batch=16,train_every=16 --config mine:envs=32,batch=64,train_every=256

Each config (`name:key=value,...`, keys of `learner.drqn`) learns on the preset (`small` by
default) from a fresh learner for `--seconds` of learning (the greedy evaluations are not
timed), with a greedy episode after every `--greedy-every` learning episodes. The learner
alone, as `bench_drqn.py` times it (`asmq run` adds the evaluator and recorder on the other
core). Every episode is scored as the evaluator scores it (asmq.metrics.Scorer, untimed).
Printed per config, pooled over the seeds: the mean average score (docs/spec.md §3: total
score / steps) and tasks completed of the last 32 learning episodes that ended before each
mark, and the same of the last 3 greedy episodes before it, at marks in wall-clock
seconds and then in environment steps (a mark a config did not reach is blank).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from asmq.config import build_config
from asmq.learners.drqn import DRQNLearner
from asmq.metrics import Scorer

LAST_LEARNING, LAST_GREEDY = 32, 3  # episodes averaged at a mark, per run
CONFIGS = {  # the replay ratio in replayed ticks per step: batch * segment / train_every
    "today": "envs=1,batch=16,train_every=16",  # 32 ticks/step, the old defaults
    "same-ratio": "envs=32,batch=256,train_every=256",  # 32 ticks/step, 32 envs
    # ... with lr and the target network scaled for 16x fewer, larger updates
    "same-ratio-lr": "envs=32,batch=256,train_every=256,lr=0.002,target_every=16",
    # 8 environments (the default) at 32 ticks/step: 8x fewer, larger updates than today's;
    # lr by sqrt(8) and the target network every 250 / 8 updates
    "envs8-same-ratio": "envs=8,batch=128,train_every=128",
    "envs8-same-ratio-lr": "envs=8,batch=128,train_every=128,lr=0.0014,target_every=31",
    "ratio8": "envs=32,batch=64,train_every=256",  # 8 ticks/step
    "ratio4": "envs=32,batch=64,train_every=512",  # 4 ticks/step
    "envs1-ratio8": "envs=1,batch=64,train_every=256",
    # the defaults since DRQN ran in parallel lanes
    "envs8-ratio8": "envs=8,batch=64,train_every=256",
}


def parse_config(text: str) -> tuple[str, dict]:
    name, _, body = text.partition(":")
    if not body:
        body = CONFIGS[name]
    over = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        over[f"learner.drqn.{key.strip()}"] = int(value) if value.strip().isdigit() else value
    return name, over


def curve(preset: str, over: dict, seed: int, seconds: float, greedy_every: int) -> dict:
    config = build_config(preset, overrides={"learner.algo": "drqn", "seed": seed,
                                             "episodes": 10**6} | over)
    learner = DRQNLearner(config)
    learner.prepare()
    d = learner.dataset
    scorer = Scorer(d.tasks, d.battery_actions, d.reserve_actions)
    counts = np.zeros(len(d.tasks) + 1, np.int64)

    def score(result) -> tuple[float, int]:  # the evaluator's average score, tasks done
        _, total, tasks, _ = scorer.score_taken(result.records, counts)
        return total / len(result.records), tasks

    learning, greedy = [], []  # (seconds, learn steps, average score[, tasks])
    spent = 0.0
    while spent < seconds:
        started = time.perf_counter()
        result = learner.run_episode(copy_records=False)
        spent += time.perf_counter() - started
        learning.append((spent, learner.learn_steps, *score(result)))
        if learner.episode % greedy_every == 0:
            g = learner.run_episode(copy_records=False, greedy=True)
            greedy.append((spent, learner.learn_steps, *score(g)))
    return {"learning": learning, "greedy": greedy, "steps_s": learner.learn_steps / spent}


def window(rows: list, axis: int, mark: float, column: int, last: int) -> list[float]:
    return [r[column] for r in rows if r[axis] <= mark][-last:]


def show(runs: dict[str, list[dict]], axis: int, marks: list[float], unit: str) -> None:
    print(f"\nby {unit}: learning episodes' average score, tasks | greedy episodes' the same")
    print(f"{'config':<12}" + "".join(f"{f'{m:,.0f} {unit}':>28}" for m in marks))
    for name, rs in runs.items():
        cells = []
        for m in marks:
            if any(r["learning"][-1][axis] < m for r in rs):
                cells.append("")
                continue
            learn = [v for r in rs for v in window(r["learning"], axis, m, 2, LAST_LEARNING)]
            learn_tasks = [v for r in rs for v in window(r["learning"], axis, m, 3, LAST_LEARNING)]
            score = [v for r in rs for v in window(r["greedy"], axis, m, 2, LAST_GREEDY)]
            tasks = [v for r in rs for v in window(r["greedy"], axis, m, 3, LAST_GREEDY)]
            cell = f"{statistics.mean(learn):+.3f} {statistics.mean(learn_tasks):4.1f}" if learn else "-"
            if score:
                cell += f" | {statistics.mean(score):+.3f} {statistics.mean(tasks):4.1f}"
            cells.append(cell)
        print(f"{name:<12}" + "".join(f"{c:>28}" for c in cells))


def main() -> None:
    parser = argparse.ArgumentParser(description="DRQN learning curves, config against config")
    parser.add_argument("--preset", default="small", choices=("paper", "small"))
    parser.add_argument("--config", action="append", metavar="NAME[:key=value,...]",
                        help=f"a config (repeatable; default: {', '.join(CONFIGS)})")
    parser.add_argument("--seconds", type=float, default=90.0, help="learning time per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--greedy-every", type=int, default=10)
    parser.add_argument("--time-marks", type=float, nargs="+")
    parser.add_argument("--step-marks", type=float, nargs="+")
    args = parser.parse_args()
    configs = [parse_config(c) for c in (args.config or list(CONFIGS))]
    runs: dict[str, list[dict]] = {}
    for name, over in configs:
        for seed in args.seeds:
            r = curve(args.preset, over, seed, args.seconds, args.greedy_every)
            runs.setdefault(name, []).append(r)
            print(f"{name:<12} seed {seed}: {r['steps_s']:>9,.0f} learning steps/s, "
                  f"{r['learning'][-1][1]:>10,} steps, {len(r['learning'])} episodes "
                  f"(load {os.getloadavg()[0]:.1f}; {', '.join(f'{k}={v}' for k, v in over.items())})",
                  flush=True)
    s = args.seconds
    show(runs, 0, args.time_marks or [s / 6, s / 3, s / 1.5, s], "s")
    most = min(r["learning"][-1][1] for rs in runs.values() for r in rs)
    show(runs, 1, args.step_marks or [most / 4, most / 2, most], "steps")


if __name__ == "__main__":
    main()
