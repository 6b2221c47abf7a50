"""A consumer's side of the whole stream: blocks in seq order, each once, and the ones it
missed asked for again (the producer's side is `retention`).

A block can come twice (live and in an answer to a recovery query, or from a consumer
started again that scores from an episode's start) and late (a link closed under a paused
consumer loses what it held; the next live block is then ahead of the one expected).
`InOrder` hands on the expected block and those after it, keeps blocks that came early
(bounded: past the bound they are dropped, the producer still has them), and drops
duplicates. `fetch` asks the producer for its kept blocks from a seq on; a consumer calls
it when a block came early, when it has heard nothing for `IDLE_ASK_S`, and when it starts.
"""

from __future__ import annotations

import time

import zenoh

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services import trust

EARLY_BYTES = 64 << 20  # blocks kept while an earlier one is asked for again
IDLE_ASK_S = 1.0  # nothing heard this long: ask the producer what it kept
ASK_EVERY_S = 0.5  # at most one recovery query per stream this often
FETCH_TIMEOUT_S = 5.0


def seq_of(payload: bytes) -> int | None:
    """A step block's or eval block's seq (both carry it as field 1), or None when the
    payload does not decode: the intake's checks then say why."""
    try:
        return pb.StepBlockHeader.FromString(payload).seq
    except Exception:
        return None


class InOrder:
    """One stream's blocks, handed on in seq order from `next` (None: from the first block
    offered), each once."""

    def __init__(self, next_seq: int | None, early_bytes: int = EARLY_BYTES):
        self.next = next_seq
        self.early: dict[int, tuple[object, int]] = {}
        self.early_bytes = 0
        self.limit = early_bytes
        self.duplicates = 0
        self.asked_at = 0.0
        self.refused = False

    def offer(self, seq: int, item, size: int) -> list:
        """The items that are due now, in order (this one and any kept after it)."""
        if self.next is None:
            self.next = seq
        if seq < self.next or seq in self.early:
            self.duplicates += 1
            return []
        if seq > self.next:
            if self.early_bytes + size <= self.limit:
                self.early[seq] = (item, size)
                self.early_bytes += size
            return []
        due = [item]
        self.next += 1
        self.refused = False
        while self.next in self.early:
            kept, kept_size = self.early.pop(self.next)
            self.early_bytes -= kept_size
            due.append(kept)
            self.next += 1
        return due

    def take(self, seq: int, item: tuple, size: int, check_early, handle) -> None:
        """`item` (block `seq` of `size` bytes; its payload at item[1]) through the gate:
        one that came early is checked at once (`check_early()`, the intake's check: a
        `trust.Duplicate` is dropped here, a `trust.Rejected` goes to the caller) so that
        only a block that may be used is kept; then each due item goes to `handle(*item)`,
        and one it refuses is expected and asked for again rather than skipped."""
        if self.next is not None and seq > self.next:
            try:
                check_early()
            except trust.Duplicate:
                return
        for due in self.offer(seq, item, size):
            if not handle(*due):
                self.rewind(seq_of(due[1]))
                break

    def rewind(self, seq: int | None) -> None:
        """`seq` was handed on but refused (a sender not yet known, say): expect it again,
        and ask for it (`behind`)."""
        if seq is not None and self.next is not None and seq < self.next:
            self.next = seq
            self.asked_at = 0.0
            self.refused = True

    @property
    def behind(self) -> bool:
        """Blocks came ahead of the one expected (it was lost on the way), or one was
        refused."""
        return bool(self.early) or self.refused

    def should_ask(self, idle: float) -> bool:
        """Whether to ask the producer again now: behind, or quiet for `IDLE_ASK_S`; at
        most every `ASK_EVERY_S`."""
        now = time.monotonic()
        if now - self.asked_at < ASK_EVERY_S or not (self.behind or idle >= IDLE_ASK_S):
            return False
        self.asked_at = now
        return True


def fetch(session, key: str, first: int, handle, timeout: float = FETCH_TIMEOUT_S) -> int:
    """Ask the producer of `key` for the blocks it kept from `first` on; hand each answer
    to `handle(payload, sender)`, in order. Returns how many came."""
    count = 0
    replies = session.get(f"{key}?from={first}", timeout=timeout,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is None:
            continue
        sender = str(reply.replier_id.zid) if reply.replier_id is not None else None
        handle(reply.ok.payload.to_bytes(), sender)
        count += 1
    return count
