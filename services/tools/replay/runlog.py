"""`RunLog`: one run logged to a Rerun recording stream, block by block.

The one logging path: `asmq replay` feeds it the blocks and episode messages of an MCAP
recording, `asmq watch --viewer / --rrd` the same messages as they arrive over Zenoh, so
both write the same entities (`layout`) for the same blueprint (`blueprint`).
"""

from __future__ import annotations

from asmq.services.tools.replay.episodes import EpisodeSeries
from asmq.services.tools.replay.maps import EpisodePaths, TaskMarks
from asmq.services.tools.replay.policy import PolicyPanel
from asmq.services.tools.replay.rows import Rows
from asmq.services.tools.replay.source import Block
from asmq.services.tools.replay.steps import StepPanels
from asmq.services.tools.replay.styles import log_static

SERIES_ROWS = 8192  # steps per chunk of the per-step rows (about 2 MiB, uncompressed)
FIRST_STEPS = 1 << 16  # episodes whose first step is remembered (for their curve rows)


def with_steps(mode: str, block: Block) -> bool:
    """Whether `block` gets per-step rows under a `--steps` mode (all, greedy, none; a
    replay resolves auto to one of these first)."""
    return mode == "all" or (mode == "greedy" and block.greedy)


class RunLog:
    """One run's entities under `base`. `per_step`: whether any episode gets per-step rows
    (then `block(b, steps=...)` says which)."""

    def __init__(self, rr_rec, base: str, label: str, color, dataset: dict | None,
                 stride: int, per_step: bool = True, several: bool = False, exploit=None):
        self.rec = rr_rec
        self.base = base
        self.stride = stride
        self.per_step = per_step
        fields = log_static(rr_rec, base, label, color, dataset, per_step=per_step,
                            several=several)
        self.series = EpisodeSeries(rr_rec, base, stride, exploit, tasks=len(fields))
        self.paths = EpisodePaths(rr_rec, base, stride)
        self.policy = PolicyPanel(rr_rec, base, fields, len(fields))
        self.paths.on_episode = self.policy.add
        self.tasks = TaskMarks(rr_rec, base, fields, stride)
        self.panels = StepPanels(rr_rec, base, stride)
        self.pending: list[Block] = []
        self.pending_rows = 0
        self.first_steps: dict[tuple[int, bool], int] = {}
        self.steps = 0  # steps logged (every block given)
        self.step_rows = 0  # ... with per-step rows
        self.cleared: tuple[int, bool] | None = None

    # -- per block ------------------------------------------------------------------------
    def block(self, block: Block, steps: bool = True, path: bool = True) -> None:
        """One step block (with its eval columns, if any); `steps`: with per-step rows;
        `path`: its episode's path, visits and sprays drawn (else an empty row)."""
        key = (block.episode, block.greedy)
        if key not in self.first_steps:
            if len(self.first_steps) >= FIRST_STEPS:
                self.first_steps.pop(next(iter(self.first_steps)))
            self.first_steps[key] = block.global_first
        self.steps += block.steps
        self.paths.add(block, ordered=steps, drawn=path or steps)
        if steps:
            self.tasks.add(block)
            self.pending.append(block)
            self.pending_rows += block.steps
            self.step_rows += block.steps
            if self.pending_rows >= SERIES_ROWS:
                self.flush_steps()
        elif self.per_step and self.cleared != key:
            # an episode without per-step rows: clear the panels at its start
            self.panels.clear(block)
            self.cleared = key

    def flush_steps(self) -> None:
        if not self.pending:
            return
        rows = Rows(self.pending, self.stride)
        self.pending, self.pending_rows = [], 0
        self.panels.send(rows)

    # -- per episode ----------------------------------------------------------------------
    def score(self, msg) -> None:
        """An EpisodeScore (the evaluator's)."""
        self.series.score(msg, self.first_steps.get((msg.episode, msg.greedy), 0))
        self.policy.score(msg.episode, msg.greedy, msg.tasks_completed, msg.total_steps,
                          msg.optimal_steps)

    def learner(self, msg) -> None:
        """A LearnerEpisode (the trainer's)."""
        self.series.learner(msg, self.first_steps.get((msg.episode, msg.greedy), 0))

    # -- the end --------------------------------------------------------------------------
    def flush(self, policy: bool = False, curves: set[tuple[str, str]] | None = None) -> None:
        """Send everything gathered so far (a live view does this now and then; with
        `policy`, the policy-formation panel too, if its choice changed; with `curves`,
        of the per-episode curves only these (subtree, entity): the others wait)."""
        self.flush_steps()
        self.panels.flush()
        self.tasks.flush()
        self.paths.flush()
        self.series.flush(curves)
        if policy:
            self.policy.log()

    def finish(self) -> None:
        self.flush_steps()
        self.panels.flush()
        self.tasks.flush()
        self.paths.finish()
        self.series.flush()
        self.policy.log()

    @property
    def episodes(self) -> int:
        return len(self.series.episodes)

    @property
    def greedy_episodes(self) -> int:
        return self.series.greedy_episodes
