"""`asmq watch`: print a live run's episodes as they are scored, and its end.

What it listens to, below `{prefix}/run/{run_id}/` (prefix `asmq` by default; every payload
is the protobuf-serialised message of package `asmq.v1`, `schemas/asmq_v1.proto`):

| key             | message          | sent by   | when                                       |
| --------------- | ---------------- | --------- | ------------------------------------------ |
| `episodes`      | `LearnerEpisode` | trainer   | each episode's end: steps, reward, tasks   |
| `eval/episodes` | `EpisodeScore`   | evaluator | each episode scored: total and average     |
|                 |                  |           | score, tasks, crashes, T* (optimal_steps)  |
| `end`           | `RunEnd`         | trainer   | the run's end: episode, step, block totals |
| `eval/end`      | `EvalEnd`        | evaluator | everything up to RunEnd has been scored    |
| `alive/trainer` | liveliness token | trainer   | while the trainer is up                    |

The other keys of a run (`config`: RunConfig, `steps`: StepBlock, `eval/steps`:
EvalStepBlock, `ack/{role}`: Ack) carry the step data; `asmq watch` leaves them alone: it
declares one subscriber on `{prefix}/run/{run_id}/**/e$*` (`{prefix}/run/*/**/e$*` with
`--all`), the keys whose last chunk starts with "e", so that what one process sends reaches
it in order (zenoh-python runs each subscriber's callbacks on its own thread: with one
subscriber per key, a RunEnd can overtake the LearnerEpisode sent just before it).
Greedy (frozen-policy) episodes carry `greedy: true`; an episode is named by (episode,
greedy). The watcher subscribes like any Zenoh client, with zenoh.ext history: joining
late, it first gets every episode summary, score and end sent so far. With `--run` and no
`--connect` it finds the run through its run file `<out>/<run_id>.json` (waiting up to
`--timeout` for it), so it can be started before the run.

Any Zenoh client can do the same; in Python (`schemas/asmq_v1_pb2.py` or your own `protoc
--python_out` of the .proto), against a router or a trainer that listens on port 7447:

    import zenoh
    from asmq.schemas import asmq_v1_pb2 as pb
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        session.declare_subscriber("asmq/run/*/eval/episodes", lambda sample: print(
            pb.EpisodeScore.FromString(sample.payload.to_bytes())))
        input("watching; Enter to stop\\n")

Output: one line per scored episode (run, episode, learning or greedy, steps, tasks,
crashes, total score, average score) up to `--max-rate` a second, a summary line for the
others every `--summary-every` seconds, T* once per run (`watch_output.py`), then one line
for the end; with `--json` one
JSON object per message instead (`{"run", "topic", "key", "type", "message"}`, the message
as `google.protobuf.json_format.MessageToDict` gives it, field names as in the .proto).
With `--run` (or no run: the first run whose trainer is up) it exits 0 once the run has
ended and every episode it saw is scored (or `--linger` seconds after the end without
news); it exits 1 if the trainer leaves without an end message. With `--all` it watches
every run under the prefix until Ctrl-C.
"""

from __future__ import annotations

import json
import os
import queue
import sys
import threading
import time
from pathlib import Path

import zenoh
from google.protobuf.json_format import MessageToDict
from google.protobuf.message import DecodeError

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import (
    END,
    EPISODES,
    EVAL_EPISODES,
    TOPICS,
    TRAINER,
    WATCHER,
    alive_key,
)
from asmq.services import joining, runfile
from asmq.services.errors import UsageError
from asmq.services.flags import add_viewer_flags
from asmq.services.signals import Signals, capture_signals
from asmq.services.tools.watch_output import EpisodeLines, end_line, unscored_line
from asmq.services.transport import (
    Endpoints,
    TransportError,
    add_network_flags,
    discover_run,
    endpoints_from,
    history_subscriber,
    open_session,
)

# What watch prints from: the topics whose history late joiners get (episodes,
# eval/episodes, end, eval/end), which are the keys whose last chunk starts with "e".
MESSAGES = {t.key: t.message for t in TOPICS if t.history}
KEY_TAIL = "**/e$*"
assert all(key.rsplit("/", 1)[-1].startswith("e") for key in MESSAGES), MESSAGES
TRAINER_GONE_GRACE_S = 2.0  # the end message may still be on its way when the token goes


def json_line(run: str, topic: str, key: str, msg) -> str:
    body = MessageToDict(msg, preserving_proto_field_name=True,
                         always_print_fields_with_no_presence=True,
                         unquote_int64_if_possible=True)
    return json.dumps({"run": run, "topic": topic, "key": key,
                       "type": msg.DESCRIPTOR.full_name, "message": body})


class RunState:
    """What one run has shown so far: episodes waiting for their score, the end."""

    def __init__(self):
        self.pending: dict[tuple[int, bool], pb.LearnerEpisode] = {}
        self.scored: set[tuple[int, bool]] = set()
        self.end: pb.RunEnd | None = None
        self.eval_end = False
        self.last_news = time.monotonic()
        self.gone_at: float | None = None
        self.closed = False

    def complete(self) -> bool:
        return self.end is not None and (self.eval_end or not self.pending)


class Watcher:
    def __init__(self, prefix: str, run_id: str | None, as_json: bool, linger: float, out,
                 max_rate: float = 0.0, summary_every: float = 2.0):
        self.base = f"{prefix}/run/"
        self.run_id = run_id  # None: every run
        self.as_json = as_json
        self.linger = linger
        self.out = out
        self.lines = EpisodeLines(self.emit, max_rate, summary_every)
        self.runs: dict[str, RunState] = {}
        self.inbox: queue.Queue = queue.Queue()
        self.result: int | None = None  # set when the watched run is over

    # -- Zenoh side (callback threads): hand over, nothing else -------------------------
    def on_sample(self, sample) -> None:
        self.inbox.put(("msg", str(sample.key_expr), sample.payload.to_bytes()))

    def on_alive(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.inbox.put(("gone", str(sample.key_expr), b""))

    def subscribe(self, session) -> list:
        run = self.run_id or "*"
        # One subscriber for the four topics, not four: each subscriber's callbacks run on
        # their own thread, so with four an end could overtake the episode sent before it.
        return [
            history_subscriber(session, f"{self.base}{run}/{KEY_TAIL}", self.on_sample),
            session.liveliness().declare_subscriber(f"{self.base}{run}/{alive_key(TRAINER)}",
                                                    self.on_alive),
        ]

    # -- main thread ---------------------------------------------------------------------
    def emit(self, line: str) -> None:
        print(line, file=self.out, flush=True)

    def split(self, key: str) -> tuple[str, str]:
        run, _, topic = key[len(self.base):].partition("/")
        return run, topic

    def handle(self, what: str, key: str, payload: bytes) -> None:
        run, topic = self.split(key)
        msg = None
        if what == "msg":
            if topic not in MESSAGES:
                return  # another key whose last chunk starts with "e"
            try:
                msg = MESSAGES[topic].FromString(payload)
            except DecodeError:
                print(f"asmq watch: skipped a message on {key} that is not a "
                      f"{MESSAGES[topic].DESCRIPTOR.full_name}", file=sys.stderr)
                return
            if self.as_json:
                self.emit(json_line(run, topic, key, msg))
        state = self.runs.setdefault(run, RunState())
        if state.closed:
            if msg is None or topic not in (EPISODES.key, EVAL_EPISODES.key):
                return  # the tail of a run already closed (eval/end, its token going)
            state = self.runs[run] = RunState()  # a resumed run: its next segment
        state.last_news = time.monotonic()
        if msg is None:  # the trainer's liveliness token went away
            if state.end is None:
                state.gone_at = time.monotonic()
            return
        ident = (getattr(msg, "episode", 0), getattr(msg, "greedy", False))
        if topic == EPISODES.key:
            if ident in state.scored:
                state.scored.discard(ident)  # its score came first and was printed
            else:
                state.pending[ident] = msg
        elif topic == EVAL_EPISODES.key:
            if state.pending.pop(ident, None) is None:
                state.scored.add(ident)
            if not self.as_json:
                self.lines.episode(run, msg)
        elif topic == END.key:
            state.end = msg
        else:
            state.eval_end = True
        self.settle(run, state)

    def settle(self, run: str, state: RunState, force: bool = False) -> None:
        """Close a run that is complete (or forced): flush what never got a score."""
        if state.closed or not (force or state.complete()):
            return
        state.closed = True
        if not self.as_json:
            self.lines.flush(run)
            for episode in sorted(state.pending.values(), key=lambda e: (e.episode, e.greedy)):
                self.emit(unscored_line(run, episode))
            if state.end is not None:
                self.emit(end_line(run, state.end))
        if self.run_id is not None:
            self.result = 0

    def tick(self) -> None:
        """Time-outs: the end came but scores stopped; the trainer left without an end."""
        now = time.monotonic()
        if not self.as_json:
            self.lines.tick(now)
        for run, state in list(self.runs.items()):
            if state.closed:
                continue
            if state.end is not None and now - state.last_news >= self.linger:
                self.settle(run, state, force=True)
            elif state.end is None and state.gone_at is not None \
                    and now - state.gone_at >= TRAINER_GONE_GRACE_S:
                print(f"asmq watch: the trainer of {run} left without an end message",
                      file=sys.stderr, flush=True)
                state.closed = True
                if self.run_id is not None:
                    self.result = 1

    def loop(self, stop: threading.Event) -> int | None:
        """The watched run's result (0 ended, 1 the trainer left without an end); None when
        stopped first."""
        while self.result is None:
            if stop.is_set():
                return None
            try:
                item = self.inbox.get(timeout=0.2)
            except queue.Empty:
                self.tick()
                continue
            self.handle(*item)
            self.tick()
        return self.result


CONNECT_RETRY_S = 0.5


def find_run(args, stop: threading.Event) -> tuple[Endpoints, str]:
    """Where to connect and the key prefix: with `--run` and no `--connect`, from the run's
    file in `--out` (waiting for it up to `--timeout`; a closed run's watcher credentials
    with it); otherwise from the flags."""
    base = endpoints_from(args)
    endpoints, info = joining.find_run(base, args.out, None if args.all else args.run,
                                       WATCHER, args.timeout, stop=stop.is_set)
    if info is None:
        return endpoints, args.prefix
    how = "closed: joining as its watcher" if info.client_config else "open"
    print(f"asmq watch: run {args.run} listens on {', '.join(info.connect)} ({how}; run file "
          f"in {args.out})", file=sys.stderr, flush=True)
    return endpoints, info.prefix


def connect(endpoints: Endpoints, timeout: float, stop: threading.Event):
    """A session, retrying while what it connects to is not up yet (a client fails at once
    when nothing listens)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session(endpoints)
        except TransportError:
            if stop.is_set() or time.monotonic() >= deadline:
                raise
            time.sleep(CONNECT_RETRY_S)


def _live_args(args) -> bool:
    """--rrd / --viewer / --serve-web: log the run to Rerun (`replay.live`)."""
    if args.serve_web:
        if args.viewer not in (None, "web"):
            raise UsageError("--serve-web is --viewer web; give one of them")
        args.viewer = "web"
    if args.port is not None and args.viewer != "web":
        raise UsageError("--port goes with --serve-web")
    if args.viewer not in (None, "spawn", "web") and not args.viewer.startswith("rerun+"):
        raise UsageError(f"--viewer takes spawn, web or a rerun+http://... URL, not {args.viewer}")
    live = bool(args.rrd or args.viewer)
    if not live:
        return False
    if args.all or args.json:
        raise UsageError("--rrd / --viewer log one run: give --run RUN_ID, not --all or --json")
    if not args.run:
        raise UsageError("--rrd / --viewer need --run RUN_ID")
    if args.rrd:
        out = Path(args.rrd)
        if out.suffix != ".rrd":
            raise UsageError(f"output {out} must end in .rrd")
        if not out.parent.is_dir():
            raise UsageError(f"cannot write {out}: folder {out.parent} does not exist")
    return True


def _say_if_finished(args) -> None:
    """A run whose run file says it is over: say so at once (then wait, as for any run that
    is not up: it may be resumed)."""
    try:
        info = runfile.read_run_file(runfile.run_file_path(args.out, args.run))
    except runfile.RunFileError:
        return  # no run file yet
    if info.state != "running":
        seen = f"; to see it: asmq replay {info.recording}" if info.recording else ""
        print(f"asmq watch: run {args.run} is over (its run file says {info.state}){seen}; "
              f"waiting up to {args.timeout:g} s for it to start again", file=sys.stderr,
              flush=True)


def cmd_watch(args) -> int:
    if args.run and args.all:
        raise UsageError("give --run RUN_ID or --all, not both")
    if args.linger < 0 or args.timeout <= 0:
        raise UsageError("--linger must be >= 0 and --timeout > 0")
    if args.summary_every <= 0:
        raise UsageError("--summary-every must be > 0")
    live = _live_args(args)
    with capture_signals("asmq watch") as caught:
        return _watch(args, live, caught)


def _watch(args, live: bool, caught: Signals) -> int:
    stop = caught.event
    waiting = None
    if live:
        # imported first, so that it subscribes in time
        from asmq.services.tools.replay.live import WaitingPage

        if args.viewer == "web":  # the page at once, "waiting for run ID" until it is found
            waiting = WaitingPage(args)
    try:
        if args.run and not args.connect and not args.all:
            _say_if_finished(args)
        endpoints, prefix = find_run(args, stop)
        args.prefix = prefix
        if live and args.run and not args.connect:  # the run file says when the run is over
            args.run_file = runfile.run_file_path(args.out, args.run)
        session = connect(endpoints, args.timeout, stop)
    except BaseException:
        if waiting is not None:
            waiting.close()
        raise
    try:
        if live:
            from asmq.services.tools.replay.live import run_live

            return run_live(session, args, args.run, stop, waiting)
        run_id = None if args.all else (args.run or discover_run(
            session, args.prefix, args.timeout, stop=stop.is_set))
        if run_id is None and not args.all:
            return caught.exit_code
        watcher = Watcher(args.prefix, run_id, args.json, args.linger, sys.stdout,
                          args.max_rate, args.summary_every)
        subs = watcher.subscribe(session)
        what = f"every run under {args.prefix}/run/" if run_id is None else f"run {run_id}"
        print(f"asmq watch: watching {what}" + (" (Ctrl-C to stop)" if run_id is None else ""),
              file=sys.stderr, flush=True)
        try:
            result = watcher.loop(stop)
            return caught.exit_code if result is None else result
        except BrokenPipeError:  # `asmq watch | head`: the reader has gone
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
        finally:
            for sub in subs:
                sub.undeclare()
    finally:
        session.close()


def add_arguments(p) -> None:

    p.description = (
        "Subscribe to a run's episodes, eval/episodes and end and print one "
        "line per episode (or one JSON line per message). Exits 0 at the run's end; with "
        "--all watches every run until Ctrl-C."
    )
    add_network_flags(p)
    p.add_argument("--all", action="store_true", help="every run under the prefix")
    p.add_argument("--json", action="store_true",
                   help="one JSON object per message (MessageToDict) instead of text")
    p.add_argument("--linger", type=float, default=5.0, metavar="S",
                   help="after the end, wait this long without news for missing scores "
                   "(default 5 s)")
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="with --run and no --connect: the folder holding the run file "
                   "{run_id}.json that says where the run listens (default: recordings)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for the run to appear: its run file, the endpoint "
                   "to connect to, or (without --run/--all) a live trainer (default 60 s)")
    p.add_argument("--max-rate", type=float, default=10.0, metavar="N",
                   help="at most N episode lines a second; the episodes beyond are summed "
                   "up in one line every --summary-every seconds (0: no limit; default 10)")
    p.add_argument("--summary-every", type=float, default=2.0, metavar="S",
                   help="how often a summary line covers the episodes not shown (default 2 s)")
    # log the run (--run) as `asmq replay` does, live, until the run ends
    p.add_argument("--rrd", metavar="FILE.rrd", help="write the live run to this .rrd")
    add_viewer_flags(p, live=True)  # --steps, --viewer | --serve-web, --port
    p.set_defaults(func=cmd_watch)
