"""`asmq runs --prune`: remove what the user asks, never a running run's files.

What goes (the listing's states, `runs_state.py`):

- `--checkpoints`: a finished run's checkpoints (`checkpoints/RUN.ckpt.npz`, `.prev`,
  `.pending`, the segment counter): its recording stays, complete; it can no longer be
  extended with `--resume --episodes N`.
- `--broken`: every file of a broken run (recording, run file, log, credentials, locks,
  checkpoints), and what is left of runs that are gone (a log, credentials).
- `--older-than DAYS`: with `--checkpoints` or `--broken`, only runs last active more than
  DAYS days ago; alone, every file of such runs, whatever their state (but running).

Every prune also takes the lock files of runs that are not running and have nothing else
left (leftovers). It is a dry run unless `--yes`: it says what it would remove, and how many
bytes. A run is never touched while it runs: the state each decision rests on is read again,
without the cache, and each run's locks are taken (`RunLock`, no waiting) for the time its
files are removed, so that no `asmq run`, trainer or recorder of it can start meanwhile; a
run whose lock a live process holds is left alone, and said so.
"""

from __future__ import annotations

import os
import shutil
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path

from asmq.services.errors import AsmqError, RunFileError
from asmq.services.lock import RunLock, RunLocked, remove_if_free
from asmq.services.recording.segments import format_size
from asmq.services.runfile import read_run_file, run_file_path
from asmq.services.tools.runs_scan import CHECKPOINTS, RunFiles
from asmq.services.tools.runs_state import Catalogue, Row, describe
from asmq.services.wording import plural

LOCK_ROLES = (("run", ""), ("recorder", ""), ("trainer", CHECKPOINTS))


@dataclass
class Removal:
    run_id: str
    what: str
    paths: list[Path]  # the files (and credential folders) to remove, locks apart
    locks: list[Path] = field(default_factory=list)  # its lock files that are there
    whole: bool = False  # a run (take its locks first), not leftovers alone

    @property
    def all_paths(self) -> list[Path]:
        return self.paths + self.locks


def size_of(path: Path) -> int:
    try:
        st = path.lstat()
    except OSError:
        return 0
    if not stat.S_ISDIR(st.st_mode):
        return st.st_size
    total = 0
    for root, _, names in os.walk(path):
        for name in names:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


def _split(paths: list[Path], files: RunFiles) -> tuple[list[Path], list[Path]]:
    locks = set(files.of("lock"))
    return [p for p in paths if p not in locks], [p for p in paths if p in locks]


def _selected(row: Row, args, old: float | None) -> tuple[str, list[Path]] | None:
    """What of `row` the flags ask to remove, and why, or None."""
    files = row.files
    if row.state in ("running", "unknown") or files is None:
        return None
    if old is not None and row.last_activity_ns / 1e9 >= old:
        return None
    if args.broken and row.state == "broken":
        why = row.why if len(row.why) <= 60 else row.why[:57] + "..."
        return f"broken ({why})", files.paths
    if args.checkpoints and row.state == "finished" and files.has("checkpoint",
                                                                  "checkpoint-aux"):
        return "finished: its checkpoints", files.of("checkpoint", "checkpoint-aux", "lock")
    if old is not None and not (args.broken or args.checkpoints):
        day = time.strftime("%Y-%m-%d", time.localtime(row.last_activity_ns / 1e9))
        return f"{row.state}, last active {day}", files.paths
    return None


def plan(folder: Path, cat: Catalogue, args) -> tuple[list[Removal], list[Row]]:
    """What the flags remove (each decision read again without the cache), and the runs
    left alone because they run."""
    old = None if args.older_than is None else time.time() - args.older_than * 86400
    removals, running = [], [r for r in cat.rows if r.state == "running"]
    for row in cat.rows:
        if _selected(row, args, old) is None:
            continue
        fresh = describe(folder, row.files, None)  # never remove on the cache's word
        if fresh is None:
            continue
        if fresh.state == "running":
            running.append(fresh)
            continue
        chosen = _selected(fresh, args, old)
        if chosen is not None:
            paths, locks = _split(chosen[1], fresh.files)
            removals.append(Removal(row.run_id, chosen[0], paths, locks, whole=True))
    for files in cat.leftovers:
        old_enough = old is None or files.last_activity_ns / 1e9 < old
        others = [p for p in files.paths if p not in files.of("lock")]
        if others and old_enough and (args.broken or not args.checkpoints):
            removals.append(Removal(files.run_id, "left of a run that is gone", others,
                                    files.of("lock"), whole=True))
        elif files.of("lock"):
            removals.append(Removal(files.run_id, "lock files of a run that is gone", [],
                                    files.of("lock")))
    return removals, running


def _take_locks(folder: Path, run_id: str) -> list[RunLock] | None:
    """The run's locks, all of them, or None when a live process holds one."""
    taken: list[RunLock] = []
    try:
        for role, under in LOCK_ROLES:
            where = Path(folder, under)
            if where.is_dir():
                taken.append(RunLock(where, run_id, role, wait=0.0))
    except RunLocked:
        for lock in taken:
            lock.release()
        return None
    return taken


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def execute(folder: Path, removal: Removal) -> tuple[list[Path], list[str]]:
    """Remove what `removal` names: (what went, a line per failure or refusal)."""
    gone, failed = [], []
    if not removal.whole:  # lock files alone, each taken before it goes
        for path in removal.locks:
            (gone.append(path) if remove_if_free(path) else
             failed.append(f"{path}: held by a live process; left"))
        return gone, failed
    try:
        locks = _take_locks(folder, removal.run_id)
    except AsmqError as exc:
        return [], [f"{removal.run_id}: {exc}; left"]
    if locks is None:
        return [], [f"{removal.run_id}: started meanwhile (a live process holds its lock); left"]
    try:
        try:
            info = read_run_file(run_file_path(folder, removal.run_id))
        except (RunFileError, OSError):
            info = None
        if info is not None and info.live:
            return [], [f"{removal.run_id}: its run file names a live trainer; left"]
        for path in removal.paths:
            try:
                _remove(path)
                gone.append(path)
            except OSError as exc:
                failed.append(f"{path}: {exc.strerror or exc}")
    finally:
        for lock in locks:
            lock.remove()  # the run's lock files go too (taken, so never under a taker)
    gone += [p for p in removal.locks if not p.exists()]
    return gone, failed


def _yes_command(args) -> str:
    words = ["asmq runs"]
    if args.folder != "recordings":
        words.append(args.folder)
    words.append("--prune")
    words += [f for f, on in (("--checkpoints", args.checkpoints), ("--broken", args.broken))
              if on]
    if args.older_than is not None:
        words.append(f"--older-than {args.older_than:g}")
    return " ".join(words + ["--yes"])


def _shown(folder: Path, paths: list[Path]) -> str:
    names = [str(p.relative_to(folder)) for p in paths]
    return ", ".join(names[:6]) + (f" (+{len(names) - 6} more)" if len(names) > 6 else "")


def prune(folder: Path, cat: Catalogue, args) -> int:
    from asmq.services.errors import EXIT_FAULT, EXIT_OK

    removals, running = plan(folder, cat, args)
    each = {p: size_of(p) for r in removals for p in r.all_paths}
    sizes = {id(r): sum(each[p] for p in r.all_paths) for r in removals}
    total = sum(sizes.values())
    count = sum(len(r.all_paths) for r in removals)
    runs = len({r.run_id for r in removals})
    if not removals:
        print(f"asmq runs --prune: nothing to remove in {folder}")
    elif not args.yes:
        print(f"would remove {plural(count, 'file')} of {plural(runs, 'run')}, "
              f"{format_size(total)} (remove them with: {_yes_command(args)}):")
        for r in removals:
            print(f"  {r.run_id}: {r.what}: {_shown(folder, r.all_paths)} "
                  f"({format_size(sizes[id(r)])})")
    status = EXIT_OK
    if removals and args.yes:
        done, freed = 0, 0
        for r in removals:
            gone, failed = execute(folder, r)
            done += len(gone)
            freed += sum(each.get(p, 0) for p in gone)
            if gone:
                print(f"  {r.run_id}: {r.what}: removed {_shown(folder, gone)}")
            for line in failed:
                print(f"  {line}")
                status = EXIT_FAULT
        print(f"removed {plural(done, 'file')}, {format_size(freed)}")
    for row in running:
        print(f"left alone, running: {row.run_id} ({row.why})")
    return status
