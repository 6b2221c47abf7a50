"""`asmq trainer`: runs the learner and publishes every step over Zenoh.

What it publishes, below `{prefix}/run/{run_id}/` (see `schemas/asmq_v1.proto`): the run
config once (and to anyone who asks later, through a queryable), step blocks of at most
1024 steps with a sequence number (a block also closes at the episode's end; the compiled
loop makes 1024 steps in well under the 50 ms bound), one learner summary per episode, a
frozen greedy episode every `--greedy-every` episodes, and the end message. It holds the
liveliness token `alive/trainer`, waits until an evaluator and a recorder are there, and
after the end message waits for the recorder's acknowledgement before it closes, so the
tail of the run is never lost in a closing socket.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

from asmq import __version__
from asmq.config import ConfigError
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import encode_step_block
from asmq.services import runfile
from asmq.services.processes import checkpoint
from asmq.services.transport import (
    add_network_flags,
    alive_roles,
    encoding_of,
    endpoints_from,
    history_publisher,
    history_size,
    open_session_listening,
    publisher,
    put,
    run_key,
    wait_for_roles,
)

BLOCK_STEPS = 1024
CONSUMERS = {"evaluator", "recorder"}


def default_run_id(config) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{config.learner.algo}-s{config.seed}-{stamp}"


class Stop:
    """SIGINT/SIGTERM: finish the episode in hand (a second signal: the block in hand),
    save a checkpoint, send the end message, close."""

    def __init__(self):
        self.signals = 0
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    def _on_signal(self, *_) -> None:
        self.signals += 1

    def __bool__(self) -> bool:
        return self.signals > 0

    @property
    def now(self) -> bool:
        """Stop inside the episode too."""
        return self.signals > 1


class TrainerService:
    def __init__(self, session, prefix: str, trainer, progress, greedy_every: int,
                 checkpoint_file: Path | None, checkpoint_every: int,
                 checkpoint_seconds: float):
        self.session = session
        self.prefix = prefix
        self.trainer = trainer
        self.progress = progress
        self.greedy_every = greedy_every
        self.checkpoint_file = checkpoint_file
        self.checkpoint_every = checkpoint_every
        self.checkpoint_seconds = checkpoint_seconds
        self.last_checkpoint = time.monotonic()
        run = progress.run_id
        self.keys = {t: run_key(prefix, run, t) for t in ("config", "steps", "episodes", "end")}
        self.pubs = {t: publisher(session, k) for t, k in self.keys.items() if t != "config"}
        # Late joiners get every episode summary of the segment and the end (zenoh.ext).
        self.pubs["episodes"] = history_publisher(session, self.keys["episodes"],
                                                  history_size(trainer.config.episodes))
        self.pubs["end"] = history_publisher(session, self.keys["end"], 1)
        self.start_episode = trainer.episode
        self.config_msg = pb.RunConfig(
            run_id=run,
            config_json=trainer.config.model_dump_json(),
            dataset_json=json.dumps(trainer.dataset.to_dict()),
            asmq_version=__version__,
            created_unix_ns=time.time_ns(),
            segment=progress.segment,
            start_episode=trainer.episode,
            start_seq=progress.next_seq,
            greedy_every=greedy_every,
        ).SerializeToString()
        self.queryable = session.declare_queryable(
            self.keys["config"], lambda query: query.reply(
                self.keys["config"], self.config_msg, encoding=encoding_of(self.keys["config"]),
                timestamp=session.new_timestamp())
        )
        self.end_msg: pb.RunEnd | None = None
        self.acks: dict[str, pb.Ack] = {}
        self.ack_sub = session.declare_subscriber(
            run_key(prefix, run, "ack/*"), self._on_ack
        )
        self.token = session.liveliness().declare_token(run_key(prefix, run, "alive/trainer"))

    def _on_ack(self, sample) -> None:
        ack = pb.Ack.FromString(sample.payload.to_bytes())
        self.acks[ack.role] = ack

    def run_episode(self, greedy: bool, stop: Stop) -> bool:
        """One episode, block by block; False if a stop cut it short."""
        trainer, progress = self.trainer, self.progress
        trainer.start_episode(greedy)
        first_seq = progress.next_seq
        first_step = 0
        started_ns = ended_ns = time.time_ns()  # the run's clock: this process's wall clock
        while not trainer.episode_done:
            block_ns = time.time_ns()
            block = trainer.run_block(BLOCK_STEPS)
            done = trainer.episode_done
            ended_ns = time.time_ns()  # an episode ends with its last block (its log time)
            payload = encode_step_block(block, progress.next_seq, trainer.episode, greedy,
                                        first_step, done, block_ns, ended_ns)
            self.pubs["steps"].put(payload)
            progress.next_seq += 1
            progress.steps += len(block)
            first_step += len(block)
            if stop.now and not done:
                return False
        summary = trainer.finish_episode()
        progress.greedy_episodes += greedy
        self.pubs["episodes"].put(pb.LearnerEpisode(
            episode=summary.episode, greedy=greedy, total_steps=summary.total_steps,
            total_reward=summary.total_reward, tasks_completed=summary.tasks_completed,
            crashes=summary.crashes, guided_steps=summary.guided_steps,
            random_steps=summary.random_steps, history_nodes=summary.history_nodes,
            wall_seconds=summary.wall_seconds, first_seq=first_seq,
            last_seq=progress.next_seq - 1, start_unix_ns=started_ns, end_unix_ns=ended_ns,
        ).SerializeToString())
        return True

    def run(self, stop: Stop, wait: float) -> bool:
        """Train to the episode budget (or until stopped); True if the run finished."""
        wait_for_roles(self.session, self.prefix, self.progress.run_id, CONSUMERS, wait)
        put(self.session, self.keys["config"], self.config_msg)
        started = time.perf_counter()
        between_episodes = True
        while self.trainer.episode < self.trainer.config.episodes and not stop:
            between_episodes = self.run_episode(False, stop)
            episode = self.trainer.episode
            if between_episodes and self.greedy_every and episode % self.greedy_every == 0:
                between_episodes = self.run_episode(True, stop)
            if not between_episodes:
                break
            if self.checkpoint_due(episode):
                self.save_checkpoint()
        finished = self.trainer.episode >= self.trainer.config.episodes and between_episodes
        # A stop inside an episode leaves a half-learned episode: keep the last checkpoint,
        # from which a resume replays that episode exactly.
        if self.checkpoint_file and between_episodes:
            self.save_checkpoint()
        self.end_msg = pb.RunEnd(
            run_id=self.progress.run_id, episodes=self.trainer.episode,
            greedy_episodes=self.progress.greedy_episodes, steps=self.progress.steps,
            blocks=self.progress.next_seq, interrupted=not finished,
            segment=self.progress.segment,
        )
        self.pubs["end"].put(self.end_msg.SerializeToString())
        self.publish_seconds = time.perf_counter() - started
        return finished

    def checkpoint_due(self, episode: int) -> bool:
        """Every N episodes if asked, and every so many seconds: a checkpoint costs O(tree),
        so on long runs time, not episodes, is what bounds the work lost to a crash."""
        if not self.checkpoint_file:
            return False
        by_episode = self.checkpoint_every > 0 and episode % self.checkpoint_every == 0
        by_time = time.monotonic() - self.last_checkpoint >= self.checkpoint_seconds
        return by_episode or by_time

    def save_checkpoint(self) -> None:
        checkpoint.save(self.checkpoint_file, self.trainer, self.progress)
        self.last_checkpoint = time.monotonic()

    def wait_for_ack(self, timeout: float) -> pb.Ack | None:
        """The recorder's acknowledgement; None after `timeout`, or soon after the
        recorder's liveliness token has gone (it died: nobody will answer)."""
        deadline = time.monotonic() + timeout
        next_check = time.monotonic() + 1.0
        while time.monotonic() < deadline and "recorder" not in self.acks:
            time.sleep(0.05)
            if time.monotonic() >= next_check:
                next_check += 1.0
                if "recorder" not in alive_roles(self.session, self.prefix, self.progress.run_id):
                    break
        return self.acks.get("recorder")


def build_trainer(args):
    """(Trainer, RunProgress) from the flags: a fresh run or a resumed one."""
    from asmq.services.cli.common import UsageError, load_dataset, run_config
    from asmq.training import make_learner

    folder = Path(args.checkpoint_dir)
    if args.resume:
        if not args.run:
            raise UsageError("--resume needs --run RUN_ID (the run to continue)")
        path = checkpoint.checkpoint_path(folder, args.run)
        try:
            trainer, progress = checkpoint.load(path, args.episodes)
        except checkpoint.CheckpointError as exc:
            raise UsageError(str(exc)) from None
        progress.segment = checkpoint.next_segment(path, progress)
        return trainer, progress
    config = run_config(args)
    run_id = args.run or default_run_id(config)
    if checkpoint.checkpoint_path(folder, run_id).exists():
        raise UsageError(f"run {run_id} already has a checkpoint in {folder}; use --resume "
                         "to continue it or another --run")
    try:
        trainer = make_learner(config, load_dataset(args, config))
    except (ConfigError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    return trainer, checkpoint.RunProgress(run_id=run_id)


def cmd_trainer(args) -> int:
    trainer, progress = build_trainer(args)
    stop = Stop()
    endpoints = endpoints_from(args)
    session, listening = open_session_listening(endpoints)
    run_file, state, service = None, "failed", None
    try:
        run_file = runfile.start_run(args.out, progress.run_id, args.prefix, listening,
                                     endpoints.connect, endpoints.mode,
                                     trainer.config.model_dump_json(), progress.segment,
                                     trainer.config.episodes)
        print(f"trainer: listening on {', '.join(listening) or '(nothing: client mode)'}; "
              f"run file {run_file}", file=sys.stderr, flush=True)
        folder = Path(args.checkpoint_dir)
        service = TrainerService(session, args.prefix, trainer, progress, args.greedy_every,
                                 checkpoint.checkpoint_path(folder, progress.run_id),
                                 args.checkpoint_every, args.checkpoint_seconds)
        print(f"trainer: run {progress.run_id} segment {progress.segment}, episodes "
              f"{trainer.episode}..{trainer.config.episodes - 1}, waiting for evaluator and "
              "recorder", file=sys.stderr, flush=True)
        started = time.perf_counter()
        finished = service.run(stop, args.wait)
        ack = service.wait_for_ack(args.ack_timeout)
        elapsed = time.perf_counter() - started
        verb = "finished" if finished else "stopped"
        print(f"trainer: {verb} run {progress.run_id} at episode {trainer.episode} "
              f"({progress.steps:,} steps in {progress.next_seq} blocks published in "
              f"{service.publish_seconds:.2f} s, {progress.steps / max(elapsed, 1e-9):,.0f} "
              "steps/s overall); "
              + (f"recorder has {ack.steps:,} steps in {ack.path}" if ack else
                 "no acknowledgement from a recorder"), file=sys.stderr, flush=True)
        if not ack:
            return 1
        state = "finished" if finished else "stopped"
        return 0 if finished else 130
    finally:
        if run_file is not None:
            end = service.end_msg if service is not None else None
            runfile.finish_run(run_file, state, None if end is None else {
                "episodes": end.episodes, "greedy_episodes": end.greedy_episodes,
                "steps": end.steps, "blocks": end.blocks, "interrupted": end.interrupted})
        session.close()


def add_arguments(p) -> None:
    from asmq.services.cli.common import add_config_flags

    add_config_flags(p)
    add_network_flags(p)
    p.add_argument("--dataset", metavar="FILE", help="a dataset file from `asmq dataset`")
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="folder for the run file {run_id}.json, how others find this run "
                   "(default: recordings)")
    p.add_argument("--greedy-every", type=int, default=10, metavar="N",
                   help="a frozen greedy episode after every N learning episodes (0: none)")
    p.add_argument("--checkpoint-dir", default="recordings/checkpoints", metavar="DIR",
                   help="folder for the learner's checkpoints (default: recordings/checkpoints)")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="also save the learner every N episodes (default: by time only)")
    p.add_argument("--checkpoint-seconds", type=float, default=60.0, metavar="S",
                   help="save the learner at the first episode end after S seconds (default 60)")
    p.add_argument("--resume", action="store_true", help="continue --run from its checkpoint")
    p.add_argument("--wait", type=float, default=60.0, metavar="S",
                   help="how long to wait for an evaluator and a recorder (default 60 s)")
    p.add_argument("--ack-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the recorder after the end (default 120 s)")
    p.set_defaults(func=cmd_trainer)
