"""Does the README's first promise hold on every world tried?

    python benchmarks/readme_promise.py                       # the default pair and five fresh ones
    python benchmarks/readme_promise.py --pairs 0:0 --within 0.02
    python benchmarks/readme_promise.py --json promise.json   # the rows, for a script

Runs the README's main command, `asmq run --algo asm-bootstrap --episodes 300`, once per
(seed:world) pair (`--seed S --set dataset_seed=W`, everything else the command's
defaults: the paper preset, a greedy episode after every 10 learning ones), reads each
recording and checks the README's sentence: every task done in each of the run's last
learning episodes (`--tail`, default 30: the last 10 %) and in its last greedy episode, and
that greedy episode's length within `--within` (default 0.05, the README's bound) of T*. It
prints one row per pair and "holds on K of N", and exits 1 unless it holds on all of them, so
the next change that breaks the promise shows.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT = "0:0"
WITHIN = 0.05  # the README's bound on the last greedy episode: steps <= (1 + WITHIN) x T*
FRESH = ["5:5", "7:11", "13:3", "21:8", "42:17"]  # not the tuning pairs s:s, s = 0-4
COMMAND = ["asmq", "run", "--algo", "asm-bootstrap", "--episodes", "300"]


def run_pair(seed: int, world: int, out: Path) -> dict:
    from asmq.services.recording.reader import read_recording

    run_id = f"promise-{seed}-{world}"
    cmd = [*COMMAND, "--seed", str(seed), "--set", f"dataset_seed={world}", "--run", run_id,
           "--out", str(out), "--quiet"]
    started = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}): "
                         f"{(done.stderr or done.stdout).strip()[-400:]}")
    rec = read_recording(sorted(out.glob(f"{run_id}*.mcap")))
    tasks = len(rec.dataset()["tasks"])
    learning = sorted((s for s in rec.scores if not s.greedy), key=lambda s: s.episode)
    greedy = sorted((s for s in rec.scores if s.greedy), key=lambda s: s.episode)
    t_star = learning[0].optimal_steps
    finished = [s for s in greedy if s.tasks_completed >= tasks]
    return {"pair": f"{seed}:{world}", "wall_s": wall, "tasks": tasks, "T*": t_star,
            "learning": len(learning), "greedy": len(greedy),
            "learning_tasks": [s.tasks_completed for s in learning],
            "last_greedy_tasks": greedy[-1].tasks_completed if greedy else 0,
            "last_greedy_ratio": greedy[-1].total_steps / t_star if finished and
            greedy[-1].tasks_completed >= tasks else None,
            "best_greedy_ratio": min(s.total_steps / t_star for s in finished)
            if finished else None}


def judge(row: dict, tail: int, within: float) -> dict:
    row = dict(row)
    learning = row.pop("learning_tasks")
    row["tail_min_tasks"] = min(learning[-tail:])
    short = [e for e, tasks in enumerate(learning) if tasks < row["tasks"]]
    row["all_from"] = short[-1] + 1 if short else 0  # every learning episode from here on
    row["all_tasks"] = row["tail_min_tasks"] >= row["tasks"] and \
        row["last_greedy_tasks"] >= row["tasks"]
    ratio = row["last_greedy_ratio"]
    row["holds"] = bool(row["all_tasks"] and ratio is not None and ratio <= 1 + within + 1e-12)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", nargs="*", default=[DEFAULT, *FRESH], metavar="SEED:WORLD")
    parser.add_argument("--tail", type=int, default=30,
                        help="the last learning episodes that must all finish every task")
    parser.add_argument("--within", type=float, default=WITHIN,
                        help="the last greedy episode's bound: steps <= (1 + within) x T*")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="asmq-promise-") as tmp:
        for pair in args.pairs:
            seed, world = (int(part) for part in pair.split(":"))
            rows.append(judge(run_pair(seed, world, Path(tmp)), args.tail, args.within))
    print(f"{' '.join(COMMAND)} --seed S --set dataset_seed=W; promise: every task in the last "
          f"{args.tail} learning episodes and the last greedy one, which is <= "
          f"{1 + args.within:.3f} x T*")
    print(f"{'pair':>6} {'T*':>5} {'min tasks, last ' + str(args.tail):>20} {'last greedy':>12} "
          f"{'steps/T*':>9} {'best':>6} {'all from':>9} {'wall s':>7}  holds")
    for r in rows:
        ratio = "-" if r["last_greedy_ratio"] is None else f"{r['last_greedy_ratio']:.3f}"
        best = "-" if r["best_greedy_ratio"] is None else f"{r['best_greedy_ratio']:.3f}"
        print(f"{r['pair']:>6} {r['T*']:>5} {r['tail_min_tasks']:>16}/{r['tasks']:<3} "
              f"{r['last_greedy_tasks']:>9}/{r['tasks']:<2} {ratio:>9} {best:>6} "
              f"{r['all_from']:>9} "
              f"{r['wall_s']:>7.1f}  {'yes' if r['holds'] else 'NO'}")
    held = sum(r["holds"] for r in rows)
    ratios = [r["last_greedy_ratio"] for r in rows if r["last_greedy_ratio"] is not None]
    if ratios:
        print(f"last greedy steps/T*: {min(ratios):.3f}-{max(ratios):.3f}; every learning "
              f"episode does every task from episode {max(r['all_from'] for r in rows)} on "
              f"(the latest of the pairs)")
    print(f"holds on {held} of {len(rows)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    sys.exit(0 if held == len(rows) else 1)


if __name__ == "__main__":
    main()
