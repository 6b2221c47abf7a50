"""`asmq run`: the embedded default. Trainer, evaluator and recorder as three processes on
loopback, one progress bar, one recording at the end.

The trainer listens on a free port of 127.0.0.1 (or `--listen`), closed by default (fresh
credentials for the run, `asmq.services.security`), and writes the run file
`<out>/<run_id>.json` with the port it really listens on; this process reads it (as any
other client would), prints the endpoint, starts the evaluator and the recorder with their
credentials and adds their pids to the run file; `supervisor.Supervisor` starts, watches
and ends them. Ctrl-C reaches only this process, which passes it on to the trainer: the
trainer sends its end message, the evaluator scores up to it, the recorder finishes the
file. A consumer that a signal ended is started again and catches up; one that exits
before the trainer otherwise is a fault: the trainer is stopped the same way and the
recording still closes cleanly. The children go with this process, so a kill -9 of `asmq
run` leaves nothing running and an immediate `--resume` finds the run free. One `asmq run`
per run id (a lock beside the recording).

What `--resume` does from each state of a run, and what the last line says, is the state
machine in docs/services.md ("A run's life"): the command it prints is one that works.
"""

from __future__ import annotations

import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import END, EVAL_EPISODES, EVALUATOR, RECORDER, WATCHER
from asmq.services import joining, runfile, security
from asmq.services.errors import (
    EXIT_FAULT,
    EXIT_OK,
    EXIT_USAGE,
    RecordingError,
    TransportError,
    UsageError,
)
from asmq.services.flags import (
    STEP_MODES,
    STEPS_HELP,
    VIEWER_HELP,
    add_config_flags,
    add_trainer_flags,
    check_folder_writable,
    check_trainer_flags,
    run_config,
)
from asmq.services.lock import RunLock, holder
from asmq.services.logs import message_of
from asmq.services.processes import checkpoint
from asmq.services.processes.supervisor import (
    RunPlan,
    Supervisor,
    TrainerNeverListened,
    stop_child,
)
from asmq.services.recording.reader import read_recording
from asmq.services.recording.segments import segment_file_name, segment_paths
from asmq.services.recording.verify import check
from asmq.services.recording.writer import add_zstd_flag, check_zstd_level
from asmq.services.signals import STOP_DEADLINE_S, Signals, capture_signals
from asmq.services.transport import (
    Endpoints,
    add_config_flag,
    check_locators,
    config_file_from,
    open_session,
    run_key,
)
from asmq.services.trust import check_run_id
from asmq.services.wording import score_verdict

RUN_DEADLINE_S = STOP_DEADLINE_S + 1.0  # its children stop within theirs; then this one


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


class FirstCompile:
    """Says on the terminal what the services' log says only there: that they compile the
    numba code (the first run in an environment: about a minute on a loaded machine), and,
    once the first episode is scored, how long that took."""

    NOTE = "asmq: compiling the numba code"

    def __init__(self, log_path: Path, run_id: str, say):
        self.path, self.run_id, self.say = log_path, run_id, say
        self.offset = 0
        self.since: float | None = None
        self.done = False

    def poll(self, scored: bool) -> None:
        if self.done:
            return
        if self.since is None:
            try:
                with open(self.path, "rb") as log:
                    log.seek(self.offset)
                    text = log.read()
            except OSError:
                text = b""
            self.offset += len(text)
            if self.NOTE.encode() in text:
                self.since = time.monotonic()
                self.say(f"run {self.run_id}: compiling the numba code for this machine (the "
                         "first run in this environment; about a minute on a loaded machine, "
                         "once) ...")
        if scored:
            if self.since is not None:
                self.say(f"run {self.run_id}: compiled in {time.monotonic() - self.since:.0f} "
                         "s; later runs load it from the cache")
            self.done = True


class Progress:
    """One bar for the whole run, fed by the evaluator's episode scores."""

    def __init__(self, session, prefix: str, run_id: str, total: int, start: int, quiet: bool,
                 learner=None):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=start, unit="ep", desc=f"run {run_id}",
                        file=sys.stderr, disable=quiet, dynamic_ncols=True)
        self.started = time.perf_counter()
        self.steps = 0
        self.last: pb.EpisodeScore | None = None
        self.greedy: pb.EpisodeScore | None = None
        self.sub = session.declare_subscriber(run_key(prefix, run_id, EVAL_EPISODES.key),
                                              self._on)
        self.run_id = run_id
        self.learner = learner  # its schedule gives each episode's exploit probability
        self.ended = False  # the trainer's end message went out: consumers may leave now
        self.scored = False  # an episode's score came
        self.end_sub = session.declare_subscriber(run_key(prefix, run_id, END.key),
                                                  self._on_end)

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
        if not self.scored:  # the first: what came before was start-up (and a first
            self.scored = True  # compile), not the rate of episodes, so the ETA skips it
            self.bar.unpause()
        if score.greedy:
            self.greedy = score
        else:
            self.last = score
            self.bar.update(1)
        rate = self.steps / max(time.perf_counter() - self.started, 1e-9)
        post = {"steps_s": f"{rate:,.0f}"}
        if self.last is not None:
            post |= {"tasks": self.last.tasks_completed, "avg": f"{self.last.average_score:.3f}"}
            if self.learner is not None:  # docs/spec.md §4's schedule: this episode's exploit
                post["exploit"] = f"{self.learner.exploit_at(self.last.episode):.3f}"
        if self.greedy is not None:  # tasks and steps / T*: never TS against T* (docs/spec.md §3)
            post["greedy"] = score_verdict(self.greedy)
        self.bar.set_postfix(post)

    def close(self, episodes: int | None = None) -> None:
        """Close the bar, first bringing it to the recorded count (the last scores can
        arrive after the trainer has gone)."""
        if episodes is not None and episodes > self.bar.n:
            self.bar.update(episodes - self.bar.n)
        self.bar.close()


def resume_command(args, run_id: str) -> str:
    """`asmq run --resume` for this run, with the flags a resume needs to find it again."""
    words = ["asmq", "run", "--resume", "--run", run_id]
    if Path(args.out) != Path("recordings"):
        words += ["--out", str(args.out)]
    for flag in ("zenoh_config",):
        if getattr(args, flag, None):
            words += [f"--{flag.replace('_', '-')}", str(getattr(args, flag))]
    if args.insecure:
        words.append("--insecure")
    return shlex.join(words)


def next_step(args, run_id: str, ckpt_dir: Path) -> str:
    """The line that says what to do now, with a command that works: resume from the last
    checkpoint; or, with none, start again (nothing was recorded)."""
    try:
        total, start, _ = checkpoint.resume_point(ckpt_dir, run_id)
    except checkpoint.CheckpointError as exc:
        if (Path(args.out) / segment_file_name(run_id, 0)).exists():
            return f"cannot resume: {exc}"
        return f"nothing to resume ({exc}); start it again with: {shlex.join(args.argv_run)}"
    if start >= total:
        return f"run {run_id} is finished; give --episodes N (more) to extend it"
    return f"resume with: {resume_command(args, run_id)}"


def check_new_run(args, out: Path, ckpt_dir: Path) -> tuple[str, int, int, object]:
    """(run id, episode budget, first episode, run config) of the run to start, or one line
    why not."""
    if args.resume:
        if not args.run:
            raise UsageError("--resume needs --run RUN_ID")
        try:
            total, start, config = checkpoint.resume_point(ckpt_dir, args.run, args.episodes)
        except checkpoint.CheckpointError as exc:
            if (out / segment_file_name(args.run, 0)).exists():
                raise UsageError(str(exc)) from None
            raise UsageError(f"{exc}: it stopped before its first checkpoint and nothing was "
                             "recorded; start it again (asmq run --run "
                             f"{args.run} with its config flags)") from None
        if start >= total:
            raise UsageError(f"run {args.run} is finished ({start:,} of {total:,} episodes) "
                             "and its recording was acknowledged complete; give --episodes N "
                             "(more) to extend it")
        return args.run, total, start, config
    from asmq.services.processes.trainer_start import default_run_id

    config = run_config(args)
    run_id = args.run or default_run_id(config)
    if (out / f"{run_id}.mcap").exists():
        raise UsageError(f"{out / (run_id + '.mcap')} exists; choose another --run")
    if checkpoint.checkpoint_path(ckpt_dir, run_id).exists():
        raise UsageError(f"run {run_id} already has a checkpoint in {ckpt_dir}; resume it "
                         f"with: {resume_command(args, run_id)}")
    return run_id, config.episodes, 0, config


def trainer_args(args, run_id: str, out: Path, ckpt_dir: Path) -> list[str]:
    words = ["trainer", *(f"--listen={locator}" for locator in args.listen or ()),
             "--run", run_id, "--out", str(out), "--checkpoint-dir", str(ckpt_dir),
             "--checkpoint-every", str(args.checkpoint_every),
             "--checkpoint-seconds", str(args.checkpoint_seconds), "--wait", str(args.wait)]
    words += (["--resume"] + ([f"--episodes={args.episodes}"] if args.episodes else [])
              if args.resume else _config_args(args))
    if args.greedy_every is not None:  # else the trainer's default, or the resumed run's
        words += ["--greedy-every", str(args.greedy_every)]
    for flag in ("consumer_timeout", "window_mb"):
        if getattr(args, flag) is not None:
            words += [f"--{flag.replace('_', '-')}", str(getattr(args, flag))]
    if args.insecure:
        words.append("--insecure")
    return words


def consumer_args(info: runfile.RunInfo, role: str, zenoh_config: str | None) -> list[str]:
    """How a consumer joins: the run's credentials for its role (closed), else the user's
    config file or the trainer's locators, as a client of the trainer."""
    config = joining.role_config(info, role)
    if config is not None:
        return ["--zenoh-config", str(config), "--run", info.run_id]
    extra = ["--zenoh-config", zenoh_config] if zenoh_config else ["--mode", "client"]
    return [*(f"--connect={locator}" for locator in info.connect), "--run", info.run_id, *extra]


def lost_line(log_path: Path) -> str:
    """The trainer's line saying which consumer it lost and why, if it said one."""
    from asmq.services.processes.trainer import LOST_LINE

    try:
        with open(log_path, errors="replace") as log:
            found = next((said for said in map(message_of, log)
                          if said.startswith(LOST_LINE)), "")
    except OSError:
        return ""
    return found.strip()[len("trainer: "):][:300]


def last_words(log_path: Path) -> str:
    """The last line the services wrote to the log (why the trainer stopped early)."""
    try:
        lines = [line for line in log_path.read_text(errors="replace").splitlines()
                 if line.strip()]
    except OSError:
        return ""
    return message_of(lines[-1])[:300] if lines else ""


def cmd_run(args) -> int:
    check_locators(args.listen, "--listen")  # before a trainer is started with them
    check_trainer_flags(args)
    check_zstd_level(args.zstd_level)
    if args.run is not None:
        check_run_id(args.run)
    args.argv_run = ["asmq", *getattr(args, "argv", ["run"])]
    zenoh_config = config_file_from(args)
    out = check_folder_writable(args.out, "--out")
    ckpt_dir = out / "checkpoints"
    run_id, total, start, config = check_new_run(args, out, ckpt_dir)
    for role, folder in (("trainer", ckpt_dir), ("recorder", out)):
        pid = holder(folder, run_id, role)
        if pid is not None:
            raise UsageError(f"run {run_id} is in use: its {role} (pid {pid}) is still running")
    plan = RunPlan(run_id, out, trainer_args(args, run_id, out, ckpt_dir) + (
        ["--zenoh-config", zenoh_config] if zenoh_config else []), args.wait, {
        RECORDER: ["--out", str(out), *(["--per-step"] if args.per_step else []),
                   "--zstd-level", str(args.zstd_level)]})
    supervisors: list[Supervisor] = []  # the one this command makes, once signals are caught
    with RunLock(out, run_id, "run", wait=0.0) as run_lock, \
            capture_signals("asmq run", RUN_DEADLINE_S,
                            on_deadline=lambda: [sup.kill_all() for sup in supervisors]) as stop:
        if stop:  # it came while the command was starting: nothing was started
            print(f"run {run_id}: stopped by {stop.name} as it started; nothing was started; "
                  f"start it again with: {shlex.join(args.argv_run)}", flush=True)
            return stop.exit_code
        supervisors.append(Supervisor(plan, stop))
        code = _run(args, supervisors[0], (total, start, config.learner), ckpt_dir,
                    zenoh_config)
        if code == EXIT_OK:
            tidy_finished(out, ckpt_dir, run_id)
            run_lock.remove()
        return code


def tidy_finished(out: Path, ckpt_dir: Path, run_id: str) -> None:
    """A finished run keeps what extends or audits it (its recording, run file, log,
    credentials and end checkpoint), not its lock files or the checkpoint before the end."""
    from asmq.services.lock import lock_path, remove_if_free

    for folder, role in ((out, "recorder"), (ckpt_dir, "trainer")):
        remove_if_free(lock_path(folder, run_id, role))
    checkpoint.previous_path(checkpoint.checkpoint_path(ckpt_dir, run_id)).unlink(
        missing_ok=True)


def _run(args, sup: Supervisor, budget, ckpt_dir: Path, zenoh_config: str | None) -> int:
    run_id, stop = sup.plan.run_id, sup.stop
    try:  # the trainer says where it listens in the run file, as it does to everyone
        info = sup.start_trainer()
    except TrainerNeverListened as exc:
        if stop:
            print(f"run {run_id}: stopped by {stop.name} before the trainer listened; "
                  f"{next_step(args, run_id, ckpt_dir)}")
            return stop.exit_code
        print(f"run {run_id}: {exc}: {last_words(sup.plan.log_path)}")
        if exc.code == EXIT_USAGE:  # it refused the input: the same command would fail again
            return EXIT_USAGE
        print(next_step(args, run_id, ckpt_dir))
        return EXIT_FAULT
    why_open = "--insecure" if args.insecure else (
        f"{zenoh_config} asks for no credentials" if zenoh_config and not
        security.config_authenticates(security.load_config(zenoh_config)) else None)
    if info.client_config is None and why_open:
        print(f"run {run_id}: OPEN to every process that reaches it ({why_open}); anyone can "
              "read it and publish on its keys", flush=True)
    print(f"run {run_id}: listening on {', '.join(info.connect)}; run file "
          f"{sup.plan.run_file}", flush=True)
    sup.start_consumers({role: consumer_args(info, role, zenoh_config)
                         for role in (EVALUATOR, RECORDER)})
    viewer = (subprocess.Popen(viewer_command(args.viewer, args.viewer_steps, run_id,
                                              sup.plan.out), start_new_session=True)
              if args.viewer else None)
    session = progress = None
    try:
        session = open_session(joining.endpoints_for(info, WATCHER, Endpoints(
            config_file=zenoh_config)))
        total, start, learner = budget
        progress = Progress(session, info.prefix, run_id, total, start, args.quiet, learner)
        compiling = FirstCompile(sup.plan.log_path, run_id, say=(lambda line: None)
                                 if args.quiet else progress.bar.write)
        while sup.trainer.poll() is None:
            compiling.poll(progress.scored)
            sup.tend(progress.ended)
            stop.wait(0.1)
        sup.wind_down()
    except TransportError as exc:
        print(f"run {run_id}: {exc}")
        sup.trainer.send_signal(signal.SIGTERM)
        sup.wind_down(STOP_DEADLINE_S)
    finally:
        if session is not None:
            session.close()
        sup.close()
        if viewer is not None:
            _end_viewer(viewer, args.viewer, stop)
    return report_end(args, sup, progress, ckpt_dir)


def report_end(args, sup: Supervisor, progress, ckpt_dir: Path) -> int:
    """What happened, in a few lines, the last of which says what to do next."""
    run_id, stop, log_path = sup.plan.run_id, sup.stop, sup.plan.log_path
    codes, early = sup.codes, list(sup.early)
    recording = sup.plan.out / f"{run_id}.mcap"
    report = None
    if not stop and any(p.exists() for p in segment_paths(recording)):
        try:
            report = check(read_recording(segment_paths(recording)))
        except RecordingError as exc:
            print(f"recording: {exc}")
    if progress is not None:
        progress.close(report.episodes if report is not None else None)
    print(f"run {run_id}: trainer exit {codes['trainer']}, evaluator {codes[EVALUATOR]}, "
          f"recorder {codes[RECORDER]}")
    if report is not None:
        state = report.state  # complete, incomplete, resumable, or the problems
        print(f"recording: {recording}: {report.summary()}: {state}")
    # the recording verifies complete and the trainer finished: a consumer that stopped
    # after its part was on disk (a SIGTERM while paused at the end, say) cost nothing
    whole = report is not None and report.ok and codes["trainer"] == EXIT_OK
    if whole:
        early = [n for n in early if codes[n] != 0]  # it left after the end went out
    lost = lost_line(log_path)
    if lost:
        print(f"run {run_id}: {lost}")
    for name in early:
        print(f"the {name} exited (status {codes[name]}) before the trainer: "
              + ("its part was on disk already; nothing to resume" if whole else "a fault"))
    if any(codes.values()) or early:
        print(f"the services' own messages are in {log_path}")
    if stop:
        print(f"run {run_id}: stopped by {stop.name}; {next_step(args, run_id, ckpt_dir)}")
        return stop.exit_code
    if whole:
        return EXIT_OK
    print(next_step(args, run_id, ckpt_dir))
    return EXIT_FAULT


def viewer_command(mode: str, steps: str, run_id: str, out: Path) -> list[str]:
    """`asmq watch --viewer MODE --steps STEPS` beside the run: the replay's view, live (it
    finds the run, and a closed run's watcher credentials, through the run file)."""
    return [sys.executable, "-m", "asmq", "watch", "--run", run_id, "--out", str(out),
            "--viewer", mode, "--steps", steps, "--linger", "2"]


def _end_viewer(viewer: subprocess.Popen, mode: str, stop: Signals) -> None:
    """The live view ends with the run; a web viewer stays until Ctrl-C."""
    seen = stop.count
    deadline = time.monotonic() + 30.0
    while viewer.poll() is None and (mode == "web" or time.monotonic() < deadline):
        if stop.count > seen or (mode == "web" and stop):
            break
        stop.wait(0.2)
    stop_child(viewer)


def add_arguments(p) -> None:
    add_config_flags(p)
    add_trainer_flags(p)
    p.add_argument("--run", metavar="RUN_ID", help="run id (default: algo, seed and time)")
    p.add_argument("--out", default="recordings", metavar="DIR",
                   help="where the recording, the log, the run file {run_id}.json and the "
                   "run's credentials go (default: recordings)")
    p.add_argument("--listen", action="append", metavar="LOCATOR",
                   help="where the trainer listens, e.g. tcp/127.0.0.1:7447 (repeatable; "
                   "default: a free port of 127.0.0.1, written to the run file)")
    p.add_argument("--per-step", action="store_true",
                   help="the recording also gets one message per step (/step, /eval/step) "
                   "for plots in Foxglove; for small runs")
    add_zstd_flag(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--viewer", nargs="?", const="spawn", metavar="spawn|web|URL",
                   help=f"watch it live (asmq watch --viewer): {VIEWER_HELP}")
    p.add_argument("--viewer-steps", choices=STEP_MODES, default="auto",
                   help=f"with --viewer, as asmq watch --steps: {STEPS_HELP}")
    add_config_flag(p)
    p.set_defaults(func=cmd_run)
