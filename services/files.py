"""Opening the files a run writes beside its recording, so that a symlink is never followed.

`--out` is the user's folder, but what lies in it may not be what it seems: a
`<run>.recorder.lock`, `.<run>.json.spare` or `<run>.log` that is a symlink would have a
write clobber its target. Every such file is opened with O_NOFOLLOW (a symlink in its place
is one line, exit 2), temporary files with O_EXCL as well, and secrets with mode 0600 in a
folder of mode 0700.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from asmq.services.errors import UsageError

NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)


def _refuse_symlink(path: Path, exc: OSError) -> None:
    if exc.errno == errno.ELOOP or path.is_symlink():
        raise UsageError(f"{path} is a symlink; refusing to follow it (remove it, or choose "
                         "another --out)") from None


def open_fd(path: str | Path, flags: int, mode: int = 0o644) -> int:
    """os.open with O_NOFOLLOW; a symlink at `path` is a one-line UsageError."""
    path = Path(path)
    try:
        return os.open(path, flags | NOFOLLOW, mode)
    except OSError as exc:
        _refuse_symlink(path, exc)
        raise


def open_append(path: str | Path):
    """A log file to append to (created 0644), never through a symlink."""
    return os.fdopen(open_fd(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT), "a")


def write_new(path: str | Path, data: bytes, mode: int = 0o644) -> None:
    """Write `data` to a fresh file at `path` (a stale one, or a symlink, is removed first,
    never followed), fsynced."""
    path = Path(path)
    if path.is_symlink() or path.exists():
        path.unlink()
    fd = open_fd(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def replace_atomically(path: str | Path, data: bytes, mode: int = 0o644) -> None:
    """`path` holds `data` or what it held before, never half: a fresh temporary file beside
    it, renamed over it (a rename replaces a symlink, it does not follow it)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write_new(tmp, data, mode)
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def write_private(path: str | Path, text: str) -> None:
    """A secret: mode 0600 from its creation, replaced atomically."""
    replace_atomically(path, text.encode(), 0o600)


def make_private_folder(path: str | Path) -> Path:
    """A folder only this user can enter (0700), made if need be; a symlink or a folder of
    another owner in its place is refused."""
    path = Path(path)
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    info = os.lstat(path)
    if stat.S_ISLNK(info.st_mode) or not stat.S_ISDIR(info.st_mode):
        raise UsageError(f"{path} is not a folder (a symlink or a file); refusing to keep "
                         "credentials there")
    if info.st_uid != os.getuid():
        raise UsageError(f"{path} belongs to another user; refusing to keep credentials there")
    os.chmod(path, 0o700)
    return path
