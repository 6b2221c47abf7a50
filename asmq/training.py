"""`asmq.train(config)`: run a learner episode by episode.

Each episode yields its step records (`asmq.records.STEP_DTYPE`) and the learner's own
summary; scoring against the oracle is separate (`asmq.score`), because in the services
the evaluator does it in another process. Which learner runs is `config.learner.algo`,
looked up in the registry (`asmq.learners`). `ScoringThread` scores a learner's episodes
on a second core while the loop runs on, as `asmq train` does.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

from asmq.config import RunConfig
from asmq.dataset import Dataset
from asmq.errors import ConfigError
from asmq.learners import get_learner
from asmq.learners.base import EpisodeResult, Learner, LearnerSummary, greedy_seed
from asmq.metrics import EpisodeScore, Scorer
from asmq.records import empty_records

__all__ = ["EpisodeResult", "Learner", "LearnerSummary", "ScoringThread", "greedy_seed",
           "make_learner", "train"]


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


class ScoringThread:
    """Scores a learner's episodes on a second thread while the loop runs the next ones.

    The loop and the scorer are compiled code that lets go of the GIL, so on two cores
    scoring costs the loop almost nothing. Episodes go over in batches of `batch` (one
    hand-over per batch, not per episode: each costs tens of µs), at most `lag` batches
    behind; the same thread makes ready the memory the learner will grow into
    (`Learner.write_ahead`). The records live in buffers from `buffer()`, taken in turn,
    none reused before its episode is scored:

        with ScoringThread(learner, scorer) as scoring:
            for _ in range(episodes):
                result = learner.run_episode(copy_records=False, out=scoring.buffer())
                for result, score in scoring.add(result): ...
            for result, score in scoring.drain(): ...
    """

    def __init__(self, learner: Learner, scorer: Scorer, batch: int = 4, lag: int = 2):
        self.learner, self.scorer = learner, scorer
        self.batch, self.lag = batch, lag
        rows = learner.config.env.max_steps
        self._buffers = [empty_records(rows) for _ in range((lag + 1) * batch)]
        self._taken = 0
        self._batch: list[EpisodeResult] = []
        self._pending: deque = deque()  # futures of [(result, score)], oldest first
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="asmq-score")
        self._pending.append(self._thread.submit(self._score, []))  # memory for the first ones

    def buffer(self):
        """The records buffer for the next episode."""
        out = self._buffers[self._taken % len(self._buffers)]
        self._taken += 1
        return out

    def add(self, result: EpisodeResult) -> list[tuple[EpisodeResult, EpisodeScore]]:
        """Hand over an episode run into `buffer()`; returns the episodes scored by now
        that have not been returned, oldest first."""
        self._batch.append(result)
        if len(self._batch) < self.batch:
            return []
        self._submit()
        return self._collect(self.lag)

    def drain(self) -> list[tuple[EpisodeResult, EpisodeScore]]:
        """Every episode handed over and not yet returned, scored, oldest first."""
        if self._batch:
            self._submit()
        return self._collect(0)

    def _collect(self, keep: int) -> list[tuple[EpisodeResult, EpisodeScore]]:
        done = []
        while len(self._pending) > keep:
            done += self._pending[0].result()  # waited for before it leaves the queue
            self._pending.popleft()
        return done

    def _submit(self) -> None:
        batch, self._batch = self._batch, []
        self._pending.append(self._thread.submit(self._score, batch))

    def _score(self, batch: list[EpisodeResult]) -> list[tuple[EpisodeResult, EpisodeScore]]:
        done = [(r, self.scorer.score_episode(r.records, masks=False)) for r in batch]
        self.learner.write_ahead((self.lag + 1) * self.batch)
        return done

    def __enter__(self) -> ScoringThread:
        return self

    def __exit__(self, *exc) -> None:
        self._thread.shutdown(wait=True, cancel_futures=True)
