"""What every learner is: the interface the trainer service, checkpoints and `asmq train`
rely on, so none of them needs to know which learner it holds.

A learner runs an episode block by block (`start_episode`, `run_block`, `finish_episode`),
filling `asmq.records.STEP_DTYPE` rows, and hands its whole state to checkpoints as named
numpy arrays (`state_arrays` / `load_state_arrays`), so a resumed run continues exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

GREEDY_STREAM = 0x5851F42D4C957F2D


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


class Learner:
    """The interface; subclasses implement everything but `run_episode`.

    Attributes: `config` (asmq.config.RunConfig), `dataset` (asmq.dataset.Dataset),
    `episode` (learning episodes finished)."""

    config: object
    dataset: object
    episode: int

    def start_episode(self, greedy: bool = False) -> None:
        """Begin a learning episode, or a frozen greedy one (no exploration, no learning,
        tie-breaks from `greedy_seed`)."""
        raise NotImplementedError

    @property
    def episode_done(self) -> bool:
        raise NotImplementedError

    def run_block(self, limit: int, out: np.ndarray | None = None) -> np.ndarray:
        """At most `limit` more steps of the open episode, as records (a view of `out`, or
        of an internal buffer that the next call overwrites)."""
        raise NotImplementedError

    def finish_episode(self) -> LearnerSummary:
        raise NotImplementedError

    @property
    def history_nodes(self) -> int:
        """States the learner has stored (0 for a learner without a history tree)."""
        return 0

    def prepare(self) -> None:
        """Load (or, once per environment, compile) the code the episodes run, so the first
        episode's time is the episode's. Changes no state."""

    def write_ahead(self, episodes: int = 1) -> None:
        """Make ready the memory that the next `episodes` episodes may grow into, if the
        learner grows (the history tree does): safe on another thread while an episode
        runs, so that a caller with a core to spare keeps the page faults of new memory
        off the loop."""

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The whole learner state between episodes, as named arrays (for checkpoints)."""
        raise NotImplementedError

    def load_state_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Continue from `state_arrays()` of a learner built with the same config."""
        raise NotImplementedError

    def run_episode(self, copy_records: bool = True, greedy: bool = False,
                    out: np.ndarray | None = None) -> EpisodeResult:
        """One episode. With `copy_records=False` the records are a view of a buffer that
        the next episode overwrites (no copy: for consumers that are done with them before
        asking for the next episode), or of `out` (records of `max_steps` rows) if given."""
        self.start_episode(greedy)
        records = self.run_block(self.config.env.max_steps, out)
        if copy_records:
            records = records.copy()
        summary = self.finish_episode()
        return EpisodeResult(summary.episode, records, summary)
