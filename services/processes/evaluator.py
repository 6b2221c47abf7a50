"""`asmq evaluator`: scores every step and every episode with the oracle.

It is the only process that holds the oracle (the learners never see it). For each step
block it publishes an `EvalStepBlock` with the same sequence number (E(s, a), Π* and C*
per step), and an `EpisodeScore` when an episode's last block has been scored. After the
trainer's end message, once every block up to it is scored, it publishes `eval/end`, and
every 0.5 s `progress/evaluator` (its heartbeat). Blocks are handled in the order they
arrive, on one thread, from a bounded queue: when the evaluator falls behind, the queue
fills and Zenoh's BLOCK congestion control holds the trainer back instead of dropping
steps. The callback waits on that queue with a timeout and gives up once the evaluator is
closing, so a stop signal ends it within seconds even when the queue is full.

It subscribes to the step blocks, and declares its token, only once the recorder's
subscription of `eval/steps` has reached it: until then a full queue of blocks (its callback
waiting) would hold the link, and that subscription behind them (seen under load: the
evaluator never scored).

Nothing from the wire is acted on unchecked (`intake.Intake`: schema, run id, seq window,
episode numbering, sender): a garbage or forged block or end is logged and dropped.

Exit status: 0 once everything up to the end is scored and the recorder has it; 128 + N
when stopped by signal N; 1 when the run ended without its end (the trainer left) or on a
network error; 2 on bad input.
"""

from __future__ import annotations

import json
import queue
import sys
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
    STEPS,
    TRAINER,
    alive_key,
)
from asmq.services import trust
from asmq.services.errors import EXIT_FAULT, EXIT_OK, TransportError, UsageError
from asmq.services.joining import find_run
from asmq.services.processes.intake import Intake
from asmq.services.processes.progress import ProgressReporter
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
    open_session,
    publisher,
    run_key,
)

TRAINER_GONE_S = 3.0  # no steps and no trainer token this long: the trainer died
PUT_WAIT_S = 0.2  # the callback's wait on a full queue between looks at `closing`
# Step blocks held before the trainer waits: with one block per episode (~600 kB on the
# paper preset) 16 of them are ~10 MB, and more buys no speed.
QUEUE_BLOCKS = 16


@dataclass(frozen=True)
class EvaluatorOptions:
    """What `asmq evaluator` was asked to do (its command builds this from the flags)."""

    run_id: str | None
    prefix: str
    endpoints: Endpoints
    out: Path  # where the run file is, to find the run without --connect
    timeout: float
    queue: int
    ack_timeout: float

    @classmethod
    def from_args(cls, args) -> EvaluatorOptions:
        if args.timeout <= 0 or args.ack_timeout < 0 or args.queue < 1:
            raise UsageError("--timeout must be > 0, --ack-timeout >= 0 and --queue >= 1")
        return cls(args.run, args.prefix, endpoints_from(args), Path(args.out), args.timeout,
                   args.queue, args.ack_timeout)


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
        episodes = json.loads(config.config_json).get("episodes", 0)
        self.pub_episodes = history_publisher(session, run_key(prefix, run_id, EVAL_EPISODES.key),
                                              history_size(episodes))
        self.pub_end = history_publisher(session, run_key(prefix, run_id, EVAL_END.key), 1)
        self.tallies: dict[tuple[int, bool], EpisodeTally] = {}
        self.blocks = 0
        self.steps = 0
        self.episodes = 0

    def score_block(self, block: trust.CheckedBlock) -> None:
        """Score one checked block (see `intake.Intake`)."""
        msg, columns = block.header, block.records
        scores, optimal, remaining = self.scorer.score_columns(columns)
        self.pub_steps.put(encode_eval_block(msg.seq, msg.episode, msg.greedy, msg.first_step,
                                             scores, optimal, remaining, msg.first_unix_ns,
                                             msg.last_unix_ns))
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

    def wait_for_recorder(self, timeout: float, stop: Signals, presence: Presence) -> float:
        """Block until a subscriber of eval/steps is reachable from here; seconds waited.

        The recorder's subscription reaches the evaluator through the trainer, and a put
        with no matching subscriber is dropped without a word (the cause of the blocks lost
        at the start of a resumed segment under heavy load). The evaluator subscribes to
        the step blocks and declares its token only after this, so the trainer, which
        waits for the token, has published nothing yet."""
        started = next_look = time.monotonic()
        while not self.pub_steps.matching and not stop:
            now = time.monotonic()
            if now - started > timeout:
                raise TransportError(f"no recorder reachable for eval/steps of run "
                                     f"{self.run_id} within {timeout:g} s")
            if now >= next_look:  # a trainer that has gone will not bring one
                next_look = now + 1.0
                if presence.gone(TRAINER):
                    raise TransportError(f"the trainer of run {self.run_id} left before a "
                                         "recorder was reachable")
            time.sleep(0.02)
        return time.monotonic() - started

    def finish(self) -> None:
        self.pub_end.put(pb.EvalEnd(blocks=self.blocks, steps=self.steps,
                                    episodes=self.episodes, run_id=self.run_id,
                                    segment=self.config.segment).SerializeToString())


def fetch_config(session, prefix: str, run_id: str, intake: Intake, timeout: float,
                 stop: Signals) -> pb.RunConfig | None:
    """The run's config from the trainer's queryable (it answers late joiners), checked
    by `intake`; None if a signal came first."""
    deadline = time.monotonic() + timeout
    key = run_key(prefix, run_id, CONFIG.key)
    while time.monotonic() < deadline and not stop:
        for reply in session.get(key, timeout=2.0):
            if reply.ok is None or intake.config is not None:
                continue
            sender = str(reply.replier_id.zid) if reply.replier_id is not None else None
            try:
                intake.accept_config(reply.ok.payload.to_bytes(), sender)
            except trust.Rejected as exc:
                print(f"evaluator: rejected a config on {key} from {sender}: {exc}",
                      file=sys.stderr, flush=True)
        if intake.config is not None:
            return intake.config
        stop.wait(0.2)
    if stop:
        return None
    raise TransportError(f"no config for run {run_id} within {timeout:g} s (is its trainer up?)")


class Inbox:
    """The bounded queue between Zenoh's callbacks and the scoring thread."""

    def __init__(self, size: int):
        self.queue: queue.Queue = queue.Queue(maxsize=size)
        self.closing = threading.Event()

    def callback(self, topic: str):
        def on_sample(sample) -> None:
            item = (topic, str(sample.key_expr), sample.payload.to_bytes(),
                    trust.sender_of(sample))
            while not self.closing.is_set():
                try:
                    self.queue.put(item, timeout=PUT_WAIT_S)
                    return
                except queue.Full:
                    continue  # behind: hold Zenoh (and so the trainer) back
        return on_sample


def cmd_evaluator(args) -> int:
    options = EvaluatorOptions.from_args(args)
    with capture_signals("asmq evaluator") as stop:
        return evaluate(options, stop)


def evaluate(options: EvaluatorOptions, stop: Signals) -> int:
    endpoints, _ = find_run(options.endpoints, options.out, options.run_id, EVALUATOR,
                            options.timeout, stop=lambda: bool(stop))
    inbox = Inbox(options.queue)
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
        intake = Intake(run_id, lambda text: print(f"evaluator: {text}", file=sys.stderr,
                                                   flush=True))
        rejections = trust.Rejections("evaluator")
        acks: list[pb.Ack] = []
        sent = [0]  # one past the last seq handed to the recorder

        def on_ack(sample) -> None:
            try:
                acks.append(trust.check_ack(sample.payload.to_bytes(), RECORDER, run_id,
                                            None, sent[0]))
            except trust.Rejected as exc:
                rejections.add(str(sample.key_expr), trust.sender_of(sample), str(exc))

        subs.append(session.declare_subscriber(run_key(prefix, run_id, ACK.key), on_ack))
        config = fetch_config(session, prefix, run_id, intake, options.timeout, stop)
        if config is None:
            return stop.exit_code
        evaluator = Evaluator(session, prefix, run_id, config)
        presence = Presence(session, prefix, run_id)
        subs.append(presence)
        reporter = ProgressReporter(session, prefix, run_id, EVALUATOR, config.segment)
        reporter.update(config.start_seq, 0)
        sent[0] = config.start_seq
        waited = evaluator.wait_for_recorder(options.timeout, stop, presence)
        # Only now the step blocks, then the token (the trainer publishes once it sees it):
        # blocks that came before the recorder was reachable would fill the queue, and a
        # callback waiting on a full queue holds the link, the recorder's subscription
        # behind them included.
        subs += [session.declare_subscriber(run_key(prefix, run_id, topic.key),
                                            inbox.callback(topic.key))
                 for topic in (STEPS, END)]
        token = session.liveliness().declare_token(run_key(prefix, run_id,
                                                           alive_key(EVALUATOR)))
        print(f"evaluator: scoring run {run_id} segment {config.segment} (the recorder was "
              f"reachable after {waited:.2f} s)", file=sys.stderr, flush=True)
        end = None
        quiet_since = time.monotonic()
        while not stop:
            try:
                topic, key, payload, sender = inbox.queue.get(timeout=0.5)
            except queue.Empty:
                gone = presence.gone(TRAINER)
                if gone and time.monotonic() - quiet_since > TRAINER_GONE_S:
                    print(f"evaluator: the trainer of {run_id} is gone; stopping",
                          file=sys.stderr)
                    break
                continue
            quiet_since = time.monotonic()
            try:
                msg = intake.accept(topic, payload, sender)
            except trust.Rejected as exc:
                rejections.add(key, sender, str(exc))
                continue
            if topic == STEPS.key:
                evaluator.score_block(msg)
                sent[0] = config.start_seq + evaluator.blocks
                reporter.update(sent[0], evaluator.steps)
            else:
                end = msg
            if end is not None and evaluator.blocks >= end.blocks - config.start_seq:
                break
        if stop:
            print(f"evaluator: stopped by {stop.name}", file=sys.stderr, flush=True)
            return stop.exit_code
        if end is None:
            return EXIT_FAULT
        evaluator.finish()
        print(f"evaluator: scored {evaluator.steps:,} steps in {evaluator.blocks} blocks, "
              f"{evaluator.episodes} episodes", file=sys.stderr, flush=True)
        # What this session has put may still sit in its queues (a slow recorder holds
        # them back): closing now would drop it. Stay until the recorder has it all.
        deadline = time.monotonic() + options.ack_timeout
        next_look = time.monotonic() + 1.0
        while not any(a.blocks >= end.blocks for a in acks) and not stop \
                and time.monotonic() < deadline:
            stop.wait(0.05)
            if time.monotonic() >= next_look:  # a recorder that died will not answer
                next_look += 1.0
                if presence.gone(RECORDER):
                    break
        if stop:
            return stop.exit_code
        if not acks:
            print("evaluator: no acknowledgement from a recorder", file=sys.stderr)
            return EXIT_FAULT
        return EXIT_OK
    finally:
        inbox.closing.set()  # a callback waiting on the full queue gives up
        if reporter is not None:
            reporter.close()
        for sub in subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        del token
        session.close()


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
    p.add_argument("--queue", type=int, default=QUEUE_BLOCKS,
                   help=f"blocks held before the trainer waits (default {QUEUE_BLOCKS})")
    p.add_argument("--ack-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the recorder after the end (default 120 s)")
    p.set_defaults(func=cmd_evaluator)
