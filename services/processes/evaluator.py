"""`asmq evaluator`: scores every step and every episode with the oracle.

It is the only process that holds the oracle (the learners never see it). For each step
block it publishes an `EvalStepBlock` with the same sequence number (E(s, a), Π* and C*
per step), and an `EpisodeScore` when an episode's last block has been scored. After the
trainer's end message, once every block up to it is scored, it publishes `eval/end`.
Blocks are handled in the order they arrive, on one thread, from a bounded queue: when the
evaluator falls behind, the queue fills and Zenoh's BLOCK congestion control holds the
trainer back instead of dropping steps.
"""

from __future__ import annotations

import json
import queue
import signal
import sys
import time

import numpy as np

from asmq.dataset import Dataset
from asmq.metrics import SCORED_COLUMNS, Scorer
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import encode_eval_block
from asmq.services.transport import (
    TransportError,
    add_network_flags,
    alive_roles,
    discover_run,
    endpoints_from,
    history_publisher,
    history_size,
    open_session,
    publisher,
    run_key,
)

TRAINER_GONE_S = 3.0  # no steps and no trainer token this long: the trainer died


class EpisodeTally:
    """Running totals of one episode's scores."""

    def __init__(self):
        self.score = 0
        self.steps = 0
        self.tasks = 0
        self.crashes = 0


class Evaluator:
    def __init__(self, session, prefix: str, run_id: str, config: pb.RunConfig):
        self.session, self.prefix, self.run_id = session, prefix, run_id
        self.config = config
        dataset = Dataset.from_dict(json.loads(config.dataset_json))
        self.scorer = Scorer.for_dataset(dataset)
        self.pub_steps = publisher(session, run_key(prefix, run_id, "eval/steps"))
        self.pub_episodes = history_publisher(session, run_key(prefix, run_id, "eval/episodes"),
                                              history_size(json.loads(config.config_json)
                                                           .get("episodes", 0)))
        self.pub_end = history_publisher(session, run_key(prefix, run_id, "eval/end"), 1)
        self.tallies: dict[tuple[int, bool], EpisodeTally] = {}
        self.blocks = 0
        self.steps = 0
        self.episodes = 0

    def score_block(self, payload: bytes) -> None:
        msg = pb.StepBlockForScoring.FromString(payload)
        columns = {name: getattr(msg, name) for name in SCORED_COLUMNS}
        scores, optimal, remaining = self.scorer.score_columns(columns)
        self.pub_steps.put(encode_eval_block(msg.seq, msg.episode, msg.greedy, msg.first_step,
                                             scores, optimal, remaining, msg.first_unix_ns,
                                             msg.last_unix_ns))
        tally = self.tallies.setdefault((msg.episode, msg.greedy), EpisodeTally())
        tally.score += int(scores.sum())
        tally.steps += len(scores)
        tally.tasks += int(np.count_nonzero(msg.completed))
        tally.crashes += int(np.count_nonzero(msg.crashed))
        self.blocks += 1
        self.steps += len(scores)
        if msg.episode_done:
            del self.tallies[(msg.episode, msg.greedy)]
            self.episodes += 1
            self.pub_episodes.put(pb.EpisodeScore(
                episode=msg.episode, greedy=msg.greedy, total_score=tally.score,
                total_steps=tally.steps, average_score=tally.score / max(tally.steps, 1),
                tasks_completed=tally.tasks, crashes=tally.crashes,
                optimal_steps=self.scorer.optimal_episode_steps, end_unix_ns=msg.last_unix_ns,
            ).SerializeToString())

    def finish(self) -> None:
        self.pub_end.put(pb.EvalEnd(blocks=self.blocks, steps=self.steps,
                                    episodes=self.episodes).SerializeToString())


def fetch_config(session, prefix: str, run_id: str, timeout: float) -> pb.RunConfig:
    """The run's config from the trainer's queryable (it answers late joiners)."""
    deadline = time.monotonic() + timeout
    key = run_key(prefix, run_id, "config")
    while time.monotonic() < deadline:
        for reply in session.get(key, timeout=2.0):
            if reply.ok is not None:
                return pb.RunConfig.FromString(reply.ok.payload.to_bytes())
        time.sleep(0.2)
    raise TransportError(f"no config for run {run_id} within {timeout:g} s (is its trainer up?)")


def cmd_evaluator(args) -> int:
    session = open_session(endpoints_from(args))
    inbox: queue.Queue = queue.Queue(maxsize=args.queue)
    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.append(True))
    try:
        run_id = args.run or discover_run(session, args.prefix, args.timeout)
        subs = [
            session.declare_subscriber(run_key(args.prefix, run_id, topic),
                                       lambda s, t=topic: inbox.put((t, s.payload.to_bytes())))
            for topic in ("steps", "end")
        ]
        acks: list[pb.Ack] = []
        ack_sub = session.declare_subscriber(
            run_key(args.prefix, run_id, "ack/recorder"),
            lambda s: acks.append(pb.Ack.FromString(s.payload.to_bytes())),
        )
        token = session.liveliness().declare_token(run_key(args.prefix, run_id, "alive/evaluator"))
        config = fetch_config(session, args.prefix, run_id, args.timeout)
        evaluator = Evaluator(session, args.prefix, run_id, config)
        print(f"evaluator: scoring run {run_id} segment {config.segment}", file=sys.stderr,
              flush=True)
        end = None
        quiet_since = time.monotonic()
        while not stopping:
            try:
                topic, payload = inbox.get(timeout=0.5)
            except queue.Empty:
                gone = "trainer" not in alive_roles(session, args.prefix, run_id)
                if gone and time.monotonic() - quiet_since > TRAINER_GONE_S:
                    print(f"evaluator: the trainer of {run_id} is gone; stopping",
                          file=sys.stderr)
                    break
                continue
            quiet_since = time.monotonic()
            if topic == "steps":
                evaluator.score_block(payload)
            else:
                end = pb.RunEnd.FromString(payload)
            if end is not None and evaluator.blocks >= end.blocks - config.start_seq:
                break
        if end is not None:
            evaluator.finish()
            print(f"evaluator: scored {evaluator.steps:,} steps in {evaluator.blocks} blocks, "
                  f"{evaluator.episodes} episodes", file=sys.stderr, flush=True)
            # What this session has put may still sit in its queues (a slow recorder holds
            # them back): closing now would drop it. Stay until the recorder has it all.
            deadline = time.monotonic() + args.ack_timeout
            while not acks and not stopping and time.monotonic() < deadline:
                time.sleep(0.05)
            if not acks:
                print("evaluator: no acknowledgement from a recorder", file=sys.stderr)
        del subs, token, ack_sub
        return 0 if end is not None and acks else 1
    finally:
        session.close()


def add_arguments(p) -> None:
    add_network_flags(p)
    p.add_argument("--timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for a run / a silent trainer (default 60 s)")
    p.add_argument("--queue", type=int, default=64, help="blocks held before the trainer waits")
    p.add_argument("--ack-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the recorder after the end (default 120 s)")
    p.set_defaults(func=cmd_evaluator)
