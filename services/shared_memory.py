"""The trainer's own pool of Zenoh shared memory for the step blocks (`SharedMemory`).

A step block put in a buffer of this pool reaches a local consumer of the same user without
a copy through TCP (~20 ns/step per side against ~55). Zenoh's automatic optimization stays
off (`transport.make_config`): its cleanup reuses chunks still in transit.
"""

from __future__ import annotations

import json
import time

import zenoh

from asmq.services.transport import Endpoints, make_config

SHM_POOL_BYTES = 16 << 20
# A pool full this long, whatever is in flight, is taken as leaked (buffers held by a link
# that closed under a paused consumer never came back, seen with Zenoh 1.10): a fresh pool
# replaces it, at most `SHM_RENEWALS` times, then every block goes as a copy.
SHM_FULL_RENEW_S = 2.0
SHM_RENEWALS = 8


def shared_memory_on(endpoints: Endpoints) -> bool:
    """Whether sessions of these endpoints negotiate shared memory (a config file may say
    no)."""
    return json.loads(make_config(endpoints).get_json("transport/shared_memory/enabled"))


class SharedMemory:
    """A pool of Zenoh shared memory, and a fresh buffer from it for every sample.

    Why fresh buffers and not Zenoh's automatic optimization: a buffer handed out here
    goes back to the pool only once every receiver has dropped it (the garbage collector
    is Zenoh's safe one), so a consumer that is descheduled, or holds samples in its
    queue, never reads one reused under it; the automatic optimization's own cleanup
    reuses chunks still in transit (eclipse-zenoh/zenoh#2628). The pool's segments are
    files of mode 0600 in /dev/shm: only processes of the run's user can map them, and
    Zenoh gives any other receiver a copy (a closed run stays closed).

    When the pool is full (the consumers hold every buffer) a sample goes at once as an
    ordinary copy: the trainer's own window (`retention`) is what holds it back, so
    nothing here waits. A pool that stays full for `SHM_FULL_RENEW_S` is replaced by a
    fresh one, so a pause that stranded its buffers costs seconds of copies, not the rest
    of the run."""

    def __init__(self, size: int = SHM_POOL_BYTES):
        from zenoh import shm

        self._size = size
        self._provider = shm.ShmProvider.default_backend(size)
        self._policy = shm.GarbageCollect()
        self.copies = 0  # samples that went as copies (the pool was full)
        self.renewals = 0  # fresh pools made for one that stayed full
        self._full_since: float | None = None

    @classmethod
    def open(cls, size: int = SHM_POOL_BYTES) -> SharedMemory | None:
        """A pool, or None where Zenoh cannot make one (no /dev/shm, too small)."""
        try:
            return cls(size)
        except (zenoh.ZError, OSError):
            return None

    def payload(self, data: bytes):
        """`data` in a buffer of the pool (a `zenoh.ZBytes`), or `data` itself when the
        pool is full."""
        try:
            buffer = self._provider.alloc(len(data), self._policy)
        except zenoh.ZError:  # out of memory: every buffer is still held somewhere
            self.copies += 1
            now = time.monotonic()
            self._full_since = self._full_since or now
            if now - self._full_since >= SHM_FULL_RENEW_S and self.renewals < SHM_RENEWALS:
                self._renew()
            return data
        self._full_since = None
        buffer[0 : len(data)] = data
        return zenoh.ZBytes(buffer)

    def _renew(self) -> None:
        from zenoh import shm

        try:
            self._provider = shm.ShmProvider.default_backend(self._size)
            self.renewals += 1
        except (zenoh.ZError, OSError):
            self.renewals = SHM_RENEWALS  # no more room for pools: copies from now on
        self._full_since = None
