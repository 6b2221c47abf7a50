"""The learning figure: when does each learner first finish all tasks, and how
well does it score at the end? Prints one row per learner over several seeds.

    python benchmarks/learning_curve.py --episodes 1000 --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from asmq.config import build_config
from asmq.metrics import Scorer
from asmq.training import make_learner


def run(algo: str, seed: int, episodes: int, preset: str) -> dict:
    config = build_config(
        preset, overrides={"learner.algo": algo, "seed": seed, "episodes": episodes}
    )
    trainer = make_learner(config)
    scorer = Scorer.for_dataset(trainer.dataset)
    n_tasks = len(trainer.dataset.tasks)
    first_all, scores, steps = None, [], 0
    started = time.perf_counter()
    for episode in range(episodes):
        result = trainer.run_episode(copy_records=False)
        scored = scorer.score_episode(result.records)
        steps += scored.total_steps
        scores.append(scored)
        if first_all is None and scored.tasks_completed == n_tasks:
            first_all = episode
    tail = scores[-min(100, episodes) :]
    return {
        "algo": algo,
        "seed": seed,
        "first_all_tasks": first_all,
        "last100_average_score": statistics.fmean(s.average_score for s in tail),
        "last100_total_score": statistics.fmean(s.total_score for s in tail),
        "last100_total_steps": statistics.fmean(s.total_steps for s in tail),
        "last100_tasks": statistics.fmean(s.tasks_completed for s in tail),
        "optimal_steps": scores[0].optimal_steps,
        "history_nodes": trainer.state.n_nodes,
        "steps": steps,
        "seconds": time.perf_counter() - started,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--algos", nargs="+", default=["asm-bootstrap", "asm", "q"])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--json", help="also write every run as JSON here")
    args = parser.parse_args()
    rows = []
    print(f"{args.preset} preset, {args.episodes} episodes, seeds {args.seeds}")
    print("algo           seed  first-all-tasks  last100: avg score  total score  steps  tasks")
    for algo in args.algos:
        for seed in args.seeds:
            row = run(algo, seed, args.episodes, args.preset)
            rows.append(row)
            print(
                f"{algo:<14} {seed:>4}  {str(row['first_all_tasks']):>15}  "
                f"{row['last100_average_score']:>18.3f}  {row['last100_total_score']:>11.0f}  "
                f"{row['last100_total_steps']:>5.0f}  {row['last100_tasks']:>5.1f}",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
