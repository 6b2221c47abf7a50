"""Each run of a folder as one row: its state and why (`asmq runs`).

- running: a live process holds one of its locks (`lock.holder`), or its run file says
  running and names a trainer that is alive (`RunInfo.live`);
- finished: its recording verifies complete (`verify.check`: ok);
- stopped (resumable): `checkpoint.resume_point` finds a checkpoint below the budget, and
  the recording holds, without a gap, every block before the one the resume starts at: a
  clean stop (verify: incomplete, resumable), a killed run (verify: not ok, its file cut
  short or without its end: a resume replaces all that), or a run that recorded nothing yet;
- broken, with why: a damaged or unreadable recording, a gap that a resume cannot fill, a
  stop without a usable checkpoint, a half-written run file, a run that never got going;
- unknown: a file that changed as it was read, or one this listing could not read. Never
  pruned.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass, field
from pathlib import Path

from asmq.services.tools.runs_scan import (
    RUN_KINDS,
    Cache,
    RunFiles,
    cached,
    checkpoint_summary,
    holders,
    looks_like_run_file,
    read_summary,
    run_file,
    scan,
)

STATES = ("running", "finished", "stopped", "broken", "unknown")


@dataclass
class Row:
    run_id: str
    state: str = "unknown"
    why: str = ""
    resume: str | None = None  # the command that continues a stopped run
    learner: str | None = None
    preset: str | None = None
    episodes: int | None = None
    planned: int | None = None
    greedy_episodes: int | None = None
    steps: int | None = None
    recording_bytes: int = 0
    segments: int = 0
    verify: str = "none"  # ok, incomplete, resumable, not ok, damaged, unreadable, being written
    verify_detail: str = ""
    last_activity_ns: int = 0
    pids: dict[str, int] = field(default_factory=dict)
    run_file_state: str | None = None
    files: RunFiles | None = None

    @property
    def resumable(self) -> bool:
        return self.state == "stopped"

    def to_dict(self, folder: Path) -> dict:
        import time

        seconds = self.last_activity_ns / 1e9
        return {
            "run_id": self.run_id, "state": self.state, "resumable": self.resumable,
            "why": self.why, "resume": self.resume, "learner": self.learner,
            "preset": self.preset, "episodes": self.episodes, "planned": self.planned,
            "greedy_episodes": self.greedy_episodes, "steps": self.steps,
            "recording_bytes": self.recording_bytes, "segments": self.segments,
            "verify": self.verify, "verify_detail": self.verify_detail,
            "last_activity_unix_ns": self.last_activity_ns,
            "last_activity": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(seconds)),
            "pids": self.pids, "run_file_state": self.run_file_state,
            "files": [str(p.relative_to(folder)) for p in self.files.paths] if self.files
            else [],
        }


@dataclass
class Catalogue:
    rows: list[Row]  # newest first
    foreign: list[str]  # names of files that are no run's
    leftovers: list[RunFiles]  # the files of runs that are gone (locks, logs, credentials)


def resume_command(folder: Path, run_id: str) -> str:
    out = "" if Path(folder) == Path("recordings") else f" --out {shlex.quote(str(folder))}"
    return f"asmq run --resume --run {shlex.quote(run_id)}{out}"


def _fill(row: Row, summary: dict) -> None:
    for name in ("learner", "preset", "planned"):
        if getattr(row, name) is None and summary.get(name) is not None:
            setattr(row, name, summary[name])


def _more(summary: dict) -> str:
    more = summary.get("problems", 0) - 1
    return summary.get("detail", "") + (f" (+{more} more)" if more > 0 else "")


def _running(folder: Path, row: Row, files: RunFiles, held: dict[str, int]) -> Row:
    """A live run: its run file, its locks, and what its recording holds so far (read
    afresh each time, never cached: it grows)."""
    row.state, row.verify = "running", "being written"
    if row.run_file_state != "running":
        row.pids = {}  # an earlier segment's processes
    row.pids = {**row.pids, **held}  # who holds a lock is who runs it
    shown = ", ".join(f"{role} {pid if pid > 0 else '?'}" for role, pid in row.pids.items())
    source = "holding its locks" if held else "from its run file: its trainer is alive"
    row.why = f"pids {shown} ({source})"
    if files.segments:
        summary = read_summary(files.segments)
        if "episodes" in summary:
            row.episodes, row.steps = summary["episodes"], summary["steps"]
            row.greedy_episodes = summary["greedy_episodes"]
            _fill(row, summary)
    return row


def _decide(folder: Path, row: Row, rec: dict | None, ckpt: dict | None, info) -> None:
    """The state of a run that is not running, and why (the module's table)."""
    usable = ckpt is not None and "budget" in ckpt
    below = usable and ckpt["reached"] < ckpt["budget"]
    resume_at = f"checkpoint at episode {ckpt['reached']:,} of {ckpt['budget']:,}" if usable \
        else ""
    gone = " (its run file says running: its processes are gone)" \
        if info is not None and info.state == "running" else ""

    def stopped(why: str) -> None:
        row.state, row.why = "stopped", why
        row.resume = resume_command(folder, row.run_id)

    def broken(why: str) -> None:
        row.state, row.why = "broken", why

    if rec is None:
        if below:
            stopped(f"nothing recorded yet{gone}; {resume_at}")
        elif usable:
            broken("its checkpoint is at the end of its episodes, but there is no recording")
        elif ckpt is not None:
            broken(f"nothing recorded, and no checkpoint to resume from: {ckpt['error']}")
        else:
            broken(f"never got going: no checkpoint, nothing recorded{gone} (start it again)")
        return
    verdict = rec["verify"]
    if verdict == "ok":
        row.state, row.why = "finished", ""
    elif verdict == "incomplete, resumable":
        if below:
            stopped(f"stopped cleanly; {resume_at}")
        else:
            why = ckpt["error"] if ckpt is not None and "error" in ckpt else \
                "its checkpoint is at the budget" if usable else "it has no checkpoint"
            broken(f"stopped, and cannot be resumed: {why}")
    elif verdict == "not ok" and below and ckpt.get("next_seq") is not None \
            and ckpt["next_seq"] <= rec.get("whole_blocks", 0):
        # the checkpoint is promoted only once the recorder holds every block before it:
        # a resume replaces everything from there on, the gap and the cut-off end included
        what = "its recording cut short" if rec.get("truncated") else rec.get("detail", "")
        stopped(f"killed ({what}); {resume_at}")
    else:
        broken(_more(rec) or verdict)


def describe(folder: Path, files: RunFiles, cache: Cache | None) -> Row | None:
    """The row of one group of files; None when they are no run after all (someone
    else's JSON or MCAP file: the caller lists it as a foreign file)."""
    folder = Path(folder)
    row = Row(files.run_id, files=files, last_activity_ns=files.last_activity_ns)
    segments = files.segments
    row.segments = len(segments)
    row.recording_bytes = sum(files.stats[p].st_size for p in segments)
    info, run_file_error = run_file(files)
    if info is not None:
        row.run_file_state, row.pids, row.planned = info.state, dict(info.pids), info.episodes
    held = holders(folder, files)
    if held or (info is not None and info.live):
        return _running(folder, row, files, held)
    has_checkpoint = files.has("checkpoint")
    if run_file_error is not None and not segments and not has_checkpoint:
        if not looks_like_run_file(files.of("runfile")[0]):
            return None
        row.state, row.why = "broken", f"half-written run file: {run_file_error}"
        return row
    rec = cached(cache, files.run_id, "recording", files.key("segment"),
                 lambda: read_summary(segments)) if segments else None
    if rec is not None and rec["verify"] == "unreadable" and info is None \
            and run_file_error is None and not has_checkpoint \
            and not any(w in rec["detail"] for w in ("cut short", "empty")):
        return None  # an MCAP file (or not even that) of someone else's
    ckpt = cached(cache, files.run_id, "checkpoint", files.key("checkpoint", "checkpoint-aux"),
                  lambda: checkpoint_summary(folder, files.run_id)) if has_checkpoint else None
    if rec is not None:
        row.verify = rec["verify"]
        row.verify_detail = rec.get("detail", "")
        for name in ("episodes", "greedy_episodes", "steps"):
            setattr(row, name, rec.get(name))
        if rec.get("segments"):
            row.segments = rec["segments"]  # without the files that hold nothing readable
        _fill(row, rec)
    if ckpt is not None:
        _fill(row, ckpt)
    if (rec or {}).get("transient") or (ckpt or {}).get("transient"):
        row.state = "unknown"
        row.why = f"changed as it was read: {(rec or ckpt or {}).get('detail') or ''}".strip()
        return row
    _decide(folder, row, rec, ckpt, info)
    if run_file_error is not None:
        row.why = "; ".join(filter(None, [row.why, f"its run file: {run_file_error}"]))
    return row


def catalogue(folder: Path, cache: Cache | None) -> Catalogue:
    """Every run of the folder, newest first; the folder's foreign files; leftovers."""
    folder = Path(folder)
    groups, foreign = scan(folder)
    rows, leftovers = [], []
    for run_id, files in groups.items():
        if not files.has(*RUN_KINDS):
            if set(files.kinds) == {"rrd"}:
                foreign.extend(p.name for p in files.paths)  # a Rerun file of its own
            else:
                leftovers.append(files)
            continue
        try:
            row = describe(folder, files, cache)
        except Exception as exc:  # noqa: BLE001 - one run this cannot read is one line
            row = Row(run_id, files=files, last_activity_ns=files.last_activity_ns,
                      why=f"asmq runs could not read it: {type(exc).__name__}: {exc}")
        if row is None:
            own = set(files.of("runfile", "segment"))
            foreign.extend(str(p.relative_to(folder)) for p in sorted(own))
            rest = RunFiles(run_id)
            for p in files.paths:
                if p not in own:
                    rest.add(next(k for k, v in files.kinds.items() if p in v), p,
                             files.stats[p])
            if rest.stats:
                leftovers.append(rest)
            continue
        rows.append(row)
    rows.sort(key=lambda r: (-r.last_activity_ns, r.run_id))
    if cache is not None:  # what someone else's file is, too, stays known
        cache.save({run_id for run_id, files in groups.items() if files.has(*RUN_KINDS)})
    return Catalogue(rows, sorted(foreign), leftovers)
