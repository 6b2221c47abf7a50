"""What a producer keeps until the recorder holds it, and how a consumer gets it again.

Zenoh's RELIABLE + BLOCK delivery holds only while a link lives: a consumer paused past
Zenoh's lease or `wait_before_close` (a debugger, a suspended laptop, a swap storm, a first
compile on a loaded machine) has its link closed, and what was in flight on it is gone. So
the stream is made whole above the transport, as TCP and Kafka do: the trainer keeps every
step block, and the evaluator every eval block, in a `Retention` until the consumers'
progress reports say they hold it, and answers a consumer's query for what it lacks
(`answer_recovery`: a queryable on the data key itself, `?from=SEQ`). A consumer asks when
it sees a gap, when it has heard nothing for a while and when it (re)starts
(`asmq.services.processes.reorder`).

The retention is bounded in bytes (`--window`, 256 MiB by default): a producer whose
retention is full waits before it publishes more, so a stopped consumer costs the run
time, never memory without bound, and no `put` is held long enough for Zenoh to close a
link. Why not zenoh.ext's AdvancedPublisher cache and recovery: its cache is a number of
samples, not bytes, and knows nothing of what the consumers hold, so the trainer could
not tell when a block may go; it would hold the shared-memory buffers of every cached
block (the pool is 16 MB); a restarted consumer needs the blocks from its own durable
point, not the last N; and Zenoh's sequence numbers are per publisher and restart with
it, while the blocks' `seq` is the recording's own.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from asmq.services import transport

DEFAULT_WINDOW_BYTES = 256 << 20
REPLY_BYTES = 32 << 20  # one recovery query is answered with at most this much; ask again


def parse_from(parameters) -> int | None:
    """The `from` of a recovery query's parameters (`from=123`), or None."""
    for part in str(parameters or "").replace(";", "&").split("&"):
        name, _, value = part.partition("=")
        if name.strip() == "from" and value.strip().isdigit():
            return int(value)
    return None


class Retention:
    """Blocks by seq (payload, and the seq where its episode began), oldest first, until
    released. Thread-safe: the producer adds and releases, Zenoh's threads answer queries."""

    def __init__(self, window_bytes: int = DEFAULT_WINDOW_BYTES):
        self.window = int(window_bytes)
        self._blocks: OrderedDict[int, tuple[bytes, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.bytes = 0
        self.peak_bytes = 0
        self.answered = 0  # blocks sent again to a consumer that missed them

    def add(self, seq: int, payload: bytes, episode_first_seq: int) -> None:
        with self._lock:
            self._blocks[seq] = (payload, episode_first_seq)
            self.bytes += len(payload)
            self.peak_bytes = max(self.peak_bytes, self.bytes)

    def has_room(self, size: int) -> bool:
        """Whether `size` more bytes fit (an empty retention takes any one block)."""
        return self.bytes == 0 or self.bytes + size <= self.window

    def release(self, held: int) -> None:
        """Every consumer holds the blocks before `held`: drop them, but keep the whole
        episode `held` is in (a consumer started again scores it from its first block)."""
        with self._lock:
            entry = self._blocks.get(held)
            keep_from = held if entry is None else min(held, entry[1])
            while self._blocks:
                seq = next(iter(self._blocks))
                if seq >= keep_from:
                    break
                payload, _ = self._blocks.pop(seq)
                self.bytes -= len(payload)

    def first(self) -> int | None:
        with self._lock:
            return next(iter(self._blocks), None)

    def since(self, seq: int, limit: int = REPLY_BYTES) -> list[bytes]:
        """The kept payloads from `seq` on (from the oldest kept, if `seq` went), in order,
        at most `limit` bytes (at least one)."""
        out, size = [], 0
        with self._lock:
            for s, (payload, _) in self._blocks.items():
                if s < seq:
                    continue
                if out and size + len(payload) > limit:
                    break
                out.append(payload)
                size += len(payload)
        return out


def answer_recovery(session, key: str, retention: Retention):
    """A queryable on `key` that answers `?from=SEQ` with the kept blocks from SEQ on (on a
    thread of its own, so Zenoh's threads are never held by a long answer)."""
    encoding = transport.encoding_of(key)

    def answer(query, first: int) -> None:
        try:
            for payload in retention.since(first):
                query.reply(key, payload, encoding=encoding)
                retention.answered += 1
        except Exception:
            pass  # the session is closing, or the asker left: it asks again
        finally:
            query.drop()

    def on_query(query) -> None:
        first = parse_from(query.parameters)
        if first is None:  # not a recovery query (a wildcard get of the run, say)
            query.drop()
            return
        threading.Thread(target=answer, args=(query, first), name="recovery",
                         daemon=True).start()

    return session.declare_queryable(key, on_query)
