"""What a folder of recordings holds: its runs, each with its files, its state and its
recording's verify verdict (for `asmq runs`, `services/tools/runs.py`).

A run is named by its files (docs/services.md, "Files" and "A run's life"):

    DIR/RUN.mcap, DIR/RUN.part{n}.mcap    its recording, one file per segment
    DIR/RUN.json                          its run file (services/runfile.py)
    DIR/RUN.log, DIR/RUN.access/, DIR/RUN.rrd, DIR/.RUN.json.spare, DIR/RUN.{run,recorder}.lock
    DIR/checkpoints/RUN.ckpt.npz[.prev|.pending|.segments], DIR/checkpoints/RUN.trainer.lock

Its state comes from what the project's own code says of each: the locks (a live process
holds one while the run runs: `lock.holder`), the run file (`read_run_file`, `RunInfo.live`),
the recording (`read_recording`, `verify.check`) and the checkpoint a resume would load
(`checkpoint.resume_point`). Reading a recording and checking a checkpoint cost a pass over
their bytes, so what they say is kept in `DIR/.asmq-runs-cache.json`, per run, with the
size and times of the files it was read from: a file that changes is read again. A running
run is never cached: its row is its run file, its locks and what its recording holds so far.
"""

from __future__ import annotations

import json
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

from asmq.services.errors import AsmqError, RunFileError
from asmq.services.files import replace_atomically
from asmq.services.lock import holder
from asmq.services.recording.segments import SEGMENT_NAME
from asmq.services.runfile import read_run_file

CACHE_NAME = ".asmq-runs-cache.json"
CACHE_FORMAT = "asmq.runs-cache/1"
CHECKPOINTS = "checkpoints"

# (pattern, kind) of the files of run RUN in DIR, and in DIR/checkpoints
_DIR_NAMES = [
    (re.compile(r"^(?P<run>.+)\.(?:run|recorder)\.lock$"), "lock"),
    (re.compile(r"^(?P<run>.+?)(?:\.part\d+)?\.mcap\.taking-over$"), "partial"),
    (re.compile(r"^(?P<run>.+)\.json$"), "runfile"),
    (re.compile(r"^(?P<run>.+)\.log$"), "log"),
    (re.compile(r"^(?P<run>.+)\.access$"), "access"),
    (re.compile(r"^(?P<run>.+)\.rrd$"), "rrd"),
    (re.compile(r"^\.(?P<run>.+)\.json\.spare$"), "spare"),
    (re.compile(r"^\.(?P<run>.+)\.json\.\d+\.tmp$"), "spare"),
]
_CHECKPOINT_NAMES = [
    (re.compile(r"^(?P<run>.+)\.trainer\.lock$"), "lock"),
    (re.compile(r"^(?P<run>.+?)\.ckpt\.npz(?:\.prev)?$"), "checkpoint"),
    (re.compile(r"^(?P<run>.+?)\.ckpt\.npz\.(?:pending|tmp|pending\.tmp|segments)$"),
     "checkpoint-aux"),
    (re.compile(r"^\.(?P<run>.+?)\.ckpt\.npz\.segments\.\d+\.tmp$"), "checkpoint-aux"),
]
# What makes a group of files a run; without any, its files are leftovers of one that is gone.
RUN_KINDS = ("segment", "runfile", "checkpoint")


@dataclass
class RunFiles:
    """The files of one run id, as the folder's listing found them."""

    run_id: str
    kinds: dict[str, list[Path]] = field(default_factory=dict)
    stats: dict[Path, os.stat_result] = field(default_factory=dict)
    parts: dict[Path, int] = field(default_factory=dict)  # segment file -> its part number

    def add(self, kind: str, path: Path, st: os.stat_result, part: int = 0) -> None:
        self.kinds.setdefault(kind, []).append(path)
        self.stats[path] = st
        if kind == "segment":
            self.parts[path] = part

    def has(self, *kinds: str) -> bool:
        return any(self.kinds.get(k) for k in kinds)

    def of(self, *kinds: str) -> list[Path]:
        return [p for k in kinds for p in self.kinds.get(k, [])]

    @property
    def segments(self) -> list[Path]:
        """The recording's files in segment order (as `segments.segment_paths` gives them)."""
        return sorted(self.of("segment"), key=lambda p: self.parts[p])

    @property
    def paths(self) -> list[Path]:
        return sorted(self.stats)

    @property
    def last_activity_ns(self) -> int:
        return max((st.st_mtime_ns for st in self.stats.values()), default=0)

    def key(self, *kinds: str) -> list[list]:
        """What a cached reading of these files is valid for: each one's name, size and
        times (a file written since, or replaced, has others)."""
        return [[p.name, self.stats[p].st_size, self.stats[p].st_mtime_ns,
                 self.stats[p].st_ctime_ns] for p in sorted(self.of(*kinds))]


def _stat(entry: os.DirEntry, follow: bool) -> os.stat_result | None:
    try:
        return entry.stat(follow_symlinks=follow)
    except OSError:  # gone since the folder was listed, or a dangling symlink
        try:
            return entry.stat(follow_symlinks=False)
        except OSError:
            return None


def _match(name: str, table) -> tuple[str, str] | None:
    for pattern, kind in table:
        m = pattern.match(name)
        if m:  # a run id never starts with a dot: `.RUN.json.spare` is RUN's
            return (m.group("run"), kind) if not m.group("run").startswith(".") else None
    return None


def scan(folder: Path) -> tuple[dict[str, RunFiles], list[str]]:
    """The folder's files grouped by run id, and the names of the files that belong to no
    run (foreign files: left alone). Hidden files other than a run file's spare are skipped
    (this listing's own cache among them)."""
    groups: dict[str, RunFiles] = {}
    foreign: list[str] = []
    with os.scandir(folder) as it:
        entries = sorted(it, key=lambda e: e.name)
    for entry in entries:
        name = entry.name
        if name == CHECKPOINTS and entry.is_dir(follow_symlinks=False):
            continue
        segment = SEGMENT_NAME.match(name) if name.endswith(".mcap") else None
        found = (segment.group("run"), "segment") if segment else _match(name, _DIR_NAMES)
        if found is None and name.startswith("."):
            continue
        st = _stat(entry, follow=segment is not None)
        if st is None:
            continue
        if found is None or (stat.S_ISDIR(st.st_mode) and found[1] != "access"):
            foreign.append(name + ("/" if stat.S_ISDIR(st.st_mode) else ""))
            continue
        run, kind = found
        part = int(segment.group("n") or 0) if segment else 0
        groups.setdefault(run, RunFiles(run)).add(kind, Path(folder, name), st, part)
    checkpoints = Path(folder, CHECKPOINTS)
    if checkpoints.is_dir() and not checkpoints.is_symlink():
        with os.scandir(checkpoints) as it:
            entries = sorted(it, key=lambda e: e.name)
        for entry in entries:
            found = _match(entry.name, _CHECKPOINT_NAMES)
            st = _stat(entry, follow=True)
            if st is None:
                continue
            if found is None:
                if not entry.name.startswith("."):
                    foreign.append(f"{CHECKPOINTS}/{entry.name}")
                continue
            run, kind = found
            groups.setdefault(run, RunFiles(run)).add(kind, checkpoints / entry.name, st)
    return groups, foreign


# -- the cache -----------------------------------------------------------------------------

_TEXT, _INT, _FLAG = (str,), (int,), (bool,)
_MAYBE_TEXT, _MAYBE_INT = (str, type(None)), (int, type(None))
SUMMARY_FIELDS = {
    "recording": {"verify": _TEXT, "detail": _TEXT, "problems": _INT, "episodes": _INT,
                  "greedy_episodes": _INT, "steps": _INT, "segments": _INT,
                  "interrupted": _FLAG, "truncated": _FLAG, "whole_blocks": _INT,
                  "run_id": _TEXT, "learner": _MAYBE_TEXT, "preset": _MAYBE_TEXT,
                  "planned": _MAYBE_INT, "transient": _FLAG},
    "checkpoint": {"error": _TEXT, "budget": _INT, "reached": _INT, "next_seq": _MAYBE_INT,
                   "learner": _MAYBE_TEXT, "preset": _MAYBE_TEXT, "planned": _MAYBE_INT,
                   "transient": _FLAG},
}


def _valid(part: str, summary: object) -> bool:
    fields = SUMMARY_FIELDS[part]
    return isinstance(summary, dict) and all(
        k in fields and isinstance(v, fields[k]) for k, v in summary.items())


class Cache:
    """`DIR/.asmq-runs-cache.json`: per run, what its recording and its checkpoint said,
    with the key (names, sizes, times) of the files read. Local input, read as untrusted:
    a file that is not one, or of another asmq version, is no cache."""

    def __init__(self, folder: Path, use: bool = True):
        from asmq import __version__

        self.path = Path(folder, CACHE_NAME)
        self.version = __version__
        self.runs: dict[str, dict] = {}
        self.changed = False
        if use:
            self.runs = self._load()

    def _load(self) -> dict[str, dict]:
        try:
            if self.path.is_symlink():
                return {}
            data = json.loads(self.path.read_text())
        except (OSError, ValueError, RecursionError):
            return {}
        if not isinstance(data, dict) or data.get("format") != CACHE_FORMAT \
                or data.get("asmq") != self.version or not isinstance(data.get("runs"), dict):
            return {}
        return {k: v for k, v in data["runs"].items() if isinstance(v, dict)}

    def get(self, run_id: str, part: str, key: list) -> dict | None:
        entry = self.runs.get(run_id, {}).get(part)
        if isinstance(entry, dict) and entry.get("key") == key \
                and _valid(part, entry.get("summary")):
            return entry["summary"]
        return None

    def put(self, run_id: str, part: str, key: list, summary: dict) -> None:
        if summary.get("transient"):
            return  # a file that vanished as it was read: read it again next time
        self.runs.setdefault(run_id, {})[part] = {"key": key, "summary": summary}
        self.changed = True

    def save(self, keep: set[str]) -> None:
        """Write the cache (atomically) if anything changed, keeping the runs in `keep`;
        a folder that takes no file (read-only, full) just goes without."""
        gone = set(self.runs) - keep
        if not self.changed and not gone:
            return
        runs = {k: v for k, v in sorted(self.runs.items()) if k in keep}
        data = {"format": CACHE_FORMAT, "asmq": self.version, "runs": runs}
        try:
            if self.path.is_symlink():
                return
            replace_atomically(self.path, (json.dumps(data) + "\n").encode())
        except (OSError, AsmqError):
            pass


def cached(cache: Cache | None, run_id: str, part: str, key: list, read) -> dict:
    if cache is not None:
        summary = cache.get(run_id, part, key)
        if summary is not None:
            return summary
    summary = read()
    if cache is not None:
        cache.put(run_id, part, key, summary)
    return summary


# -- what the recording and the checkpoint say -----------------------------------------------

_PRESET_WORLDS: dict[str, dict] = {}


def _preset(config: dict) -> str:
    """The preset whose world (UAV, farm, environment) the run's config is, or "custom"."""
    from asmq.config import PRESETS, build_config

    if not _PRESET_WORLDS:
        for name in PRESETS:
            full = build_config(name).model_dump(mode="json")
            _PRESET_WORLDS[name] = {k: full.get(k) for k in ("uav", "farm", "env")}
    for name, world in _PRESET_WORLDS.items():
        if all(config.get(k) == v for k, v in world.items()):
            return name
    return "custom"


def config_labels(config: object) -> dict:
    """learner, preset and planned episodes of a run config (a dict, or its JSON)."""
    if isinstance(config, str):
        try:
            config = json.loads(config)
        except (ValueError, RecursionError):
            config = None
    if not isinstance(config, dict):
        return {"learner": None, "preset": None, "planned": None}
    learner = config.get("learner")
    algo = learner.get("algo") if isinstance(learner, dict) else None
    planned = config.get("episodes")
    return {"learner": algo if isinstance(algo, str) else None, "preset": _preset(config),
            "planned": planned if isinstance(planned, int) else None}


def whole_blocks(rec) -> int:
    """How many blocks from seq 0 on the recording holds without a gap, each with its eval
    block: those a resume does not replace (the supersede rule of `segments`)."""
    from asmq.services.recording.segments import effective_blocks

    starts = [f.config.start_seq for f in rec.files]
    steps, _, _ = effective_blocks(rec.steps, starts)
    evals, _, _ = effective_blocks(rec.eval_steps, starts)
    have = {b.seq for b in steps} & {b.seq for b in evals}
    n = 0
    while n in have:
        n += 1
    return n


def read_summary(paths: list[Path]) -> dict:
    """What `read_recording` and `verify.check` say of the run's segment files."""
    from asmq.services.errors import DamagedRecording, RecordingError
    from asmq.services.recording.reader import read_recording
    from asmq.services.recording.verify import check

    try:
        rec = read_recording(paths)
        report = check(rec)
    except DamagedRecording as exc:
        return {"verify": "damaged", "detail": str(exc)}
    except RecordingError as exc:
        return {"verify": "unreadable", "detail": str(exc)}
    except OSError as exc:  # a file gone, or replaced, as it was read
        return {"verify": "unreadable", "detail": f"cannot be read: {exc.strerror or exc}",
                "transient": True}
    verdict = "ok" if report.ok else "incomplete, resumable" if report.resumable else "not ok"
    return {"verify": verdict, "detail": report.problems[0] if report.problems else "",
            "problems": len(report.problems), "episodes": report.episodes,
            "greedy_episodes": report.greedy_episodes, "steps": report.steps,
            "segments": report.segments, "interrupted": report.interrupted,
            "truncated": rec.files[-1].truncated, "whole_blocks": whole_blocks(rec),
            "run_id": rec.run_id, **config_labels(rec.configs[-1].config_json)}


def checkpoint_summary(folder: Path, run_id: str) -> dict:
    """What `checkpoint.resume_point` says of the run's checkpoint: the episode budget, the
    episode it reached, and (from the same file) the block a resume starts at."""
    from asmq.services.processes import checkpoint

    where = Path(folder, CHECKPOINTS)
    try:
        budget, reached, config = checkpoint.resume_point(where, run_id)
        used, _ = checkpoint.intact_copy(checkpoint.checkpoint_path(where, run_id))
        progress = checkpoint.read_meta(used).get("progress")
        next_seq = progress.get("next_seq") if isinstance(progress, dict) else None
    except checkpoint.CheckpointError as exc:
        return {"error": str(exc)}
    except OSError as exc:
        return {"error": f"cannot be read: {exc.strerror or exc}", "transient": True}
    return {"budget": budget, "reached": reached,
            "next_seq": next_seq if isinstance(next_seq, int) else None,
            **config_labels(config.model_dump(mode="json"))}


def looks_like_run_file(path: Path) -> bool:
    """A JSON file that is not a whole run file but begins as one (cut short, or mangled):
    a broken run file, not someone else's JSON."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096).decode("utf-8", errors="replace")
    except OSError:
        return False
    return head.lstrip().startswith("{") and ('"asmq.run/' in head or '"run_id"' in head)


def run_file(files: RunFiles):
    """(RunInfo or None, why it is not one or None)."""
    paths = files.of("runfile")
    if not paths:
        return None, None
    try:
        return read_run_file(paths[0]), None
    except RunFileError as exc:
        return None, str(exc)


def holders(folder: Path, files: RunFiles) -> dict[str, int]:
    """The roles whose lock a live process holds, and its pid (-1 when it cannot be told:
    a lock that cannot be opened counts as held)."""
    held = {}
    for path in files.of("lock"):
        run, role = files.run_id, path.name.rsplit(".", 2)[-2]
        try:
            pid = holder(path.parent, run, role)
        except (OSError, AsmqError):
            pid = -1
        if pid is not None:
            held[role] = pid
    return held
