"""`asmq.train(config)`: run a learner episode by episode.

Each episode yields its step records (`asmq.records.STEP_DTYPE`) and the learner's own
summary; scoring against the oracle is separate (`asmq.score`), because in the services
the evaluator does it in another process. Which learner runs is `config.learner.algo`,
looked up in the registry (`asmq.learners`).
"""

from __future__ import annotations

from collections.abc import Iterator

from asmq.config import RunConfig
from asmq.dataset import Dataset
from asmq.learners import make_learner
from asmq.learners.base import EpisodeResult, Learner, LearnerSummary, greedy_seed

__all__ = ["EpisodeResult", "Learner", "LearnerSummary", "greedy_seed", "make_learner", "train"]


def train(config: RunConfig, dataset: Dataset | None = None) -> Iterator[EpisodeResult]:
    """Yield one `EpisodeResult` per episode, `config.episodes` of them."""
    learner = make_learner(config, dataset)
    for _ in range(config.episodes):
        yield learner.run_episode()
