"""`asmq recorder`: write every message of one run to an MCAP file, bytes in, bytes out.

Order of business: open the session, find the run, subscribe to `{run}/**`, then declare
`alive/recorder` (so a trainer that sees the token already has the subscription). The run
config comes from the trainer's put or, when that was missed, from its queryable. Messages
that arrive before the config are held and written once the file is open.

The Zenoh callback hands samples to a bounded queue that the main thread writes out: when
the recorder falls behind the queue fills, the callback waits, and the trainer's BLOCK
congestion control stalls the trainer instead of dropping data.

Exit status: 0 when every block from the segment's start_seq to RunEnd.blocks - 1 of both
steps and eval steps was recorded (or when stopped by SIGINT/SIGTERM, with a note); 1 when
blocks are missing, the end never came, or on a network error; 2 on bad input (an existing
output file included).
"""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time
from pathlib import Path

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services import transport
from asmq.services.recording.errors import RecordingError
from asmq.services.recording.segments import format_size, segment_file_name
from asmq.services.recording.writer import RecordingWriter

QUEUE_MESSAGES = 256  # samples waiting for the writer before Zenoh is made to wait
CONFIG_QUERY_EVERY_S = 1.0
LINGER_AFTER_ACK_S = 0.3
# With both end messages in, a block still missing is lost (each sender's messages arrive in
# order); wait this long for news before finishing with the gaps reported.
GRACE_AFTER_ENDS_S = 2.0
RUN_TOPICS = frozenset("/" + t for t in transport.TOPICS)


def add_arguments(p) -> None:
    p.description = (
        "Subscribe to a run and write every message to {out}/{run_id}.mcap "
        "(segment n > 0: {run_id}.part{n}.mcap). Exits 0 when nothing is missing, 1 when "
        "blocks are missing or the run did not end, 2 on bad input."
    )
    p.add_argument(
        "--out",
        default="recordings",
        metavar="DIR",
        help="folder for the recordings (default: recordings)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="give up after this many seconds without news: finding the run, "
        "or waiting for missing blocks after the end message (default: 60)",
    )
    p.add_argument(
        "--throttle-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="sleep this long per step block written (to test a slow consumer)",
    )
    p.add_argument(
        "--per-step",
        action="store_true",
        help="also write one message per step (/step, /eval/step) for plots in generic "
        "tools such as Foxglove; ~10 us a step, for small runs",
    )
    transport.add_network_flags(p)
    p.set_defaults(func=run_recorder)


def _usage(message: str):
    from asmq.services.cli.common import UsageError

    return UsageError(message)


def _ranges(values: list[int]) -> str:
    """1, 2, 3, 7 -> '1-3, 7'."""
    out = []
    start = prev = None
    for v in values:
        if start is None:
            start = prev = v
        elif v == prev + 1:
            prev = v
        else:
            out.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = prev = v
    if start is not None:
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
    if len(out) > 8:
        out = out[:8] + [f"... ({len(out) - 8} more ranges)"]
    return ", ".join(out)


def _plural(n: int, word: str) -> str:
    return f"{n:,} {word}" + ("" if n == 1 else "s")


class SeqTracker:
    """Which sequence numbers of one stream arrived, and the gaps, reported as found."""

    def __init__(self, name: str, start: int, warn):
        self.name = name
        self.start = start
        self.seen: set[int] = set()
        self.expected = start
        self.duplicates = 0
        self._warn = warn

    def add(self, seq: int) -> None:
        if seq in self.seen:
            self.duplicates += 1
            self._warn(f"duplicate {self.name} block {seq}")
            return
        self.seen.add(seq)
        if seq > self.expected:
            missing = list(range(self.expected, seq))
            self._warn(
                f"gap: {self.name} blocks {_ranges(missing)} missing "
                f"({_plural(len(missing), 'block')})"
            )
        self.expected = max(self.expected, seq + 1)

    def missing(self, end: int | None) -> list[int]:
        stop = end if end is not None else self.expected
        return [s for s in range(self.start, stop) if s not in self.seen]

    def complete(self, end: int) -> bool:
        return len([s for s in self.seen if self.start <= s < end]) == end - self.start


class Recorder:
    def __init__(self, args):
        self.args = args
        self.prefix = args.prefix
        self.out = Path(args.out)
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_MESSAGES)
        self.stopping = threading.Event()  # set by a signal
        self.closing = threading.Event()  # set when the recorder stops taking samples
        self.subscriber = None
        self.stop_signal: str | None = None
        self.writer: RecordingWriter | None = None
        self.config: pb.RunConfig | None = None
        self.pending: list[tuple[str, bytes, int, int | None]] = []
        self.steps: SeqTracker | None = None
        self.evals: SeqTracker | None = None
        self.step_count = 0
        self.eval_step_count = 0
        self.end: pb.RunEnd | None = None
        self.eval_end: pb.EvalEnd | None = None
        self.last_news = time.monotonic()

    # -- Zenoh side (callback threads) --------------------------------------------------
    def on_sample(self, sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(),
                transport.timestamp_ns(sample.timestamp))
        while not self.closing.is_set():
            try:
                self.queue.put(item, timeout=0.2)
                return
            except queue.Full:
                continue  # the writer is behind: hold Zenoh (and so the trainer) back

    # -- main thread ------------------------------------------------------------------
    def warn(self, message: str) -> None:
        print(f"asmq recorder: {message}", file=sys.stderr, flush=True)

    def handle(self, key: str, payload: bytes, t_ns: int, sent_ns: int | None = None) -> None:
        topic = transport.topic_of(key, self.prefix, self.run_id)
        if topic not in RUN_TOPICS:
            return  # acks and anything else below the run are not part of the recording
        if self.config is None:
            if topic == "/config":
                self.open(payload)
            else:
                self.pending.append((topic, payload, t_ns, sent_ns))
            return
        self.write(topic, payload, t_ns, sent_ns)

    def open(self, config_bytes: bytes) -> None:
        try:
            config = pb.RunConfig.FromString(config_bytes)
        except Exception:
            raise transport.TransportError(
                f"the run config of {self.run_id} does not decode"
            ) from None
        path = self.out / segment_file_name(config.run_id or self.run_id, config.segment)
        try:
            self.writer = RecordingWriter(path, config_bytes, per_step=getattr(self.args, "per_step", False))
        except RecordingError as exc:
            raise _usage(str(exc)) from None
        self.config = config
        self.steps = SeqTracker("step", config.start_seq, self.warn)
        self.evals = SeqTracker("eval step", config.start_seq, self.warn)
        pending, self.pending = self.pending, []
        for topic, payload, t_ns, sent_ns in pending:
            self.write(topic, payload, t_ns, sent_ns)

    def write(self, topic: str, payload: bytes, t_ns: int, sent_ns: int | None = None) -> None:
        if topic == "/config":
            return  # written once, when the file was opened
        self.writer.write(topic, payload, t_ns, sent_ns)
        if topic == "/steps":
            block = pb.StepBlockHeader.FromString(payload)
            self.steps.add(block.seq)
            self.step_count += block.steps
            if self.args.throttle_ms > 0:
                time.sleep(self.args.throttle_ms / 1000.0)
        elif topic == "/eval/steps":
            block = pb.EvalStepBlockHeader.FromString(payload)
            self.evals.add(block.seq)
            self.eval_step_count += block.steps
        elif topic == "/end":
            self.end = pb.RunEnd.FromString(payload)
        elif topic == "/eval/end":
            self.eval_end = pb.EvalEnd.FromString(payload)

    def done(self) -> bool:
        if self.config is None or self.end is None or self.eval_end is None:
            return False
        return self.steps.complete(self.end.blocks) and self.evals.complete(self.end.blocks)

    def query_config(self, session) -> None:
        key = transport.run_key(self.prefix, self.run_id, "config")
        for reply in session.get(key, timeout=1.0):
            if reply.ok is not None and self.config is None:
                self.open(reply.ok.payload.to_bytes())

    def trainer_alive(self, session) -> bool:
        return "trainer" in transport.alive_roles(session, self.prefix, self.run_id)

    def loop(self, session) -> str:
        """Write until the run is complete, a signal, or the timeout; says which."""
        timeout = self.args.timeout
        last_query = 0.0
        while True:
            if self.stopping.is_set():
                return "signal"
            try:
                item = self.queue.get(timeout=0.1)
            except queue.Empty:
                item = None
            now = time.monotonic()
            if item is not None:
                self.last_news = now
                self.handle(*item)
                # drain what is there without re-checking the clock every time
                for _ in range(64):
                    try:
                        self.handle(*self.queue.get_nowait())
                    except queue.Empty:
                        break
            if self.done():
                return "complete"
            if self.config is None and now - last_query >= CONFIG_QUERY_EVERY_S:
                last_query = now
                self.query_config(session)
                if self.done():
                    return "complete"
            idle = now - self.last_news
            if (
                item is None
                and self.end is not None
                and self.eval_end is not None
                and idle >= min(timeout, GRACE_AFTER_ENDS_S)
            ):
                return "incomplete"
            if item is None and idle >= timeout:
                if self.end is not None:
                    return "timeout"
                if not self.trainer_alive(session):
                    return "trainer gone"
                self.last_news = now  # the trainer is alive, only quiet: keep waiting

    def stop_listening(self) -> None:
        self.closing.set()  # a callback waiting on a full queue gives up
        if self.subscriber is not None:
            try:
                self.subscriber.undeclare()
            except Exception:
                pass
            self.subscriber = None

    def finish(self, session, reason: str) -> int:
        self.stop_listening()
        cfg = self.config
        if cfg is None:
            if reason == "signal":
                print(
                    f"asmq recorder: stopped before run {self.run_id} sent its config; "
                    "nothing was written"
                )
                return 0
            raise transport.TransportError(
                f"no run config for {self.run_id} within {self.args.timeout:g} s and no "
                "trainer alive for it; start the trainer or check --run and the endpoints"
            )
        # What is still queued was received: write it before closing.
        while True:
            try:
                self.handle(*self.queue.get_nowait())
            except queue.Empty:
                break
        self.writer.close()
        end_blocks = self.end.blocks if self.end is not None else None
        missing_steps = self.steps.missing(end_blocks)
        missing_evals = self.evals.missing(end_blocks)
        if missing_steps:
            self.warn(
                f"missing step blocks {_ranges(missing_steps)} "
                f"({_plural(len(missing_steps), 'block')})"
            )
        if missing_evals:
            self.warn(
                f"missing eval step blocks {_ranges(missing_evals)} "
                f"({_plural(len(missing_evals), 'block')})"
            )
        if self.end is None:
            self.warn("no end message: the run did not finish")
        elif self.eval_end is None:
            self.warn("no eval end message: the evaluator did not finish")
        complete = reason == "complete"
        blocks = len(self.steps.seen)
        # Ack.blocks counts like RunEnd.blocks: sequence numbers start_seq .. blocks-1 are here.
        contiguous = self.steps.start
        while contiguous in self.steps.seen:
            contiguous += 1
        if complete:
            ack = pb.Ack(
                role="recorder",
                blocks=contiguous,
                steps=self.step_count,
                path=str(self.writer.path),
            )
            transport.put(
                session,
                transport.run_key(self.prefix, self.run_id, "ack/recorder"),
                ack.SerializeToString(),
            )
        size = self.writer.path.stat().st_size
        if missing_steps or missing_evals:
            gaps = (
                f"missing {_plural(len(missing_steps), 'step block')} and "
                f"{_plural(len(missing_evals), 'eval block')}"
            )
        else:
            gaps = "no gaps"
        per_step = f"{size / self.step_count:.1f} B/step" if self.step_count else "no steps"
        print(
            f"recorded {self.writer.path}: {_plural(self.step_count, 'step')} in "
            f"{_plural(blocks, 'block')}, {gaps}, {format_size(size)} ({per_step})",
            flush=True,
        )
        if reason == "signal":
            print(
                f"note: stopped by {self.stop_signal}; run {self.run_id} was not complete "
                "(the file is finished and readable)",
                flush=True,
            )
            return 0
        if complete:
            time.sleep(LINGER_AFTER_ACK_S)  # let the ack leave before the session closes
            return 0
        if reason == "trainer gone":
            self.warn(f"the trainer left without finishing run {self.run_id}")
        elif reason == "timeout":
            self.warn(f"gave up after {self.args.timeout:g} s without news after the end message")
        elif reason == "incomplete":
            self.warn("both end messages arrived but blocks are missing: they were lost")
        return 1

    def discover(self, session) -> str | None:
        """The first run with a live trainer (None if a signal came first)."""
        deadline = time.monotonic() + self.args.timeout
        while not self.stopping.is_set():
            try:
                return transport.discover_run(session, self.prefix, 1.0)
            except transport.TransportError:
                if time.monotonic() >= deadline:
                    raise transport.TransportError(
                        f"no trainer found under {self.prefix}/run/* within "
                        f"{self.args.timeout:g} s; start one or give --run and the endpoints"
                    ) from None
        return None

    def run(self) -> int:
        args = self.args
        session = transport.open_session(transport.endpoints_from(args))
        token = None
        try:
            self.run_id = args.run or self.discover(session)
            if self.run_id is None:
                print("asmq recorder: stopped before a run was found; nothing was written")
                return 0
            self.subscriber = session.declare_subscriber(
                transport.run_key(self.prefix, self.run_id, "**"), self.on_sample
            )
            token = session.liveliness().declare_token(
                transport.run_key(self.prefix, self.run_id, "alive/recorder")
            )
            reason = self.loop(session)
            return self.finish(session, reason)
        finally:
            self.stop_listening()
            if self.writer is not None and not self.writer.closed:
                self.writer.close()
            if token is not None:
                try:
                    token.undeclare()
                except Exception:
                    pass
            session.close()


def run_recorder(args) -> int:
    if args.timeout <= 0:
        raise _usage(f"--timeout must be positive, got {args.timeout:g}")
    if args.throttle_ms < 0:
        raise _usage(f"--throttle-ms must be 0 or more, got {args.throttle_ms:g}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _usage(f"--out {out} is a file, not a folder")
    if not out.exists():
        if not out.parent.exists():
            raise _usage(f"--out {out}: folder {out.parent} does not exist")
        out.mkdir()
    recorder = Recorder(args)

    def on_signal(signum, _frame):
        recorder.stop_signal = signal.Signals(signum).name
        recorder.stopping.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return recorder.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
