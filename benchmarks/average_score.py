"""What the average score of a learning episode measures (docs/reproduction.md):
a policy whose greedy episode is within ~1 % of T* averages only ~0.82 while it explores,
because each random action scores -1 (or -50) and every step of the detour it causes is
still an optimal step from where the UAV then is (+1), so the episode grows longer than T*.

    python benchmarks/average_score.py                       # asm-bootstrap, world 0
    python benchmarks/average_score.py --pair 1:1 --set learner.step_one=task-cost

Trains `--episodes` learning episodes, then scores the last `--last` of them step by step
(E(s, a) of docs/spec.md §3, split by whether the step's choice explored) and one greedy episode.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from asmq.config import ConfigError, build_config
from asmq.metrics import Scorer
from asmq.services.errors import UsageError
from asmq.services.flags import parse_set
from asmq.training import make_learner


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", default="asm-bootstrap")
    parser.add_argument("--pair", default="0:0", help="SEED:WORLD")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--last", type=int, default=100)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    try:
        seed, world = (int(v) for v in args.pair.split(":"))
        overrides = {"learner.algo": args.algo, "seed": seed, "dataset_seed": world,
                     **parse_set(args.set)}
        config = build_config("paper", overrides=overrides)
    except (ValueError, ConfigError, UsageError) as exc:
        print(f"average_score: {exc}", file=sys.stderr)
        return 2
    learner = make_learner(config)
    scorer = Scorer.for_dataset(learner.dataset)
    tally = {"steps": 0, "random": 0, "score": 0}
    by = {(r, e): 0 for r in (False, True) for e in (1, -1, -50)}
    averages = []
    for episode in range(args.episodes):
        records = learner.run_episode(copy_records=False).records
        if episode < args.episodes - args.last:
            continue
        scored = scorer.score_episode(records)
        averages.append(scored.average_score)
        tally["steps"] += scored.total_steps
        tally["random"] += int(records["random"].sum())
        tally["score"] += scored.total_score
        for r in (False, True):
            mine = scored.step_scores[records["random"] == r]
            for e in (1, -1, -50):
                by[(r, e)] += int((mine == e).sum())
    greedy = scorer.score_episode(learner.run_episode(greedy=True).records)
    n, t_star = args.last, greedy.optimal_steps
    steps = tally["steps"] / n
    print(f"{config.learner.algo} (step_one={config.learner.step_one}, "
          f"untried={config.learner.untried}), seed {seed}, world {world}, T* = {t_star}: "
          f"the last {n} of {args.episodes} learning episodes, exploit "
          f"{config.learner.exploit_at(args.episodes - 1):.2f}")
    print(f"  steps per episode {steps:.1f} = {steps / t_star:.3f} x T*; random choices "
          f"{tally['random'] / n:.1f} per episode ({tally['random'] / tally['steps']:.1%} of "
          f"steps); average score {np.mean(averages):.3f}")
    for r, name in ((False, "greedy choices"), (True, "random choices")):
        count = sum(by[(r, e)] for e in (1, -1, -50))
        print(f"  {name}: {count / n:.1f} per episode: E = +1 {by[(r, 1)] / n:.1f}, "
              f"-1 {by[(r, -1)] / n:.1f}, -50 {by[(r, -50)] / n:.2f}")
    print(f"  greedy episode after them: {greedy.total_steps} steps = "
          f"{greedy.total_steps / t_star:.3f} x T*, average score {greedy.average_score:.3f}"
          f" ({greedy.tasks_completed} tasks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
