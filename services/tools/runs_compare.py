"""`asmq runs --compare A B`: two runs' config differences and headline numbers, side by side.

The configs are the run config JSON each recording carries (its last segment's: a resume
may have given another budget); the numbers come from the recording as `asmq verify`
counts it (`verify.check`), the study's summary of a recording (`study.report.summarize`:
T*, the first episode with every task done, the best greedy episode's steps / T*) and the
evaluator's scores (the last greedy episode: tasks, steps / T*, `wording.score_verdict`).
Wall time comes from the run file, when it has the run's start and end. `asmq replay A.mcap
B.mcap` shows the same runs side by side in Rerun, episode by episode.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from asmq.services.errors import RecordingError, RunFileError, UsageError
from asmq.services.recording.segments import format_size, segment_paths
from asmq.services.runfile import read_run_file, run_file_path


def recording_of(folder: Path, name: str) -> list[Path]:
    """The segment files of run `name` in `folder`, or of the .mcap file `name` names."""
    given = Path(name)
    first = given if name.endswith(".mcap") else Path(folder, f"{name}.mcap")
    paths = [p for p in segment_paths(first) if p.is_file()]
    if not paths:
        raise UsageError(f"no recording of run {name} in {folder}" if first != given else
                         f"no such recording: {name}")
    return paths


def flat(data: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out |= flat(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def _seconds(s: float | None) -> str:
    if s is None:
        return "-"
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def headline(folder: Path, name: str) -> dict:
    """A run's config (flattened) and its headline numbers, as strings to print."""
    from asmq.services.recording.reader import read_recording
    from asmq.services.recording.verify import check
    from asmq.services.tools.study.report import summarize
    from asmq.services.wording import score_verdict

    paths = recording_of(folder, name)
    try:
        rec = read_recording(paths)
    except RecordingError as exc:  # a damaged one included: bad input, one line
        raise UsageError(str(exc)) from None
    report = check(rec)
    try:
        config = json.loads(rec.configs[-1].config_json)
        summary = summarize(rec)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise UsageError(f"{paths[0]}: its run config cannot be read ({exc})") from None
    scores = {(s.episode, s.greedy): s for s in rec.scores}  # a later segment's wins
    greedy = [s for (_, g), s in sorted(scores.items()) if g]
    learning = {(m.episode, m.greedy): m for m in rec.episodes}
    run_id = paths[0].name.removesuffix(".mcap").split(".part")[0]
    wall = None
    try:
        info = read_run_file(run_file_path(folder, run_id))
        if info.ended_unix_ns and info.segment == 0 and info.ended_unix_ns > info.started_unix_ns:
            wall = (info.ended_unix_ns - info.started_unix_ns) / 1e9
    except (RunFileError, OSError):
        pass
    ratio = summary.get("best_greedy_ratio")
    first_all = summary.get("first_all_tasks")
    budget = config.get("episodes")
    return {
        "config": flat(config),
        "numbers": {
            "recording": f"{format_size(sum(p.stat().st_size for p in paths))}, "
                         f"{len(paths)} segment{'s' if len(paths) > 1 else ''}",
            "verify": "ok" if report.ok else "incomplete, resumable" if report.resumable
            else f"not ok: {report.problems[0]}",
            "learner": str(config.get("learner", {}).get("algo", "?")),
            "episodes": f"{report.episodes:,} of {budget:,}" if isinstance(budget, int)
            else f"{report.episodes:,}",
            "steps": f"{report.steps:,}",
            "greedy episodes": f"{report.greedy_episodes:,}",
            "T*": str(summary.get("t_star") or "-"),
            "first episode with every task": "-" if first_all is None else f"{first_all:,}",
            "last greedy": f"{score_verdict(greedy[-1])} ({greedy[-1].total_steps:,} steps, "
                           f"episode {greedy[-1].episode})" if greedy else "-",
            "best greedy": "-" if ratio is None else f"{ratio:.3f}xT*",
            "time in episodes": _seconds(sum(m.wall_seconds for m in learning.values())
                                         if learning else None),
            "wall time": _seconds(wall),
        },
        "paths": paths,
    }


def _table(rows: list[tuple[str, str, str]], heads: tuple[str, str, str]) -> list[str]:
    widths = [max(len(r[i]) for r in [heads, *rows]) for i in range(2)]
    return [f"  {a:<{widths[0]}}  {b:<{widths[1]}}  {c}".rstrip() for a, b, c in [heads, *rows]]


def _shown(value) -> str:
    return "-" if value is None else json.dumps(value) if not isinstance(value, str) else value


def compare(folder: Path, a: str, b: str) -> int:
    left, right = headline(folder, a), headline(folder, b)
    names = (a, b)
    print("\n".join(_table([(k, v, right["numbers"][k]) for k, v in left["numbers"].items()],
                           ("", *names))))
    keys = sorted(set(left["config"]) | set(right["config"]))
    differ = [(k, _shown(left["config"].get(k)), _shown(right["config"].get(k))) for k in keys
              if left["config"].get(k, "\0") != right["config"].get(k, "\0")]
    if differ:
        print(f"config: {len(differ)} difference{'s' if len(differ) > 1 else ''}")
        print("\n".join(_table(differ, ("setting", *names))))
    else:
        print("config: the same")
    files = " ".join(shlex.quote(str(x["paths"][0])) for x in (left, right))
    print(f"side by side in Rerun, episode by episode: asmq replay {files} --spawn")
    return 0
