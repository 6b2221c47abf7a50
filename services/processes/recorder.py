"""`asmq recorder`: write every message of one run to an MCAP file, bytes in, bytes out.

Order of business: open the session, find the run, subscribe to `{run}/**`, then declare
`alive/recorder` (so a trainer that sees the token already has the subscription). The run
config comes from the trainer's put or, when that was missed, from its queryable. Messages
that arrive before the config are held (up to `PENDING_MAX` and `PENDING_MAX_BYTES`) and
written once the file is open.

Nothing is written unchecked: every sample goes through `intake.Intake` (schema, run id,
seq window, episode numbering, sender) and one that fails is logged, counted (the MCAP
metadata record `asmq.rejected`) and dropped. The file's name comes from `--out` and
`--run` only. While it writes, the recorder reports `progress/recorder` every 0.5 s (an Ack
whose `blocks` is one past the last block that is flushed with its eval block, summary and
score), so the trainer keeps no checkpoint ahead of the file.

The Zenoh callbacks hand samples to a queue that the main thread writes out; they never
wait, so a slow recorder holds no link (the trainer's window, `retention`, holds the
trainer back instead). Step blocks and eval blocks are written in seq order, each once
(`reorder.InOrder`); one missed (a link closed while the recorder was paused, a restart) it
asks its producer for again, and the summaries, scores and ends come through their
publishers' history. A recorder started again on a segment whose file exists (killed
mid-run: `asmq run` starts it again) takes over that file: it copies what the one before
flushed into a new file, renames it over the old one and goes on from there.

Why it stopped, and the exit status of each reason, is the table `STOPS`.
"""

from __future__ import annotations

import enum
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import (
    ACK,
    BY_MCAP_TOPIC,
    CONFIG,
    END,
    EPISODES,
    EVAL_END,
    EVAL_EPISODES,
    EVAL_STEPS,
    EVALUATOR,
    RECORDER,
    STEPS,
    TRAINER,
    alive_key,
)
from asmq.services import transport, trust
from asmq.services.errors import EXIT_FAULT, EXIT_OK, RecordingError, TransportError, UsageError
from asmq.services.flags import check_folder_writable
from asmq.services.joining import find_run
from asmq.services.lock import RunLock
from asmq.services.logs import process_logger
from asmq.services.processes.intake import Intake, span_count
from asmq.services.processes.progress import ProgressReporter
from asmq.services.processes.reorder import InOrder, fetch, seq_of
from asmq.services.processes.startup import freeze_startup_objects, keep_freed_memory
from asmq.services.processes.takeover import check_owner, take_over, takeover_path
from asmq.services.recording.segments import format_size, segment_file_name
from asmq.services.recording.writer import (
    ZSTD_LEVEL,
    RecordingWriter,
    add_zstd_flag,
    check_zstd_level,
)
from asmq.services.signals import Signals, capture_signals
from asmq.services.wording import format_ranges, plural

log = process_logger("recorder")

CONFIG_QUERY_EVERY_S = 1.0
# The acknowledgement is put again every ACK_EVERY_S until the trainer has left (it leaves
# once it has it), for at most ACK_FOR_S; a trainer unseen for TRAINER_AWAY_S is not coming.
ACK_EVERY_S = 0.5
ACK_FOR_S = 10.0
TRAINER_AWAY_S = 2.0
PENDING_MAX = 1024  # samples held before the config; a flood beyond is dropped
PENDING_MAX_BYTES = 64 << 20  # ... and their bytes
PROGRESS_EVERY_S = 0.5
# The topics whose publishers keep their history: the recorder takes them from there (a
# link that closed and came back, or a recorder started again, gets them all again).
HISTORY = (EPISODES, EVAL_EPISODES, END, EVAL_END)
HISTORY_TOPICS = frozenset(topic.mcap_topic for topic in HISTORY)
HISTORY_AGAIN_S = 3.0  # the file stalled this long on a summary or score: ask again
REJECTED_METADATA = "asmq.rejected"


class Stop(enum.Enum):
    """Why the recorder stopped."""

    COMPLETE = "complete"
    SIGNAL = "signal"
    DISK = "disk"
    INCOMPLETE = "incomplete"
    TIMEOUT = "timeout"
    TRAINER_GONE = "trainer gone"
    EVALUATOR_GONE = "evaluator gone"


# Each reason's exit status and the line that explains it ({run}, {timeout}).
STOPS: dict[Stop, tuple[int | None, str]] = {
    Stop.COMPLETE: (EXIT_OK, ""),
    Stop.SIGNAL: (None, "stopped by a signal; run {run} was not complete (the file is "
                        "finished and readable)"),
    Stop.DISK: (EXIT_FAULT, "the disk refused a write; the file keeps what was flushed before "
                            "(free space, then resume the run)"),
    Stop.INCOMPLETE: (EXIT_FAULT, "both end messages arrived but blocks are missing, and "
                                  "their producers did not send them again within "
                                  "{timeout:g} s (resume the run)"),
    Stop.TIMEOUT: (EXIT_FAULT, "gave up after {timeout:g} s without news after the end "
                               "message"),
    Stop.TRAINER_GONE: (EXIT_FAULT, "the trainer left without finishing run {run}"),
    Stop.EVALUATOR_GONE: (EXIT_FAULT, "the evaluator was gone for {timeout:g} s without "
                                      "finishing run {run}"),
}


@dataclass(frozen=True)
class RecorderOptions:
    """What `asmq recorder` was asked to do (its command builds this from the flags)."""

    run_id: str | None
    prefix: str
    endpoints: transport.Endpoints
    out: Path
    timeout: float
    throttle_ms: float = 0.0
    per_step: bool = False
    zstd_level: int = ZSTD_LEVEL

    @classmethod
    def from_args(cls, args) -> RecorderOptions:
        if args.timeout <= 0:
            raise UsageError(f"--timeout must be positive, got {args.timeout:g}")
        if args.throttle_ms < 0:
            raise UsageError(f"--throttle-ms must be 0 or more, got {args.throttle_ms:g}")
        check_zstd_level(args.zstd_level)
        endpoints = transport.endpoints_from(args)  # --run and --zenoh-config, checked first
        out = Path(args.out)
        if not out.exists() and not out.parent.exists():
            raise UsageError(f"--out {out}: folder {out.parent} does not exist")
        check_folder_writable(out, "--out")
        return cls(args.run, args.prefix, endpoints, out, args.timeout, args.throttle_ms,
                   args.per_step, args.zstd_level)


class Recorder:
    def __init__(self, options: RecorderOptions, stop: Signals):
        self.options = options
        self.prefix = options.prefix
        self.out = options.out
        self.stop = stop
        self.queue: queue.SimpleQueue = queue.SimpleQueue()  # unbounded: see the module doc
        self.closing = threading.Event()  # set when the recorder stops taking samples
        self.subscriber = None
        self.presence: transport.Presence | None = None  # the run's roles, once listening
        self.writer: RecordingWriter | None = None
        self.config: pb.RunConfig | None = None
        self.intake: Intake | None = None
        self.rejections = trust.Rejections("asmq recorder")
        self.pending: list[tuple[str, bytes, int, str | None, int | None]] = []
        self.pending_bytes = 0
        self.step_count = 0
        self.last_news = time.monotonic()
        self.last_progress = 0.0
        self.evaluator_gone_since: float | None = None
        self.reporter: ProgressReporter | None = None
        self.run_id: str | None = options.run_id
        self.orders: dict[str, InOrder] = {}  # /steps and /eval/steps, once the config came
        self.taken_over = 0  # blocks read back from the file of the recorder before
        self.history_subs: list = []
        self.settled_at = (-1, 0.0)  # the file's progress, and since when

    # -- Zenoh side (callback threads) --------------------------------------------------
    def on_sample(self, sample) -> None:
        """The run's live samples, but those that come with their publishers' history."""
        topic = transport.topic_of(str(sample.key_expr), self.prefix, self.run_id)
        if topic in BY_MCAP_TOPIC and topic not in HISTORY_TOPICS:
            self.on_history_sample(sample)  # acks, progress, liveliness: not recorded

    def on_history_sample(self, sample) -> None:
        if not self.closing.is_set():
            self.queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(),
                            trust.sender_of(sample), transport.timestamp_ns(sample.timestamp)))

    # -- main thread ------------------------------------------------------------------
    def warn(self, message: str) -> None:
        log.warning(f"recorder: {message}")

    @property
    def end(self) -> pb.RunEnd | None:
        return self.intake.end

    @property
    def eval_end(self) -> pb.EvalEnd | None:
        return self.intake.eval_end

    def take(self, key: str, payload: bytes, t_ns: int, sender: str | None,
             sent_ns: int | None = None) -> None:
        """One sample: a block through its stream's in-order gate, anything else as is."""
        topic = transport.topic_of(key, self.prefix, self.run_id)
        order = self.orders.get(topic)
        seq = None if order is None else seq_of(payload)
        if seq is None:
            self.handle(key, payload, t_ns, sender, sent_ns)
            return
        try:
            order.take(seq, (key, payload, t_ns, sender, sent_ns), len(payload),
                       lambda: self.intake.check_early(topic[1:], payload, sender), self.handle)
        except trust.Rejected as exc:
            self.rejections.add(key, sender, str(exc))

    def handle(self, key: str, payload: bytes, t_ns: int, sender: str | None,
               sent_ns: int | None = None, own: bool = False) -> bool:
        """One received sample (`sent_ns`: its sender's timestamp, the MCAP publish time)."""
        topic = transport.topic_of(key, self.prefix, self.run_id)
        if self.config is None and topic != CONFIG.mcap_topic:
            if len(self.pending) < PENDING_MAX and \
                    self.pending_bytes + len(payload) <= PENDING_MAX_BYTES:
                self.pending.append((key, payload, t_ns, sender, sent_ns))
                self.pending_bytes += len(payload)
            else:
                self.rejections.add(key, sender, "too many messages before the run config")
            return True
        try:
            msg = self.intake.accept(topic[1:], payload, sender, own=own)
        except trust.Duplicate:
            return True  # it came again (a recovery answer, a history): it is written once
        except trust.Rejected as exc:
            self.rejections.add(key, sender, str(exc))
            return False
        if topic == CONFIG.mcap_topic:
            if msg is not None:
                self.open(msg, payload)
            return True
        steps = msg.header.steps if topic == STEPS.mcap_topic else 0
        # a block's log time, read by the check already (`times.log_time` would parse it again)
        logged = msg.header.last_unix_ns if steps else \
            msg.last_unix_ns if topic == EVAL_STEPS.mcap_topic else None
        if own:
            logged = t_ns  # its log time as the recorder before wrote it
        self.writer.write(topic, payload, t_ns, sent_ns, steps=steps, log_time_ns=logged)
        if steps:
            self.step_count += steps
            if self.options.throttle_ms > 0:
                time.sleep(self.options.throttle_ms / 1000.0)
        return True

    def open(self, config: pb.RunConfig, config_bytes: bytes) -> None:
        """Open the segment's file: its name from --out and --run, never from the wire."""
        path = self.out / segment_file_name(self.run_id, config.segment)
        existing = takeover_path(path)  # a recorder before this one was killed: take over
        if existing is not None:
            check_owner(path, existing[1], self.run_id, config.segment)
        target = path if existing is None else existing[0]
        try:
            if target != path:
                target.unlink(missing_ok=True)  # a takeover killed before it renamed
            self.writer = RecordingWriter(target, config_bytes, per_step=self.options.per_step,
                                          zstd_level=self.options.zstd_level)
        except RecordingError as exc:
            raise UsageError(str(exc)) from None
        except OSError as exc:
            raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None
        self.config = config
        if target != path:
            self.taken_over = take_over(self, path)
            self.warn(f"took over {path}: {plural(self.taken_over, 'step block')} from the "
                      "recorder before; the rest comes from the producers")
        start = config.start_seq
        self.orders = {STEPS.mcap_topic: InOrder(self.intake.steps.first_missing()),
                       EVAL_STEPS.mcap_topic: InOrder(self.intake.evals.first_missing())}
        assert start <= min(order.next for order in self.orders.values())
        pending, self.pending, self.pending_bytes = self.pending, [], 0
        for item in pending:
            self.take(*item)

    def key_of(self, topic: str) -> str:
        return transport.run_key(self.prefix, self.run_id, topic[1:])

    def ask_again(self, session, idle: float) -> None:
        """Ask the producers for blocks missing from the file (see the module doc)."""
        for topic, order in self.orders.items():
            if order.should_ask(idle) and not self.stream_complete(topic):
                key = self.key_of(topic)
                fetch(session, key, order.next, lambda payload, sender, key=key:
                      self.take(key, payload, time.time_ns(), sender))

    def stream_complete(self, topic: str) -> bool:
        tracker = self.intake.steps if topic == STEPS.mcap_topic else self.intake.evals
        return self.end is not None and tracker.complete(self.end.blocks)

    def done(self) -> bool:
        """Both ends, and every block up to them with its eval block, and every episode
        with its summary and score (they come on other subscriptions than the ends, so
        an end can come before the last score)."""
        if self.config is None or self.end is None or self.eval_end is None:
            return False
        return self.settled() >= self.end.blocks

    def settled(self) -> int:
        return self.intake.settled(self.config.start_seq)

    def report_progress(self, session) -> None:
        """Flush, then say how far the file is whole (see the module doc)."""
        self.writer.flush()
        if self.reporter is None:
            self.reporter = ProgressReporter(session, self.prefix, self.run_id, RECORDER,
                                             self.config.segment)
        settled = self.settled()
        self.reporter.update(settled, self.step_count)
        self.ask_for_history(session, settled)

    def ask_for_history(self, session, settled: int) -> None:
        """The file stalls on a summary, score or end that blocks after it do not wait
        for: subscribe to the history again, which brings every one its publisher kept
        (what came already is dropped as a duplicate). Zenoh's own recovery normally
        gets there first; this is for when it does not."""
        now = time.monotonic()
        if settled != self.settled_at[0]:
            self.settled_at = (settled, now)
            return
        stalled = now - self.settled_at[1] >= HISTORY_AGAIN_S
        blocks_past = settled in self.intake.steps.seen and settled in self.intake.evals.seen
        ended = self.end is not None and self.intake.steps.complete(self.end.blocks) and \
            self.intake.evals.complete(self.end.blocks)
        if stalled and (blocks_past or ended):
            self.settled_at = (settled, now)
            old, self.history_subs = self.history_subs, self.subscribe_history(session)
            for sub in old:
                sub.undeclare()

    def subscribe_history(self, session) -> list:
        return [transport.history_subscriber(
            session, transport.run_key(self.prefix, self.run_id, topic.key),
            self.on_history_sample) for topic in HISTORY]

    def query_config(self, session) -> None:
        key = transport.run_key(self.prefix, self.run_id, CONFIG.key)
        for reply in session.get(key, timeout=1.0):
            if reply.ok is not None and self.config is None:
                sender = str(reply.replier_id.zid) if reply.replier_id is not None else None
                self.handle(str(reply.ok.key_expr), reply.ok.payload.to_bytes(),
                            time.time_ns(), sender)

    def loop(self, session) -> Stop:
        """Write until the run is complete, a signal, or the timeout; says which."""
        timeout = self.options.timeout
        last_query = 0.0
        while True:
            if self.stop:
                return Stop.SIGNAL
            try:
                item = self.queue.get(timeout=0.1)
            except queue.Empty:
                item = None
            now = time.monotonic()
            try:
                if item is not None:
                    self.last_news = now
                    self.take(*item)
                    # drain what is there without re-checking the clock every time
                    for _ in range(64):
                        try:
                            self.take(*self.queue.get_nowait())
                        except queue.Empty:
                            break
                if self.done():
                    return Stop.COMPLETE
                if self.config is not None and now - self.last_progress >= PROGRESS_EVERY_S:
                    self.last_progress = now
                    self.report_progress(session)
                if self.config is not None:
                    self.ask_again(session, 0.0 if item is not None else now - self.last_news)
            except RecordingError:
                return Stop.DISK  # ENOSPC and the like: stop taking samples, keep the file
            if self.config is None and now - last_query >= CONFIG_QUERY_EVERY_S:
                last_query = now
                self.query_config(session)
                if self.done():
                    return Stop.COMPLETE
            idle = now - self.last_news
            ends = self.config is not None and self.end is not None
            if item is None and ends and self.eval_end is not None and idle >= timeout:
                return Stop.INCOMPLETE
            if EVALUATOR not in self.presence.roles:
                self.evaluator_gone_since = self.evaluator_gone_since or now
            else:
                self.evaluator_gone_since = None
            if (item is None and ends and self.eval_end is None and self.evaluator_gone_since
                    and now - self.evaluator_gone_since >= timeout):
                return Stop.EVALUATOR_GONE  # no eval end will come: finish with the gaps
            if item is None and idle >= timeout:
                if ends:
                    return Stop.TIMEOUT
                if self.presence.gone(TRAINER):
                    if self.config is None:
                        raise TransportError(
                            f"no run config for {self.run_id} within {timeout:g} s and no "
                            "trainer alive for it; start the trainer or check --run and the "
                            "endpoints")
                    return Stop.TRAINER_GONE
                self.last_news = now  # the trainer is alive, only quiet: keep waiting

    def stop_listening(self) -> None:
        self.closing.set()  # a callback waiting on a full queue gives up
        if self.reporter is not None:
            self.reporter.close()
        for sub in [self.subscriber, *self.history_subs]:
            try:
                if sub is not None:
                    sub.undeclare()
            except Exception:
                pass
        self.subscriber, self.history_subs = None, []

    def close_file(self, reason: Stop) -> Stop:
        """Write what is still queued (it was received), the blocks kept for an earlier one
        that never came, the rejections, the summary."""
        if reason is not Stop.DISK:
            try:
                while True:
                    self.take(*self.queue.get_nowait())
            except queue.Empty:
                pass
            except RecordingError:
                reason = Stop.DISK
            try:
                for order in self.orders.values():  # received: written, gaps and all
                    for seq in sorted(order.early):
                        self.handle(*order.early.pop(seq)[0])
            except RecordingError:
                reason = Stop.DISK
        try:
            if self.rejections.total:
                self.writer.add_metadata(REJECTED_METADATA, self.rejections.as_metadata())
            self.writer.close()
        except RecordingError:
            reason = Stop.DISK
        return reason

    def report(self, reason: Stop) -> None:
        """What the file holds, the gaps, and why it stopped: one line each."""
        end_blocks = self.end.blocks if self.end is not None else None
        missing_steps = self.intake.steps.missing_spans(end_blocks)
        missing_evals = self.intake.evals.missing_spans(end_blocks)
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
        writer = self.writer
        steps, blocks = writer.flushed_steps, writer.flushed_blocks
        if reason is Stop.DISK:
            self.warn(f"{writer.error}")
        size = writer.path.stat().st_size
        gaps = (f"missing {plural(n_steps, 'step block')} and {plural(n_evals, 'eval block')}"
                if missing_steps or missing_evals else "no gaps")
        per_step = f"{size / steps:.1f} B/step" if steps else "no steps"
        print(f"recorded {writer.path}: {plural(steps, 'step')} in {plural(blocks, 'block')} "
              f"on disk, {gaps}, {format_size(size)} ({per_step})", flush=True)

    def finish(self, session, reason: Stop) -> int:
        self.stop_listening()
        reason = self.close_file(reason)
        if reason is Stop.COMPLETE:
            # Ack.blocks counts like RunEnd.blocks: seqs start_seq .. blocks-1 are here,
            # each with its eval block, summary and score.
            ack = pb.Ack(role=RECORDER, blocks=self.settled(), steps=self.step_count,
                         path=str(self.writer.path), run_id=self.run_id,
                         segment=self.config.segment)
            self.deliver_ack(session, ack.SerializeToString())
        self.report(reason)
        status, line = STOPS[reason]
        if line:
            self.warn(line.format(run=self.run_id, timeout=self.options.timeout))
        return self.stop.exit_code if reason is Stop.SIGNAL else status

    def deliver_ack(self, session, payload: bytes) -> None:
        """Put the acknowledgement until the trainer has it, which it shows by leaving (its
        token goes): a put made while a link is down (just after a pause) goes nowhere, so
        one is not enough."""
        key = transport.run_key(self.prefix, self.run_id, ACK.key)
        transport.put(session, key, payload)  # at least once, stop signal or not
        started = seen = time.monotonic()
        was_there = False
        while time.monotonic() - started < ACK_FOR_S and not self.stop:
            there = TRAINER in self.presence.roles
            if there:
                transport.put(session, key, payload)
                seen, was_there = time.monotonic(), True
            elif was_there or time.monotonic() - seen > TRAINER_AWAY_S:
                return  # it left with the ack, or it is not there to be told
            time.sleep(ACK_EVERY_S if there else 0.05)

    def discover(self, session) -> str | None:
        """The first run with a live trainer (None if a signal came first)."""
        run_id = transport.discover_run(session, self.prefix, self.options.timeout,
                                        stop=lambda: bool(self.stop))
        return run_id

    def run(self) -> int:
        endpoints, _ = find_run(self.options.endpoints, self.out, self.run_id, RECORDER,
                                self.options.timeout, stop=lambda: bool(self.stop))
        session = transport.open_session(endpoints)
        freeze_startup_objects()
        keep_freed_memory()
        token, lock = None, None
        try:
            self.run_id = self.run_id or self.discover(session)
            if self.run_id is None:
                print("recorder: stopped before a run was found; nothing was written")
                return self.stop.exit_code
            trust.check_run_id(self.run_id)
            self.intake = Intake(self.run_id, self.warn, generation=lambda role: (
                0 if self.presence is None else self.presence.generation(role)))
            lock = RunLock(self.out, self.run_id, RECORDER)
            self.subscriber = session.declare_subscriber(
                transport.run_key(self.prefix, self.run_id, "**"), self.on_sample)
            self.history_subs = self.subscribe_history(session)
            self.presence = transport.Presence(session, self.prefix, self.run_id)
            token = session.liveliness().declare_token(
                transport.run_key(self.prefix, self.run_id, alive_key(RECORDER)))
            reason = self.loop(session)
            if self.config is None:
                self.stop_listening()
                print(f"recorder: stopped before run {self.run_id} sent its config; "
                      "nothing was written")
                return self.stop.exit_code if reason is Stop.SIGNAL else EXIT_FAULT
            return self.finish(session, reason)
        finally:
            self.stop_listening()
            if self.writer is not None and not self.writer.closed:
                try:
                    self.writer.close()
                except RecordingError:
                    pass
            if token is not None:
                try:
                    token.undeclare()
                except Exception:
                    pass
            session.close()
            if lock is not None:
                lock.release()


def run_recorder(args) -> int:
    options = RecorderOptions.from_args(args)
    with capture_signals("asmq recorder") as stop:
        return Recorder(options, stop).run()


def add_arguments(p) -> None:
    p.description = (
        "Subscribe to a run and write every message to {out}/{run_id}.mcap "
        "(segment n > 0: {run_id}.part{n}.mcap). Exits 0 when nothing is missing, 1 when "
        "blocks are missing, the run did not end or the disk refused a write, 128+N when "
        "stopped by signal N, 2 on bad input."
    )
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="folder for the recordings, where the run file {run_id}.json is "
                   "found too (default: recordings)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S",
                   help="give up after this many seconds without news: finding the run, "
                   "or waiting for missing blocks after the end message (default: 60)")
    p.add_argument("--throttle-ms", type=float, default=0.0, metavar="MS",
                   help="sleep this long per step block written (to test a slow consumer)")
    p.add_argument("--per-step", action="store_true",
                   help="also write one message per step (/step, /eval/step) for plots in "
                   "generic tools such as Foxglove; ~10 us a step, for small runs")
    add_zstd_flag(p)
    transport.add_network_flags(p)
    p.set_defaults(func=run_recorder)
