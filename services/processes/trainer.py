"""`asmq trainer`: runs the learner and publishes every step over Zenoh.

What it publishes, below `{prefix}/run/{run_id}/` (the topic table, `asmq.schemas.topics`):
the run config once (and to the run's processes who ask later, through a queryable), step
blocks of at most `BLOCK_STEPS` steps with a sequence number (a block also closes at the
episode's end), one learner summary per episode, a frozen greedy episode every
`--greedy-every` episodes, and the end message. It holds the liveliness token
`alive/trainer`, waits until an evaluator and a recorder are there, and after the end
message waits for the recorder's acknowledgement before it closes, so the tail of the run
is never lost in a closing socket.

Closed by default: a trainer that listens makes fresh credentials for its run and admits
only them (`asmq.services.security`); `--insecure` opens it, and says so first.

The stream is whole above the transport (`retention`): the trainer keeps every step block
until both consumers' progress reports (every 0.5 s) say they hold it, answers a consumer's
query for what it missed (a closed link, a restart), and waits before publishing more when
`--window-mb` is full. A consumer's token going (its link closed by a pause, or a restart)
is no fault: only a consumer whose progress reports stop for `--consumer-timeout` seconds
(60) ends the run, resumable; a process starved of CPU still reports within that.
Checkpoints follow the run's state machine
(docs/services.md, "A run's life"): a fresh run's first one is written before anything is
published; later ones are saved as pending and become the checkpoint only once the
recorder's progress covers them; the last one of a finished run only once the recorder has
acknowledged the end, so a checkpoint never says "finished" before the recording is. One
trainer per run: a lock in the checkpoint folder.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from asmq import __version__
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import encode_step_block
from asmq.schemas.topics import (
    ACK,
    CONFIG,
    CONSUMERS,
    END,
    EPISODES,
    EVALUATOR,
    EVALUATOR_PROGRESS,
    RECORDER,
    RECORDER_PROGRESS,
    STEPS,
    TRAINER,
    WATCHER,
    alive_key,
)
from asmq.services import runfile, security, trust
from asmq.services.errors import EXIT_FAULT, EXIT_OK
from asmq.services.flags import (
    add_config_flags,
    add_trainer_flags,
    check_folder_writable,
    load_dataset,
    run_config,
)
from asmq.services.lock import RunLock
from asmq.services.logs import process_logger
from asmq.services.patience import Patience, supervised_pids
from asmq.services.processes import checkpoint
from asmq.services.processes.retention import (
    DEFAULT_WINDOW_BYTES,
    Retention,
    answer_recovery,
)
from asmq.services.processes.startup import freeze_startup_objects, keep_freed_memory
from asmq.services.processes.trainer_start import (
    CONSUMER_TIMEOUT_S,
    TrainerOptions,
    fresh_trainer,
    greedy_every,
    resumed_trainer,
)
from asmq.services.shared_memory import SharedMemory, shared_memory_on
from asmq.services.signals import Signals, capture_signals
from asmq.services.transport import (
    Endpoints,
    Presence,
    add_network_flags,
    check_port_free,
    effective_mode,
    encoding_of,
    history_publisher,
    history_size,
    open_session_listening,
    publisher,
    put,
    run_key,
    wait_for_roles,
)

log = process_logger("trainer")

BLOCK_STEPS = trust.MAX_BLOCK_STEPS  # one block per episode up to 16,384 steps (measured)
# One that reports but holds the window full without moving on for this many times as long
# is stuck: longer than any first compile (~1 min on a loaded machine), so a run still ends.
STUCK_FACTOR = 5
LOST_LINE = "trainer: a consumer is lost"  # `asmq run` repeats this line on the terminal
ACK_AFTER_SIGNAL_S = 2.0  # after a stop signal, how long the end still waits for the ack


class TrainerService:
    def __init__(self, session, prefix: str, trainer, progress, greedy_every: int,
                 checkpoint_file: Path | None, checkpoint_every: int,
                 checkpoint_seconds: float, consumer_timeout: float = CONSUMER_TIMEOUT_S,
                 shm: SharedMemory | None = None, window_bytes: int = DEFAULT_WINDOW_BYTES):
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
        self.config_key = run_key(prefix, run, CONFIG.key)
        # the step blocks go in shared memory to local consumers (transport.SharedMemory)
        self.pubs = {STEPS.key: publisher(session, run_key(prefix, run, STEPS.key), shm),
                     # late joiners get every episode summary of the segment and the end
                     EPISODES.key: history_publisher(session, run_key(prefix, run, EPISODES.key),
                                                     history_size(trainer.config.episodes)),
                     END.key: history_publisher(session, run_key(prefix, run, END.key), 1)}
        self.start_episode = trainer.episode
        # every step block until both consumers hold it; a consumer that missed some asks
        self.retention = Retention(window_bytes)
        self.recovery = answer_recovery(session, run_key(prefix, run, STEPS.key),
                                        self.retention)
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
            self.config_key, lambda query: query.reply(
                self.config_key, self.config_msg, encoding=encoding_of(self.config_key),
                timestamp=session.new_timestamp())
        )
        self.end_msg: pb.RunEnd | None = None
        self.started_at = time.monotonic()
        self.waits = 0  # times the trainer waited for room in the retention
        self.ended_at = 0.0
        self.publish_seconds = 0.0
        self.acks: dict[str, pb.Ack] = {}
        self.heard: dict[str, float] = {}  # role -> when its last progress report came
        # ... and the time since then that it could run (starvation is not silence)
        self.quiet = {role: Patience(supervised_pids(role, launcher=False))
                      for role in CONSUMERS}
        self.held: dict[str, int] = {}  # role -> the blocks its last report counted
        self.advanced: dict[str, float] = {}  # role -> when that count last changed
        self.recorded = progress.next_seq  # the recorder's progress: blocks safely on disk
        self.scored = progress.next_seq  # the evaluator's: blocks scored
        self.pending_seq: int | None = None  # blocks covered by the pending checkpoint
        self.save_failed = False
        self.consumer_timeout = consumer_timeout
        self.lost: str | None = None
        self.linked = set(CONSUMERS)  # whose tokens were up when last looked at
        self.rejections = trust.Rejections("trainer")
        self.pins = trust.SenderPins(handover=CONSUMERS,
                                     generation=lambda role: self.presence.generation(role))
        self.presence = Presence(session, prefix, run)  # the consumers' tokens
        self.ack_subs = [session.declare_subscriber(run_key(prefix, run, topic.key),
                                                    lambda sample, t=topic: self._on_ack(t, sample))
                         for topic in (ACK, RECORDER_PROGRESS, EVALUATOR_PROGRESS)]
        self.token = session.liveliness().declare_token(run_key(prefix, run, alive_key(TRAINER)))

    def _on_ack(self, topic, sample) -> None:
        """An acknowledgement (final) or a progress report, believed only when it is the
        role's (the key's role, authenticated in a closed run; then the same sender), for
        this run and segment, and in range."""
        key, sender, role = str(sample.key_expr), trust.sender_of(sample), topic.sender
        try:
            ack = trust.check_ack(sample.payload.to_bytes(), role, self.progress.run_id,
                                  self.progress.segment, self.progress.next_seq)
            self.pins.check(role, sender)
        except trust.Rejected as exc:
            self.rejections.add(key, sender, str(exc))
            return
        self.pins.pin(role, sender)
        self.heard[role] = time.monotonic()
        self.quiet[role].restart()
        if ack.blocks != self.held.get(role):
            self.held[role], self.advanced[role] = ack.blocks, time.monotonic()
        if role == RECORDER:
            self.recorded = max(self.recorded, ack.blocks)
        else:
            self.scored = ack.blocks  # a restarted evaluator may start again further back
        if topic is ACK:
            self.acks[role] = ack

    def run_episode(self, greedy: bool, stop: Signals) -> bool:
        """One episode, block by block; False if a stop cut it short."""
        trainer, progress = self.trainer, self.progress
        trainer.start_episode(greedy)
        first_seq = progress.next_seq
        first_step = 0
        started_ns = ended_ns = time.time_ns()  # the run's clock: this process's wall clock
        steps = self.pubs[STEPS.key]
        while not trainer.episode_done:
            block_ns = time.time_ns()
            block = trainer.run_block(BLOCK_STEPS)
            done = trainer.episode_done
            if not len(block):  # a learner bug: no consumer would take it (trust.py)
                raise RuntimeError(f"{type(trainer).__name__}.run_block gave no steps in "
                                   f"episode {trainer.episode} (done: {done})")
            ended_ns = time.time_ns()  # an episode ends with its last block (its log time)
            seq = progress.next_seq
            payload = encode_step_block(block, seq, trainer.episode, greedy, first_step, done,
                                        block_ns, ended_ns)
            if not self.wait_for_room(len(payload), stop):
                return False
            self.retention.add(seq, payload, first_seq)
            progress.next_seq += 1  # before the put: a report of it may come back at once
            steps.put(payload)
            progress.steps += len(block)
            first_step += len(block)
            if stop.now and not done:
                return False
        summary = trainer.finish_episode()
        progress.greedy_episodes += greedy
        self.pubs[EPISODES.key].put(pb.LearnerEpisode(
            episode=summary.episode, greedy=greedy, total_steps=summary.total_steps,
            total_reward=summary.total_reward, tasks_completed=summary.tasks_completed,
            crashes=summary.crashes, guided_steps=summary.guided_steps,
            random_steps=summary.random_steps, history_nodes=summary.history_nodes,
            wall_seconds=summary.wall_seconds, first_seq=first_seq,
            last_seq=progress.next_seq - 1, start_unix_ns=started_ns, end_unix_ns=ended_ns,
        ).SerializeToString())
        return True

    def wait_for_consumers(self, stop: Signals, wait: float) -> bool:
        """Both consumers' tokens are up (True), or a stop signal came first (False)."""
        if not wait_for_roles(self.session, self.prefix, self.progress.run_id, set(CONSUMERS),
                              wait, stop=lambda: bool(stop),
                              patience=Patience(supervised_pids(*CONSUMERS))):
            return False
        deadline = time.monotonic() + 5.0
        while (not set(CONSUMERS) <= self.presence.roles and time.monotonic() < deadline
               and not stop):
            time.sleep(0.02)  # the liveliness subscriber catches up with the query
        # A consumer declares its subscriptions before its token, so the step publisher
        # should match by now. Once in CI both consumers missed block 0 (unexplained, not
        # reproduced since): check the route itself before the first block, and say so
        # when it lagged.
        self.started_at = time.monotonic()  # consumers' silence counts from here
        for quiet in self.quiet.values():
            quiet.restart()
        steps, waited_since = self.pubs[STEPS.key], time.monotonic()
        while not steps.matching and time.monotonic() < deadline and not stop:
            time.sleep(0.005)
        lag = time.monotonic() - waited_since
        if lag > 0.004:
            log.info(f"trainer: the step subscribers were routable {lag:.3f} s after the "
                     "consumers' tokens came")
        return not stop

    def run(self, stop: Signals, wait: float) -> bool:
        """Train to the episode budget (or until stopped); True if every episode ran."""
        if not self.wait_for_consumers(stop, wait):
            return False  # stopped before anything was published: the checkpoint stands
        put(self.session, self.config_key, self.config_msg)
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
        self.pubs[END.key].put(self.end_msg.SerializeToString())
        self.ended_at = time.monotonic()
        log.info(f"trainer: sent the end of run {self.progress.run_id} ({self.progress.next_seq} "
                 "blocks); waiting for the recorder")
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

    def wait_for_room(self, size: int, stop: Signals) -> bool:
        """Release what both consumers hold; while the retention has no room for `size`
        more bytes, wait (the application's own back pressure, so that no put waits long
        enough for Zenoh to close a link). False on a stop signal or a silent consumer."""
        waited = False
        while True:
            self.retention.release(min(self.recorded, self.scored))
            self.watch_links()
            silent = self.silent_consumers()
            if silent:
                return self.stop_for(f"{' and '.join(silent)} said nothing for "
                                     f"{self.consumer_timeout:g} s")
            if self.retention.has_room(size):
                break
            if stop:
                return False
            stuck = self.stuck_consumer()
            if stuck:
                return self.stop_for(f"{stuck} reported no progress for "
                                     f"{self.consumer_timeout * STUCK_FACTOR:g} s while the "
                                     "trainer waited on it")
            if not waited:
                waited = True
                self.waits += 1
            time.sleep(0.002)
        return True

    def stop_for(self, why: str) -> bool:
        """A consumer is lost: say so at once (the end and its wait come after), False."""
        self.lost = why
        log.warning(f"{LOST_LINE}: the {why}; the run stops here, resumable (--resume --run "
                    f"{self.progress.run_id})")
        return False

    def stuck_consumer(self) -> str | None:
        """The consumer holding the retention full that has not moved on for
        `STUCK_FACTOR` x `consumer_timeout` seconds, if any (alive, not progressing)."""
        role = RECORDER if self.recorded <= self.scored else EVALUATOR
        since = self.advanced.get(role, self.started_at)
        limit = self.consumer_timeout * STUCK_FACTOR
        return role if time.monotonic() - since > limit else None

    def silent_consumers(self) -> list[str]:
        """The consumers not heard from for `consumer_timeout` seconds."""
        now = time.monotonic()
        return [role for role in CONSUMERS
                if now - self.heard.get(role, self.started_at) > self.consumer_timeout
                and self.quiet[role].elapsed() > self.consumer_timeout]

    def watch_links(self) -> None:
        """Say when a consumer's token goes or comes back: no fault, but worth a line in
        the log (a pause past Zenoh's lease, a restart)."""
        roles = set(self.presence.roles) & set(CONSUMERS)
        if roles == self.linked:
            return
        for role in sorted(self.linked - roles):
            log.warning(f"trainer: the {role}'s link went (paused, restarted or starved); keeping "
                        f"its blocks for up to {self.consumer_timeout:g} s of silence")
        for role in sorted(roles - self.linked):
            log.info(f"trainer: the {role} is back; it catches up from the kept blocks")
        self.linked = roles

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
                log.warning(f"trainer: {exc}; training on (a resume starts from the last "
                            "checkpoint)")
            self.save_failed = True
            return
        self.save_failed = False
        if final:  # the one a user waits for at the end: what it cost, said
            size = checkpoint.pending_path(self.checkpoint_file).stat().st_size
            log.info(f"trainer: saved the end checkpoint ({size / 2**20:,.1f} MiB in "
                     f"{time.monotonic() - self.last_checkpoint:.2f} s)")
        else:
            self.promote_checkpoint()

    def promote_checkpoint(self) -> None:
        if self.pending_seq is not None and self.recorded >= self.pending_seq:
            checkpoint.promote(self.checkpoint_file)
            self.pending_seq = None

    def wait_for_ack(self, timeout: float, stop: Signals, finished: bool) -> pb.Ack | None:
        """The recorder's acknowledgement of the end; None after `timeout`, after its
        reports stop for `consumer_timeout` (meanwhile a recorder started again catches
        up from the kept blocks), or shortly after a stop signal. Then the end's
        checkpoint: a finished run's becomes the checkpoint only with the acknowledgement
        (the recording is complete); a stopped run's once the recorder's progress covers
        it; otherwise it is dropped and the one before stands."""
        deadline = time.monotonic() + timeout
        while RECORDER not in self.acks:
            now = time.monotonic()
            if now >= deadline or (stop and stop.since() > ACK_AFTER_SIGNAL_S):
                break
            heard = max(self.heard.get(RECORDER, 0.0), self.ended_at)
            if (now - heard > self.consumer_timeout
                    and self.quiet[RECORDER].elapsed() > self.consumer_timeout):
                log.warning(f"trainer: no word from the recorder for {self.consumer_timeout:g} s "
                            "after the end; not waiting for its acknowledgement")
                break
            self.retention.release(min(self.recorded, self.scored))
            self.watch_links()
            time.sleep(0.05)
        ack = self.acks.get(RECORDER)
        if self.checkpoint_file and self.pending_seq is not None:
            if ack is not None or (not finished and self.recorded >= self.pending_seq):
                checkpoint.promote(self.checkpoint_file)
            else:
                checkpoint.discard_pending(self.checkpoint_file)
            self.pending_seq = None
        return ack


def cmd_trainer(args) -> int:
    options = TrainerOptions.from_args(args)
    check_folder_writable(options.checkpoint_dir, "--checkpoint-dir")
    check_folder_writable(options.out, "--out")
    for locator in options.endpoints.listen:  # before the run's first checkpoint
        check_port_free(locator)
    with capture_signals("asmq trainer") as stop:
        lock = RunLock(options.checkpoint_dir, options.run_id, "trainer") \
            if options.run_id else None
        try:
            if options.resume:
                trainer, progress = resumed_trainer(options)
            else:
                config = run_config(args)
                trainer, progress = fresh_trainer(options, config, load_dataset(args, config))
            if lock is None:
                lock = RunLock(options.checkpoint_dir, progress.run_id, "trainer")
            return serve(options, trainer, progress, stop)
        finally:
            if lock is not None:
                lock.release()


def access_of(options: TrainerOptions, run_id: str) -> tuple[security.RunAccess | None, str]:
    """The run's fresh credentials when it is closed (the default), and the line that says
    who the run admits."""
    endpoints = options.endpoints
    if options.insecure:
        return None, (f"run {run_id} is OPEN (--insecure): any local process can read it and "
                      "publish on its keys")
    if endpoints.config_file is not None:
        config = security.load_config(endpoints.config_file)
        if security.config_authenticates(config):
            return None, (f"run {run_id} admits whom {endpoints.config_file} admits (its "
                          "user/password or TLS and access rules)")
        return None, (f"run {run_id} is OPEN: {endpoints.config_file} asks for no "
                      "user/password or TLS, so any process that reaches it can read and "
                      "publish")
    if effective_mode(endpoints) == "client":
        return None, (f"run {run_id} is OPEN: it connects as a client with no credentials "
                      "(give --zenoh-config with user/password for a router that checks)")
    access = security.new_run_access(options.out, run_id)
    return access, (f"run {run_id} is closed: it admits its evaluator, its recorder and "
                    f"watchers that hold {access.client_config(WATCHER)}")


def serve(options: TrainerOptions, trainer, progress, stop: Signals) -> int:
    access, admits = access_of(options, progress.run_id)
    endpoints = options.endpoints
    if access is not None:
        settings = access.listener_settings(options.prefix, progress.run_id)
        endpoints = Endpoints(endpoints.listen, endpoints.connect, endpoints.mode,
                              endpoints.config_file, tuple(settings.items()))
    session, listening = open_session_listening(endpoints)
    freeze_startup_objects()
    keep_freed_memory()
    run_file, state, service = None, "failed", None
    try:
        if access is not None:
            access.write_client_configs(list(listening))
        log.info(f"trainer: {admits}")  # its files are there now
        run_file = runfile.start_run(
            options.out, progress.run_id, options.prefix, listening, endpoints.connect,
            effective_mode(endpoints), trainer.config.model_dump_json(), progress.segment,
            trainer.config.episodes,
            client_config=access.client_config(WATCHER) if access is not None else None)
        log.info(f"trainer: listening on {', '.join(listening) or '(nothing: client mode)'}; "
                 f"run file {run_file}")
        progress.greedy_every = greedy_every(options.greedy_every, progress)
        service = TrainerService(session, options.prefix, trainer, progress,
                                 progress.greedy_every,
                                 checkpoint.checkpoint_path(options.checkpoint_dir,
                                                            progress.run_id),
                                 options.checkpoint_every, options.checkpoint_seconds,
                                 options.consumer_timeout,
                                 SharedMemory.open() if shared_memory_on(endpoints) else None,
                                 options.window_bytes)
        log.info(f"trainer: run {progress.run_id} segment {progress.segment}, episodes "
                 f"{trainer.episode}..{trainer.config.episodes - 1}, waiting for evaluator and "
                 "recorder")
        started = time.perf_counter()
        finished = service.run(stop, options.wait)
        if service.end_msg is None:  # stopped while waiting for the consumers
            log.info(f"trainer: stopped by {stop.name} before run {progress.run_id} published "
                     "anything; its checkpoint stands")
            state = "stopped"
            return stop.exit_code
        ack = service.wait_for_ack(options.ack_timeout, stop, finished)
        elapsed = time.perf_counter() - started
        verb = "finished" if finished else "stopped"
        shm = service.pubs[STEPS.key].shm
        if shm is not None and shm.copies:
            log.info(f"trainer: {shm.copies} step blocks went as copies (the shared memory "
                     f"was full: a consumer was behind; {shm.renewals} fresh pools)")
        kept = service.retention
        if service.waits or kept.answered:
            log.info(f"trainer: waited {service.waits} times for the consumers (at most "
                     f"{kept.peak_bytes / 2**20:.1f} MiB kept), sent {kept.answered} blocks "
                     "again to a consumer that had missed them")
        log.info(f"trainer: {verb} run {progress.run_id} at episode {trainer.episode} "
                 f"({progress.steps:,} steps in {progress.next_seq} blocks published in "
                 f"{service.publish_seconds:.2f} s, {progress.steps / max(elapsed, 1e-9):,.0f} "
                 "steps/s overall); "
                 + (f"recorder has {ack.steps:,} steps in {ack.path}" if ack else
                    "no acknowledgement from a recorder"))
        if stop:
            state = "stopped"
            return stop.exit_code
        if service.lost or not ack:  # (why a consumer was lost is said as it happened)
            return EXIT_FAULT
        state = "finished" if finished else "stopped"
        return EXIT_OK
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
    add_config_flags(p)
    add_network_flags(p)
    add_trainer_flags(p)
    p.add_argument("--dataset", metavar="FILE", help="a dataset file from `asmq dataset`")
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="folder for the run file {run_id}.json, how others find this run, "
                   "and its credentials {run_id}.access/ (default: recordings)")
    p.add_argument("--checkpoint-dir", default="recordings/checkpoints", metavar="DIR",
                   help="folder for the learner's checkpoints (default: recordings/checkpoints)")
    p.add_argument("--ack-timeout", type=float, default=120.0, metavar="S",
                   help="how long to wait for the recorder after the end, while it reports "
                   "progress (default 120 s)")
    p.set_defaults(func=cmd_trainer)
