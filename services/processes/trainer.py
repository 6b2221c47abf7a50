"""`asmq trainer`: runs the learner and publishes every step over Zenoh.

What it publishes, below `{prefix}/run/{run_id}/` (see `schemas/asmq_v1.proto`): the run
config once (and to anyone who asks later, through a queryable), step blocks of at most
1024 steps with a sequence number (a block also closes at the episode's end; the compiled
loop makes 1024 steps in well under the 50 ms bound), one learner summary per episode, a
frozen greedy episode every `--greedy-every` episodes, and the end message. It holds the
liveliness token `alive/trainer`, waits until an evaluator and a recorder are there, and
after the end message waits for the recorder's acknowledgement before it closes, so the
tail of the run is never lost in a closing socket.

The consumers are part of the run: the trainer watches their liveliness tokens and when one
goes it pauses (publishes nothing) for `--consumer-grace` seconds, then stops cleanly. A
checkpoint is first saved as pending and only becomes the checkpoint once the recorder's
progress says every block up to it is on disk with its scores, so a resume never starts
past a hole. One trainer per run: a lock in the checkpoint folder.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import zenoh

from asmq import __version__
from asmq.config import ConfigError
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import encode_step_block
from asmq.services import runfile, trust
from asmq.services.errors import UsageError
from asmq.services.lock import RunLock
from asmq.services.processes import checkpoint
from asmq.services.processes.startup import freeze_startup_objects
from asmq.services.transport import (
    add_network_flags,
    effective_mode,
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


class ConsumerLost(Exception):
    """An evaluator or recorder went away during the run."""


class TrainerService:
    def __init__(self, session, prefix: str, trainer, progress, greedy_every: int,
                 checkpoint_file: Path | None, checkpoint_every: int,
                 checkpoint_seconds: float, consumer_grace: float = 10.0):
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
        self.recorded = progress.next_seq  # the recorder's progress: blocks safely on disk
        self.pending_seq: int | None = None  # blocks covered by the pending checkpoint
        self.save_failed = False
        self.consumer_grace = consumer_grace
        self.lost: str | None = None
        self.rejections = trust.Rejections("trainer")
        self.pins = trust.SenderPins()
        self.alive: set[str] = set()
        self.ack_subs = [session.declare_subscriber(run_key(prefix, run, f"{kind}/*"),
                                                    self._on_ack)
                         for kind in ("ack", "progress")]
        self.alive_sub = session.liveliness().declare_subscriber(
            run_key(prefix, run, "alive/*"), self._on_alive, history=True)
        self.token = session.liveliness().declare_token(run_key(prefix, run, "alive/trainer"))

    def _on_alive(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(role)
        else:
            self.alive.discard(role)

    def _on_ack(self, sample) -> None:
        """An acknowledgement (final) or progress report, believed only when it is the
        recorder's (the first one heard, then the same sender) and in range."""
        key, sender = str(sample.key_expr), trust.sender_of(sample)
        kind, role = key.rsplit("/", 2)[-2:]
        try:
            ack = trust.decode(pb.Ack, sample.payload.to_bytes())
            if ack.role != role or role not in CONSUMERS:
                raise trust.Rejected(f"an ack for role {ack.role!r} on {kind}/{role}")
            self.pins.check(role, sender)
            if ack.blocks > self.progress.next_seq:
                raise trust.Rejected(f"{ack.blocks} blocks acknowledged, "
                                     f"{self.progress.next_seq} sent")
        except trust.Rejected as exc:
            self.rejections.add(key, sender, str(exc))
            return
        self.pins.pin(role, sender)
        if role == "recorder":
            self.recorded = max(self.recorded, ack.blocks)
        if kind == "ack":
            self.acks[role] = ack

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
            if not len(block):  # a learner bug: no consumer would take it (trust.py)
                raise RuntimeError(f"{type(trainer).__name__}.run_block gave no steps in "
                                   f"episode {trainer.episode} (done: {done})")
            ended_ns = time.time_ns()  # an episode ends with its last block (its log time)
            payload = encode_step_block(block, progress.next_seq, trainer.episode, greedy,
                                        first_step, done, block_ns, ended_ns)
            self.pubs["steps"].put(payload)
            progress.next_seq += 1
            progress.steps += len(block)
            first_step += len(block)
            if stop.now and not done:
                return False
            if not CONSUMERS <= self.alive and not self.consumers_back():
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
        deadline = time.monotonic() + 5.0
        while not CONSUMERS <= self.alive and time.monotonic() < deadline:
            time.sleep(0.02)  # the liveliness subscriber catches up with the query
        if self.checkpoint_file and self.trainer.episode == 0 and self.progress.next_seq == 0:
            # A checkpoint before the first block (nothing for the recorder to acknowledge),
            # so a run killed before its first acknowledged one still resumes.
            self.save_checkpoint()
        put(self.session, self.keys["config"], self.config_msg)
        started = time.perf_counter()
        between_episodes = True
        while self.trainer.episode < self.trainer.config.episodes and not stop and not self.lost:
            between_episodes = self.run_episode(False, stop)
            episode = self.trainer.episode
            if between_episodes and self.greedy_every and episode % self.greedy_every == 0:
                between_episodes = self.run_episode(True, stop)
            if not between_episodes:
                break
            self.promote_checkpoint()
            if self.checkpoint_due(episode):
                self.save_checkpoint()
        finished = (self.trainer.episode >= self.trainer.config.episodes and between_episodes
                    and not self.lost)
        # A stop inside an episode leaves a half-learned episode: keep the last checkpoint,
        # from which a resume replays that episode exactly.
        if self.checkpoint_file and between_episodes:
            self.save_checkpoint(final=True)
        self.end_msg = pb.RunEnd(
            run_id=self.progress.run_id, episodes=self.trainer.episode,
            greedy_episodes=self.progress.greedy_episodes, steps=self.progress.steps,
            blocks=self.progress.next_seq, interrupted=not finished,
            segment=self.progress.segment,
        )
        self.pubs["end"].put(self.end_msg.SerializeToString())
        self.ended_at = time.monotonic()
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

    def consumers_back(self) -> bool:
        """A consumer's token went: publish nothing for the grace period; True if it came
        back (a flapping link), else note the loss for a clean stop."""
        gone = sorted(CONSUMERS - self.alive)
        print(f"trainer: {' and '.join(gone)} gone; pausing up to {self.consumer_grace:g} s",
              file=sys.stderr, flush=True)
        deadline = time.monotonic() + self.consumer_grace
        while time.monotonic() < deadline:
            if CONSUMERS <= self.alive:
                print("trainer: consumers back; continuing", file=sys.stderr, flush=True)
                return True
            time.sleep(0.05)
        self.lost = " and ".join(gone)
        return False

    def save_checkpoint(self, final: bool = False) -> None:
        """A pending checkpoint: it becomes the checkpoint once the recorder has it all.
        While one waits for that, no other is taken (it would never catch up), except the
        last one, which the recorder's final acknowledgement covers."""
        if self.pending_seq is not None and not final:
            return
        self.last_checkpoint = time.monotonic()
        try:
            self.pending_seq = checkpoint.save_pending(self.checkpoint_file, self.trainer,
                                                       self.progress)
        except checkpoint.CheckpointError as exc:
            if not self.save_failed:  # once, not at every episode
                print(f"trainer: {exc}; training on (a resume starts from the last "
                      "checkpoint)", file=sys.stderr, flush=True)
            self.save_failed = True
            return
        self.save_failed = False
        self.promote_checkpoint()

    def promote_checkpoint(self) -> None:
        if self.pending_seq is not None and self.recorded >= self.pending_seq:
            checkpoint.promote(self.checkpoint_file)
            self.pending_seq = None

    def wait_for_ack(self, timeout: float) -> pb.Ack | None:
        """The recorder's acknowledgement; None after `timeout`, or soon after the
        recorder's liveliness token has gone (it died: nobody will answer). A checkpoint
        the recorder has covered by then is promoted; one beyond it is dropped."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and "recorder" not in self.acks:
            time.sleep(0.05)
            if "recorder" not in self.alive and time.monotonic() > self.ended_at + 1.0:
                break
        if self.checkpoint_file:
            self.promote_checkpoint()
            if self.pending_seq is not None:
                checkpoint.discard_pending(self.checkpoint_file)
        return self.acks.get("recorder")


DEFAULT_GREEDY_EVERY = 10


def greedy_every(flag: int | None, progress) -> int:
    """The flag if given, else the run's own (kept in its checkpoints), else the default."""
    if flag is not None:
        return flag
    return DEFAULT_GREEDY_EVERY if progress.greedy_every is None else progress.greedy_every


def build_trainer(args):
    """(Trainer, RunProgress) from the flags: a fresh run or a resumed one."""
    from asmq.services.flags import load_dataset, run_config
    from asmq.training import make_learner

    folder = Path(args.checkpoint_dir)
    if args.run is not None:
        trust.check_run_id(args.run)
    if args.resume:
        if not args.run:
            raise UsageError("--resume needs --run RUN_ID (the run to continue)")
        path = checkpoint.checkpoint_path(folder, args.run)
        try:
            trainer, progress, note = checkpoint.load_intact(path, args.episodes)
        except checkpoint.CheckpointError as exc:
            raise UsageError(str(exc)) from None
        except (ConfigError, ValueError, KeyError) as exc:
            raise UsageError(f"checkpoint {path} cannot be used: {exc}") from None
        if note:
            print(f"trainer: {note}", file=sys.stderr, flush=True)
        if trainer.episode >= trainer.config.episodes:
            raise UsageError(f"run {args.run} is finished ({trainer.episode:,} of "
                             f"{trainer.config.episodes:,} episodes); give --episodes N "
                             "(more) to extend it")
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
    from asmq.services.flags import check_counts, check_folder_writable

    check_counts(args, "--greedy-every", "--checkpoint-every")
    endpoints = endpoints_from(args)
    folder = Path(args.checkpoint_dir)
    check_folder_writable(folder, "--checkpoint-dir")
    lock = RunLock(folder, args.run, "trainer") if args.run else None
    try:
        trainer, progress = build_trainer(args)
        if lock is None:
            lock = RunLock(folder, progress.run_id, "trainer")
        return _serve(args, endpoints, trainer, progress)
    finally:
        if lock is not None:
            lock.release()


def _serve(args, endpoints, trainer, progress) -> int:
    stop = Stop()
    session, listening = open_session_listening(endpoints)
    freeze_startup_objects()
    run_file, state, service = None, "failed", None
    try:
        run_file = runfile.start_run(args.out, progress.run_id, args.prefix, listening,
                                     endpoints.connect, effective_mode(endpoints),
                                     trainer.config.model_dump_json(), progress.segment,
                                     trainer.config.episodes)
        print(f"trainer: listening on {', '.join(listening) or '(nothing: client mode)'}; "
              f"run file {run_file}", file=sys.stderr, flush=True)
        folder = Path(args.checkpoint_dir)
        progress.greedy_every = greedy_every(args.greedy_every, progress)
        service = TrainerService(session, args.prefix, trainer, progress, progress.greedy_every,
                                 checkpoint.checkpoint_path(folder, progress.run_id),
                                 args.checkpoint_every, args.checkpoint_seconds,
                                 args.consumer_grace)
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
        if service.lost:
            print(f"trainer: stopped because the {service.lost} left the run; resume it "
                  f"with --resume --run {progress.run_id}", file=sys.stderr, flush=True)
            return 1
        if not ack:
            return 1
        state = "finished" if finished else "stopped"
        return 0 if finished else 130
    finally:
        try:
            if run_file is not None:
                end = service.end_msg if service is not None else None
                runfile.finish_run(run_file, state, None if end is None else {
                    "episodes": end.episodes, "greedy_episodes": end.greedy_episodes,
                    "steps": end.steps, "blocks": end.blocks, "interrupted": end.interrupted})
        finally:
            session.close()  # always: an open session keeps the process alive


def add_arguments(p) -> None:
    from asmq.services.flags import add_config_flags

    add_config_flags(p)
    add_network_flags(p)
    p.add_argument("--dataset", metavar="FILE", help="a dataset file from `asmq dataset`")
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="folder for the run file {run_id}.json, how others find this run "
                   "(default: recordings)")
    p.add_argument("--greedy-every", type=int, metavar="N",
                   help="a frozen greedy episode after every N learning episodes (0: none; "
                   f"default {DEFAULT_GREEDY_EVERY}, and a resume keeps the run's)")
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
    p.add_argument("--consumer-grace", type=float, default=10.0, metavar="S",
                   help="pause this long when the evaluator or recorder goes, then stop "
                   "cleanly (default 10 s)")
    p.set_defaults(func=cmd_trainer)
