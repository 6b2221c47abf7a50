"""Speed of the DRQN baseline (`asmq.learners.drqn`): learning steps/s by number of environments.

    python benchmarks/bench_drqn.py                       # paper preset: 1, 8, 32, 128 envs
    python benchmarks/bench_drqn.py --envs 32 --set learner.drqn.train_every=16
    python benchmarks/bench_drqn.py --preset small --steps 200000

For each device (the CPU, and CUDA when torch sees one: the training device is
`learner.drqn.device`; acting is compiled code on the CPU either way) and each number of
environments: learning steps/s over at least `--steps` steps of learning episodes from a
fresh learner (the compiled code loaded first; whole episodes, so with many environments
the first ones end together at the step cap), the updates made per second, and acting alone
(the same learner with no update) for comparison. The last column is what a 10,000-episode
paper run costs at that pace while its episodes run to the 6,000-step cap (the learner
alone: `asmq run` adds the evaluator and recorder, on the other core). The load average
is printed beside each line: on a shared machine it moves the figures.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from asmq.config import build_config
from asmq.learners.drqn import DRQNLearner
from asmq.services.flags import parse_set


def measure(preset: str, steps: int, overrides: dict) -> dict:
    config = build_config(preset, overrides={"learner.algo": "drqn"} | overrides)
    learner = DRQNLearner(config)
    learner.prepare()
    started = time.perf_counter()
    while learner.learn_steps < steps:
        learner.run_episode(copy_records=False)
    seconds = time.perf_counter() - started
    return {"config": config, "device": str(learner.device),
            "steps_s": learner.learn_steps / seconds, "updates_s": learner.updates / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description="DRQN learning steps/s by environments")
    parser.add_argument("--preset", default="paper", choices=("paper", "small"))
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 8, 32, 128])
    parser.add_argument("--steps", type=int, default=300_000,
                        help="learning steps timed per line (at least)")
    parser.add_argument("--acting-steps", type=int, default=300_000,
                        help="steps timed with no update (0: skip)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. learner.drqn.batch=32")
    args = parser.parse_args()
    overrides = parse_set(args.set)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"torch {torch.__version__}, CUDA {'seen' if len(devices) > 1 else 'not seen'}")
    shown = False
    for device in devices:
        for envs in args.envs:
            over = overrides | {"learner.drqn.envs": envs, "learner.drqn.device": device}
            m = measure(args.preset, args.steps, over)
            load = os.getloadavg()[0]
            if not shown:
                hp = m["config"].learner.drqn
                ticks = hp.batch * hp.segment / hp.train_every
                print(f"drqn on {args.preset}: embedding {hp.embedding}, hidden {hp.hidden}; an "
                      f"update of {hp.batch} x {hp.segment} ticks every {hp.train_every} steps "
                      f"({ticks:g} replayed ticks per step); {hp.threads or 'default'} torch "
                      f"thread(s)")
                print(f"{'device':<7}{'envs':>5}{'learn steps/s':>15}{'updates/s':>11}"
                      f"{'acting steps/s':>16}{'10k paper episodes':>20}{'load':>6}")
                shown = True
            acting = float("nan")
            if args.acting_steps:
                alone = over | {"learner.drqn.learning_starts": 10**15}
                acting = measure(args.preset, args.acting_steps, alone)["steps_s"]
            hours = 10_000 * 6000 / m["steps_s"] / 3600
            print(f"{m['device']:<7}{envs:>5}{m['steps_s']:>15,.0f}{m['updates_s']:>11,.0f}"
                  f"{acting:>16,.0f}{hours:>18.2f} h{load:>6.1f}", flush=True)


if __name__ == "__main__":
    main()
