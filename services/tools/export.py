"""`asmq export FILE --parquet DIR [--episodes A:B]`: a run's tables as Parquet files.

`episodes.parquet` (every finished episode: the learner's summary and the evaluator's
score) and `steps.parquet` (one row per step of the episodes chosen, every one by default),
the tables of `asmq.open` (`notebook.py`), written with zstd; each file's schema carries
the run id and its config. The steps are written block by block, a row group at a time,
so memory stays small whatever the run's length; both files are written beside their
places and then renamed into them, so a failed export leaves no half file, and no new file
beside an old one. A recording cut short (its
recorder killed, or still writing) is refused unless `--partial` says to take what it
holds.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from asmq.services.errors import RecordingWriteError, UsageError

ROW_GROUP_ROWS = 1 << 20  # steps gathered before a row group is written
COMPRESSION = "zstd"
BYTES_PER_STEP = 18  # steps.parquet's bytes per step, about (the paper preset's: docs/notebooks.md)


def add_arguments(p) -> None:
    p.description = (
        "Write a run's recording (every segment of it) as Parquet files for notebooks and "
        "data frames: DIR/episodes.parquet, one row per finished episode (the learner's "
        "summary and the evaluator's score), and DIR/steps.parquet, one row per step of "
        "the episodes chosen (all of them by default, which for a long run is large: the "
        "command says how many steps before it starts). The same tables as asmq.open(FILE) "
        "in Python (docs/notebooks.md)."
    )
    p.add_argument("file", metavar="FILE",
                   help="a run's .mcap file; its other segments are found next to it")
    p.add_argument("--parquet", metavar="DIR", required=True,
                   help="the folder to write episodes.parquet and steps.parquet in (made if "
                   "need be; files of those names there are replaced)")
    p.add_argument("--episodes", metavar="A:B",
                   help="steps.parquet holds only episodes A to B-1 (learning and greedy; A:, "
                   ":B and A alone work too); episodes.parquet holds every episode")
    p.add_argument("--partial", action="store_true",
                   help="export a recording that is cut short (its recorder killed, or still "
                   "writing) up to where it ends")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    from asmq.services.flags import check_folder_writable
    from asmq.services.recording.segments import format_size
    from asmq.services.tools.notebook import episode_filter, open_run

    try:
        chosen = episode_filter(args.episodes)  # "A:B", as asmq replay's --episodes
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    path = Path(args.file)
    if not path.exists():
        raise UsageError(f"{path}: no such file")
    folder = check_folder_writable(args.parquet, "--parquet")
    started = time.perf_counter()
    run = open_run(path, warn=False)
    cut = [f for f in run.recording.files if f.truncated]
    if cut and not args.partial:
        raise UsageError(f"{cut[0].path} is cut short ({cut[0].problem}: its recorder was "
                         "killed, or is still writing); --partial exports what it holds")
    blocks = run.blocks(chosen)
    if chosen is not None and not blocks:
        raise UsageError(f"--episodes {args.episodes}: run {run.run_id} has no steps of "
                         f"those episodes ({_span_of(run)})")
    say = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
    for f in cut:
        say(f"note: {f.path} is cut short ({f.problem}); exported up to there")
    steps = sum(b.steps for b in blocks)
    episodes = len({(b.episode, b.greedy) for b in blocks})
    if chosen is None:
        say(f"steps.parquet: every step of the run, {steps:,} steps of {episodes:,} episodes "
            f"(about {format_size(steps * BYTES_PER_STEP)}; --episodes A:B for fewer)")
    else:
        say(f"steps.parquet: episodes {args.episodes}, {steps:,} steps of {episodes:,} "
            f"episodes (about {format_size(steps * BYTES_PER_STEP)})")
    episodes_path, steps_path = folder / "episodes.parquet", folder / "steps.parquet"
    table = run.episodes
    rows = _write_both(
        (episodes_path, lambda tmp: _write_table(table, tmp)),
        (steps_path, lambda tmp: _write_steps(run.step_batches(chosen), tmp, run.metadata)))
    seconds = time.perf_counter() - started
    say(f"wrote {episodes_path} ({table.num_rows:,} episodes, "
        f"{format_size(episodes_path.stat().st_size)}) and {steps_path} ({rows:,} steps, "
        f"{format_size(steps_path.stat().st_size)}) in {seconds:.1f} s")
    return 0


def _span_of(run) -> str:
    numbers = sorted({b.episode for b in run.blocks()})
    return f"its episodes: {numbers[0]} to {numbers[-1]}" if numbers else "no steps at all"


def _write_both(*files) -> int:
    """Each (path, write) as `write(tmp)` to a file beside its path, then all renamed into
    place, so a failure leaves the files there were (never a new one beside an old one);
    an OSError is one line. Returns the last write's rows."""
    done: list[tuple[Path, Path]] = []
    try:
        for path, write in files:
            tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
            done.append((tmp, path))
            rows = write(tmp)
        for tmp, path in done:
            os.replace(tmp, path)
        return rows
    except OSError as exc:
        raise RecordingWriteError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        for tmp, _ in done:
            if tmp.exists():
                tmp.unlink()


def _write_table(table, tmp: Path) -> int:
    import pyarrow.parquet as pq

    pq.write_table(table, tmp, compression=COMPRESSION)
    return table.num_rows


def _write_steps(batches, tmp: Path, metadata: dict[str, str]) -> int:
    """The step batches, row groups of about ROW_GROUP_ROWS steps."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from asmq.services.tools.notebook import step_schema

    schema = step_schema(metadata=metadata)
    # dictionaries for the whole-number columns (few values each: most of the size saved),
    # none for q, t1 and t2 (where they cost a third of the time and save nothing)
    scalars = [f.name for f in schema if not pa.types.is_fixed_size_list(f.type)]
    rows = 0
    pending: list = []
    pending_rows = 0
    with pq.ParquetWriter(tmp, schema, compression=COMPRESSION,
                          use_dictionary=scalars) as writer:
        for batch in batches:
            pending.append(batch)
            pending_rows += batch.num_rows
            if pending_rows >= ROW_GROUP_ROWS:
                writer.write_table(pa.Table.from_batches(pending, schema),
                                   row_group_size=pending_rows)
                rows += pending_rows
                pending, pending_rows = [], 0
        if pending:
            writer.write_table(pa.Table.from_batches(pending, schema),
                               row_group_size=pending_rows)
            rows += pending_rows
    return rows
