"""A run's numbers in a notebook: its episodes and steps as tables (docs/notebooks.md).

    python examples/analyse_run.py [recordings/RUN.mcap]    (default: the sample recording)

Each block below is a notebook cell. The tables are Arrow tables: with pandas installed
they become data frames (`.to_pandas()`, done below when it is there), polars takes them as
they are (`polars.from_arrow(table)`), and pyarrow alone does the same sums (the `else`s).
"""

from __future__ import annotations

import sys

import pyarrow.compute as pc

import asmq

try:
    import pandas as pd
except ImportError:
    pd = None

# -- open the run: every segment of it, read once; the steps wait until asked for ---------
path = sys.argv[1] if len(sys.argv) > 1 else "recordings/sample.mcap"
run = asmq.open(path)
print(run)
print("learner:", {k: run.config["learner"][k] for k in ("algo", "alpha", "exploit")},
      "tasks:", run.config["farm"]["tasks"])

# -- the episodes: one row per finished episode, the learner's summary and its score -------
episodes = run.episodes
print(f"{episodes.num_rows} episodes, columns: {', '.join(episodes.column_names)}")

# -- how learning went: per tenth of the run, the mean score, length and tasks done --------
tenth = max(1, run.config["episodes"] // 10)
if pd is not None:
    df = episodes.to_pandas()
    learning = df[~df.greedy]
    print(learning.groupby(learning.episode // tenth * tenth)[
        ["total_score", "total_steps", "tasks_completed", "optimal_steps"]].mean().round(1))
    # learning against greedy episodes: the average step score, and how often every task
    print(df.groupby("greedy")[["average_score", "all_tasks"]].mean().round(3))
else:
    learning = episodes.filter(pc.invert(episodes["greedy"]))
    learning = learning.append_column(
        "part", pc.multiply(pc.divide(learning["episode"], tenth), tenth))
    print(learning.group_by("part").aggregate(
        [("total_score", "mean"), ("total_steps", "mean"), ("tasks_completed", "mean"),
         ("optimal_steps", "mean")]).sort_by("part").to_pylist())
    print(episodes.group_by("greedy").aggregate(
        [("average_score", "mean"), ("all_tasks", "mean")]).to_pylist())

# -- the first episode that finished every task, step by step -----------------------------
done = episodes.filter(episodes["all_tasks"])
if done.num_rows == 0:
    sys.exit("no episode finished every task (a longer run does)")
first = done.slice(0, 1).to_pylist()[0]
kind = "greedy episode" if first["greedy"] else "episode"
steps = run.steps(episodes=first["episode"], greedy=first["greedy"])
optimal = pc.sum(pc.equal(steps["score"], 1)).as_py()
print(f"{kind} {first['episode']}: every task in {steps.num_rows} steps (T* "
      f"{first['optimal_steps']}), {optimal} of them optimal, score {first['total_score']}")
assert pc.sum(steps["score"]).as_py() == first["total_score"]  # E(s, a), step by step
# where the steps off the optimal path went: per task, the steps that scored -1 or worse
off = steps.filter(pc.less(steps["score"], 1))
if pd is not None:
    print(off.to_pandas().groupby("task").size().rename("steps off the optimal path"))
else:
    print(sorted(off.group_by("task").aggregate([("step", "count")]).to_pylist(),
                 key=lambda row: row["task"]))
