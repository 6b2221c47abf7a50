"""The run file, `<out>/<run_id>.json`: how a watcher, a viewer or a third party finds a live
run without reading the process list.

The trainer writes it once it listens (its real endpoints, not port 0), `asmq run` adds the
pids of the processes it started, and the trainer rewrites it at the end with the totals
and `state` set to `finished`, `stopped` or `failed`. Every write goes to a temporary file
that is renamed over the old one, so a reader never sees half a file; updates from two
processes are serialised by a lock on the folder. The last write must land even on a full
disk, so that the file does not say `running` for ever: the trainer reserves the room for
it when it starts (`.<run_id>.json.spare`, blank), and the end is written into that file
and renamed over the old one when a new file cannot be written (`finish_run`).

Format (`"format": "asmq.run/1"`; docs/services.md has the table):

    {"format": "asmq.run/1", "run_id": "demo", "state": "running",
     "prefix": "asmq", "key": "asmq/run/demo",
     "connect": ["tcp/127.0.0.1:40611"], "listen": ["tcp/127.0.0.1:40611"], "mode": "peer",
     "config_hash": "sha256:...", "segment": 0, "episodes": 1000,
     "recording": "recordings/demo.mcap", "log": "recordings/demo.log",
     "pids": {"trainer": 4242, "evaluator": 4243, "recorder": 4244, "run": 4240},
     "host": "...", "started_unix_ns": ..., "updated_unix_ns": ..., "ended_unix_ns": null,
     "topics": {"steps": "application/protobuf;asmq.v1.StepBlock", ...},
     "end": null}

`end` is, once the run is over, `{"episodes", "greedy_episodes", "steps", "blocks",
"interrupted"}` as in `RunEnd`. A client connects to any locator of `connect` and
subscribes below `key`; each sample's encoding names its protobuf message.

The file is local input: it is read as untrusted (types checked, unknown fields kept) and
never names a path that is opened for writing.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import socket
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from asmq.services.errors import BadRunFile, RunFileError
from asmq.services.files import open_fd, replace_atomically, write_new
from asmq.services.logs import process_logger
from asmq.services.patience import RUN_PID_ENV, Patience

log = process_logger("asmq")

FORMAT = "asmq.run/1"
_PREFIX = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*")
_LOCATOR = re.compile(r"[a-z0-9]+/[^\s#]+(#[^\s]*)?")
STATES = ("running", "finished", "stopped", "failed")
POLL_S = 0.2


@dataclass
class RunInfo:
    run_id: str
    prefix: str
    connect: list[str]
    listen: list[str] = field(default_factory=list)
    mode: str = "peer"
    state: str = "running"
    config_hash: str = ""
    segment: int = 0
    episodes: int | None = None
    recording: str | None = None
    log: str | None = None
    pids: dict[str, int] = field(default_factory=dict)
    host: str = field(default_factory=socket.gethostname)
    started_unix_ns: int = field(default_factory=time.time_ns)
    updated_unix_ns: int = 0
    ended_unix_ns: int | None = None
    topics: dict[str, str] = field(default_factory=dict)
    end: dict | None = None
    # a closed run: the Zenoh client config (0600) a watcher loads to follow it read-only
    client_config: str | None = None
    format: str = FORMAT

    @property
    def key(self) -> str:
        """The run's key below which every topic lives: `{prefix}/run/{run_id}`."""
        return f"{self.prefix}/run/{self.run_id}"

    @property
    def live(self) -> bool:
        """Running, and (on this host) its trainer process still exists."""
        if self.state != "running":
            return False
        pid = self.pids.get("trainer")
        if pid is None or self.host != socket.gethostname():
            return True
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def to_dict(self) -> dict:
        out = asdict(self)
        out["key"] = self.key
        return out

    @classmethod
    def from_dict(cls, data: object) -> RunInfo:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise BadRunFile(f"not a run file (expected \"format\": \"{FORMAT}\")")
        checks = {"run_id": str, "prefix": str, "connect": list, "listen": list, "mode": str,
                  "state": str, "config_hash": str, "segment": int, "pids": dict,
                  "topics": dict, "started_unix_ns": int, "client_config": (str, type(None))}
        for name, kind in checks.items():
            if name in data and not isinstance(data[name], kind):
                what = kind.__name__ if isinstance(kind, type) else kind[0].__name__
                raise BadRunFile(f"run file field {name!r} is not a {what}")
        for name in ("run_id", "prefix", "connect"):
            if name not in data:
                raise BadRunFile(f"run file has no {name!r}")
        if not all(isinstance(x, str) for x in data["connect"] + data.get("listen", [])):
            raise BadRunFile("run file endpoints are not strings")
        if data.get("state", "running") not in STATES:
            raise BadRunFile(f"run file state {data['state']!r} is not one of {STATES}")
        if not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 2**31
                   for v in data.get("pids", {}).values()):
            raise BadRunFile("run file pids are not process ids")
        if not _PREFIX.fullmatch(data["prefix"]):
            raise BadRunFile(f"run file prefix {data['prefix'][:40]!r} is not a key prefix "
                               "(letters, digits, '-', '_', '.', chunks joined by '/')")
        if not data["connect"] or not all(_LOCATOR.fullmatch(c) for c in data["connect"]):
            raise BadRunFile(f"run file connect {data['connect'][:3]!r} holds no Zenoh "
                               "locator (such as tcp/127.0.0.1:7447)")
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in data.items() if k in known})


def run_file_path(out_dir: str | Path, run_id: str) -> Path:
    """`<out_dir>/<run_id>.json`."""
    if not run_id or "/" in run_id or run_id.startswith("."):
        raise RunFileError(f"{run_id!r} cannot name a run file")
    return Path(out_dir) / f"{run_id}.json"


def config_hash(config_json: str) -> str:
    return "sha256:" + hashlib.sha256(config_json.encode()).hexdigest()


@contextlib.contextmanager
def _locked(folder: Path):
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError as exc:
        raise RunFileError(f"cannot lock the run files' folder {folder}: "
                           f"{exc.strerror or exc}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


SPARE_BYTES = 8192  # a run file with its end is ~2 kB


def spare_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.spare")


def reserve_room(path: Path) -> None:
    """Write the blank spare file the last update may need (best effort: without it, a full
    disk leaves the old state)."""
    try:
        write_new(spare_path(path), b" " * SPARE_BYTES)
    except OSError:
        spare_path(path).unlink(missing_ok=True)


def _into_spare(path: Path, data: bytes) -> bool:
    """Write `data` over the spare file's blank bytes (it takes no new room), then rename it
    over `path`: atomic, as `_write`. False if there is no spare or it is too small."""
    spare = spare_path(path)
    try:
        if spare.is_symlink():
            return False
        room = spare.lstat().st_size
        if len(data) > room:
            return False
        with os.fdopen(open_fd(spare, os.O_RDWR), "r+b") as fh:
            fh.write(data + b" " * (room - len(data)))  # JSON allows the trailing blanks
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(spare, path)
        return True
    except OSError:
        return False


def _write(path: Path, info: RunInfo, last: bool = False) -> None:
    """Atomic: the old file stays whole if this one cannot be written (a full disk). The
    `last` write may use the room reserved for it (`reserve_room`)."""
    info.updated_unix_ns = time.time_ns()
    data = (json.dumps(info.to_dict(), indent=2) + "\n").encode()
    try:
        replace_atomically(path, data)
    except OSError as exc:
        if last and _into_spare(path, data):
            return
        raise RunFileError(f"cannot write the run file {path}: {exc.strerror or exc}") from None
    if last:
        spare_path(path).unlink(missing_ok=True)


def write_run_file(path: str | Path, info: RunInfo) -> Path:
    """Write (or replace) the run file, atomically."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a full disk, a file in the folder's place: one line
        raise RunFileError(f"cannot write the run file {path}: {exc.strerror or exc}") from None
    with _locked(path.parent):
        _write(path, info)
    return path


def update_run_file(path: str | Path, last: bool = False, **changes) -> RunInfo | None:
    """Change some fields of the run file (`pids` is merged, not replaced); None if the file
    is not there or not a run file. `last`: the run's end (see `_write`)."""
    path = Path(path)
    with _locked(path.parent):
        try:
            info = read_run_file(path)
        except RunFileError:
            return None
        pids = changes.pop("pids", None)
        if pids:
            info.pids = {**info.pids, **pids}
        for name, value in changes.items():
            setattr(info, name, value)
        _write(path, info, last=last)
        return info


def read_run_file(path: str | Path) -> RunInfo:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RunFileError(f"no run file {path}") from None
    except OSError as exc:
        raise RunFileError(f"cannot read {path}: {exc.strerror}") from None
    try:
        data = json.loads(text)
    except (ValueError, RecursionError):
        raise BadRunFile(f"{path} is not a run file: not JSON (or nested too deep)") from None
    try:
        return RunInfo.from_dict(data)
    except BadRunFile as exc:
        raise BadRunFile(f"{path}: {exc}") from None


def wait_for_run(out_dir: str | Path, run_id: str, timeout: float | None = 60.0,
                 live_only: bool = True, stop=None, accept=None, patience=None) -> RunInfo:
    """The run file of `run_id` in `out_dir` once it is there and (with `live_only`) says
    the run is running with its trainer alive: a file left by an earlier segment of the
    same run is waited past. `timeout` None waits for ever; `stop` (a callable) ends the
    wait early; `accept(info)` may refuse a file (e.g. not the trainer one started). Raises
    RunFileError when the time is up (of `patience`, a `Patience`, if given: the starved
    time of the trainer does not count), and at once for a file that is there but not a
    run file (it is written atomically: no reader ever sees half of one)."""
    path = run_file_path(out_dir, run_id)
    patience = patience or Patience()
    last = "no run file yet"
    while True:
        try:
            info = read_run_file(path)
            if (not live_only or info.live) and (accept is None or accept(info)):
                return info
            last = f"its run file says {info.state}" if info.state != "running" else \
                "its run file names a trainer that is gone"
        except BadRunFile:
            raise  # written atomically: a reader never sees half of one
        except RunFileError as exc:
            last = str(exc)
        if stop is not None and stop():
            raise RunFileError(f"stopped while waiting for run {run_id} ({last})")
        if timeout is not None and patience.elapsed() >= timeout:
            raise RunFileError(f"no live run {run_id} in {out_dir} within {timeout:g} s"
                               f"{patience.said()} ({last}); start it with `asmq run --run "
                               f"{run_id} --out {out_dir}` or give --connect")
        time.sleep(POLL_S)


def topic_encodings() -> dict[str, str]:
    """Each topic below the run and the encoding of its samples (from the topic table)."""
    from asmq.schemas.topics import TOPICS

    return {t.key: t.encoding for t in TOPICS}


def start_run(out_dir: str | Path, run_id: str, prefix: str, listen, connect, mode: str,
              config_json: str, segment: int, episodes: int | None,
              client_config: Path | None = None) -> Path:
    """The trainer's run file once it listens: `listen` are its real locators."""
    from asmq.services.recording.segments import segment_file_name

    path = run_file_path(out_dir, run_id)
    out_dir = Path(out_dir).resolve()  # the paths inside hold wherever the reader runs
    pids = {"trainer": os.getpid()}
    launcher = os.environ.get(RUN_PID_ENV)
    if launcher and launcher.isdigit():
        pids["run"] = int(launcher)
    info = RunInfo(run_id=run_id, prefix=prefix, connect=[*listen, *connect],
                   listen=list(listen), mode=mode, config_hash=config_hash(config_json),
                   segment=segment, episodes=episodes,
                   recording=str(out_dir / segment_file_name(run_id, segment)),
                   log=str(out_dir / f"{run_id}.log") if launcher else None,
                   pids=pids, topics=topic_encodings(),
                   client_config=None if client_config is None else str(
                       Path(client_config).resolve()))
    written = write_run_file(path, info)
    reserve_room(written)
    return written


def finish_run(path: str | Path, state: str, end: dict | None) -> RunInfo | None:
    """The end: `state` finished, stopped or failed, and the totals of `RunEnd`. The run file
    only helps others find the run, so failing to update it is a warning; a full disk is not
    a failure (the room was reserved at the start)."""
    try:
        return update_run_file(path, last=True, state=state, end=end,
                               ended_unix_ns=time.time_ns())
    except RunFileError as exc:
        log.warning(f"asmq: {exc}; its state stays as it was")
        return None
