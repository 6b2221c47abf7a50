"""`asmq runs [DIR]`: the runs a folder holds, one line each, newest first.

For each run: its id, its state (running, finished, stopped and resumable, broken: with
why; `runs_state.py`), learner and preset, episodes done of planned, steps, the size of its
recording (every segment), the verify verdict and its last activity (the newest of its
files). `--json` gives the same as a list of objects, one per run. Foreign files and the
leftovers of runs that are gone are a line each at the end; a missing folder is one line
and exit 2. What each recording and checkpoint says is cached in `DIR/.asmq-runs-cache.json`
(`runs_scan.py`): a second listing reads only the files that changed.

`--prune` removes what `--checkpoints`, `--broken` and `--older-than DAYS` ask for, a dry
run unless `--yes` (`runs_prune.py`); `--compare A B` prints two runs' config differences
and headline numbers side by side (`runs_compare.py`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from asmq.services.errors import UsageError
from asmq.services.recording.segments import format_size
from asmq.services.tools.runs_scan import CACHE_NAME, Cache
from asmq.services.tools.runs_state import STATES, Catalogue, Row, catalogue


def add_arguments(p) -> None:
    p.description = (
        "List the runs a folder holds: state (running, finished, stopped and resumable, "
        "broken: why), learner and preset, episodes, steps, recording size, the verify "
        "verdict, last activity; newest first. Prune what you no longer need, or compare "
        "two runs. (asmq replay A.mcap B.mcap shows runs side by side in Rerun.)"
    )
    p.add_argument("folder", nargs="?", default="recordings", metavar="DIR",
                   help="the folder of recordings and run files (default: recordings)")
    p.add_argument("--json", action="store_true",
                   help="a JSON list of objects, one per run, for scripts")
    p.add_argument("--fresh", action="store_true",
                   help=f"read every recording and checkpoint again (the verdicts are kept "
                   f"in DIR/{CACHE_NAME}, valid while the files' sizes and times stay)")
    prune = p.add_argument_group("pruning (a dry run unless --yes)")
    prune.add_argument("--prune", action="store_true",
                       help="say what --checkpoints, --broken, --older-than remove, and how "
                       "many bytes; never a running run's files")
    prune.add_argument("--checkpoints", action="store_true",
                       help="the checkpoints of finished runs (.ckpt.npz, .prev, ...)")
    prune.add_argument("--broken", action="store_true", help="every file of broken runs")
    prune.add_argument("--older-than", type=float, metavar="DAYS",
                       help="with --checkpoints or --broken: only runs last active more than "
                       "DAYS days ago; alone: every file of such runs")
    prune.add_argument("--yes", action="store_true", help="remove them")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"),
                   help="two runs (ids in DIR, or .mcap files): config differences and "
                   "headline numbers side by side")
    p.set_defaults(func=cmd_runs)


def check_args(args) -> Path:
    pruning = args.checkpoints or args.broken or args.older_than is not None or args.yes
    if pruning and not args.prune:
        raise UsageError("--checkpoints, --broken, --older-than and --yes go with --prune")
    if args.prune and not (args.checkpoints or args.broken or args.older_than is not None):
        raise UsageError("--prune needs what to remove: --checkpoints, --broken and/or "
                         "--older-than DAYS")
    if args.older_than is not None and not args.older_than >= 0:
        raise UsageError(f"--older-than {args.older_than:g}: give a number of days, 0 or more")
    if args.compare and (args.prune or args.json):
        raise UsageError("--compare goes alone (not with --prune or --json)")
    if args.prune and args.json:
        raise UsageError("--json is for the listing, not --prune")
    folder = Path(args.folder)
    if not folder.exists():
        raise UsageError(f"no folder {folder}")
    if not folder.is_dir():
        raise UsageError(f"{folder} is not a folder")
    return folder


def _episodes(row: Row) -> str:
    if row.episodes is None:
        return "-" if row.planned is None else f"-/{row.planned:,}"
    return f"{row.episodes:,}/{row.planned:,}" if row.planned is not None else f"{row.episodes:,}"


def _state(row: Row) -> str:
    return "stopped, resumable" if row.resumable else row.state


def _note(row: Row) -> str:
    if row.state == "finished":
        return row.why
    if row.resumable and row.resume:
        return f"{row.why}: {row.resume} continues it"
    return row.why


VERIFY_SHORT = {"incomplete, resumable": "resumable"}
HEADS = ("RUN", "STATE", "LEARNER", "PRESET", "EPISODES", "STEPS", "SIZE", "VERIFY",
         "LAST ACTIVITY", "")


def _cells(row: Row) -> list[str]:
    when = time.strftime("%Y-%m-%d %H:%M", time.localtime(row.last_activity_ns / 1e9))
    return [row.run_id, _state(row), row.learner or "-", row.preset or "-", _episodes(row),
            "-" if row.steps is None else f"{row.steps:,}",
            format_size(row.recording_bytes) if row.segments else "-",
            VERIFY_SHORT.get(row.verify, row.verify), when, _note(row)]


def table(rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    right = {4, 5, 6}  # numbers
    out = []
    for r in rows:
        cells = [c.rjust(w) if i in right else c.ljust(w)
                 for i, (c, w) in enumerate(zip(r, widths))]
        out.append(("  ".join(cells) + "  " + r[-1]).rstrip())
    return out


def _footer(folder: Path, cat: Catalogue) -> list[str]:
    counts = {s: sum(1 for r in cat.rows if r.state == s) for s in STATES}
    said = [f"{n} {s}" + (" (resumable)" if s == "stopped" else "")
            for s, n in counts.items() if n]
    total = sum(r.recording_bytes for r in cat.rows)
    lines = [f"{len(cat.rows)} run{'s' if len(cat.rows) != 1 else ''} in {folder}"
             + (f": {', '.join(said)}" if said else "") + f"; recordings {format_size(total)}"]
    if cat.foreign:
        shown = ", ".join(cat.foreign[:8]) + (f" (+{len(cat.foreign) - 8} more)"
                                              if len(cat.foreign) > 8 else "")
        lines.append(f"not runs, left alone: {shown}")
    if cat.leftovers:
        names = [str(p.relative_to(folder)) for f in cat.leftovers for p in f.paths]
        shown = ", ".join(names[:8]) + (f" (+{len(names) - 8} more)" if len(names) > 8 else "")
        lines.append(f"left of runs that are gone: {shown} (asmq runs --prune --broken "
                     "removes them; any --prune their lock files)")
    return lines


def cmd_runs(args) -> int:
    folder = check_args(args)
    try:
        return _cmd_runs(args, folder)
    except BrokenPipeError:  # `asmq runs | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _cmd_runs(args, folder: Path) -> int:
    if args.compare:
        from asmq.services.tools.runs_compare import compare

        return compare(folder, *args.compare)
    try:
        cat = catalogue(folder, Cache(folder, use=not args.fresh))
    except OSError as exc:  # a folder that cannot be listed
        raise UsageError(f"cannot list {folder}: {exc.strerror or exc}") from None
    if args.prune:
        from asmq.services.tools.runs_prune import prune

        return prune(folder, cat, args)
    if args.json:
        json.dump([r.to_dict(folder) for r in cat.rows], sys.stdout, indent=1)
        print(flush=True)
        for line in _footer(folder, cat)[1:]:
            print(f"asmq runs: {line}", file=sys.stderr)
        return 0
    if cat.rows:
        print("\n".join(table([list(HEADS), *(_cells(r) for r in cat.rows)])))
    print("\n".join(_footer(folder, cat)), flush=True)
    return 0
