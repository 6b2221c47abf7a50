"""What `asmq watch` prints, at any speed: one line per scored episode up to a rate, then a
summary line every so often for the episodes not shown.

A paper-preset run scores dozens of episodes a second; a terminal cannot be read at that
pace. `EpisodeLines` prints an episode's line while fewer than `max_rate` lines went out in
the last second; the others are counted, and every `summary_every` seconds one line sums
them up (how many, their range, their steps, the best tasks, the latest learning figures)
in one line of at most 100 columns. The episodes a reader looks for are never folded away:
every greedy episode (the policy itself; the best so far is marked) and the first learning
episode that does every task. Nothing is dropped silently: shown + summarised = scored. T*, the same for every episode
of a run (the start state does not change), is printed once per run, not on every line.
`--json` (one object per message, for machines) is never rate limited.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services.wording import score_verdict


def _kind(greedy: bool) -> str:
    return "greedy" if greedy else "learn"


def score_line(run: str, s: pb.EpisodeScore) -> str:
    return (f"{run}  episode {s.episode:>5}  {_kind(s.greedy):<6}  steps {s.total_steps:>6}  "
            f"crashes {s.crashes:>2}  score {s.total_score:>8}  avg {s.average_score:7.3f}  "
            f"tasks {score_verdict(s)}")


def unscored_line(run: str, e: pb.LearnerEpisode) -> str:
    return (f"{run}  episode {e.episode:>5}  {_kind(e.greedy):<6}  steps {e.total_steps:>6}  "
            f"tasks {e.tasks_completed:>3}  crashes {e.crashes:>2}  (no score received)")


def end_line(run: str, end: pb.RunEnd) -> str:
    how = "interrupted (resumable)" if end.interrupted else "finished"
    return (f"{run}  end: {how}, {end.episodes} episodes (+{end.greedy_episodes} greedy), "
            f"{end.steps:,} steps in {end.blocks:,} blocks, segment {end.segment}")


@dataclass
class Hidden:
    """The episodes of one run not shown since the last summary."""

    count: int = 0
    first: int | None = None
    last: int | None = None
    steps: int = 0
    best_tasks: int = 0
    learn: pb.EpisodeScore | None = None
    greedy: pb.EpisodeScore | None = None

    def add(self, s: pb.EpisodeScore) -> None:
        self.count += 1
        self.first = s.episode if self.first is None else min(self.first, s.episode)
        self.last = s.episode if self.last is None else max(self.last, s.episode)
        self.steps += s.total_steps
        self.best_tasks = max(self.best_tasks, s.tasks_completed)
        if s.greedy:
            self.greedy = s
        else:
            self.learn = s

    def line(self, run: str, seconds: float) -> str:
        """One line, at most `SUMMARY_COLUMNS` wide for a run id of up to 32 characters."""
        text = (f"{run}  ... {self.count} more ({self.first}-{self.last}, {seconds:.1f} s): "
                f"{self.steps:,} steps, best {self.best_tasks} tasks")
        more = "" if self.learn is None else f", last avg {self.learn.average_score:.3f}"
        return text + more if len(text + more) <= SUMMARY_COLUMNS else text


SUMMARY_COLUMNS = 100


@dataclass
class _Run:
    optimal_steps: int | None = None
    all_tasks_seen: bool = False  # a learning episode did every task
    best_greedy: tuple[int, int] | None = None  # (-tasks, steps) of the best greedy so far
    hidden: Hidden = field(default_factory=Hidden)
    since: float = field(default_factory=time.monotonic)


class EpisodeLines:
    """Text output of `asmq watch`: `episode()` per score, `tick()` now and then, `flush()`
    before a run's last lines. `max_rate` <= 0: every episode gets its line."""

    def __init__(self, emit, max_rate: float = 10.0, summary_every: float = 2.0,
                 clock=time.monotonic):
        self.emit = emit
        self.max_rate = max_rate
        self.summary_every = summary_every
        self.clock = clock
        self.recent: deque[float] = deque()  # when the last lines went out
        self.runs: dict[str, _Run] = {}
        self.shown = 0
        self.summarised = 0

    def _allowed(self, now: float) -> bool:
        if self.max_rate <= 0:
            return True
        while self.recent and now - self.recent[0] >= 1.0:
            self.recent.popleft()
        return len(self.recent) < self.max_rate

    def episode(self, run: str, s: pb.EpisodeScore) -> None:
        now = self.clock()
        state = self.runs.setdefault(run, _Run(since=now))
        if state.optimal_steps != s.optimal_steps:
            state.optimal_steps = s.optimal_steps
            self.emit(f"{run}  T* {s.optimal_steps} (the optimal episode length, the same for "
                      "every episode from this start)")
        mark = self._mark(state, s)
        if mark:  # never folded away: what was hidden before it first, to keep the order
            self.flush(run)
            self.shown += 1
            self.emit(f"{score_line(run, s)}  <- {mark}" if mark != "greedy" else
                      score_line(run, s))
            state.since = now
            return
        if state.hidden.count == 0 and self._allowed(now):
            self.recent.append(now)
            self.shown += 1
            self.emit(score_line(run, s))
            state.since = now
            return
        state.hidden.add(s)
        self.tick(now)

    @staticmethod
    def _mark(state: _Run, s: pb.EpisodeScore) -> str:
        """Why this episode is always shown ("" if it is not): a greedy episode (the best
        so far named), the first learning episode with every task."""
        done_all = s.tasks_total > 0 and s.tasks_completed >= s.tasks_total
        if s.greedy:
            rank = (-s.tasks_completed, s.total_steps)
            first, better = state.best_greedy is None, rank < (state.best_greedy or rank)
            state.best_greedy = min(rank, state.best_greedy or rank)
            return "best greedy so far" if better and not first else "greedy"
        if done_all and not state.all_tasks_seen:
            state.all_tasks_seen = True
            return "first episode with every task"
        return ""

    def tick(self, now: float | None = None) -> None:
        """A summary line for each run whose hidden episodes have waited long enough."""
        now = self.clock() if now is None else now
        for run, state in self.runs.items():
            if state.hidden.count and now - state.since >= self.summary_every:
                self._summarise(run, state, now)

    def flush(self, run: str) -> None:
        """Sum up what is hidden of `run` now (before its end line)."""
        state = self.runs.get(run)
        if state is not None and state.hidden.count:
            self._summarise(run, state, self.clock())

    def _summarise(self, run: str, state: _Run, now: float) -> None:
        self.summarised += state.hidden.count
        self.emit(state.hidden.line(run, now - state.since))
        state.hidden = Hidden()
        state.since = now
