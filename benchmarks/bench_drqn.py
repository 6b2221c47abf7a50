"""Speed of the DRQN baseline (`asmq.drqn`): learning steps/s and seconds per episode.

    python benchmarks/bench_drqn.py                    # paper and small presets, on the CPU
    python benchmarks/bench_drqn.py --paper-episodes 5 --set learner.drqn.train_every=8

Per preset, after one warm-up episode (numba's compile or cache load, the replay filling up
to `learning_starts`): learning episodes timed one by one (acting + training: steps/s and
seconds per episode, with the updates made), then greedy episodes (acting only, no update).
Learning episodes of the paper preset run to the 6000-step cap while the policy is poor,
so their time is what a 10,000-episode paper run costs per episode at the start.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from asmq.config import build_config
from asmq.learners.drqn import DRQNLearner
from asmq.services.flags import parse_set


def measure(preset: str, episodes: int, greedy: int, overrides: dict) -> dict:
    config = build_config(preset, overrides={"learner.algo": "drqn"} | overrides)
    trainer = DRQNLearner(config)
    trainer.run_episode(copy_records=False)  # warm-up
    seconds, steps, updates = [], 0, trainer.updates
    for _ in range(episodes):
        started = time.perf_counter()
        result = trainer.run_episode(copy_records=False)
        seconds.append(time.perf_counter() - started)
        steps += result.summary.total_steps
    updates = trainer.updates - updates
    g_steps, g_started = 0, time.perf_counter()
    for _ in range(greedy):
        g_steps += trainer.run_episode(copy_records=False, greedy=True).summary.total_steps
    g_seconds = time.perf_counter() - g_started
    return {
        "config": config,
        "steps_s": steps / sum(seconds),
        "s_per_episode": statistics.mean(seconds),
        "steps_per_episode": steps / episodes,
        "updates_s": updates / sum(seconds),
        "greedy_steps_s": g_steps / g_seconds if greedy else float("nan"),
        "device": str(trainer.device),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description="DRQN speed on the paper and small presets")
    parser.add_argument("--paper-episodes", type=int, default=3)
    parser.add_argument("--small-episodes", type=int, default=10)
    parser.add_argument("--greedy-episodes", type=int, default=3)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. learner.drqn.device=auto")  # fmt: skip
    args = parser.parse_args()
    overrides = parse_set(args.set)

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads available by default")
    header = (
        f"{'preset':<8}{'device':>7}{'learn steps/s':>15}{'s/episode':>11}{'steps/ep':>10}"
        f"{'updates/s':>11}{'greedy steps/s':>16}"
    )
    first = True
    for preset, episodes in (("paper", args.paper_episodes), ("small", args.small_episodes)):
        if episodes <= 0:
            continue
        m = measure(preset, episodes, args.greedy_episodes, overrides)
        if first:
            hp = m["config"].learner.drqn
            print(
                f"drqn: embedding {hp.embedding}, hidden {hp.hidden}, batch {hp.batch} x "
                f"segment {hp.segment}, an update every {hp.train_every} steps, "
                f"{hp.threads or 'default'} thread(s)"
            )
            print(header)
            first = False
        print(
            f"{preset:<8}{m['device']:>7}{m['steps_s']:>15,.0f}{m['s_per_episode']:>11.2f}"
            f"{m['steps_per_episode']:>10,.0f}{m['updates_s']:>11,.0f}"
            f"{m['greedy_steps_s']:>16,.0f}"
        )
        if preset == "paper":
            hours = 10_000 * m["s_per_episode"] / 3600
            print(f"{'':<8}a 10,000-episode paper run at this pace: {hours:.1f} h")


if __name__ == "__main__":
    main()
