"""`asmq.train(config)`: run the compiled learner episode by episode.

Each episode yields its step records (`asmq.records.STEP_DTYPE`) and the learner's own
summary; scoring against the oracle is separate (`asmq.score`), because in the services
the evaluator does it in another process.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from asmq.config import RunConfig
from asmq.dataset import Dataset, generate_dataset
from asmq.env import PlantProtectionEnv
from asmq.fast import ALGO_CODES, run_episode
from asmq.records import empty_records
from asmq.rng import new_state
from asmq.tree import LearnerState


@dataclass(frozen=True)
class LearnerSummary:
    """What the learner knows about its own episode (no oracle involved)."""

    episode: int
    total_steps: int
    total_reward: int
    tasks_completed: int
    crashes: int
    guided_steps: int
    random_steps: int
    history_nodes: int
    terminated: bool
    wall_seconds: float


@dataclass(frozen=True)
class EpisodeResult:
    episode: int
    records: np.ndarray
    summary: LearnerSummary


class Trainer:
    """The compiled learner with its state, advanced one episode at a time."""

    def __init__(self, config: RunConfig, dataset: Dataset | None = None):
        self.config = config
        self.dataset = dataset if dataset is not None else generate_dataset(config)
        # Validates that every task can be done on one charge.
        PlantProtectionEnv(
            self.dataset.tasks,
            self.dataset.battery_actions,
            self.dataset.reserve_actions,
            config.env.max_steps,
        )
        self.forward, self.right, self.need = self.dataset.arrays()
        self.state = LearnerState(len(self.dataset.tasks), self.dataset.battery_actions)
        self.rng = new_state(config.seed)
        self.episode = 0
        self._records = empty_records(config.env.max_steps)

    def run_episode(self, copy_records: bool = True) -> EpisodeResult:
        """One learning episode. With `copy_records=False` the records are a view of a
        buffer that the next episode overwrites (no copy: for consumers that are done with
        them before asking for the next episode)."""
        cfg, st = self.config, self.state
        max_steps = cfg.env.max_steps
        st.ensure_room(2 * max_steps + len(self.forward) + 2, max_steps + 1)
        started = time.perf_counter()
        steps, total_reward, tasks, crashes = run_episode(
            st.counters,
            st.parent,
            st.symbol,
            st.first_child,
            st.next_sibling,
            st.q,
            st.keys,
            st.visited,
            st.order,
            st.marker_chain,
            st.ene_count,
            st.ene_sum,
            st.pos_map,
            st.pos_count,
            st.pos_sum,
            self.forward,
            self.right,
            self.need,
            self.dataset.battery_actions,
            self.dataset.reserve_actions,
            max_steps,
            ALGO_CODES[cfg.learner.algo],
            cfg.learner.similarity == "sampled",
            cfg.learner.match_limit,
            cfg.learner.alpha,
            cfg.learner.exploit,
            self.rng,
            self.episode,
            self._records,
        )
        wall = time.perf_counter() - started
        records = self._records[:steps]
        if copy_records:
            records = records.copy()
        summary = LearnerSummary(
            episode=self.episode,
            total_steps=int(steps),
            total_reward=int(total_reward),
            tasks_completed=int(tasks),
            crashes=int(crashes),
            guided_steps=int(records["guided"].sum()),
            random_steps=int(records["random"].sum()),
            history_nodes=st.n_nodes,
            terminated=int(tasks) == len(self.forward),
            wall_seconds=wall,
        )
        self.episode += 1
        return EpisodeResult(self.episode - 1, records, summary)


def train(config: RunConfig, dataset: Dataset | None = None) -> Iterator[EpisodeResult]:
    """Yield one `EpisodeResult` per episode, `config.episodes` of them."""
    trainer = Trainer(config, dataset)
    for _ in range(config.episodes):
        yield trainer.run_episode()
