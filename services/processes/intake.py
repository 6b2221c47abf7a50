"""What a consumer (recorder, evaluator) accepts of a run, message by message.

`Intake.accept` applies `asmq.services.trust`'s checks plus the ones that need the run's
history: sequence numbers inside a window past the last block (a replayed block is a
duplicate, a block far ahead a forgery), episodes numbered inside the budget and continuing
the previous block, one end message per sender, the run's own segment. It raises `Rejected`;
the caller logs, counts and drops. `SeqTracker` keeps which blocks arrived without ever
materialising a range, so no sequence number, however large, costs memory.
"""

from __future__ import annotations

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import BlockHeader
from asmq.schemas.topics import BY_KEY, CONSUMERS
from asmq.services import trust
from asmq.services.trust import Duplicate, Rejected
from asmq.services.wording import format_ranges, plural


class SeqTracker:
    """Which sequence numbers of one stream arrived, and the gaps, reported as found."""

    def __init__(self, name: str, start: int, warn):
        self.name = name
        self.start = start
        self.seen: set[int] = set()
        self.expected = start  # one past the highest seq seen
        self._warn = warn

    def admissible(self, seq: int) -> None:
        """Raise Rejected unless `seq` is new and inside the window."""
        if seq in self.seen:
            raise Duplicate(f"{self.name} block {seq} again (a duplicate or a replay)")
        if not self.start <= seq < self.expected + trust.SEQ_WINDOW:
            raise Rejected(f"{self.name} block {seq} outside {self.start}.."
                           f"{self.expected + trust.SEQ_WINDOW - 1}")

    def add(self, seq: int) -> None:
        self.seen.add(seq)
        if seq > self.expected:
            n = seq - self.expected
            self._warn(f"gap: {self.name} blocks {format_ranges([(self.expected, seq - 1)])} "
                       f"missing ({plural(n, 'block')})")
        self.expected = max(self.expected, seq + 1)

    def missing_spans(self, end: int | None) -> list[tuple[int, int]]:
        stop = self.expected if end is None else end
        spans, at = [], self.start
        for s in sorted(x for x in self.seen if self.start <= x < stop):
            if s > at:
                spans.append((at, s - 1))
            at = s + 1
        if at < stop:
            spans.append((at, stop - 1))
        return spans

    def first_missing(self) -> int:
        """The first seq from `start` that has not arrived."""
        seq = self.start
        while seq in self.seen:
            seq += 1
        return seq

    def complete(self, end: int) -> bool:
        return sum(1 for s in self.seen if self.start <= s < end) == end - self.start


def span_count(spans: list[tuple[int, int]]) -> int:
    return sum(b - a + 1 for a, b in spans)


class Intake:
    """The checks of one consumer for one run; holds what they need of the run's past."""

    def __init__(self, run_id: str, warn, generation=None):
        self.run_id = run_id
        self.warn = warn
        self.pins = trust.SenderPins(handover=CONSUMERS, generation=generation)
        self.config: pb.RunConfig | None = None
        self.config_bytes: bytes | None = None
        self.budget = 0
        self.steps: SeqTracker | None = None
        self.evals: SeqTracker | None = None
        self.last_block: BlockHeader | None = None
        self.limits: trust.StepLimits | None = None
        self.episodes: set[tuple[int, bool]] = set()
        self.scores: set[tuple[int, bool]] = set()
        self.done_blocks: dict[int, tuple[int, bool]] = {}  # seq of an episode's last block
        self.eval_steps: dict[int, int] = {}  # seq -> steps, to match the step blocks
        self.block_steps: dict[int, int] = {}
        self.end: pb.RunEnd | None = None
        self.eval_end: pb.EvalEnd | None = None
        self._settled = 0

    def accept_config(self, payload: bytes, sender: str | None) -> pb.RunConfig | None:
        """The config if it is the first good one (None for a repeat of it)."""
        if self.config is not None:
            if payload == self.config_bytes and sender == self.pins.ids.get("trainer"):
                return None
            raise Rejected("a second, different run config")
        if sender is None:
            raise Rejected("a run config with no sender id")
        config, self.budget = trust.check_config(payload, self.run_id)
        self.config, self.config_bytes = config, bytes(payload)
        self.limits = trust.StepLimits.of(config)
        self.pins.pin("trainer", sender)
        self.steps = SeqTracker("step", config.start_seq, self.warn)
        self.evals = SeqTracker("eval step", config.start_seq, self.warn)
        return config

    def start_steps_at(self, seq: int) -> None:
        """Take the step blocks from `seq` on (a consumer started again mid-run: what came
        before is on disk already)."""
        if seq != self.steps.start:
            self.steps = SeqTracker("step", seq, self.warn)

    def _episode(self, episode: int) -> None:
        if not self.config.start_episode <= episode <= self.budget:
            raise Rejected(f"episode {episode} outside {self.config.start_episode}.."
                           f"{self.budget}")

    def accept(self, topic: str, payload: bytes, sender: str | None, own: bool = False):
        """The decoded message if `topic`'s payload from `sender` may be used; `own`: read
        back from this recorder's own file (a recorder started again), so no sender to
        check."""
        if topic not in BY_KEY:
            raise Rejected(f"{topic!r} is not a topic of the run")
        if topic == "config":
            return self.accept_config(payload, sender)
        if self.config is None:
            raise Rejected("before the run config")
        if not own:
            self.pins.check(BY_KEY[topic].sender, sender)
        handler = getattr(self, "_" + topic.replace("/", "_"))
        msg = handler(payload)
        if not own:
            self.pins.pin(BY_KEY[topic].sender, sender)
        return msg

    def check_early(self, topic: str, payload: bytes, sender: str | None) -> None:
        """What can be checked of a block that came ahead of the one expected, before it is
        kept for later: its sender, its seq window, its content (Rejected, or Duplicate)."""
        self.pins.check(BY_KEY[topic].sender, sender)
        if topic == "steps":
            self.steps.admissible(trust.check_step_block(payload, self.limits).header.seq)
        else:
            self.evals.admissible(trust.check_eval_block(payload).seq)

    def _steps(self, payload: bytes) -> trust.CheckedBlock:
        block = trust.check_step_block(payload, self.limits)
        msg = block.header
        self.steps.admissible(msg.seq)
        self._episode(msg.episode)
        prev = self.last_block
        if prev is not None and msg.seq == prev.seq + 1:
            if prev.episode_done:
                if msg.first_step != 0 or msg.episode < prev.episode:
                    raise Rejected(f"block {msg.seq} does not start an episode after "
                                   f"episode {prev.episode} ended")
            elif (msg.episode, msg.greedy, msg.first_step) != (
                    prev.episode, prev.greedy, prev.first_step + prev.steps):
                raise Rejected(f"block {msg.seq} does not continue episode {prev.episode}")
        elif prev is not None and msg.episode < prev.episode:
            raise Rejected(f"block {msg.seq} of episode {msg.episode} after episode "
                           f"{prev.episode}")
        self.steps.add(msg.seq)
        self.block_steps[msg.seq] = msg.steps
        if msg.episode_done:
            self.done_blocks[msg.seq] = (msg.episode, msg.greedy)
        if prev is None or msg.seq > prev.seq:
            self.last_block = msg
        return block

    def _eval_steps(self, payload: bytes) -> BlockHeader:
        msg = trust.check_eval_block(payload)
        self.evals.admissible(msg.seq)
        self._episode(msg.episode)
        known = self.block_steps.get(msg.seq)
        if known is not None and known != msg.steps:
            raise Rejected(f"eval block {msg.seq} has {msg.steps} steps, its block {known}")
        self.evals.add(msg.seq)
        self.eval_steps[msg.seq] = msg.steps
        return msg

    def _episodes(self, payload: bytes) -> pb.LearnerEpisode:
        msg = trust.decode(pb.LearnerEpisode, payload)
        self._episode(msg.episode)
        if msg.total_steps < 1 or msg.last_seq < msg.first_seq:
            raise Rejected(f"episode {msg.episode} summary of {msg.total_steps} steps in "
                           f"blocks {msg.first_seq}..{msg.last_seq}")
        if (msg.episode, msg.greedy) in self.episodes:
            raise Duplicate(f"episode {msg.episode} summary again")
        self.episodes.add((msg.episode, msg.greedy))
        return msg

    def _eval_episodes(self, payload: bytes) -> pb.EpisodeScore:
        msg = trust.decode(pb.EpisodeScore, payload)
        self._episode(msg.episode)
        if msg.total_steps < 1:
            raise Rejected(f"episode {msg.episode} score of {msg.total_steps} steps")
        if len(msg.task_steps) != len(msg.task_optimal_steps) or (
                msg.tasks_total and len(msg.task_steps) > msg.tasks_total):
            raise Rejected(f"episode {msg.episode} score: {len(msg.task_steps)} task step "
                           f"counts, {len(msg.task_optimal_steps)} C*, {msg.tasks_total} tasks")
        if (msg.episode, msg.greedy) in self.scores:
            raise Duplicate(f"episode {msg.episode} score again")
        self.scores.add((msg.episode, msg.greedy))
        return msg

    def _end(self, payload: bytes) -> pb.RunEnd:
        msg = trust.decode(pb.RunEnd, payload)
        if self.end is not None:
            if msg == self.end:
                raise Duplicate("the end message again")
            raise Rejected("a second end message")
        if msg.run_id != self.run_id or msg.segment != self.config.segment:
            raise Rejected(f"an end for run {msg.run_id[:80]!r} segment {msg.segment}")
        if not self.steps.expected <= msg.blocks < self.steps.expected + trust.SEQ_WINDOW:
            raise Rejected(f"an end at {msg.blocks} blocks, {self.steps.expected} arrived")
        if msg.episodes > self.budget:
            raise Rejected(f"an end after {msg.episodes} episodes, budget {self.budget}")
        if self.eval_end is not None:  # it came first: it must fit, or it was not the
            try:                       # evaluator's
                self._eval_end_fits(self.eval_end, msg)
            except Rejected:
                self.eval_end = None
                raise Rejected("an eval end that does not fit the end message came before "
                               "it; dropped") from None
        self.end = msg
        return msg

    def _eval_end(self, payload: bytes) -> pb.EvalEnd:
        msg = trust.decode(pb.EvalEnd, payload)
        if self.eval_end is not None:
            if msg == self.eval_end:
                raise Duplicate("the eval end message again")
            raise Rejected("a second eval end message")
        if msg.run_id != self.run_id or msg.segment != self.config.segment:
            raise Rejected(f"an eval end for run {msg.run_id[:80]!r} segment {msg.segment}")
        if self.end is not None:
            self._eval_end_fits(msg, self.end)
        self.eval_end = msg
        return msg

    def _eval_end_fits(self, eval_end: pb.EvalEnd, end: pb.RunEnd) -> None:
        """The evaluator scored exactly the blocks of the segment that the end announces."""
        want = end.blocks - self.config.start_seq
        if eval_end.blocks != want:
            raise Rejected(f"an eval end after {eval_end.blocks} blocks, the segment has {want}")

    def settled(self, start: int) -> int:
        """One past the last seq from `start` on such that every block up to it has its
        eval block and every episode ending in it its summary and score."""
        seq = max(start, self._settled)  # it only grows: go on from where it was
        while seq in self.steps.seen and seq in self.evals.seen:
            key = self.done_blocks.get(seq)
            if key is not None and (key not in self.episodes or key not in self.scores):
                break
            seq += 1
        self._settled = seq
        return seq
