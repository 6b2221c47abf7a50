"""A consumer's progress report: every 0.5 s it tells the trainer how far it has got.

The report (`progress/{role}`, an `Ack`) is also the consumer's heartbeat: the trainer keeps
no checkpoint ahead of the recorder's report, and takes a consumer whose reports stop as
frozen. The put happens on a thread of its own: from the consumer's main thread it could
wait on Zenoh while Zenoh's callback waits on that thread's queue.
"""

from __future__ import annotations

import threading

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import PROGRESS
from asmq.services import transport

REPORT_EVERY_S = 0.5


class ProgressReporter:
    """Puts the latest report of `role` every `REPORT_EVERY_S` until closed."""

    def __init__(self, session, prefix: str, run_id: str, role: str, segment: int):
        self.session = session
        self.key = transport.run_key(prefix, run_id, PROGRESS[role].key)
        self.role, self.run_id, self.segment = role, run_id, segment
        self.payload = self._ack(0, 0)
        self.closing = threading.Event()
        self.thread = threading.Thread(target=self._loop, name=f"progress-{role}", daemon=True)
        self.thread.start()

    def _ack(self, blocks: int, steps: int) -> bytes:
        return pb.Ack(role=self.role, blocks=blocks, steps=steps, run_id=self.run_id,
                      segment=self.segment).SerializeToString()

    def update(self, blocks: int, steps: int) -> None:
        """The figures the next report carries."""
        self.payload = self._ack(blocks, steps)

    def _loop(self) -> None:
        while not self.closing.wait(REPORT_EVERY_S):
            try:
                transport.put(self.session, self.key, self.payload)
            except Exception:
                return  # the session is closing

    def close(self) -> None:
        self.closing.set()
        self.thread.join(2.0)
