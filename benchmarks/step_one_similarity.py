"""A negative result: step one's T1 over finer similar sets does not help.

    python benchmarks/step_one_similarity.py energy-pos 0:0
    python benchmarks/step_one_similarity.py energy-task 4:4 --episodes 600

A prototype over the plain-Python reference learner (`asmq.reference`, slow: about a minute
for 600 paper episodes): asm-bootstrap with its defaults, except that step one's T1 is the
mean Q over the states with the same energy key *and* the same task key (`energy-task`),
or the same task, vertical and horizontal keys (`energy-pos`), falling back to the energy
key alone where those states hold no value. `energy` is the unchanged learner. Prints, every
50 episodes, the first all-task episode, the mean average score of the last 100 episodes
and a greedy episode's tasks, steps and steps / T*. Results: docs/core-results.md.
"""

from __future__ import annotations

import argparse
import time

from asmq.config import build_config
from asmq.dataset import generate_dataset
from asmq.metrics import Scorer
from asmq.reference import ReferenceLearner
from asmq.rng import SplitMix64

MODES = ("energy", "energy-task", "energy-pos")


class FinerStepOne(ReferenceLearner):
    """The reference learner with a second, finer index that step one reads first."""

    def __init__(self, config, dataset, mode: str):
        self.mode = mode
        self.fine: dict[tuple, list] = {}  # finer key -> [count, sums of Q]
        super().__init__(config, dataset)

    def _fine_key(self, keys) -> tuple:
        energy, vertical, horizontal, task = keys
        return (energy, task) if self.mode == "energy-task" else (energy, task, vertical,
                                                                  horizontal)

    def _visit(self, node: int) -> None:
        if node not in self.visited:
            self.fine.setdefault(self._fine_key(self.keys[node]), [0, [0.0] * 6])[0] += 1
        super()._visit(node)

    def _update(self, node: int, action: int, target: float) -> None:
        old = self.q[node][action]
        super()._update(node, action, target)
        self.fine[self._fine_key(self.keys[node])][1][action] += self.q[node][action] - old

    def temporary_tables(self, keys, rng):
        t1, t2, n_ene, n_pos = super().temporary_tables(keys, rng)
        if self.mode != "energy":
            count, sums = self.fine.get(self._fine_key(keys), (0, [0.0] * 6))
            if count and any(sums):
                t1 = [value / count for value in sums]
        return t1, t2, n_ene, n_pos


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=MODES)
    parser.add_argument("pair", metavar="SEED:DATASET_SEED")
    parser.add_argument("--episodes", type=int, default=600)
    args = parser.parse_args()
    seed, dataset_seed = map(int, args.pair.split(":"))
    config = build_config("paper", overrides={
        "learner.algo": "asm-bootstrap", "learner.untried": "t2", "seed": seed,
        "dataset_seed": dataset_seed, "episodes": args.episodes})
    dataset = generate_dataset(config)
    learner = FinerStepOne(config, dataset, args.mode)
    scorer = Scorer.for_dataset(dataset)
    greedy_rng = SplitMix64(12345)
    first, averages, started = None, [], time.perf_counter()
    for episode in range(args.episodes):
        scored = scorer.score_episode(learner.run_episode(episode), masks=False)
        averages.append(scored.average_score)
        if first is None and scored.tasks_completed == len(dataset.tasks):
            first = episode
        if (episode + 1) % 50 == 0:
            greedy = scorer.score_episode(learner.run_episode(episode, greedy_rng=greedy_rng),
                                          masks=False)
            ratio = f"{greedy.steps_ratio:.3f}" if greedy.steps_ratio else "-"
            print(f"{args.mode} {args.pair} episode {episode + 1}: first all-task {first}, "
                  f"last-100 average {sum(averages[-100:]) / len(averages[-100:]):.3f}, "
                  f"greedy {greedy.tasks_completed}/{len(dataset.tasks)} tasks in "
                  f"{greedy.total_steps} steps = {ratio} x T* "
                  f"({time.perf_counter() - started:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
