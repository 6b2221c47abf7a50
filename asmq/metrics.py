"""Episode metrics of SPEC §3 (paper Definitions 9-11, §5.2), from step records.

Only the evaluator side uses this: it needs the physical state, which the learners never see.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from asmq.dataset import Dataset
from asmq.oracle import OracleTables, score_block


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
    optimal_mask: np.ndarray  # Π* per step as a bitmask over the six actions

    def as_dict(self) -> dict:
        return {
            "episode": self.episode,
            "total_steps": self.total_steps,
            "total_score": self.total_score,
            "average_score": self.average_score,
            "tasks_completed": self.tasks_completed,
            "crashes": self.crashes,
            "optimal_steps": self.optimal_steps,
        }


# The fields the oracle needs per step: the physical state before the action, and the action.
SCORED_COLUMNS = ("task", "y", "x", "sprays", "used", "action")


class Scorer:
    """The oracle's tables for one dataset, reused for every episode."""

    def __init__(self, tasks, battery_actions: int, reserve_actions: int):
        self.tables = OracleTables(tasks, battery_actions, reserve_actions)
        self.optimal_episode_steps = self.tables.optimal_steps((0, 0, 0, 0, 0))

    @classmethod
    def for_dataset(cls, dataset: Dataset) -> Scorer:
        return cls(dataset.tasks, dataset.battery_actions, dataset.reserve_actions)

    def score_columns(self, columns) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(E, Π* bitmask, C*) per step from the columns task, y, x, sprays, used and action
        (a mapping of arrays: step records, or a block's decoded columns), in one compiled
        call per block (`asmq.oracle.score_block`, tens of ns a step)."""
        t = self.tables
        physical = [np.asarray(columns[name], dtype=np.int64) for name in SCORED_COLUMNS]
        n = len(physical[-1])
        scores = np.empty(n, dtype=np.int16)
        optimal = np.empty(n, dtype=np.uint8)
        remaining = np.empty(n, dtype=np.int64)
        score_block(t.at_field, t.fresh, t.forward, t.right, t.need, t.battery, t.reserve,
                    *physical, scores, optimal, remaining)
        return scores, optimal, remaining

    def score_records(self, records: np.ndarray):
        """(E per step, Π* bitmask per step) for any step records."""
        scores, optimal, _ = self.score_columns(records)
        return scores, optimal

    def score_episode(self, records: np.ndarray) -> EpisodeScore:
        if len(records) and records["episode"].min() != records["episode"].max():
            raise ValueError("score_episode takes the records of one episode")
        scores, optimal = self.score_records(records)
        total = int(scores.sum(dtype=np.int64))
        steps = len(records)
        done = records["completed"].sum() if steps else 0
        return EpisodeScore(
            episode=int(records["episode"][0]) if steps else 0,
            total_score=total,
            total_steps=steps,
            average_score=total / steps if steps else 0.0,
            tasks_completed=int(done),
            crashes=int(records["crashed"].sum()) if steps else 0,
            optimal_steps=self.optimal_episode_steps,
            step_scores=scores,
            optimal_mask=optimal,
        )


def score(tasks, records: np.ndarray, battery_actions: int = 180, reserve_actions: int = 8):
    """Evaluate one episode's records (SPEC §3). `tasks` may be a `Dataset`."""
    if isinstance(tasks, Dataset):
        battery_actions, reserve_actions = tasks.battery_actions, tasks.reserve_actions
        tasks = tasks.tasks
    return Scorer(tasks, battery_actions, reserve_actions).score_episode(records)
