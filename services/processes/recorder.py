"""`asmq recorder`: write every message of one run to an MCAP file, bytes in, bytes out.

Order of business: open the session, find the run, subscribe to `{run}/**`, then declare
`alive/recorder` (so a trainer that sees the token already has the subscription). The run
config comes from the trainer's put or, when that was missed, from its queryable. Messages
that arrive before the config are held and written once the file is open.

Nothing is written unchecked: every sample goes through `intake.Intake` (schema, run id,
seq window, episode numbering, sender) and one that fails is logged, counted (the MCAP
metadata record `asmq.rejected`) and dropped. The file's name comes from `--out` and
`--run` only. While it writes, the recorder publishes `progress/recorder` (an Ack whose
`blocks` is one past the last block that is flushed with its eval block, summary and score),
so the trainer keeps no checkpoint ahead of the file.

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
from asmq.services import transport, trust
from asmq.services.errors import UsageError
from asmq.services.lock import RunLock
from asmq.services.processes.intake import Intake, span_count
from asmq.services.processes.startup import freeze_startup_objects
from asmq.services.recording.errors import RecordingError
from asmq.services.recording.segments import format_size, segment_file_name
from asmq.services.recording.writer import RecordingWriter
from asmq.services.wording import format_ranges, plural

QUEUE_MESSAGES = 256  # samples waiting for the writer before Zenoh is made to wait
CONFIG_QUERY_EVERY_S = 1.0
LINGER_AFTER_ACK_S = 0.3
# With both end messages in, a block still missing is lost (each sender's messages arrive in
# order); wait this long for news before finishing with the gaps reported.
GRACE_AFTER_ENDS_S = 2.0
RUN_TOPICS = frozenset("/" + t for t in transport.TOPICS)
PENDING_MAX = 1024  # samples held before the config; a flood beyond is dropped
PROGRESS_EVERY_S = 0.5
REJECTED_METADATA = "asmq.rejected"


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
    return UsageError(message)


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
        self.intake: Intake | None = None
        self.rejections = trust.Rejections("asmq recorder")
        self.pending: list[tuple[str, bytes, int, str | None, int | None]] = []
        self.step_count = 0
        self.eval_step_count = 0
        self.last_news = time.monotonic()
        self.progress_sent = -1
        self.last_progress = 0.0
        self.progress_box = b""
        self.progress_ready = threading.Event()
        self.progress_thread: threading.Thread | None = None

    # -- Zenoh side (callback threads) --------------------------------------------------
    def on_sample(self, sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(),
                trust.sender_of(sample), transport.timestamp_ns(sample.timestamp))
        while not self.closing.is_set():
            try:
                self.queue.put(item, timeout=0.2)
                return
            except queue.Full:
                continue  # the writer is behind: hold Zenoh (and so the trainer) back

    # -- main thread ------------------------------------------------------------------
    def warn(self, message: str) -> None:
        print(f"asmq recorder: {message}", file=sys.stderr, flush=True)

    @property
    def steps(self):
        return self.intake.steps

    @property
    def evals(self):
        return self.intake.evals

    @property
    def end(self) -> pb.RunEnd | None:
        return self.intake.end

    @property
    def eval_end(self) -> pb.EvalEnd | None:
        return self.intake.eval_end

    def handle(self, key: str, payload: bytes, t_ns: int, sender: str | None,
               sent_ns: int | None = None) -> None:
        """One received sample (`sent_ns`: its sender's timestamp, the MCAP publish time)."""
        topic = transport.topic_of(key, self.prefix, self.run_id)
        if topic not in RUN_TOPICS:
            return  # acks, progress and liveliness below the run are not recorded
        if self.config is None and topic != "/config":
            if len(self.pending) < PENDING_MAX:
                self.pending.append((key, payload, t_ns, sender, sent_ns))
            else:
                self.rejections.add(key, sender, "too many messages before the run config")
            return
        try:
            msg = self.intake.accept(topic[1:], payload, sender)
        except trust.Rejected as exc:
            self.rejections.add(key, sender, str(exc))
            return
        if topic == "/config":
            if msg is not None:
                self.open(msg, payload)
            return
        self.writer.write(topic, payload, t_ns, sent_ns)
        if topic == "/steps":
            self.step_count += msg.header.steps
            if self.args.throttle_ms > 0:
                time.sleep(self.args.throttle_ms / 1000.0)
        elif topic == "/eval/steps":
            self.eval_step_count += msg.steps

    def open(self, config: pb.RunConfig, config_bytes: bytes) -> None:
        """Open the segment's file: its name from --out and --run, never from the wire."""
        path = self.out / segment_file_name(self.run_id, config.segment)
        try:
            self.writer = RecordingWriter(path, config_bytes,
                                          per_step=getattr(self.args, "per_step", False))
        except RecordingError as exc:
            raise _usage(str(exc)) from None
        except OSError as exc:
            raise _usage(f"cannot write {path}: {exc.strerror or exc}") from None
        self.config = config
        pending, self.pending = self.pending, []
        for item in pending:
            self.handle(*item)

    def done(self) -> bool:
        if self.config is None or self.end is None or self.eval_end is None:
            return False
        return self.steps.complete(self.end.blocks) and self.evals.complete(self.end.blocks)

    def settled(self) -> int:
        return self.intake.settled(self.config.start_seq)

    def send_progress(self, session) -> None:
        """Flush, then tell the trainer how far the file is whole (see the module doc).
        The put happens on a thread of its own: from this thread it could wait on Zenoh
        while Zenoh's callback waits on this thread's queue."""
        self.writer.flush()
        blocks = self.settled()
        if blocks != self.progress_sent:
            self.progress_sent = blocks
            self.progress_box = pb.Ack(role="recorder", blocks=blocks,
                                       steps=self.step_count).SerializeToString()
            if self.progress_thread is None:
                self.progress_thread = threading.Thread(
                    target=self._progress_loop, args=(session,), name="progress", daemon=True)
                self.progress_thread.start()
            self.progress_ready.set()

    def _progress_loop(self, session) -> None:
        key = transport.run_key(self.prefix, self.run_id, "progress/recorder")
        while not self.closing.is_set():
            if not self.progress_ready.wait(0.2):
                continue
            self.progress_ready.clear()
            try:
                transport.put(session, key, self.progress_box)
            except Exception:
                return  # the session is closing

    def query_config(self, session) -> None:
        key = transport.run_key(self.prefix, self.run_id, "config")
        for reply in session.get(key, timeout=1.0):
            if reply.ok is not None and self.config is None:
                sender = str(reply.replier_id.zid) if reply.replier_id is not None else None
                self.handle(str(reply.ok.key_expr), reply.ok.payload.to_bytes(),
                            time.time_ns(), sender)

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
            try:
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
                if self.config is not None and now - self.last_progress >= PROGRESS_EVERY_S:
                    self.last_progress = now
                    self.send_progress(session)
            except RecordingError:
                return "disk"  # ENOSPC and the like: stop taking samples, keep the file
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
            if (item is None and self.end is not None and self.eval_end is None
                    and idle >= GRACE_AFTER_ENDS_S and now - last_query >= 1.0):
                last_query = now
                if "evaluator" not in transport.alive_roles(session, self.prefix, self.run_id):
                    return "evaluator gone"  # no eval end will come: finish with the gaps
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
        if reason != "disk":
            while True:
                try:
                    self.handle(*self.queue.get_nowait())
                except queue.Empty:
                    break
                except RecordingError:
                    reason = "disk"
                    break
        if self.rejections.total:
            try:
                self.writer.add_metadata(REJECTED_METADATA, self.rejections.as_metadata())
            except RecordingError:
                reason = "disk"
        try:
            self.writer.close()
        except RecordingError:
            reason = "disk"
        if reason == "disk":
            self.warn(f"{self.writer.error}; the file keeps what was flushed before "
                      f"(free space, then resume the run)")
        end_blocks = self.end.blocks if self.end is not None else None
        missing_steps = self.steps.missing_spans(end_blocks)
        missing_evals = self.evals.missing_spans(end_blocks)
        n_steps, n_evals = span_count(missing_steps), span_count(missing_evals)
        if missing_steps:
            self.warn(f"missing step blocks {format_ranges(missing_steps)} "
                      f"({plural(n_steps, 'block')})")
        if missing_evals:
            self.warn(f"missing eval step blocks {format_ranges(missing_evals)} "
                      f"({plural(n_evals, 'block')})")
        if self.end is None:
            self.warn("no end message: the run did not finish")
        elif self.eval_end is None:
            self.warn("no eval end message: the evaluator did not finish")
        if self.rejections.total:
            self.warn(f"rejected {plural(self.rejections.total, 'message')} "
                      f"(counted in the file's {REJECTED_METADATA} metadata)")
        complete = reason == "complete"
        blocks = len(self.steps.seen)
        if complete:
            # Ack.blocks counts like RunEnd.blocks: seqs start_seq .. blocks-1 are here,
            # each with its eval block, summary and score.
            ack = pb.Ack(role="recorder", blocks=self.settled(), steps=self.step_count,
                         path=str(self.writer.path))
            transport.put(
                session,
                transport.run_key(self.prefix, self.run_id, "ack/recorder"),
                ack.SerializeToString(),
            )
        size = self.writer.path.stat().st_size
        if missing_steps or missing_evals:
            gaps = (f"missing {plural(n_steps, 'step block')} and "
                    f"{plural(n_evals, 'eval block')}")
        else:
            gaps = "no gaps"
        per_step = f"{size / self.step_count:.1f} B/step" if self.step_count else "no steps"
        print(
            f"recorded {self.writer.path}: {plural(self.step_count, 'step')} in "
            f"{plural(blocks, 'block')}, {gaps}, {format_size(size)} ({per_step})",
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
        elif reason == "evaluator gone":
            self.warn(f"the evaluator left without finishing run {self.run_id}")
        elif reason == "timeout":
            self.warn(f"gave up after {self.args.timeout:g} s without news after the end message")
        elif reason == "incomplete":
            self.warn("both end messages arrived but blocks are missing: they were lost")
        return 1 if reason != "disk" else 3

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
        freeze_startup_objects()
        token = None
        try:
            self.run_id = args.run or self.discover(session)
            if self.run_id is None:
                print("asmq recorder: stopped before a run was found; nothing was written")
                return 0
            trust.check_run_id(self.run_id)
            self.intake = Intake(self.run_id, self.warn)
            self.lock = RunLock(self.out, self.run_id, "recorder")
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
            if getattr(self, "lock", None) is not None:
                self.lock.release()


def run_recorder(args) -> int:
    if args.timeout <= 0:
        raise _usage(f"--timeout must be positive, got {args.timeout:g}")
    if args.throttle_ms < 0:
        raise _usage(f"--throttle-ms must be 0 or more, got {args.throttle_ms:g}")
    from asmq.services.flags import check_folder_writable

    transport.endpoints_from(args)  # --run and --zenoh-config, checked before anything
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _usage(f"--out {out} is a file, not a folder")
    if not out.exists() and not out.parent.exists():
        raise _usage(f"--out {out}: folder {out.parent} does not exist")
    check_folder_writable(out, "--out")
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
