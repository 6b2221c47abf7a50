"""Where asm-bootstrap's greedy episode loses its steps against T*.

    python benchmarks/greedy_errors.py                    # the held-out pairs, 600 episodes
    python benchmarks/greedy_errors.py --pairs 0:0 --episodes 1500
    python benchmarks/greedy_errors.py --pairs 0:0 --episodes 10000 \
        --set learner.step_one=task-cost --set learner.exploit_start=0 --set learner.exploit_ramp=4400

Trains asm-bootstrap with its defaults (and any `--set`) on each (seed, dataset_seed) pair, runs the frozen
greedy episode after the last learning episode, scores every step against Π* and sorts
the wrong actions: a move or a spray where e was the only optimal action (the recharge
came too late: the rest of the task did not fit the charge), in an unguided state (so
step one decided) or a guided one; an overshoot (f or r once that coordinate of the field
is reached, in an unguided state: step two's T2 decided); and the rest. It also prints
the greedy states
that were unguided, and T1's value of e against the best other action over the energy
keys below the reserve (battery - reserve - 1 and down): when T1(e) is never the
largest there, step one asks for e only once energy is insufficient, whatever the task.
"""

from __future__ import annotations

import argparse

import numpy as np

from asmq.config import build_config
from asmq.metrics import Scorer
from asmq.services.flags import parse_set
from asmq.training import make_learner

HELD_OUT = ["101:1001", "102:1002", "103:1003", "104:1004", "105:1005"]
E = 5


def diagnose(seed: int, dataset_seed: int, episodes: int, overrides: dict | None = None) -> dict:
    config = build_config("paper", overrides={"learner.algo": "asm-bootstrap", "seed": seed,
                                              "dataset_seed": dataset_seed,
                                              "episodes": episodes, **(overrides or {})})
    learner = make_learner(config)
    scorer = Scorer.for_dataset(learner.dataset)
    for _ in range(episodes):
        learner.run_episode(copy_records=False)
    greedy = learner.run_episode(greedy=True).records
    scores, optimal = scorer.score_records(greedy)
    wrong = scores != 1
    only_e = optimal == 1 << E
    late = wrong & only_e & (greedy["action"] != E)
    forward, right, _ = learner.dataset.arrays()
    task = np.minimum(greedy["task"], len(forward) - 1)
    overshoot = wrong & ~greedy["guided"] & (
        ((greedy["action"] == 0) & (greedy["y"] >= forward[task]))
        | ((greedy["action"] == 3) & (greedy["x"] >= right[task])))
    st = learner.state
    top = learner.dataset.battery_actions - learner.dataset.reserve_actions
    counts = np.maximum(st.ene_count[:top], 1)[:, None]
    t1 = st.ene_sum[:top] / counts  # T1 by energy key, exact mode
    e_wins = int((t1[:, E] >= t1[:, :E].max(axis=1)).sum())
    done = scorer.score_episode(greedy, masks=False)
    return {
        "pair": f"{seed}:{dataset_seed}",
        "ratio": done.steps_ratio,
        "tasks": done.tasks_completed,
        "steps": len(greedy),
        "T*": scorer.optimal_episode_steps,
        "wrong": int(wrong.sum()),
        "late_unguided": int((late & ~greedy["guided"]).sum()),
        "late_guided": int((late & greedy["guided"]).sum()),
        "overshoot": int(overshoot.sum()),
        "other": int((wrong & ~late & ~overshoot).sum()),
        "unguided": float((~greedy["guided"]).mean()),
        "e_wins": e_wins,
        "keys": top,
        "t1_e_max": float(t1[:, E].max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", nargs="*", default=HELD_OUT, metavar="SEED:WORLD")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    overrides = parse_set(args.set)
    changed = "".join(f", {key.removeprefix('learner.')}={value}"
                      for key, value in overrides.items())
    planning = " (a planning extension)" if overrides.get("learner.step_one") == "task-cost" else ""
    print(f"asm-bootstrap defaults{changed}{planning}, paper preset, greedy episode after "
          f"{args.episodes} learning episodes")
    print(f"{'pair':>9} {'steps/T*':>9} {'steps':>6} {'T*':>4} {'wrong':>6} "
          f"{'late e, unguided':>17} {'late e, guided':>15} {'overshoot':>10} {'other':>6} "
          f"{'unguided':>9} "
          f"{'T1(e) largest':>14} {'max T1(e)':>10}")
    for pair in args.pairs:
        seed, world = (int(part) for part in pair.split(":"))
        r = diagnose(seed, world, args.episodes, overrides)
        ratio = f"{r['ratio']:.3f}" if r["ratio"] else f"{r['tasks']}/80"
        print(f"{r['pair']:>9} {ratio:>9} {r['steps']:>6} {r['T*']:>4} {r['wrong']:>6} "
              f"{r['late_unguided']:>17} {r['late_guided']:>15} {r['overshoot']:>10} "
              f"{r['other']:>6} "
              f"{r['unguided']:>9.1%} {r['e_wins']:>6} of {r['keys']:<5} "
              f"{r['t1_e_max']:>10.2e}")


if __name__ == "__main__":
    main()
