"""`asmq evaluator`: scores every step and every episode with the oracle.

It is the only process that holds the oracle (the learners never see it). For each step
block it publishes an `EvalStepBlock` with the same sequence number (E(s, a), Π* and C*
per step), and an `EpisodeScore` when an episode's last block has been scored. After the
trainer's end message, once every block up to it is scored, it publishes `eval/end`, and
every 0.5 s `progress/evaluator` (its heartbeat). Blocks are scored in seq order, each
once (`reorder.InOrder`), on one thread; Zenoh's callbacks only queue them, and never wait,
so a slow evaluator never holds a link: the trainer's window (`retention`) is what holds
the trainer back. Blocks it missed (a link closed while it was paused, a restart) it asks
the trainer for again; its own eval blocks it keeps until the recorder's progress says they
are on disk, and answers the recorder's queries for them. Started again mid-run, it scores
from the first block the trainer still keeps (the start of an episode the recorder does not
hold whole), and the recorder drops what it already has.

It subscribes to the step blocks, and declares its token, only once the recorder's
subscription of `eval/steps` has reached it: a put with no matching subscriber is dropped
without a word (seen under load: the blocks lost at the start of a resumed segment).

Nothing from the wire is acted on unchecked (`intake.Intake`: schema, run id, seq window,
episode numbering, sender): a garbage or forged block or end is logged and dropped.

Exit status: 0 once everything up to the end is scored and the recorder has it; 128 + N
when stopped by signal N; 1 when the run ended without its end (the trainer gone for
`--timeout`), the recorder never acknowledged, or on a network error; 2 on bad input.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from asmq.dataset import Dataset
from asmq.metrics import Scorer
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.eval_codec import encode_eval_block
from asmq.schemas.topics import (
    ACK,
    CONFIG,
    END,
    EVAL_END,
    EVAL_EPISODES,
    EVAL_STEPS,
    EVALUATOR,
    RECORDER,
    RECORDER_PROGRESS,
    STEPS,
    TRAINER,
    alive_key,
)
from asmq.services import trust
from asmq.services.errors import EXIT_FAULT, EXIT_OK, TransportError, UsageError
from asmq.services.joining import find_run
from asmq.services.logs import process_logger
from asmq.services.patience import Patience, supervised_pids
from asmq.services.processes.intake import Intake
from asmq.services.processes.progress import ProgressReporter
from asmq.services.processes.reorder import InOrder, fetch, seq_of
from asmq.services.processes.retention import Retention, answer_recovery
from asmq.services.processes.startup import freeze_startup_objects, keep_freed_memory
from asmq.services.signals import Signals, capture_signals
from asmq.services.transport import (
    Endpoints,
    Presence,
    add_network_flags,
    discover_run,
    endpoints_from,
    history_publisher,
    history_size,
    history_subscriber,
    open_session,
    publisher,
    run_key,
)

log = process_logger("evaluator")


@dataclass(frozen=True)
class EvaluatorOptions:
    """What `asmq evaluator` was asked to do (its command builds this from the flags)."""

    run_id: str | None
    prefix: str
    endpoints: Endpoints
    out: Path  # where the run file is, to find the run without --connect
    timeout: float
    ack_timeout: float

    @classmethod
    def from_args(cls, args) -> EvaluatorOptions:
        if args.timeout <= 0 or args.ack_timeout < 0:
            raise UsageError("--timeout must be > 0 and --ack-timeout >= 0")
        return cls(args.run, args.prefix, endpoints_from(args), Path(args.out), args.timeout,
                   args.ack_timeout)


# After the end: the trainer's token gone this long means it has left (with the recorder's
# acknowledgement, or it gave up and says so itself).
TRAINER_LEFT_S = 3.0


class EpisodeTally:
    """Running totals of one episode's scores."""

    def __init__(self, task_steps: np.ndarray):
        self.score = 0
        self.steps = 0
        self.tasks = 0
        self.crashes = 0
        self.task_steps = task_steps  # steps per task index (Scorer.tally)


class Evaluator:
    def __init__(self, session, prefix: str, run_id: str, config: pb.RunConfig):
        self.session, self.prefix, self.run_id = session, prefix, run_id
        self.config = config
        dataset = Dataset.from_dict(json.loads(config.dataset_json))
        self.scorer = Scorer.for_dataset(dataset)
        self.pub_steps = publisher(session, run_key(prefix, run_id, EVAL_STEPS.key))
        # every eval block until the recorder has it on disk; a recorder asks for what it missed
        self.retention = Retention()
        self.recovery = answer_recovery(session, run_key(prefix, run_id, EVAL_STEPS.key),
                                        self.retention)
        episodes = json.loads(config.config_json).get("episodes", 0)
        self.pub_episodes = history_publisher(session, run_key(prefix, run_id, EVAL_EPISODES.key),
                                              history_size(episodes))
        self.pub_end = history_publisher(session, run_key(prefix, run_id, EVAL_END.key), 1)
        self.tallies: dict[tuple[int, bool], EpisodeTally] = {}
        self.end_blocks = config.start_seq
        self.last_seq: int | None = None  # the last block scored
        self.blocks = 0
        self.steps = 0
        self.episodes = 0

    def score_block(self, block: trust.CheckedBlock) -> None:
        """Score one checked block (see `intake.Intake`)."""
        msg, columns = block.header, block.records
        scores, optimal, remaining = self.scorer.score_columns(columns)
        payload = encode_eval_block(msg.seq, msg.episode, msg.greedy, msg.first_step, scores,
                                    optimal, remaining, msg.first_unix_ns, msg.last_unix_ns)
        self.retention.add(msg.seq, payload, msg.seq)
        self.pub_steps.put(payload)
        tally = self.tallies.get((msg.episode, msg.greedy))
        if tally is None:
            tally = self.tallies[(msg.episode, msg.greedy)] = EpisodeTally(
                self.scorer.new_counts())
        tally.score += int(scores.sum())
        tally.steps += len(scores)
        done, crashes = self.scorer.tally(columns, tally.task_steps)
        tally.tasks += done
        tally.crashes += crashes
        self.blocks += 1
        self.last_seq = msg.seq
        self.steps += len(scores)
        if msg.episode_done:
            del self.tallies[(msg.episode, msg.greedy)]
            self.episodes += 1
            task_steps, task_optimal, frontier = self.scorer.judge_tasks(tally.task_steps,
                                                                         tally.tasks)
            self.pub_episodes.put(pb.EpisodeScore(
                episode=msg.episode, greedy=msg.greedy, total_score=tally.score,
                total_steps=tally.steps, average_score=tally.score / max(tally.steps, 1),
                tasks_completed=tally.tasks, crashes=tally.crashes,
                optimal_steps=self.scorer.optimal_episode_steps, end_unix_ns=msg.last_unix_ns,
                tasks_total=len(self.scorer.task_optimal), task_steps=task_steps.tolist(),
                task_optimal_steps=task_optimal.tolist(), frontier_task=frontier,
            ).SerializeToString())

    def next_seq(self, start: int) -> int:
        """One past the last block scored (`start` before the first)."""
        return start if self.last_seq is None else self.last_seq + 1

    def wait_for_recorder(self, timeout: float, stop: Signals, presence: Presence) -> float:
        """Block until a subscriber of eval/steps is reachable from here; seconds waited.

        The recorder's subscription reaches the evaluator through the trainer, and a put
        with no matching subscriber is dropped without a word (the cause of the blocks lost
        at the start of a resumed segment under heavy load). The evaluator subscribes to
        the step blocks and declares its token only after this, so the trainer, which
        waits for the token, has published nothing yet."""
        started = next_look = time.monotonic()
        patience = Patience(supervised_pids(RECORDER))
        while not self.pub_steps.matching and not stop:
            now = time.monotonic()
            if now - started > timeout and patience.elapsed() > timeout:
                raise TransportError(f"no recorder reachable for eval/steps of run "
                                     f"{self.run_id} within {timeout:g} s{patience.said()}")
            if now >= next_look:  # a trainer that has gone will not bring one
                next_look = now + 1.0
                if presence.gone(TRAINER):
                    raise TransportError(f"the trainer of run {self.run_id} left before a "
                                         "recorder was reachable")
            time.sleep(0.02)
        return time.monotonic() - started

    def finish(self) -> None:
        """`eval/end`: every block of the segment is scored (`blocks` counts the segment's,
        some perhaps by an evaluator before this one; `steps` and `episodes` this one's)."""
        blocks = self.end_blocks - self.config.start_seq
        self.pub_end.put(pb.EvalEnd(blocks=blocks, steps=self.steps,
                                    episodes=self.episodes, run_id=self.run_id,
                                    segment=self.config.segment).SerializeToString())


def fetch_config(session, prefix: str, run_id: str, intake: Intake, timeout: float,
                 stop: Signals) -> pb.RunConfig | None:
    """The run's config from the trainer's queryable (it answers late joiners), checked
    by `intake`; None if a signal came first."""
    patience = Patience(supervised_pids(TRAINER))
    key = run_key(prefix, run_id, CONFIG.key)
    while patience.elapsed() < timeout and not stop:
        for reply in session.get(key, timeout=2.0):
            if reply.ok is None or intake.config is not None:
                continue
            sender = str(reply.replier_id.zid) if reply.replier_id is not None else None
            try:
                intake.accept_config(reply.ok.payload.to_bytes(), sender)
            except trust.Rejected as exc:
                log.warning(f"evaluator: rejected a config on {key} from {sender}: {exc}")
        if intake.config is not None:
            return intake.config
        stop.wait(0.2)
    if stop:
        return None
    raise TransportError(f"no config for run {run_id} within {timeout:g} s{patience.said()} "
                         "(is its trainer up?)")


class Inbox:
    """The queue between Zenoh's callbacks and the scoring thread. Unbounded, so that a
    callback never waits and never holds a link: what it can hold is bounded by the
    trainer's window, which does not publish past what the consumers hold."""

    def __init__(self):
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.closing = threading.Event()

    def callback(self, topic: str):
        def on_sample(sample) -> None:
            if not self.closing.is_set():
                self.queue.put((topic, str(sample.key_expr), sample.payload.to_bytes(),
                                trust.sender_of(sample)))
        return on_sample


def cmd_evaluator(args) -> int:
    options = EvaluatorOptions.from_args(args)
    with capture_signals("asmq evaluator") as stop:
        return evaluate(options, stop)


def evaluate(options: EvaluatorOptions, stop: Signals) -> int:
    endpoints, _ = find_run(options.endpoints, options.out, options.run_id, EVALUATOR,
                            options.timeout, stop=lambda: bool(stop))
    inbox = Inbox()
    session = open_session(endpoints)
    freeze_startup_objects()
    keep_freed_memory()
    subs, reporter, token = [], None, None
    prefix = options.prefix
    try:
        run_id = options.run_id or discover_run(session, prefix, options.timeout,
                                                stop=lambda: bool(stop))
        if run_id is None:
            return stop.exit_code
        intake = Intake(run_id, lambda text: log.warning(f"evaluator: {text}"))
        config = fetch_config(session, prefix, run_id, intake, options.timeout, stop)
        if config is None:
            return stop.exit_code
        evaluator = Evaluator(session, prefix, run_id, config)
        run = Scoring(session, prefix, run_id, config, intake, evaluator, inbox, stop,
                      options)
        presence = Presence(session, prefix, run_id)
        subs.append(presence)
        subs += [session.declare_subscriber(run_key(prefix, run_id, topic.key), run.on_recorder)
                 for topic in (ACK, RECORDER_PROGRESS)]
        reporter = ProgressReporter(session, prefix, run_id, EVALUATOR, config.segment)
        reporter.update(config.start_seq, 0)
        waited = evaluator.wait_for_recorder(options.timeout, stop, presence)
        # Only now the step blocks, then the token (the trainer publishes once it sees it):
        # a put with no matching subscriber is dropped, so nothing is scored before the
        # recorder can hear it.
        subs.append(session.declare_subscriber(run_key(prefix, run_id, STEPS.key),
                                               inbox.callback(STEPS.key)))
        subs.append(history_subscriber(session, run_key(prefix, run_id, END.key),
                                       inbox.callback(END.key)))
        token = session.liveliness().declare_token(run_key(prefix, run_id,
                                                           alive_key(EVALUATOR)))
        log.info(f"evaluator: scoring run {run_id} segment {config.segment} (the recorder was "
                 f"reachable after {waited:.2f} s)")
        run.catch_up(config.start_seq)  # a restart: what the trainer kept, from its start
        outcome = run.score_to_end(presence, reporter)
        if outcome is not None:
            return outcome
        evaluator.finish()
        log.info(f"evaluator: scored {evaluator.steps:,} steps in {evaluator.blocks} blocks, "
                 f"{evaluator.episodes} episodes")
        return run.wait_for_recorder_ack(presence)
    finally:
        inbox.closing.set()
        if reporter is not None:
            reporter.close()
        for sub in subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        del token
        session.close()


class Scoring:
    """The evaluator's main loop: blocks in seq order from the inbox and from the
    trainer's kept blocks, scored, until the end; then the wait for the recorder."""

    def __init__(self, session, prefix, run_id, config, intake, evaluator, inbox, stop,
                 options):
        self.session, self.run_id, self.config = session, run_id, config
        self.steps_key = run_key(prefix, run_id, STEPS.key)
        self.intake, self.evaluator, self.inbox = intake, evaluator, inbox
        self.stop, self.options = stop, options
        self.rejections = trust.Rejections("evaluator")
        self.order = InOrder(config.start_seq)
        self.end: pb.RunEnd | None = None
        self.acked = -1  # the recorder's acknowledgement: blocks of the finished file
        self.recorded = config.start_seq  # its progress: blocks on disk

    def on_recorder(self, sample) -> None:
        """The recorder's progress (blocks on disk: those eval blocks may go) or its
        final acknowledgement."""
        key = str(sample.key_expr)
        try:
            # no bound on its blocks: after a restart of this evaluator the recorder holds
            # blocks scored by the one before
            ack = trust.check_ack(sample.payload.to_bytes(), RECORDER, self.run_id,
                                  self.config.segment, 1 << 62)
        except trust.Rejected as exc:
            self.rejections.add(key, trust.sender_of(sample), str(exc))
            return
        self.recorded = max(self.recorded, ack.blocks)
        if key.endswith(ACK.key):
            self.acked = max(self.acked, ack.blocks)

    def take(self, topic: str, key: str, payload: bytes, sender: str | None) -> None:
        """One sample: a step block through the in-order gate, or the end."""
        if topic == STEPS.key:
            seq = seq_of(payload)
            if seq is None:  # no block: the intake says why
                self.score(key, payload, sender)
                return
            try:
                self.order.take(seq, (key, payload, sender), len(payload),
                                lambda: self.intake.check_early(topic, payload, sender),
                                self.score)
            except trust.Rejected as exc:
                self.rejections.add(key, sender, str(exc))
            return
        try:
            self.end = self.intake.accept(topic, payload, sender) or self.end
        except trust.Duplicate:
            pass  # the end again: history answers a link that came back
        except trust.Rejected as exc:
            self.rejections.add(key, sender, str(exc))

    def score(self, key: str, payload: bytes, sender: str | None) -> bool:
        """Score one block; False if the intake refused it."""
        try:
            block = self.intake.accept(STEPS.key, payload, sender)
        except trust.Duplicate:
            return True
        except trust.Rejected as exc:
            self.rejections.add(key, sender, str(exc))
            return False
        self.evaluator.score_block(block)
        return True

    def catch_up(self, first: int) -> None:
        """Ask the trainer for the blocks it kept from `first` on, and take them. An answer
        that starts after the block expected means the trainer let the blocks before it
        go: both consumers held them (an evaluator before this one scored them, and the
        recorder has them on disk), so this one starts there, at an episode's first block."""
        answer: list[tuple[bytes, str | None]] = []
        fetch(self.session, self.steps_key, first,
              lambda payload, sender: answer.append((payload, sender)))
        start = seq_of(answer[0][0]) if answer else None
        if start is not None and start > self.order.next and self.evaluator.blocks == 0:
            log.info(f"evaluator: starting at block {start}: the run's blocks before it are "
                     "scored and on the recorder's disk")
            self.order.next = start
            self.intake.start_steps_at(start)
        for payload, sender in answer:
            self.take(STEPS.key, self.steps_key, payload, sender)

    def finished(self) -> bool:
        return self.end is not None and self.order.next >= self.end.blocks

    def score_to_end(self, presence: Presence, reporter: ProgressReporter) -> int | None:
        """Score until every block up to the end is scored (None), or the exit status
        when it cannot be: a stop signal, or the trainer gone for `--timeout`."""
        heard = gone_since = time.monotonic()
        while not self.stop and not self.finished():
            try:
                item = self.inbox.queue.get(timeout=0.2)
            except queue.Empty:
                item = None
            now = time.monotonic()
            if item is not None:
                heard = now
                self.take(*item)
            self.evaluator.retention.release(self.recorded)
            reporter.update(self.evaluator.next_seq(self.config.start_seq), self.evaluator.steps)
            if self.order.should_ask(now - heard):
                self.catch_up(self.order.next)
            if TRAINER in presence:
                gone_since = now
            elif now - max(gone_since, heard) > self.options.timeout:
                log.warning(f"evaluator: no trainer for run {self.run_id} for "
                            f"{self.options.timeout:g} s; stopping")
                return EXIT_FAULT
        if self.stop:
            log.info(f"evaluator: stopped by {self.stop.name}")
            return self.stop.exit_code
        self.evaluator.end_blocks = self.end.blocks
        return None

    def wait_for_recorder_ack(self, presence: Presence) -> int:
        """Stay (answering the recorder's queries for eval blocks) until the recorder has
        acknowledged the whole segment: a recorder started again after the end still needs
        them. The trainer leaving counts as the acknowledgement (it waits for the same one
        before it leaves, and an evaluator paused as it came missed it). Exit status 0 with
        either, 1 with neither after `--ack-timeout`."""
        deadline = time.monotonic() + self.options.ack_timeout
        trainer_seen = time.monotonic()
        while self.acked < self.end.blocks and not self.stop \
                and time.monotonic() < deadline:
            self.evaluator.retention.release(self.recorded)
            if TRAINER in presence:
                trainer_seen = time.monotonic()
            elif time.monotonic() - trainer_seen > TRAINER_LEFT_S:
                log.info("evaluator: the trainer has left the run after its end; done")
                return EXIT_OK
            self.stop.wait(0.05)
        if self.stop:
            return self.stop.exit_code
        if self.acked < self.end.blocks:
            log.warning("evaluator: no acknowledgement from a recorder")
            return EXIT_FAULT
        return EXIT_OK


def add_arguments(p) -> None:
    p.description = ("Score every step and episode of a run with the exact oracle. Exits 0 "
                     "when the run is scored to its end, 128+N when stopped by signal N, 1 "
                     "on a fault, 2 on bad input.")
    add_network_flags(p)
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="with --run and no --connect/--zenoh-config: the folder of the run "
                   "file {run_id}.json, which says where the run is and (closed runs) where "
                   "its credentials are (default: recordings)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for a run / a silent trainer (default 60 s)")
    p.add_argument("--ack-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the recorder after the end (default 120 s)")
    p.set_defaults(func=cmd_evaluator)
