"""`asmq watch --run ID --rrd FILE / --viewer`: a live run, logged as `asmq replay` logs it.

One subscriber on everything below the run's key (one callback thread, so what the trainer
sends arrives in its order); the messages are decoded with the one wire decoder and fed to
the same `RunLog`, with the same entities and blueprint as a replay of the recording. A
step block waits (a bounded number of blocks) for the evaluator's block of the same seq,
so that E(s, a) and Π* come with it. The view ends with the run: at the evaluator's end
message (or `linger` seconds after the trainer's end), when the trainer leaves, or when
the run file goes away (`asmq run` removes it at the end).

Keeping up (`--steps auto`, the default): every episode's summary, the greedy episodes'
paths and steps, and a thinned few learning episodes' paths and steps (`choice.StepChoice`;
the other episodes' paths are logged empty), so that
a viewer keeps up with a fast run and its memory holds the whole run (none of the early
episodes is dropped). While the messages waiting to be logged pile up beyond BEHIND,
per-step rows are left out; beyond BACKLOG_BYTES of waiting step blocks, new step blocks
are dropped on arrival (an episode missing some then has a partial path; the episodes'
summaries and scores are never dropped): the watcher's memory stays bounded whatever the
run and the viewer do.

What it gathers goes to the viewer in sends (`Pace`): the first as soon as the run's
first episodes are in, then one every FLUSH_SECONDS to FLUSH_MAX_S, paced to what the
viewer takes in. Measured (docs/rerun.md): Rerun's web viewer takes in a few chunks per
frame, and in headless Chromium on this 2-core machine beside a paper run it draws a
frame every 2-5 s, so a view sent a chunk per entity every second fell minutes behind
(everything arrived, late). Each send is one chunk per entity that has news (every
episode curve is one `send_columns`), so the pace is chunks: after a send of n chunks the
next waits n / VIEWER_CHUNKS_PER_S seconds (within the bounds); the curves on show at
first (the "scores per episode" tab) go in every send, the other tab's every
OTHER_CURVES_EVERY-th, the policy panel every POLICY_SECONDS. The view's policy panel
title says what was thinned.

Zenoh delivers what is published after the subscriber is declared; a view that joined
late (the run started before it subscribed) fills in what it missed from the run's
recording once the run is over, so its file holds the whole run.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.eval_codec import decode_eval_columns
from asmq.schemas.topics import (
    CONFIG,
    END,
    EPISODES,
    EVAL_END,
    EVAL_EPISODES,
    EVAL_STEPS,
    STEPS,
    TRAINER,
    alive_key,
)
from asmq.services.tools.replay.blueprint import EPISODE_VIEWS, RunView, build_blueprint
from asmq.services.tools.replay.choice import StepChoice
from asmq.services.tools.replay.episodes import exploit_schedule
from asmq.services.tools.replay.layout import (
    RUN_COLORS,
    max_steps_of,
    run_names,
    short_labels,
    stride_for,
)
from asmq.services.tools.replay.runlog import RunLog
from asmq.services.tools.replay.source import decode_block
from asmq.services.tools.replay.styles import task_count

WAIT_FOR_EVAL = 256  # step blocks held for their eval block, at most
FLUSH_SECONDS = 1.0  # the shortest time between two sends to the viewer
FLUSH_MAX_S = 5.0  # ... the longest (a send's worth of news is never held longer)
VIEWER_CHUNKS_PER_S = 4.0  # what the pace allows the viewer (a send of n: n / this s)
OTHER_CURVES_EVERY = 4  # the curves of the tab not on show: in every 4th send
POLICY_SECONDS = 15.0  # how often the policy-formation panel is logged again (if it changed)
BEHIND = 512  # messages waiting beyond this: per-step rows are left out until caught up
BACKLOG_BYTES = 32 << 20  # step and eval blocks waiting beyond this: dropped on arrival
SINK_WAIT_S = 1.0  # how long the loop waits for the sink each FLUSH_SECONDS, at most


SHOWN_CURVES = {pair for _, pairs, _ in EPISODE_VIEWS[:len(EPISODE_VIEWS) // 2]
                for pair in pairs}  # the curves of the tab the view opens on


class Counted:
    """A recording stream that counts what is sent through it: one chunk for each
    `send_columns`, one at most for each `log` (the SDK's batcher may join them)."""

    def __init__(self, rec):
        self.rec = rec
        self.chunks = 0

    def send_columns(self, *args, **kwargs):
        self.chunks += 1
        return self.rec.send_columns(*args, **kwargs)

    def log(self, *args, **kwargs):
        self.chunks += 1
        return self.rec.log(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.rec, name)


class Pace:
    """When the next send to the viewer is due: at once when the first episodes are in
    (`first`), then FLUSH_SECONDS to FLUSH_MAX_S after the last, by its chunks."""

    def __init__(self):
        self.sends = 0
        self.due = 0.0

    def ready(self, now: float) -> bool:
        return now >= self.due

    def sent(self, now: float, chunks: int) -> None:
        self.sends += 1
        wait = min(FLUSH_MAX_S, max(FLUSH_SECONDS, chunks / VIEWER_CHUNKS_PER_S))
        self.due = now + wait

    def all_curves(self) -> bool:
        """Whether this send takes every curve (else only those on show at first)."""
        return self.sends % OTHER_CURVES_EVERY == 0


def thinned_note(steps: str) -> str:
    """What a live view leaves out, said in the view."""
    from asmq.services.tools.replay.choice import LIVE_EVERY, LIVE_GREEDY

    if steps == "auto":
        return (f"live: every episode's curves; steps and paths of greedy episodes (first "
                f"{LIVE_GREEDY}, then every 10th) and learning 0, 1, 2, 4, ... and every "
                f"{LIVE_EVERY}th (asmq replay: the rest)")
    return f"live: every episode's curves; steps: {steps}"


class LiveRun:
    """One live run, from its Zenoh messages to a recording stream."""

    def __init__(self, rr_rec, prefix: str, run_id: str, connect_sink, linger: float = 5.0,
                 run_file: Path | None = None, recording: Path | None = None,
                 steps: str = "auto"):
        self.rec = Counted(rr_rec)
        self.pace = Pace()
        self.steps = steps  # which episodes get per-step rows: auto, all, greedy, none
        self.choice = StepChoice(steps)
        self.skipped_rows = 0  # steps left out while behind
        self.backlog = 0  # bytes of step and eval blocks waiting in the inbox
        self.dropped = 0  # step and eval blocks dropped on arrival (the backlog was full)
        self.lock = threading.Lock()
        self.run_file = run_file
        self.recording = recording
        self.logged_blocks: set[int] = set()
        self.logged_episodes: set[tuple[str, int, bool]] = set()
        self.base_key = f"{prefix}/run/{run_id}/"
        self.run_id = run_id
        self.connect_sink = connect_sink  # called with the blueprint once the config is in
        self.linger = linger
        self.inbox: queue.Queue = queue.Queue()
        self.log: RunLog | None = None
        self.early: list[tuple[str, bytes]] = []  # what came before the config
        self.early_bytes = 0
        self.blocks: dict[int, object] = {}  # seq -> Block waiting for its eval block
        self.evals: dict[int, tuple] = {}
        self.next_seq = 0
        self.next_step = 0
        self.end_at: float | None = None
        self.eval_end = False
        self.gone = False
        self.bad = 0
        self.session = None
        self.asked = time.monotonic()

    # -- Zenoh side ---------------------------------------------------------------------
    def on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if key.endswith("steps"):  # steps and eval/steps: the bulk
            with self.lock:
                if self.backlog + len(payload) > BACKLOG_BYTES:
                    self.dropped += 1
                    return
                self.backlog += len(payload)
        self.inbox.put((key, payload))

    def on_alive(self, sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.DELETE:
            self.inbox.put(("", b"gone"))

    def subscribe(self, session) -> list:
        self.session = session
        subs = [session.declare_subscriber(self.base_key + "**", self.on_sample),
                session.liveliness().declare_subscriber(self.base_key + alive_key(TRAINER),
                                                        self.on_alive)]
        self.ask_config()
        return subs

    def ask_config(self) -> None:
        """A late joiner asks the trainer's queryable for the config (again and again
        until it has one: the queryable may not be declared yet)."""
        self.asked = time.monotonic()
        try:
            for reply in self.session.get(self.base_key + "config", timeout=1.0):
                if reply.ok is not None:
                    self.inbox.put((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        except Exception:
            pass

    # -- main thread --------------------------------------------------------------------
    def start(self, config: pb.RunConfig) -> None:
        name = run_names([config.run_id or self.run_id])[0]
        label = short_labels([name])[0]
        base = f"runs/{name}"
        dataset = json.loads(config.dataset_json) if config.dataset_json else None
        max_steps = max_steps_of(config.config_json)
        stride = stride_for(max_steps)
        tasks = task_count(dataset)
        known = {"tasks done": (0.0, float(tasks))} if tasks else {}  # the others fit
        self.connect_sink(build_blueprint([RunView(label, base, dataset, known)],
                                          max_steps=max_steps, live=True,
                                          note=thinned_note(self.steps)))
        self.rec.send_recording_name("asmq: " + name)
        self.log = RunLog(self.rec, base, label, RUN_COLORS[0], dataset, stride,
                          per_step=self.steps != "none",
                          exploit=exploit_schedule(config.config_json))
        early, self.early, self.early_bytes = self.early, [], 0
        for key, payload in early:
            if key.endswith("steps"):  # (handle takes it off the backlog again)
                with self.lock:
                    self.backlog += len(payload)
            self.handle(key, payload)

    def handle(self, key: str, payload: bytes) -> None:
        if not key:
            self.gone = True
            return
        topic = key[len(self.base_key):]
        if topic in (STEPS.key, EVAL_STEPS.key):
            with self.lock:
                self.backlog -= len(payload)
        if topic == CONFIG.key:
            if self.log is None:
                try:
                    self.start(pb.RunConfig.FromString(payload))
                except Exception:
                    self.bad += 1
            return
        if self.log is None:  # before the config: kept, the step blocks up to BACKLOG_BYTES
            bulky = topic in (STEPS.key, EVAL_STEPS.key)
            if bulky and self.early_bytes + len(payload) > BACKLOG_BYTES:
                self.dropped += 1
            elif len(self.early) < 65536:
                self.early.append((key, payload))
                self.early_bytes += len(payload) if bulky else 0
            return
        try:
            if topic == STEPS.key:
                block = decode_block(payload)
                if block.header.seq >= self.next_seq:
                    self.blocks[block.header.seq] = block
                if not self.logged_blocks and self.next_seq < min(self.blocks):
                    self.next_seq = min(self.blocks)  # joined late: the rest is backfilled
            elif topic == EVAL_STEPS.key:
                ev = decode_eval_columns(payload)
                if ev[0].seq >= self.next_seq:
                    self.evals[ev[0].seq] = ev
            elif topic == EPISODES.key:
                msg = pb.LearnerEpisode.FromString(payload)
                self.logged_episodes.add(("learner", msg.episode, msg.greedy))
                self.log.learner(msg)
            elif topic == EVAL_EPISODES.key:
                msg = pb.EpisodeScore.FromString(payload)
                self.logged_episodes.add(("score", msg.episode, msg.greedy))
                self.log.score(msg)
            elif topic == END.key:
                self.end_at = time.monotonic()
            elif topic == EVAL_END.key:
                self.eval_end = True
        except Exception:  # a message that does not decode: counted, dropped
            self.bad += 1
        self.advance()

    def advance(self, force: bool = False) -> None:
        """Log the blocks in seq order, each once its eval block is in (or when too many
        wait, or at the end; a block without per-step rows waits for nothing). After a
        drop, a missing seq is one that was dropped: the next one there is logged."""
        if self.dropped and self.blocks and self.next_seq not in self.blocks:
            self.next_seq = min(self.blocks)
        while self.next_seq in self.blocks:
            seq = self.next_seq
            ev = self.evals.pop(seq, None)
            block = self.blocks[seq]
            if ev is None and not (force or len(self.blocks) > WAIT_FOR_EVAL) and \
                    self.choice.wants(block.episode, block.greedy):
                return
            block = self.blocks.pop(seq)
            if ev is not None:
                block.attach(*ev)
            block.global_first = self.next_step
            self.next_step += block.steps
            # every episode's summary; the paths of the greedy episodes and of the episodes
            # chosen for per-step rows (a path for each of 20,000 episodes is most of what
            # a long run would send)
            self.log.block(block, steps=self.wants(block),
                           path=self.drawn(block.episode, block.greedy))
            self.logged_blocks.add(seq)
            self.next_seq += 1
        if force and self.blocks:  # a gap: skip to what there is
            self.next_seq = min(self.blocks)
            self.advance(force=True)

    def drawn(self, episode: int, greedy: bool) -> bool:
        """Whether an episode's path is sent: a greedy one's, or a learning episode's that
        the choice gives per-step rows."""
        return greedy or self.choice.wants(episode, False)

    def wants(self, block) -> bool:
        """Per-step rows for this block: the choice's, unless the view is behind."""
        wanted = self.choice.wants(block.episode, block.greedy)
        if wanted and self.inbox.qsize() > BEHIND:
            self.skipped_rows += block.steps
            return False
        return wanted

    def over(self) -> bool:
        if self.eval_end or self.gone:
            return True
        if self.run_file is not None and not _still_running(self.run_file):
            return True  # the run file says the run is over (or it is gone)
        return self.end_at is not None and time.monotonic() - self.end_at >= self.linger

    def loop(self, stop: threading.Event) -> int:
        last_policy = time.monotonic()
        while not stop.is_set():
            try:
                self.handle(*self.inbox.get(timeout=0.1))
            except queue.Empty:
                pass
            if self.log is None and time.monotonic() - self.asked >= 1.0:
                self.ask_config()
            now = time.monotonic()
            if self.log is not None and self.pace.ready(now) and self.log.episodes:
                policy = now - last_policy >= POLICY_SECONDS
                before = self.rec.chunks
                self.log.flush(policy=policy,
                               curves=None if self.pace.all_curves() else SHOWN_CURVES)
                last_policy = now if policy else last_policy
                # give the sink a moment (what it has to send is small: summaries, paths,
                # the thinned per-step rows)
                self.rec.flush(timeout_sec=SINK_WAIT_S)
                self.pace.sent(time.monotonic(), self.rec.chunks - before)
            if self.over() and self.inbox.empty():
                break
        if self.log is not None:
            self.advance(force=True)
        complete = self.eval_end or self.end_at is not None
        if not stop.is_set() and self.backfill():
            complete = True
        if self.log is not None:
            self.log.finish()
        return 0 if complete else 1

    def backfill(self) -> bool:
        """What the view missed (it joined late, or dropped blocks while behind), from the
        finished recording."""
        if self.recording is None or not self.recording.exists():
            return False
        from asmq.services.errors import RecordingError
        from asmq.services.recording.reader import read_recording
        from asmq.services.recording.segments import segment_paths
        from asmq.services.tools.replay.source import RunReader

        deadline = time.monotonic() + 30.0  # the recorder finishes the file after the end
        rec = None
        while time.monotonic() < deadline:
            try:
                rec = read_recording(segment_paths(self.recording))
            except RecordingError:
                rec = None
            if rec is not None and rec.run_end is not None and not rec.truncated:
                break
            time.sleep(0.3)
        if rec is None:
            return False
        if self.log is None:
            self.start(rec.configs[-1])
        reader = RunReader(rec)
        # an episode that lost blocks (joined late, or dropped while behind) gets its whole
        # path again: the later row at its time is the one the map shows
        partial = {(b.episode, b.greedy) for b in rec.steps if b.seq not in self.logged_blocks
                   and self.drawn(b.episode, b.greedy)}
        for block in reader.blocks():
            if block.header.seq not in self.logged_blocks:
                self.log.block(block, steps=self.choice.wants(block.episode, block.greedy),
                               path=self.drawn(block.episode, block.greedy))
            elif (block.episode, block.greedy) in partial:
                self.log.paths.add(block, ordered=False)
        for msg in reader.learner_episodes():
            if ("learner", msg.episode, msg.greedy) not in self.logged_episodes:
                self.log.learner(msg)
        for msg in reader.scores():
            if ("score", msg.episode, msg.greedy) not in self.logged_episodes:
                self.log.score(msg)
        return rec.run_end is not None


class WaitingPage:
    """`asmq watch --serve-web`: the web viewer served at once, before the run is found,
    showing "waiting for run ID" until the run's data and blueprint replace it."""

    def __init__(self, args):
        import rerun as rr
        import rerun.blueprint as rrb

        from asmq.services.tools.replay.serve import (
            DEFAULT_WEB_PORT,
            start_web_server,
            viewer_url,
        )
        from asmq.services.tools.replay.write import new_stream

        self.port = args.port or DEFAULT_WEB_PORT
        self.server = start_web_server(self.port)
        print(f"web viewer: {viewer_url(self.port)} (Ctrl-C to stop)", flush=True)
        self.rec = new_stream()
        self.rec.set_sinks(rr.GrpcSink(f"rerun+http://127.0.0.1:{self.port + 1}/proxy"),
                           default_blueprint=rrb.Blueprint(
                               rrb.TextDocumentView(origin="/waiting", name="asmq watch"),
                               collapse_panels=True))
        self.rec.log("waiting", rr.TextDocument(
            f"waiting for run {args.run} (`asmq run --run {args.run}`) ..."), static=True)
        self.rec.flush(timeout_sec=5.0)

    def close(self) -> None:
        from asmq.services.tools.replay.serve import stop_server

        if self.server is not None:
            stop_server(self.server)
            self.server = None


def run_live(session, args, run_id: str, stop: threading.Event,
             waiting: WaitingPage | None = None) -> int:
    """The live view of `run_id`: an .rrd (`args.rrd`), a viewer (`args.viewer`: spawn,
    web, or a viewer's rerun+http URL), or both. `waiting`: the web viewer, already
    served (`WaitingPage`)."""
    import sys

    from asmq.services.tools.replay.serve import DEFAULT_WEB_PORT, ViewerDied, spawn_viewer
    from asmq.services.tools.replay.write import new_stream
    from asmq.services.transport import free_port

    out = Path(args.rrd) if args.rrd else None
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial") if out else None
    viewer = args.viewer
    if viewer == "web" and waiting is None:
        waiting = WaitingPage(args)
    rr_rec = waiting.rec if waiting is not None else new_stream()
    server = waiting.server if waiting is not None else None
    port = waiting.port if waiting is not None else (args.port or DEFAULT_WEB_PORT)
    spawned: list = []  # the native viewer, once started

    def connect_sink(blueprint) -> None:
        import rerun as rr

        sinks = []
        if tmp is not None:
            sinks.append(rr.FileSink(str(tmp)))
        if viewer == "spawn":  # (the SDK's spawn would bind every interface)
            viewer_port = free_port()
            spawned.append(spawn_viewer(port=viewer_port, quiet=True))
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{viewer_port}/proxy"))
        elif viewer == "web":
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port + 1}/proxy"))
        elif viewer:
            sinks.append(rr.GrpcSink(viewer))
        if waiting is None:
            rr_rec.set_sinks(*sinks, default_blueprint=blueprint)
        else:  # the run's view replaces "waiting for run ..." (its blueprint sent once)
            rr_rec.set_sinks(*sinks)
            rr_rec.send_blueprint(blueprint, make_active=True, make_default=True)
            rr_rec.log("waiting", rr.Clear(recursive=True), static=True)

    run_file = getattr(args, "run_file", None)
    live = LiveRun(rr_rec, args.prefix, run_id, connect_sink, linger=args.linger,
                   run_file=run_file, steps=getattr(args, "steps", "auto"),
                   recording=getattr(args, "recording", None) or (
                       Path(args.out) / f"{run_id}.mcap" if getattr(args, "out", None) else None))
    subs = live.subscribe(session)
    print(f"asmq watch: logging run {run_id}" + (f" to {out}" if out else "")
          + (f", viewer: {viewer}" if viewer else ""), file=sys.stderr, flush=True)
    try:
        try:
            code = live.loop(stop)
        except ViewerDied as exc:
            print(f"asmq watch: {exc}", file=sys.stderr, flush=True)
            return 1
        rr_rec.flush()
        rr_rec.disconnect()
        if tmp is not None:
            if tmp.exists():
                os.replace(tmp, out)
                left = (f" ({live.skipped_rows:,} steps' per-step rows left out while the view "
                        "was behind)") if live.skipped_rows else ""
                if live.dropped:
                    left += f" ({live.dropped:,} step blocks dropped: the view fell behind)"
                print(f"wrote {out}: {live.next_step:,} steps{left}", file=sys.stderr, flush=True)
            else:
                print(f"asmq watch: no data from run {run_id}; nothing written", file=sys.stderr)
                code = 1
        if server is not None and not stop.is_set():
            # the run is over; the web viewer stays until Ctrl-C or SIGTERM
            print("asmq watch: the run is over; the web viewer stays until Ctrl-C",
                  file=sys.stderr, flush=True)
            while server.poll() is None and not stop.is_set():
                stop.wait(0.2)
        return code
    finally:
        for sub in subs:
            sub.undeclare()
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        if waiting is not None:
            waiting.close()


def _still_running(path: Path) -> bool:
    from asmq.services.runfile import RunFileError, read_run_file

    try:
        return read_run_file(path).state == "running"
    except RunFileError:
        return False
