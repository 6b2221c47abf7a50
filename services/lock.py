"""One run, one owner: an advisory lock file per run id and role.

`RunLock` takes `flock` on `<folder>/<run_id>.<role>.lock` and writes its pid there. The
kernel drops the lock when the owner dies however it dies (kill -9 included), so a stale
file never blocks a resume; while the owner lives, a second trainer or recorder of the same
run is refused with one line. `holder()` lets readers tell "still being written" from
"truncated".

A lock file left by a run that is over may be removed (`asmq runs --prune` does, with
`RunLock.remove` or `remove_if_free`): the remover holds the lock while it unlinks the file,
and a taker checks, once it holds the lock, that the file it locked is still the one at the
path (else it takes the new one), so that two processes never both hold a run's lock.
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path

from asmq.services.errors import UsageError
from asmq.services.files import open_fd

WAIT_FOR_DYING_OWNER_S = 3.0  # an owner killed a moment ago may take that long to go


class RunLocked(UsageError):
    """The run is in use by a live process."""


def lock_path(folder: str | Path, run_id: str, role: str) -> Path:
    return Path(folder) / f"{run_id}.{role}.lock"


class RunLock:
    def __init__(self, folder: str | Path, run_id: str, role: str,
                 wait: float = WAIT_FOR_DYING_OWNER_S):
        self.path = lock_path(folder, run_id, role)
        self._fd = None
        self._open()
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                if _names(self.path, self._fd):
                    break
                os.close(self._fd)  # removed (a leftover) as we opened it: take its successor
                self._fd = None
                self._open()
                continue
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    pid = _read_pid(self._fd)
                    os.close(self._fd)
                    who = "an asmq run" if role == "run" else f"a {role}"
                    raise RunLocked(f"run {run_id} is in use: it already has {who} (pid "
                                    f"{pid or '?'}, lock {self.path}); wait for it to end or "
                                    "stop it") from None
                time.sleep(0.1)
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"{os.getpid()}\n".encode())

    def _open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = open_fd(self.path, os.O_RDWR | os.O_CREAT)
        except OSError as exc:
            raise UsageError(f"cannot take the lock {self.path}: {exc.strerror or exc}") from None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock; the file stays (harmless)
            self._fd = None

    def remove(self) -> None:
        """Remove the lock file, then release the lock (see the module's docstring)."""
        if self._fd is not None:
            if _names(self.path, self._fd):
                self.path.unlink(missing_ok=True)
            self.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode().strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


def _names(path: Path, fd: int) -> bool:
    """Whether `path` is still the file open as `fd` (not removed, nor replaced)."""
    try:
        here, mine = os.stat(path, follow_symlinks=False), os.fstat(fd)
    except OSError:
        return False
    return (here.st_dev, here.st_ino) == (mine.st_dev, mine.st_ino)


def remove_if_free(path: str | Path) -> bool:
    """Remove the lock file at `path` unless a live process holds it (taking it first, so
    that nobody takes it meanwhile); False when it is held. A symlink is removed, never
    followed."""
    path = Path(path)
    if path.is_symlink():
        path.unlink(missing_ok=True)
        return True
    try:
        fd = open_fd(path, os.O_RDONLY)
    except FileNotFoundError:
        return True
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        if _names(path, fd):
            path.unlink(missing_ok=True)
        return True
    finally:
        os.close(fd)


def holder(folder: str | Path, run_id: str, role: str) -> int | None:
    """The pid holding the run's lock for `role`, or None when nobody does."""
    path = lock_path(folder, run_id, role)
    if not path.is_file() or path.is_symlink():
        return None
    fd = open_fd(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_pid(fd) or -1
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
