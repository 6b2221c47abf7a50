"""Episode metrics of docs/spec.md §3 (paper Definitions 9-11, §5.2), from step records.

Only the evaluator side uses this: it needs the physical state, which the learners never see.

An episode is judged by its steps against T* (steps - T*, steps / T*), its tasks and its
average score, never by its total score against T* (TS is unbounded: a useless e and the way
out again score more than they cost). Per task: the steps spent on task k against C*_k,
the fewest actions that finish task k alone from its base point on a fresh battery. The
*frontier* is the first task that the episode does not finish within
`TASK_BUDGET_FACTOR` x C*_k steps: where a greedy policy stops knowing its way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from asmq.dataset import Dataset
from asmq.oracle import OracleTables, score_block, score_taken, tally_tasks

# A task done in more than this many times its own C* marks the frontier. An optimal episode
# spends at most C*_k + 1 + (the way out again) <= 2 C*_k on a task, recharge included.
TASK_BUDGET_FACTOR = 3


@dataclass(frozen=True)
class EpisodeScore:
    episode: int
    total_score: int
    total_steps: int
    average_score: float  # TS / steps; meaningful only when TS > 0
    tasks_completed: int
    crashes: int
    optimal_steps: int  # T* = C*(start)
    step_scores: np.ndarray  # E(s, a) per step, int16
    optimal_mask: np.ndarray | None  # Π* per step as a bitmask over the six actions
    task_steps: np.ndarray  # steps spent on each task the episode reached
    task_optimal: np.ndarray  # C*_k of those tasks
    frontier_task: int | None  # the first task not done within its budget; None: none

    @property
    def all_done(self) -> bool:
        return self.tasks_completed == len(self.task_optimal) and self.total_steps > 0

    @property
    def steps_over_optimal(self) -> int | None:
        """steps - T*, or None when some task was not done (then it compares nothing)."""
        return self.total_steps - self.optimal_steps if self.all_done else None

    @property
    def steps_ratio(self) -> float | None:
        """steps / T* (1.0: an optimal episode), or None when some task was not done."""
        return self.total_steps / self.optimal_steps if self.all_done else None

    def as_dict(self, per_task: bool = False) -> dict:
        out = {
            "episode": self.episode,
            "total_steps": self.total_steps,
            "total_score": self.total_score,
            "average_score": self.average_score,
            "tasks_completed": self.tasks_completed,
            "crashes": self.crashes,
            "optimal_steps": self.optimal_steps,
            "steps_over_optimal": self.steps_over_optimal,
            "steps_ratio": self.steps_ratio,
            "frontier_task": self.frontier_task,
        }
        if per_task:
            out["task_steps"] = self.task_steps.tolist()
            out["task_optimal"] = self.task_optimal.tolist()
        return out


# The fields the oracle needs per step: the physical state before the action, and the action.
SCORED_COLUMNS = ("task", "y", "x", "sprays", "used", "action")


def describe_step(columns, i: int) -> str:
    """Step i's state and action, for an error line: 'task 3, y 0, ..., action 5'."""
    return ", ".join(f"{name} {int(columns[name][i])}" for name in SCORED_COLUMNS)


class Scorer:
    """The oracle's tables for one dataset, reused for every episode."""

    def __init__(self, tasks, battery_actions: int, reserve_actions: int):
        self.tables = OracleTables(tasks, battery_actions, reserve_actions)
        self.optimal_episode_steps = self.tables.optimal_steps((0, 0, 0, 0, 0))
        self.task_optimal = np.array(
            [OracleTables([task], battery_actions, reserve_actions).optimal_steps((0, 0, 0, 0, 0))
             for task in self.tables.tasks],
            dtype=np.int64,
        )

    def tally(self, columns, counts: np.ndarray) -> tuple[int, int]:
        """Add the steps per task index of some steps (the columns task, completed and
        crashed: step records, or a block's) into `counts`, in one compiled pass; returns
        their (tasks completed, crashes). Summed over an episode's blocks, `counts` is what
        `judge_tasks` takes."""
        done, crashes = tally_tasks(columns["task"], columns["completed"], columns["crashed"],
                                    counts)
        return int(done), int(crashes)

    def new_counts(self) -> np.ndarray:
        return np.zeros(len(self.task_optimal), dtype=np.int64)

    def judge_tasks(self, counts: np.ndarray, done: int) -> tuple[np.ndarray, np.ndarray,
                                                                 int | None]:
        """(steps per task reached, C*_k of those tasks, the frontier task or None) from an
        episode's steps per task and its number of tasks done."""
        n_tasks = len(self.task_optimal)
        reached = min(done + 1, n_tasks) if counts.sum() else 0
        steps = counts[:reached]
        optimal = self.task_optimal[:reached]
        over = np.nonzero(steps > TASK_BUDGET_FACTOR * optimal)[0]
        frontier = int(over[0]) if len(over) else None
        if frontier is None and done < n_tasks and reached:
            frontier = done  # the task the episode ended in, unfinished
        return steps, optimal, frontier

    @classmethod
    def for_dataset(cls, dataset: Dataset) -> Scorer:
        return cls(dataset.tasks, dataset.battery_actions, dataset.reserve_actions)

    def score_columns(self, columns) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(E, Π* bitmask, C*) per step from the columns task, y, x, sprays, used and action
        (a mapping of arrays: step records, or a block's decoded columns), in one compiled
        call per block (`asmq.oracle.score_block`, tens of ns a step). ValueError for a
        step that cannot happen in this world."""
        t = self.tables
        # As they come (the record fields are strided int16 views): score_block reads each
        # value as int64 itself, so no column is copied.
        physical = [np.asarray(columns[name]) for name in SCORED_COLUMNS]
        n = len(physical[-1])
        scores = np.empty(n, dtype=np.int16)
        optimal = np.empty(n, dtype=np.uint8)
        remaining = np.empty(n, dtype=np.int64)
        bad = score_block(t.at_field, t.fresh, t.forward, t.right, t.need, t.battery,
                          t.reserve, *physical, scores, optimal, remaining)
        if bad >= 0:
            raise _impossible(columns, bad)
        return scores, optimal, remaining

    def score_taken(self, columns, counts: np.ndarray) -> tuple[np.ndarray, int, int, int]:
        """(E per step, its total, tasks completed, crashes) of some steps (the columns of
        `score_columns`, completed and crashed), their steps per task added into
        `counts`: one compiled pass (`asmq.oracle.score_taken`), what a training loop
        needs. ValueError for a step that cannot happen in this world."""
        t = self.tables
        physical = [np.asarray(columns[name]) for name in SCORED_COLUMNS]
        scores = np.empty(len(physical[-1]), dtype=np.int16)
        bad, total, done, crashes = score_taken(
            t.at_field, t.fresh, t.forward, t.right, t.need, t.battery, t.reserve, *physical,
            columns["completed"], columns["crashed"], scores, counts)
        if bad >= 0:
            raise _impossible(columns, bad)
        return scores, int(total), int(done), int(crashes)

    def score_records(self, records: np.ndarray):
        """(E per step, Π* bitmask per step) for any step records."""
        scores, optimal, _ = self.score_columns(records)
        return scores, optimal

    def score_episode(self, records: np.ndarray, masks: bool = True) -> EpisodeScore:
        """One episode judged (docs/spec.md §3). Without `masks` (what a training loop needs: the
        totals), `optimal_mask` is None and scoring is one pass of two lookups a step
        (`score_taken`)."""
        steps = len(records)
        if steps and records["episode"][0] != records["episode"][-1]:
            raise ValueError("score_episode takes the records of one episode")
        counts = self.new_counts()
        if masks:
            scores, optimal, _ = self.score_columns(records)
            total = int(scores.sum(dtype=np.int64))
            done, crashes = self.tally(records, counts)
        else:
            scores, total, done, crashes = self.score_taken(records, counts)
            optimal = None
        task_steps, task_optimal, frontier = self.judge_tasks(counts, done)
        return EpisodeScore(
            episode=int(records["episode"][0]) if steps else 0,
            total_score=total,
            total_steps=steps,
            average_score=total / steps if steps else 0.0,
            tasks_completed=done,
            crashes=crashes,
            optimal_steps=self.optimal_episode_steps,
            step_scores=scores,
            optimal_mask=optimal,
            task_steps=task_steps,
            task_optimal=task_optimal,
            frontier_task=frontier,
        )


def _impossible(columns, i: int) -> ValueError:
    return ValueError(f"step {i} of the block cannot happen in this world "
                      f"({describe_step(columns, i)})")


def score(tasks, records: np.ndarray, battery_actions: int = 180, reserve_actions: int = 8):
    """Evaluate one episode's records (docs/spec.md §3). `tasks` may be a `Dataset`."""
    if isinstance(tasks, Dataset):
        battery_actions, reserve_actions = tasks.battery_actions, tasks.reserve_actions
        tasks = tasks.tasks
    return Scorer(tasks, battery_actions, reserve_actions).score_episode(records)
