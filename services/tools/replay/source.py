"""Reading a run for the view: its step blocks in order, each with its eval block.

The recording's effective blocks (the segment rule of `services.recording.segments`),
decoded with the one wire decoder (`asmq.schemas.codec`), with the global step index of
each block's first step. An episode range (`--episodes A:B`) keeps the blocks and the
per-episode messages of the episodes in [A, B).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from asmq.schemas.codec import BlockHeader, decode_step_block
from asmq.schemas.eval_codec import decode_eval_columns
from asmq.schemas.topics import EVAL_STEPS, STEPS
from asmq.services.errors import RecordingError
from asmq.services.recording.reader import Recording
from asmq.services.recording.segments import effective_blocks

PENDING_BLOCKS = 64  # eval blocks read ahead of their step blocks, at most
# the record fields the view shows (the others are not decoded: they stay zero)
VIEW_FIELDS = frozenset({"action", "random", "guided", "task", "x", "y", "q", "t1", "t2",
                         "ene_size", "pos_size"})


@dataclass
class Block:
    """One step block's records (STEP_DTYPE) and, when scored, its eval columns."""

    header: BlockHeader
    records: np.ndarray
    global_first: int = 0  # the global step index of its first step
    score: np.ndarray | None = None  # E(s, a) per step, int64
    optimal_mask: np.ndarray | None = None  # Π*(s) as bits over f b l r p e

    @property
    def episode(self) -> int:
        return self.header.episode

    @property
    def greedy(self) -> bool:
        return self.header.greedy

    @property
    def first_step(self) -> int:
        return self.header.first_step

    @property
    def done(self) -> bool:
        return self.header.episode_done

    @property
    def steps(self) -> int:
        return len(self.records)

    def attach(self, header: BlockHeader, score: np.ndarray, mask: np.ndarray) -> None:
        if header.steps == self.steps and len(score) == self.steps:
            self.score, self.optimal_mask = score, mask


def decode_block(data: bytes, fields=VIEW_FIELDS) -> Block:
    try:
        header, records = decode_step_block(data, fields)
    except ValueError as exc:
        raise RecordingError(str(exc)) from None
    return Block(header, records)


def decode_eval(data: bytes):
    """(header, score, mask) of an eval block, None if it does not decode."""
    try:
        return decode_eval_columns(data)
    except ValueError:
        return None


@dataclass(frozen=True)
class EpisodeRange:
    """Episodes in [start, stop) (None: unbounded), learning and greedy alike."""

    start: int | None = None
    stop: int | None = None

    def __contains__(self, episode: int) -> bool:
        return (self.start is None or episode >= self.start) and (
            self.stop is None or episode < self.stop)

    @classmethod
    def parse(cls, text: str | None) -> EpisodeRange:
        """`A:B`, `A:`, `:B` or `A` (that episode alone)."""
        if not text:
            return cls()
        head, colon, tail = text.partition(":")
        try:
            start = int(head) if head.strip() else None
            stop = (int(tail) if tail.strip() else None) if colon else (start + 1)
        except (ValueError, TypeError):
            raise ValueError(f"--episodes wants A:B, A:, :B or A, got {text!r}") from None
        if (start is not None and start < 0) or (stop is not None and stop < 0) or (
            start is not None and stop is not None and stop <= start
        ):
            raise ValueError(f"--episodes {text}: an empty or negative range")
        return cls(start, stop)


class RunReader:
    """One run's recording, block by block with its eval blocks alongside."""

    def __init__(self, rec: Recording, episodes: EpisodeRange | None = None):
        self.rec = rec
        self.range = episodes or EpisodeRange()
        starts = [f.config.start_seq for f in rec.files]
        kept, _, _ = effective_blocks(rec.steps, starts)
        self.offsets: dict[tuple[int, int], int] = {}
        self.first_steps: dict[tuple[int, bool], int] = {}  # each episode's first step
        total = 0
        for b in kept:
            if b.episode in self.range:
                self.offsets[(b.segment, b.seq)] = total
                self.first_steps.setdefault((b.episode, b.greedy), total)
            total += b.steps
        self.total_steps = total  # the run's, whatever the range
        self.selected_steps = sum(b.steps for b in kept if b.episode in self.range)
        self.eval_keys = {(b.segment, b.seq)
                          for b in effective_blocks(rec.eval_steps, starts)[0]}

    def scores(self):
        """The episode scores in the range, one per (episode, greedy): a later segment's."""
        return [m for m in _latest(self.rec.scores) if m.episode in self.range]

    def learner_episodes(self):
        return [m for m in _latest(self.rec.episodes) if m.episode in self.range]

    def blocks(self) -> Iterator[Block]:
        """The effective step blocks in the range, in order, each with its eval columns.

        The evaluator can lag the trainer by any number of blocks, so the eval blocks are
        read by a second reader over the same files, advanced in step with the first:
        memory holds one block at a time whatever the lag."""
        evals = self.rec.iter_raw(EVAL_STEPS.mcap_topic)
        early: dict[tuple[int, int], tuple] = {}  # eval blocks read past the step reader
        exhausted = False
        for raw in self.rec.iter_raw(STEPS.mcap_topic):
            block = decode_block(raw.data)
            key = (raw.segment, block.header.seq)
            if key not in self.offsets:
                continue  # superseded by a later segment, or outside the range
            block.global_first = self.offsets[key]
            ev = early.pop(key, None)
            while ev is None and not exhausted and key in self.eval_keys:
                try:
                    e_raw = next(evals)
                except StopIteration:
                    exhausted = True
                    break
                e = decode_eval(e_raw.data)
                if e is None:
                    continue
                e_key = (e_raw.segment, e[0].seq)
                if e_key == key:
                    ev = e
                elif e_key > key and e_key in self.eval_keys:
                    early[e_key] = e  # (its step block is missing, or comes out of order)
                    if len(early) >= PENDING_BLOCKS:
                        break
            for stale in [k for k in early if k < key]:
                del early[stale]
            if ev is not None:
                block.attach(*ev)
            yield block


def _latest(messages, key=lambda m: (m.episode, m.greedy)):
    """One message per (episode, greedy), the last one read (a later segment wins)."""
    out = {}
    for m in messages:
        out[key(m)] = m
    return [out[k] for k in sorted(out)]
