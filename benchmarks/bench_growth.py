"""The history tree's growth, as the trainer service pays it: learner episodes on one thread.

    python benchmarks/bench_growth.py --episodes 600 --rounds 3

`asmq train` makes the memory its tree grows into on its scoring thread (`write_ahead`);
the trainer of `asmq run` has no spare core for that, so each episode's growth
(`LearnerState.ensure_room`) runs on its own thread. This runs paper-preset asm episodes
with the new rows made memory by one madvise(MADV_POPULATE_WRITE) per array (`asmq.tree`),
and with that call switched off (each page then faults where it is first written), in turn,
each in a fresh process; it prints CPU per step and the time spent growing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

ONE = """
import json, sys, time
import asmq.tree as tree
from asmq.config import build_config
from asmq.training import make_learner
episodes, populate = int(sys.argv[1]), sys.argv[2] == "on"
if not populate:
    tree.MADV_POPULATE_WRITE = None
learner = make_learner(build_config("paper", overrides={"learner.algo": "asm"}))
learner.run_episode(copy_records=False)  # compiles (or loads the cache)
grow, ensure_room = 0.0, learner.state.ensure_room
def timed(*args):
    global grow
    start = time.perf_counter(); ensure_room(*args); grow += time.perf_counter() - start
learner.state.ensure_room = timed
start, steps = time.process_time(), 0
for _ in range(episodes):
    steps += len(learner.run_episode(copy_records=False).records)
print(json.dumps({"cpu": (time.process_time() - start) / steps * 1e9,
                  "grow": grow / steps * 1e9}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    rows: dict[str, list[dict]] = {"on": [], "off": []}
    for r in range(args.rounds):
        for mode in (("on", "off") if r % 2 == 0 else ("off", "on")):
            out = subprocess.run([sys.executable, "-c", ONE, str(args.episodes), mode],
                                 check=True, capture_output=True, text=True).stdout
            rows[mode].append(json.loads(out))
            print(f"round {r} populate {mode:<3} {rows[mode][-1]['cpu']:6.1f} ns/step CPU, "
                  f"growing {rows[mode][-1]['grow']:5.1f}", flush=True)
        time.sleep(0.5)
    print(f"medians of {args.rounds} rounds, asm, paper preset, {args.episodes} episodes:")
    for mode, got in rows.items():
        print(f"  populate {mode:<3} {statistics.median(g['cpu'] for g in got):6.1f} ns/step CPU, "
              f"growing {statistics.median(g['grow'] for g in got):5.1f} ns/step")


if __name__ == "__main__":
    main()
