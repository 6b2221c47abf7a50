"""Speed and memory of the core engine, measured in one process so the ratios hold.

    python benchmarks/bench_core.py            # paper preset, every learner
    python benchmarks/bench_core.py --episodes 30 --plain-episodes 1

Prints, per learner: steps/s of the compiled loop (median over episodes, after a warm-up
episode that includes compilation), steps/s of the plain-Python implementation on the same
first episodes of the same run, their ratio, and the history tree's bytes per node with
what that means for a 10,000-episode paper run. The compiled loop is single-threaded: one
core. Targets: compiled >= 40x plain, >= 3 M steps/s for asm, <= 64 B per node.
"""

from __future__ import annotations

import argparse
import statistics
import time

from asmq.config import build_config
from asmq.dataset import generate_dataset
from asmq.reference import ReferenceLearner
from asmq.training import make_learner


def compiled_rate(config, dataset, episodes: int) -> tuple[float, object]:
    trainer = make_learner(config, dataset)
    trainer.run_episode(copy_records=False)  # compiles (or loads the cache)
    rates = []
    for _ in range(episodes):
        result = trainer.run_episode(copy_records=False)
        rates.append(result.summary.total_steps / result.summary.wall_seconds)
    return statistics.median(rates), trainer


def plain_rate(config, dataset, episodes: int) -> float:
    learner = ReferenceLearner(config, dataset)
    steps = 0
    started = time.perf_counter()
    for episode in range(episodes):
        steps += len(learner.run_episode(episode))
    return steps / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description="core engine speed and memory")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--episodes", type=int, default=40, help="compiled episodes timed")
    parser.add_argument("--plain-episodes", type=int, default=1)
    parser.add_argument("--algos", nargs="+", default=["q", "asm", "asm-bootstrap"])
    args = parser.parse_args()

    print(
        f"preset {args.preset}; compiled: median of {args.episodes} episodes; "
        f"plain: {args.plain_episodes} episode(s) of the same run"
    )
    print(
        f"{'learner':<14}{'compiled steps/s':>18}{'plain steps/s':>15}{'ratio':>8}"
        f"{'B/node':>8}{'nodes/step':>11}"
    )
    for algo in args.algos:
        config = build_config(args.preset, overrides={"learner.algo": algo})
        dataset = generate_dataset(config)
        fast, trainer = compiled_rate(config, dataset, args.episodes)
        plain = plain_rate(config, dataset, args.plain_episodes)
        steps = (args.episodes + 1) * config.env.max_steps
        nodes_per_step = trainer.state.n_nodes / steps
        per_node = trainer.state.bytes_per_node()
        print(
            f"{algo:<14}{fast:>18,.0f}{plain:>15,.0f}{fast / plain:>7.0f}x"
            f"{per_node:>8.0f}{nodes_per_step:>11.2f}"
        )
    full = 10_000 * 6000 * nodes_per_step * per_node
    print(
        f"a 10,000-episode paper run at <= 6000 steps/episode: at most "
        f"{full / 2**30:.1f} GiB of tree ({per_node:.0f} B/node, {nodes_per_step:.2f} nodes/step)"
    )


if __name__ == "__main__":
    main()
