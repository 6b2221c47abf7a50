"""`asmq run`: the embedded default. Trainer, evaluator and recorder as three processes on
loopback, one progress bar, one recording at the end.

The trainer listens on a free port of 127.0.0.1 (or `--listen`) and writes the run file
`<out>/<run_id>.json` with the port it really listens on; this process reads it (as any
other client would), prints the endpoint, starts the evaluator and the recorder connected
to it and adds their pids to the run file. The children run in a process group of their
own, so Ctrl-C reaches only this process, which passes it on
to the trainer: the trainer sends its end message, the evaluator scores up to it, the
recorder finishes the file. Any child that exits before the trainer, with status 0 or not,
is a fault: the trainer is stopped the same way and the recording still closes cleanly;
`--resume` continues the run from its last checkpoint into a new segment of the same
recording. The children go with this process: on Linux each has a parent-death signal
(SIGKILL), and the group is killed on the way out, so a kill -9 of `asmq run` leaves nothing
running and an immediate `--resume` finds the run free.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services import runfile
from asmq.services.processes import checkpoint
from asmq.services.tools.watch_output import score_verdict
from asmq.services.transport import Endpoints, TransportError, open_session, run_key

CHILD_EXIT_WAIT_S = 120.0
CONSUMER_LEFT_GRACE_S = 5.0


def _die_with_parent() -> None:
    """In the child, before exec: SIGKILL when the parent dies (Linux PR_SET_PDEATHSIG)."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG


def _child(args: list[str], log, group: int | None) -> subprocess.Popen:
    """A service process in the children's process group (so Ctrl-C reaches only us),
    logging to `log`; it dies with us."""
    return subprocess.Popen([sys.executable, "-m", "asmq", *args],
                            process_group=group or 0, preexec_fn=_die_with_parent,
                            stdout=log, stderr=log,
                            env={**os.environ, "ASMQ_RUN_PID": str(os.getpid())})


def _config_args(args) -> list[str]:
    out = ["--preset", args.preset]
    if args.config:
        out += ["--config", args.config]
    for pair in args.set or []:
        out += ["--set", pair]
    for flag in ("algo", "episodes", "seed"):
        value = getattr(args, flag)
        if value is not None:
            out += [f"--{flag}", str(value)]
    return out


class Progress:
    """One bar for the whole run, fed by the evaluator's episode scores."""

    def __init__(self, session, prefix: str, run_id: str, total: int, start: int, quiet: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=start, unit="ep", desc=f"run {run_id}",
                        file=sys.stderr, disable=quiet, dynamic_ncols=True)
        self.started = time.perf_counter()
        self.steps = 0
        self.last: pb.EpisodeScore | None = None
        self.greedy: pb.EpisodeScore | None = None
        self.sub = session.declare_subscriber(run_key(prefix, run_id, "eval/episodes"), self._on)
        self.run_id = run_id
        self.ended = False  # the trainer's end message went out: consumers may leave now
        self.end_sub = session.declare_subscriber(run_key(prefix, run_id, "end"), self._on_end)
        self.learner = self._learner_config(session, run_key(prefix, run_id, "config"))

    @staticmethod
    def _learner_config(session, key: str):
        """The run's learner config, from the trainer's config queryable (it is up before
        the run file names it), for the bar's exploit probability; None if not to be had."""
        from asmq.config import RunConfig

        try:
            for reply in session.get(key, timeout=2.0):
                if reply.ok is not None:
                    msg = pb.RunConfig.FromString(reply.ok.payload.to_bytes())
                    return RunConfig.model_validate_json(msg.config_json).learner
        except Exception:
            pass  # the bar goes without it
        return None

    def _on_end(self, sample) -> None:
        try:
            end = pb.RunEnd.FromString(sample.payload.to_bytes())
        except Exception:
            return
        if end.run_id == self.run_id:
            self.ended = True

    def _on(self, sample) -> None:
        try:
            score = pb.EpisodeScore.FromString(sample.payload.to_bytes())
        except Exception:
            return  # not ours to judge: the recorder logs and counts it
        self.steps += score.total_steps
        if score.greedy:
            self.greedy = score
        else:
            self.last = score
            self.bar.update(1)
        rate = self.steps / max(time.perf_counter() - self.started, 1e-9)
        post = {"steps_s": f"{rate:,.0f}"}
        if self.last is not None:
            post |= {"tasks": self.last.tasks_completed, "avg": f"{self.last.average_score:.3f}"}
            if getattr(self, "learner", None) is not None:  # SPEC §4's schedule: this episode's exploit
                post["exploit"] = f"{self.learner.exploit_at(self.last.episode):.3f}"
        if self.greedy is not None:  # tasks and steps / T*: never TS against T* (SPEC §3)
            post["greedy"] = score_verdict(self.greedy)
        self.bar.set_postfix(post)

    def close(self, episodes: int | None = None) -> None:
        """Close the bar, first bringing it to the recorded count (the last scores can
        arrive after the trainer has gone)."""
        if episodes is not None and episodes > self.bar.n:
            self.bar.update(episodes - self.bar.n)
        self.bar.close()


def cmd_run(args) -> int:
    from asmq.services.cli.common import (
        UsageError,
        check_counts,
        check_folder_writable,
        run_config,
    )
    from asmq.services.processes.lock import holder
    from asmq.services.recording.errors import RecordingError
    from asmq.services.recording.reader import read_recording
    from asmq.services.recording.segments import segment_paths
    from asmq.services.recording.verify import check
    from asmq.services.transport import config_file_from
    from asmq.services.trust import check_run_id

    check_counts(args, "--greedy-every", "--checkpoint-every")
    if args.run is not None:
        check_run_id(args.run)
    zenoh_config = config_file_from(args)
    out = check_folder_writable(args.out, "--out")
    ckpt_dir = out / "checkpoints"
    if args.resume:
        if not args.run:
            raise UsageError("--resume needs --run RUN_ID")
        path = checkpoint.checkpoint_path(ckpt_dir, args.run)
        if not path.is_file() and not checkpoint.previous_path(path).is_file():
            raise UsageError(f"no checkpoint for run {args.run} in {ckpt_dir}")
        run_id = args.run
        total, start = _resumed_budget(ckpt_dir, run_id, args.episodes)
        if start >= total:
            raise UsageError(f"run {run_id} is finished ({start:,} of {total:,} episodes); "
                             "give --episodes N (more) to extend it")
    else:
        from asmq.services.processes.trainer import default_run_id

        config = run_config(args)
        run_id = args.run or default_run_id(config)
        total, start = config.episodes, 0
        if (out / f"{run_id}.mcap").exists():
            raise UsageError(f"{out / (run_id + '.mcap')} exists; choose another --run")
    for role, folder in (("trainer", ckpt_dir), ("recorder", out)):
        pid = holder(folder, run_id, role)
        if pid is not None:
            raise UsageError(f"run {run_id} is in use: its {role} (pid {pid}) is still running")
    listen = [f"--listen={locator}" for locator in args.listen or ()]
    trainer_args = ["trainer", *listen, "--run", run_id, "--out", str(out), "--checkpoint-dir",
                    str(ckpt_dir), "--checkpoint-every", str(args.checkpoint_every),
                    "--checkpoint-seconds", str(args.checkpoint_seconds), "--wait", str(args.wait)]
    trainer_args += ["--resume"] + ([f"--episodes={args.episodes}"] if args.episodes else []) \
        if args.resume else _config_args(args)
    if args.greedy_every is not None:  # else the trainer's default, or the resumed run's
        trainer_args += ["--greedy-every", str(args.greedy_every)]
    if args.consumer_grace is not None:
        trainer_args += ["--consumer-grace", str(args.consumer_grace)]
    extra = ["--zenoh-config", zenoh_config] if zenoh_config else []
    log_path = out / f"{run_id}.log"
    log = open(log_path, "a")
    children = {"trainer": _child(trainer_args + extra, log, None)}
    group = children["trainer"].pid
    interrupted = []
    signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    signal.signal(signal.SIGTERM, lambda *_: interrupted.append(True))
    try:  # the trainer says where it listens in the run file, as it does to everyone
        info = runfile.wait_for_run(
            out, run_id, timeout=args.wait, stop=lambda: children["trainer"].poll() is not None
            or bool(interrupted), accept=lambda i: i.pids.get("trainer") == group)
    except runfile.RunFileError:
        if children["trainer"].poll() is None:
            children["trainer"].kill()
        code = children["trainer"].wait()
        log.close()
        if interrupted:
            return 130
        raise TransportError(f"the trainer exited ({code}) before it listened; its messages "
                             f"are in {log_path}") from None
    print(f"run {run_id}: listening on {', '.join(info.connect)}; run file "
          f"{runfile.run_file_path(out, run_id)}", flush=True)
    common = [*(f"--connect={locator}" for locator in info.connect), "--run", run_id, *extra]
    children["evaluator"] = _child(["evaluator", *common], log, group)
    children["recorder"] = _child(["recorder", *common, "--out", str(out),
                                   *(["--per-step"] if args.per_step else [])], log, group)
    runfile.update_run_file(runfile.run_file_path(out, run_id), pids={
        "evaluator": children["evaluator"].pid, "recorder": children["recorder"].pid})
    viewer = (subprocess.Popen(viewer_command(args.viewer, args.viewer_steps, common),
                               start_new_session=True) if args.viewer else None)
    session = None
    progress = None
    early: list[str] = []  # consumers that exited while the trainer ran: a fault
    left_at = 0.0
    try:
        session = open_session(Endpoints(connect=tuple(info.connect), config_file=zenoh_config))
        progress = Progress(session, "asmq", run_id, total, start, args.quiet)
        forwarded = 0
        while children["trainer"].poll() is None:
            if len(interrupted) > forwarded:  # one Ctrl-C: end after this episode; two: now
                children["trainer"].send_signal(signal.SIGINT)
                forwarded += 1
            for name, proc in children.items():
                if (name != "trainer" and proc.poll() is not None and name not in early
                        and not progress.ended):
                    early.append(name)
                    left_at = time.monotonic()
            # A consumer left: the trainer sees its token go and stops by itself; if it has
            # not within a few seconds, tell it. (Not at once: a short run's end may have
            # gone out before this session joined, and the consumer left as it should.)
            if early and not forwarded and time.monotonic() - left_at > CONSUMER_LEFT_GRACE_S:
                children["trainer"].send_signal(signal.SIGTERM)
                forwarded = 1
            time.sleep(0.1)
        _wait_or_stop(children, CHILD_EXIT_WAIT_S)
    finally:
        if session is not None:
            session.close()
        for proc in children.values():
            if proc.poll() is None:
                proc.kill()
        try:
            os.killpg(group, signal.SIGKILL)  # anything the children left behind
        except (ProcessLookupError, PermissionError):
            pass
        for proc in children.values():
            proc.wait()
        log.close()
        if viewer is not None:
            _end_viewer(viewer, args.viewer, interrupted)
    codes = {name: proc.returncode for name, proc in children.items()}
    recording = out / f"{run_id}.mcap"
    report = None
    if recording.exists():
        try:
            report = check(read_recording(segment_paths(recording)))
        except RecordingError as exc:
            print(f"recording: {exc}")
    if progress is not None:
        progress.close(report.episodes if report is not None else None)
    print(f"run {run_id}: trainer exit {codes['trainer']}, evaluator {codes['evaluator']}, "
          f"recorder {codes['recorder']}")
    if report is not None:
        state = "complete" if report.ok else "; ".join(report.problems)
        print(f"recording: {recording}: {report.summary()}: {state}")
    if report is not None and report.ok and codes["trainer"] in (0, 130):
        early = [n for n in early if codes[n] != 0]  # it left after the end went out
    for name in early:
        print(f"the {name} exited (status {codes[name]}) before the trainer: a fault")
    if any(codes.values()) or early:
        print(f"the services' own messages are in {log_path}")
    if codes["trainer"] != 0 or early or (report is not None and not report.ok):
        print(f"resume with: asmq run --resume --run {run_id}")
    if interrupted:
        return 130
    fine = all(c == 0 for c in codes.values()) and not early
    return 0 if fine and report is not None and report.ok else 1


def viewer_command(mode: str, steps: str, common: list[str]) -> list[str]:
    """`asmq watch --viewer MODE --steps STEPS` beside the run: the replay's view, live."""
    return [sys.executable, "-m", "asmq", "watch", *common, "--viewer", mode, "--steps", steps,
            "--linger", "2"]


def _end_viewer(viewer: subprocess.Popen, mode: str, interrupted: list) -> None:
    """The live view ends with the run; a web viewer stays until Ctrl-C."""
    seen = len(interrupted)
    deadline = time.monotonic() + 30.0
    while viewer.poll() is None and (mode == "web" or time.monotonic() < deadline):
        if len(interrupted) > seen or (mode == "web" and interrupted):
            break
        time.sleep(0.2)
    if viewer.poll() is None:
        viewer.send_signal(signal.SIGTERM)
        try:
            viewer.wait(15)
        except subprocess.TimeoutExpired:
            viewer.kill()


def _resumed_budget(ckpt_dir: Path, run_id: str, episodes: int | None) -> tuple[int, int]:
    """(episode budget, episode reached) of the checkpoint a resume would load."""
    from asmq.services.cli.common import UsageError

    path = checkpoint.checkpoint_path(ckpt_dir, run_id)
    try:
        try:
            checkpoint.check_intact(path)
        except checkpoint.CheckpointError as first:
            prev = checkpoint.previous_path(path)
            if not prev.is_file():
                raise
            try:
                checkpoint.check_intact(prev)
            except checkpoint.CheckpointError:
                raise first from None
            path = prev  # what the trainer will fall back to
        meta = checkpoint.read_meta(path)
        return (episodes or meta["config"]["episodes"]), int(meta["episode"])
    except checkpoint.CheckpointError as exc:
        raise UsageError(str(exc)) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"checkpoint {path} cannot be used: {exc}") from None


def _wait_or_stop(children: dict, timeout: float) -> None:
    """Let the consumers finish (they end on the end message); stop them if they do not."""
    deadline = time.monotonic() + timeout
    trainer_failed = children["trainer"].returncode not in (0, 130)
    for name, proc in children.items():
        if name == "trainer":
            continue
        if trainer_failed and proc.poll() is None:
            time.sleep(1.0)  # a killed trainer sends no end: give the consumers a moment
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


def add_arguments(p) -> None:
    from asmq.services.cli.common import LIVE_STEP_MODES, add_config_flags

    add_config_flags(p)
    p.add_argument("--run", metavar="RUN_ID", help="run id (default: algo, seed and time)")
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="where the recording, the log and the run file {run_id}.json go "
                   "(default: recordings)")
    p.add_argument("--listen", action="append", metavar="LOCATOR",
                   help="where the trainer listens, e.g. tcp/127.0.0.1:7447 (repeatable; "
                   "default: a free port of 127.0.0.1, written to the run file)")
    p.add_argument("--greedy-every", type=int, metavar="N",
                   help="a frozen greedy episode after every N learning episodes (0: none; "
                   "default 10; --resume keeps the run's)")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="also checkpoint every N episodes (default: every 60 s)")
    p.add_argument("--checkpoint-seconds", type=float, default=60.0, metavar="S",
                   help="checkpoint at the first episode end after S seconds (default 60)")
    p.add_argument("--resume", action="store_true", help="continue --run from its checkpoint")
    p.add_argument("--wait", type=float, default=60.0, metavar="S",
                   help="how long the trainer waits for the evaluator and the recorder, "
                   "and this command for the trainer to listen (default 60 s)")
    p.add_argument("--per-step", action="store_true",
                   help="the recording also gets one message per step (/step, /eval/step) "
                   "for plots in Foxglove; for small runs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--viewer", nargs="?", const="spawn", metavar="spawn|web|URL",
                   help="watch it live in Rerun (asmq watch --viewer): spawn the native "
                   "viewer (default), serve the web viewer (web; it stays until Ctrl-C), "
                   "or send to a running viewer's rerun+http://... URL")
    p.add_argument("--viewer-steps", choices=LIVE_STEP_MODES, default="all",
                   help="with --viewer: which episodes get per-step rows (asmq watch "
                   "--steps): all (default), greedy ones only (a viewer that falls behind a "
                   "fast run keeps up), none")
    p.add_argument("--consumer-grace", type=float, metavar="S",
                   help="how long the trainer pauses for a lost consumer (default 10 s)")
    from asmq.services.transport import add_config_flag

    add_config_flag(p)
    p.set_defaults(func=cmd_run)
