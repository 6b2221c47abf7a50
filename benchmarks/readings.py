"""The table of readings: how each reading of Algorithm 4 and each extension learns, judged by
docs/spec.md §3 (steps / T*, tasks, average score), over (seed, dataset_seed) pairs that no test or
doc uses, on the paper preset.

    python benchmarks/readings.py                       # the table of docs/core-results.md
    python benchmarks/readings.py --variants asm-bootstrap --set learner.gamma=0.95

Per run: the first episode with every task done, the mean average score and tasks done over
the last 100 learning episodes, and the last greedy episode (every `--greedy-every` episodes; it stops
after `learner.greedy_task_budget` steps on one task) as steps / T*, or its tasks and
frontier task when it did not finish.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from asmq.config import ConfigError, build_config
from asmq.metrics import Scorer
from asmq.services.flags import parse_set
from asmq.training import make_learner

# Held out: no test, doc or tuning run uses these worlds or seeds.
PAIRS = [(101, 1001), (102, 1002), (103, 1003), (104, 1004), (105, 1005)]
VARIANTS = {
    "asm-bootstrap": {"learner.algo": "asm-bootstrap"},
    # the planning extension (docs/spec.md §4), beside the state-matching defaults above
    "boot task-cost": {"learner.algo": "asm-bootstrap", "learner.step_one": "task-cost"},
    "boot untried=zero": {"learner.algo": "asm-bootstrap", "learner.untried": "zero"},
    "boot, untried zero": {"learner.algo": "asm-bootstrap", "learner.untried": "zero",
                         "learner.step_one": "t1", "learner.step_two": "all",
                         "learner.exploration": "per-step"},
    "asm": {"learner.algo": "asm"},
    "asm per-step": {"learner.algo": "asm", "learner.exploration": "per-step"},
    "asm all": {"learner.algo": "asm", "learner.step_two": "all"},
    "asm all per-step": {"learner.algo": "asm", "learner.step_two": "all",
                         "learner.exploration": "per-step"},
    "q": {"learner.algo": "q"},
}


def run(overrides: dict, seed: int, dataset_seed: int, episodes: int, greedy_every: int,
        preset: str = "paper") -> dict:
    config = build_config(preset, overrides={**overrides, "seed": seed,
                                             "dataset_seed": dataset_seed, "episodes": episodes})
    trainer = make_learner(config)
    scorer = Scorer.for_dataset(trainer.dataset)
    n_tasks = len(trainer.dataset.tasks)
    first_all, averages, tasks, steps, greedy = None, [], [], 0, None
    started = time.perf_counter()
    for episode in range(episodes):
        scored = scorer.score_episode(trainer.run_episode(copy_records=False).records)
        steps += scored.total_steps
        averages.append(scored.average_score)
        tasks.append(scored.tasks_completed)
        if first_all is None and scored.tasks_completed == n_tasks:
            first_all = episode
        if greedy_every and (episode + 1) % greedy_every == 0:
            greedy = scorer.score_episode(trainer.run_episode(greedy=True).records)
    return {
        "seed": seed,
        "dataset_seed": dataset_seed,
        "first_all_tasks": first_all,
        "last100_average_score": statistics.fmean(averages[-100:]),
        "last100_tasks": statistics.fmean(tasks[-100:]),
        "greedy_episode": greedy.episode if greedy else None,
        "greedy_tasks": greedy.tasks_completed if greedy else None,
        "greedy_steps": greedy.total_steps if greedy else None,
        "greedy_steps_ratio": greedy.steps_ratio if greedy else None,
        "greedy_frontier": greedy.frontier_task if greedy else None,
        "optimal_steps": scorer.optimal_episode_steps,
        "steps": steps,
        "seconds": time.perf_counter() - started,
    }


def greedy_cell(row: dict, n_tasks: int) -> str:
    if row["greedy_steps_ratio"] is not None:
        return f"{row['greedy_steps_ratio']:.3f}"
    return f"{row['greedy_tasks']}/{n_tasks} (frontier {row['greedy_frontier']})"




def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--greedy-every", type=int, default=10)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--pairs", nargs="+", metavar="SEED:DATASET_SEED",
                        help="default: the five held-out pairs")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="an override applied to every variant (repeatable)")
    parser.add_argument("--json", help="also write every run as JSON here")
    args = parser.parse_args()
    pairs = [tuple(map(int, p.split(":"))) for p in args.pairs] if args.pairs else PAIRS
    extra = parse_set(args.set)
    n_tasks = build_config("paper").farm.tasks
    print(f"paper preset, {args.episodes} episodes, greedy every {args.greedy_every}, "
          f"(seed, dataset_seed) {pairs}" + (f", {extra}" if extra else ""))
    print(f"{'variant':<18} {'pair':>10}  {'first all':>9}  {'last100 avg':>11}  {'tasks':>5}  "
          f"{'T*':>4}  {'last greedy steps/T*':<24} {'s':>5}")
    rows = []
    for name in args.variants:
        mine = []
        for seed, dataset_seed in pairs:
            try:
                row = run({**VARIANTS[name], **extra}, seed, dataset_seed, args.episodes,
                          args.greedy_every)
            except ConfigError as exc:
                sys.exit(f"readings.py: {exc}")
            row["variant"] = name
            mine.append(row)
            print(f"{name:<18} {f'{seed}:{dataset_seed}':>10}  {str(row['first_all_tasks']):>9}  "
                  f"{row['last100_average_score']:>11.3f}  {row['last100_tasks']:>5.1f}  "
                  f"{row['optimal_steps']:>4}  "
                  f"{greedy_cell(row, n_tasks):<24} {row['seconds']:>5.1f}", flush=True)
        firsts = [r["first_all_tasks"] for r in mine]
        ratios = [r["greedy_steps_ratio"] for r in mine if r["greedy_steps_ratio"] is not None]
        print(f"{name:<18} {'all':>10}  "
              f"{'max ' + str(max(firsts)) if None not in firsts else 'some none':>9}  "
              f"{statistics.fmean(r['last100_average_score'] for r in mine):>11.3f}  "
              f"{statistics.fmean(r['last100_tasks'] for r in mine):>5.1f}  {'':>4}  "
              + (f"{min(ratios):.3f}-{max(ratios):.3f} ({len(ratios)}/{len(mine)} finished)"
                 if ratios else f"none of {len(mine)} finished"), flush=True)
        rows += mine
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
