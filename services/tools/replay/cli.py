"""`asmq replay FILE... [-o out.rrd] [--episodes A:B] [--spawn | --serve-web [--port N]]`."""

from __future__ import annotations

import re
import sys
from collections.abc import Iterable
from pathlib import Path

from asmq.services.errors import RecordingError, UsageError
from asmq.services.flags import add_viewer_flags, check_writable
from asmq.services.recording.reader import read_recording
from asmq.services.recording.segments import format_size, recording_groups
from asmq.services.tools.replay.serve import (
    DEFAULT_WEB_PORT,
    ViewerDied,
    check_ports_free,
    serve_web,
    spawn_viewer,
)
from asmq.services.tools.replay.source import EpisodeRange
from asmq.services.tools.replay.write import replay


def add_arguments(p) -> None:
    p.description = (
        "Read one or more runs' MCAP recordings (every segment of each run) and "
        "write a Rerun recording: per-episode curves, the field map with the path so far, "
        "and per step Q(s, .), T1 and T2 over f b l r p e with Π* and the action taken, "
        "E(s, a), the guided / random / tabled flags and the similar sets' sizes, on the "
        "timelines episode, step and episode_step. Several runs go side by side, one "
        "entity tree each (runs/{run}/...)."
    )
    p.add_argument("files", nargs="*", metavar="FILE",
                   help="a run's .mcap file; its other segments are found next to it")
    p.add_argument("--sample", action="store_true",
                   help="replay the sample recording shipped with asmq")
    p.add_argument("-o", "--output", metavar="OUT.rrd",
                   help="where to write (default: next to the first FILE, RUN.rrd; "
                   "sample.rrd in the current folder with --sample)")
    p.add_argument("--episodes", metavar="A:B",
                   help="only episodes A to B-1 (learning and greedy; A:, :B and A alone "
                   "work too)")
    add_viewer_flags(p, live=False)  # --steps, --spawn | --serve-web, --port
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_replay)


def sample_path() -> Path:
    """The sample recording in the installed package (asmq/data/sample.mcap)."""
    from importlib.resources import as_file, files

    resource = files("asmq") / "data" / "sample.mcap"
    with as_file(resource) as path:  # a real file for an installed wheel or a checkout
        return Path(path)


def group_runs(files: Iterable[str | Path]) -> list[list[Path]]:
    """The inputs as runs: each file with its sibling segments, a run given twice once."""
    return recording_groups(files)


def default_output(first: str | Path) -> Path:
    """`dir/RUN.rrd` for `dir/RUN.mcap` (or `dir/RUN.part2.mcap`)."""
    first = Path(first)
    match = re.match(r"^(?P<run>.+?)(?:\.part\d+)?\.mcap$", first.name)
    return first.with_name(match.group("run") + ".rrd") if match else first.with_suffix(".rrd")


def check_output(out: Path, inputs: list[Path]) -> None:
    """One line before the replay's work when `out` cannot be written: not a .rrd, one of
    the inputs, a folder, or in a folder that is missing, is a file or takes no file (no
    permission, read-only, full: a real probe, `check_writable`)."""
    if out.suffix != ".rrd":
        raise UsageError(f"output {out} must end in .rrd")
    if any(out.resolve() == p.resolve() for p in inputs if p.exists()):
        raise UsageError(f"output {out} is one of the inputs")
    check_writable(out)


def cmd_replay(args) -> int:
    if args.port is not None and not args.serve_web:
        raise UsageError("--port goes with --serve-web")
    if args.port is not None and not 1 <= args.port <= 65534:
        raise UsageError(f"--port must be in 1..65534, got {args.port}")
    try:
        episodes = EpisodeRange.parse(args.episodes)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    files = list(args.files)
    if args.sample:
        files.insert(0, sample_path())
    if not files:
        raise UsageError("give a recording (FILE.mcap) or --sample")
    runs = group_runs(files)
    inputs = [p for run in runs for p in run]
    if args.output:
        out = Path(args.output)
    else:
        out = Path("sample.rrd") if args.sample and not args.files else default_output(files[0])
    check_output(out, inputs)
    if args.serve_web:  # before the replay's work, not after it
        check_ports_free(args.port or DEFAULT_WEB_PORT)
    try:
        recordings = [read_recording(paths) for paths in runs]
        stats = replay(runs, out, steps=args.steps, recordings=recordings, episodes=episodes,
                       progress=not args.quiet)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    if not args.quiet:
        for path in stats.truncated:
            print(f"note: {path} is truncated (its writer was killed); replayed up to there",
                  file=sys.stderr)
        chosen = set(stats.modes.values())
        modes = chosen.pop() if len(chosen) == 1 else ", ".join(
            f"{run} {m}" for run, m in stats.modes.items())
        print(
            f"wrote {out} ({format_size(stats.bytes)}): {len(stats.runs)} "
            f"run{'s' if len(stats.runs) != 1 else ''}, {stats.steps:,} steps "
            f"({stats.step_rows:,} with per-step rows: {modes}), "
            f"{stats.episodes:,} episodes (+{stats.greedy_episodes} greedy), "
            f"{stats.steps / max(stats.seconds, 1e-9):,.0f} steps/s"
        )
        if stats.when is not None:
            episode, what = stats.when
            print(f"worth a look: episode {episode}, {what} (click it in a curve, or type it "
                  "into the time field; the viewer opens paused at episode 0)")
    if args.spawn:
        try:
            spawn_viewer(out, quiet=args.quiet)
        except ViewerDied as exc:
            print(f"asmq replay: wrote {out}, but {exc}", file=sys.stderr)
            return 1
        return 0
    if args.serve_web:
        return serve_web(out, args.port or DEFAULT_WEB_PORT, quiet=args.quiet)
    return 0
