"""`asmq.train(config)`: run the compiled learner episode by episode.

Each episode yields its step records (`asmq.records.STEP_DTYPE`) and the learner's own
summary; scoring against the oracle is separate (`asmq.score`), because in the services
the evaluator does it in another process. `Trainer` also runs an episode block by block
(`start_episode`, `run_block`, `finish_episode`), which is how the trainer service
publishes steps while an episode is still running.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from asmq import fast
from asmq.config import ConfigError, RunConfig
from asmq.dataset import Dataset, generate_dataset
from asmq.env import PlantProtectionEnv
from asmq.fast import ALGO_CODES, EP_FIELDS, NODE, REWARD, STEPS, K, run_steps
from asmq.records import empty_records
from asmq.rng import new_state
from asmq.tree import LearnerState

GREEDY_STREAM = 0x5851F42D4C957F2D


def reading_array(learner) -> np.ndarray:
    """The learner's readings and extensions as `run_steps` takes them."""
    return np.array(
        [
            learner.step_two == "all",
            learner.exploration == "per-choice",
            learner.untried == "t2",
            learner.gamma,
            learner.step_cost,
            learner.greedy_task_budget,
        ],
        dtype=np.float64,
    )


def greedy_seed(seed: int, episode: int) -> int:
    """A greedy episode's own random stream (tie-breaks only), apart from the learner's."""
    return (seed ^ GREEDY_STREAM) + 7919 * (episode + 1)


@dataclass(frozen=True)
class LearnerSummary:
    """What the learner knows about its own episode (no oracle involved)."""

    episode: int
    greedy: bool
    total_steps: int
    total_reward: int
    tasks_completed: int
    crashes: int
    guided_steps: int
    random_steps: int
    history_nodes: int
    terminated: bool
    wall_seconds: float
    stopped: bool = False  # a greedy episode stopped by `learner.greedy_task_budget`


@dataclass(frozen=True)
class EpisodeResult:
    episode: int
    records: np.ndarray
    summary: LearnerSummary


class WholeEpisodes:
    """`run_episode` for any trainer with `start_episode`, `run_block` and
    `finish_episode` (the compiled learners and `asmq.drqn.DRQNTrainer`)."""

    def run_episode(self, copy_records: bool = True, greedy: bool = False) -> EpisodeResult:
        """One episode. With `copy_records=False` the records are a view of a buffer that
        the next episode overwrites (no copy: for consumers that are done with them before
        asking for the next episode)."""
        self.start_episode(greedy)
        records = self.run_block(self.config.env.max_steps)
        if copy_records:
            records = records.copy()
        summary = self.finish_episode()
        return EpisodeResult(summary.episode, records, summary)


class Trainer(WholeEpisodes):
    """The compiled learner with its state, advanced one episode (or block) at a time."""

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
        self.world = self.dataset.arrays()
        self.state = LearnerState(len(self.dataset.tasks), self.dataset.battery_actions)
        self.rng = new_state(config.seed)
        self.episode = 0  # learning episodes finished
        self.ep = np.zeros(len(EP_FIELDS), dtype=np.int64)
        self.greedy = False
        self._episode_rng = self.rng
        self._records = empty_records(config.env.max_steps)
        self._guided = self._random = 0
        self._wall = 0.0
        self._open = False
        self._reading = reading_array(config.learner)

    # -- block by block ----------------------------------------------------------------
    def start_episode(self, greedy: bool = False) -> None:
        """Begin a learning episode, or a frozen greedy one (no exploration, no learning)."""
        max_steps = self.config.env.max_steps
        self.state.ensure_room(2 * max_steps + len(self.world[0]) + 2, max_steps + 1)
        self.ep[:] = 0
        self.ep[NODE] = 0
        self.greedy = greedy
        self._episode_rng = (
            new_state(greedy_seed(self.config.seed, self.episode)) if greedy else self.rng
        )
        self._guided = self._random = 0
        self._wall = 0.0
        self._open = True

    @property
    def episode_done(self) -> bool:
        finished = self.ep[K] >= len(self.world[0])
        capped = self.ep[STEPS] >= self.config.env.max_steps
        return bool(finished or capped or self.ep[fast.STOPPED])

    def run_block(self, limit: int, out: np.ndarray | None = None) -> np.ndarray:
        """Run at most `limit` more steps of the open episode; return their records (a view
        of `out`, or of an internal buffer that the next call overwrites)."""
        if not self._open:
            raise RuntimeError("start_episode() first")
        out = self._records if out is None else out
        cfg, st = self.config, self.state
        started = time.perf_counter()
        n = run_steps(
            st.tree_arrays(), st.index_arrays(), self.world,
            self.dataset.battery_actions, self.dataset.reserve_actions, cfg.env.max_steps,
            ALGO_CODES[cfg.learner.algo], cfg.learner.similarity == "sampled",
            cfg.learner.match_limit, cfg.learner.alpha, cfg.learner.exploit, self._reading,
            not self.greedy,
            self._episode_rng, self.episode, self.ep, min(limit, len(out)), out,
        )  # fmt: skip
        self._wall += time.perf_counter() - started
        block = out[:n]
        self._guided += int(block["guided"].sum())
        self._random += int(block["random"].sum())
        return block

    def finish_episode(self) -> LearnerSummary:
        summary = LearnerSummary(
            episode=self.episode,
            greedy=self.greedy,
            total_steps=int(self.ep[STEPS]),
            total_reward=int(self.ep[REWARD]),
            tasks_completed=int(self.ep[K]),
            crashes=int(self.ep[fast.CRASHES]),
            guided_steps=self._guided,
            random_steps=self._random,
            history_nodes=self.state.n_nodes,
            terminated=int(self.ep[K]) == len(self.world[0]),
            wall_seconds=self._wall,
            stopped=bool(self.ep[fast.STOPPED]),
        )
        if not self.greedy:
            self.episode += 1
        self._open = False
        return summary


def make_trainer(config: RunConfig, dataset: Dataset | None = None):
    """The trainer for `config.learner.algo`: `asmq.drqn.DRQNTrainer` for drqn (imported
    only then, so installs without torch never import it), `Trainer` otherwise."""
    if config.learner.algo == "drqn":
        try:
            from asmq.drqn import DRQNTrainer
        except ModuleNotFoundError as exc:
            if exc.name != "torch":
                raise
            raise ConfigError("learner.algo drqn needs PyTorch: pip install 'asmq[drqn]'") from None
        return DRQNTrainer(config, dataset)
    return Trainer(config, dataset)


def train(config: RunConfig, dataset: Dataset | None = None) -> Iterator[EpisodeResult]:
    """Yield one `EpisodeResult` per episode, `config.episodes` of them."""
    trainer = make_trainer(config, dataset)
    for _ in range(config.episodes):
        yield trainer.run_episode()
