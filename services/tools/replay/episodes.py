"""The per-episode curves: the evaluator's scores and the learner's summaries.

One row per episode on every timeline: `episode`, `step` (its first step) and
`episode_step` (`layout.episode_origin`), learning episodes under
`episodes/`, greedy ones under `greedy/`; with each learning episode's summary, the
greedy-choice probability that the run config's exploration schedule gives it
(`exploit_schedule`); and `episodes/all_tasks`, the task count as a line from the first
learning episode to the latest (the viewer labels only some multiples of 10 on a short
plot's axis: the line and its legend say where "every task" is). Rows are gathered and
sent in chunks.
"""

from __future__ import annotations

import numpy as np

import asmq.services.tools.replay.columns as col
from asmq.services.tools.replay.layout import (
    ALL_TASKS_SERIES,
    EXPLOIT_SERIES,
    GREEDY_SERIES,
    LEARNER_SERIES,
    SCORE_SERIES,
    episode_origin,
)

CHUNK_ROWS = 4096  # rows per chunk of each per-episode series


class EpisodeSeries:
    def __init__(self, rr_rec, base: str, stride: int, exploit=None, tasks: int = 0):
        self.rec = rr_rec
        self.exploit = exploit  # episode -> the greedy-choice probability (run config)
        self.tasks = tasks  # the `all_tasks` line's height (none when 0)
        self.latest: tuple[int, int] | None = None  # (learning episode, its first step)
        self.drawn_to = -1  # the latest episode the `all_tasks` line reaches
        self.base = base
        self.stride = stride
        # (subtree, entity) -> rows of (episode, first step, episode_step, value)
        self.pending: dict[tuple[str, str], list[tuple[int, int, int, float]]] = {}
        self.rows = 0
        self.episodes: set[int] = set()
        self.greedy_episodes = 0

    def _add(self, subtree: str, name: str, episode: int, greedy: bool, first: int,
             value: float) -> None:
        at = episode_origin(episode, greedy, self.stride)
        rows = self.pending.setdefault((subtree, name), [])
        rows.append((episode, first, at, float(value)))
        self.rows = max(self.rows, len(rows))

    def score(self, msg, first_step: int) -> None:
        """A pb.EpisodeScore."""
        if msg.greedy:
            self.greedy_episodes += 1
            for attr in GREEDY_SERIES:
                self._add("greedy", attr, msg.episode, True, first_step, getattr(msg, attr))
        else:
            self.episodes.add(msg.episode)
            if self.latest is None or msg.episode > self.latest[0]:
                if self.latest is None and self.tasks:  # the line's start
                    self._add("episodes", ALL_TASKS_SERIES[0], msg.episode, False,
                              first_step, self.tasks)
                    self.drawn_to = msg.episode
                self.latest = (msg.episode, first_step)
            for attr, name, _ in SCORE_SERIES:
                self._add("episodes", name, msg.episode, False, first_step, getattr(msg, attr))
        if self.rows >= CHUNK_ROWS:
            self.flush()

    def learner(self, msg, first_step: int) -> None:
        """A pb.LearnerEpisode (learning episodes only: a greedy one learns nothing)."""
        if msg.greedy:
            return
        self.episodes.add(msg.episode)
        for attr, name, _ in LEARNER_SERIES:
            self._add("episodes", name, msg.episode, False, first_step, getattr(msg, attr))
        if self.exploit is not None:
            self._add("episodes", EXPLOIT_SERIES[0], msg.episode, False, first_step,
                      self.exploit(msg.episode))
        if self.rows >= CHUNK_ROWS:
            self.flush()

    def flush(self, only: set[tuple[str, str]] | None = None) -> None:
        """Send the rows gathered; with `only`, those of these (subtree, entity) alone (a
        live view sends the curves on show often, the others now and then)."""
        line = ("episodes", ALL_TASKS_SERIES[0])
        if (self.tasks and self.latest is not None and self.latest[0] > self.drawn_to
                and (only is None or line in only)):  # the line reaches the latest episode
            self._add(*line, self.latest[0], False, self.latest[1], self.tasks)
            self.drawn_to = self.latest[0]
        for (subtree, name), rows in self.pending.items():
            if not rows or (only is not None and (subtree, name) not in only):
                continue
            a = np.array(rows, dtype=np.float64)
            self.rec.send_columns(
                f"{self.base}/{subtree}/{name}",
                col.timelines(episode=a[:, 0], step=a[:, 1], episode_step=a[:, 2]),
                col.scalars(a[:, 3]), strict=True)
        if only is None:
            self.pending = {}
        else:
            self.pending = {k: v for k, v in self.pending.items() if k not in only}
        self.rows = max((len(v) for v in self.pending.values()), default=0)


def exploit_schedule(config_json: str | None):
    """episode -> the probability of the greedy choice in that learning episode, from the
    run config's learner section (`LearnerConfig.exploit_at`: its exploit_schedule, or the
    ramp of exploit_start / exploit_ramp); a recording from before the schedule (none of
    these) has a constant exploit."""
    import json

    try:
        learner = json.loads(config_json or "{}").get("learner", {}) or {}
    except (ValueError, AttributeError):
        learner = {}
    try:
        from asmq.config import LearnerConfig

        return LearnerConfig.model_validate(learner).exploit_at
    except Exception:  # an older or foreign config: its exploit, constant
        try:
            exploit = float(learner.get("exploit", 0.9))
        except (TypeError, ValueError):
            exploit = 0.9
        return lambda episode: exploit
