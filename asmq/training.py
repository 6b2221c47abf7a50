"""`asmq.train(config)`: run a learner episode by episode.

Each episode yields its step records (`asmq.records.STEP_DTYPE`) and the learner's own
summary; scoring against the oracle is separate (`asmq.score`), because in the services
the evaluator does it in another process. Which learner runs is `config.learner.algo`,
looked up in the registry (`asmq.learners`).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Iterator

from asmq.config import RunConfig
from asmq.dataset import Dataset
from asmq.errors import ConfigError
from asmq.learners import get_learner
from asmq.learners.base import EpisodeResult, Learner, LearnerSummary, greedy_seed

__all__ = ["EpisodeResult", "Learner", "LearnerSummary", "greedy_seed", "make_learner", "train"]


def make_learner(config, dataset=None):
    """The learner of `config.learner.algo`, built for `config` (and `dataset`, or the
    config's own). Raises `asmq.config.ConfigError` when its extra is not installed."""
    spec = get_learner(config.learner.algo)
    if spec.needs and importlib.util.find_spec(spec.needs) is None:
        raise ConfigError(f"learner.algo {spec.name} needs {spec.needs}: "
                          f"pip install 'asmq[{spec.extra}]'")
    module, _, attribute = spec.factory.partition(":")
    return getattr(importlib.import_module(module), attribute)(config, dataset, **spec.options)


def train(config: RunConfig, dataset: Dataset | None = None) -> Iterator[EpisodeResult]:
    """Yield one `EpisodeResult` per episode, `config.episodes` of them."""
    learner = make_learner(config, dataset)
    for _ in range(config.episodes):
        yield learner.run_episode()
