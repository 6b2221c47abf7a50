"""Recordings -> a Rerun recording stream: `log_runs` (any sink), `replay` (an .rrd file).

Everything is logged columnar (`send_columns`), block by block as the recording is read.
Memory stays flat however long the run is: a chunk of per-step rows, one episode's path,
the policy panel's paths and a bounded backlog of the sink. `--steps` picks which episodes
get per-step rows (`choice`: by default the greedy episodes and the learning episodes that
matter; they are most of the file).
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from asmq.services.recording.reader import Recording, read_recording
from asmq.services.tools.replay.blueprint import EPISODE_VIEWS, RunView, build_blueprint
from asmq.services.tools.replay.choice import STEP_MODES, StepChoice
from asmq.services.tools.replay.episodes import exploit_schedule
from asmq.services.tools.replay.heap import keep_freed_memory
from asmq.services.tools.replay.layout import (
    RUN_COLORS,
    max_steps_of,
    run_names,
    short_labels,
    stride_for,
)
from asmq.services.tools.replay.runlog import RunLog
from asmq.services.tools.replay.source import EpisodeRange, RunReader
from asmq.services.tools.replay.styles import task_count

FLUSH_STEPS = 1 << 20  # per-step rows sent between two waits for the sink
__all__ = ["STEP_MODES", "Stats", "log_runs", "new_stream", "replay"]
APPLICATION_ID = "asmq"


@dataclass
class Stats:
    runs: list[str] = field(default_factory=list)
    steps: int = 0  # steps read
    step_rows: int = 0  # steps logged with per-step rows
    episodes: int = 0
    greedy_episodes: int = 0
    truncated: list[Path] = field(default_factory=list)
    seconds: float = 0.0
    bytes: int = 0
    modes: dict[str, str] = field(default_factory=dict)
    when: tuple[int, str] | None = None  # the episode worth opening at (`key_episode`)


def choose_steps(mode: str, reader: RunReader, tasks: int) -> StepChoice:
    scores = reader.scores()
    greedy = sorted({e for (e, g) in reader.first_steps if g})
    learning = sorted({e for (e, g) in reader.first_steps if not g})
    return StepChoice.for_replay(mode, scores, tasks, greedy, learning)


def run_layout(recordings: list[Recording], prefix: str = ""):
    """(names, short labels, bases, datasets, stride, max_steps) of the runs; `prefix`: an
    entity path the run trees go below."""
    names = run_names([rec.run_id for rec in recordings])
    labels = short_labels(names)
    head = prefix.strip("/")
    bases = [f"{head}/runs/{name}" if head else f"runs/{name}" for name in names]
    datasets = [rec.dataset() for rec in recordings]
    max_steps = max(max_steps_of(rec.configs[0].config_json if rec.configs else None)
                    for rec in recordings)
    return names, labels, bases, datasets, stride_for(max_steps), max_steps


def data_ranges(rec: Recording) -> dict[str, tuple[float, float]]:
    """Each curve view's data range (its title -> (low, high)) in one run."""
    scores = list(rec.scores)
    learner = [e for e in rec.episodes if not e.greedy]
    values = {"episodes": {}, "greedy": {}}
    for s in scores:
        into = values["greedy" if s.greedy else "episodes"]
        for name in ("total_score", "average_score", "tasks_completed", "total_steps",
                     "optimal_steps", "crashes"):
            into.setdefault(name, []).append(float(getattr(s, name)))
    for e in learner:
        for name in ("history_nodes", "guided_steps", "random_steps"):
            values["episodes"].setdefault(name, []).append(float(getattr(e, name)))
    values["episodes"]["exploit"] = [0.0, 1.0]
    tasks = task_count(rec.dataset())
    if tasks:  # tasks done reads 0 to the task count (the `all_tasks` line)
        values["episodes"]["all_tasks"] = [0.0, float(tasks)]
    out = {}
    for title, pairs, _ in EPISODE_VIEWS:
        seen = [v for sub, name in pairs for v in values[sub].get(name, [])]
        if seen:
            out[title] = (min(seen), max(seen))
    return out


def key_episode(rec: Recording) -> tuple[int, str] | None:
    """The episode worth opening at, and what it is: the first learning episode that does
    every task, else the last greedy episode, else the last episode."""
    tasks = task_count(rec.dataset())
    learning = sorted(s.episode for s in rec.scores
                      if not s.greedy and s.tasks_completed >= tasks > 0)
    if learning:
        return learning[0], "the first learning episode that does every task"
    greedy = sorted(s.episode for s in rec.scores if s.greedy)
    if greedy:
        return greedy[-1], "the last greedy episode"
    last = max((s.episode for s in rec.scores), default=None)
    return None if last is None else (last, "the last episode")


def blueprint_for(recordings: list[Recording], prefix: str = ""):
    from asmq.services.tools.replay.policy import PANELS

    _, labels, bases, datasets, _, max_steps = run_layout(recordings, prefix)
    views = []
    for label, base, dataset, rec in zip(labels, bases, datasets, recordings):
        greedy = len({s.episode for s in rec.scores if s.greedy})
        views.append(RunView(label, base, dataset, data_ranges(rec),
                             panels=min(PANELS, greedy or PANELS)))
    when = key_episode(recordings[0]) if recordings else None
    return build_blueprint(views, max_steps=max_steps,
                           highlight=None if when is None else when[0])


def log_runs(rr_rec, recordings: list[Recording], steps: str = "auto",
             episodes: EpisodeRange | None = None, progress: bool = False,
             prefix: str = "") -> Stats:
    """Log each run under its own entity tree (`runs/{name}`) to `rr_rec`."""
    stats = Stats()
    names, labels, bases, datasets, stride, _ = run_layout(recordings, prefix)
    readers = [RunReader(rec, episodes) for rec in recordings]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(r.selected_steps for r in readers), unit=" steps",
                   unit_scale=True, desc="replay", file=sys.stderr, mininterval=0.5,
                   leave=False)
    try:
        rr_rec.send_recording_name("asmq: " + ", ".join(names))
        for i, (reader, name, label, base, dataset) in enumerate(
                zip(readers, names, labels, bases, datasets)):
            stats.runs.append(name)
            stats.truncated += reader.rec.truncated
            tasks = task_count(dataset)
            choice = choose_steps(steps, reader, tasks)
            stats.modes[name] = choice.describe()
            config = reader.rec.configs[0].config_json if reader.rec.configs else None
            log = RunLog(rr_rec, base, label, RUN_COLORS[i % len(RUN_COLORS)], dataset,
                         stride, per_step=steps != "none", several=len(recordings) > 1,
                         exploit=exploit_schedule(config))
            # the curves first: a viewer loading the file shows them at once
            log.first_steps.update(reader.first_steps)
            for msg in reader.scores():
                log.score(msg)
            for msg in reader.learner_episodes():
                log.learner(msg)
            log.series.flush()
            unflushed = 0
            for block in reader.blocks():
                per_step = choice.wants(block.episode, block.greedy)
                log.block(block, steps=per_step)
                if bar is not None:
                    bar.update(block.steps)
                if per_step:
                    unflushed += block.steps
                    if unflushed >= FLUSH_STEPS:
                        # wait for the sink now and then, so that what it has yet to write
                        # stays bounded when it falls behind
                        rr_rec.flush()
                        unflushed = 0
            log.finish()
            stats.steps += log.steps
            stats.step_rows += log.step_rows
            stats.episodes += log.episodes
            stats.greedy_episodes += log.greedy_episodes
    finally:
        if bar is not None:
            bar.close()
    return stats


def new_stream(recording_id: str | None = None, application_id: str = APPLICATION_ID):
    """A recording stream for step rows; the process keeps freed memory for the next
    chunk's arrays from now on (`heap`)."""
    import rerun as rr

    keep_freed_memory()

    rr_rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()),
                                send_properties=True)
    rr_rec.set_log_time_enabled(False)
    rr_rec.set_log_tick_enabled(False)
    return rr_rec


def replay(runs: list[list[Path]] | list[Recording], out: str | Path, steps: str = "auto",
           recordings: list[Recording] | None = None, episodes: EpisodeRange | None = None,
           progress: bool = False) -> Stats:
    """Write the .rrd of some runs (each a list of segment paths). Returns the figures."""
    started = time.perf_counter()
    if recordings is None:
        recordings = [r if isinstance(r, Recording) else read_recording(r) for r in runs]
    out = Path(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    rr_rec = new_stream()
    rr_rec.save(tmp, default_blueprint=blueprint_for(recordings))
    try:
        stats = log_runs(rr_rec, recordings, steps=steps, episodes=episodes,
                         progress=progress)
        rr_rec.flush()
        rr_rec.disconnect()
        os.replace(tmp, out)
    except BaseException:
        try:
            rr_rec.disconnect()
        finally:
            tmp.unlink(missing_ok=True)
        raise
    stats.when = key_episode(recordings[0]) if recordings else None
    stats.seconds = time.perf_counter() - started
    stats.bytes = out.stat().st_size
    return stats
