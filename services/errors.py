"""The services' errors, each worded as one line for the user, and the exit status each gives.

One table of exit statuses for every `asmq` command (docs/services.md, "Exit status"):

| status | meaning |
| --- | --- |
| 0 | done: the run finished and its recording is complete, the file verifies, ... |
| 1 | a fault: a run that did not finish, a recording with gaps or damaged, the network, the disk |
| 2 | bad input: flags, configs, files (a damaged recording given to a reader); one line on stderr, nothing done |
| 3 | `asmq verify`: incomplete, resumable: a stopped run's recording, whole up to the stop |
| 128 + N | stopped by signal N (130 for Ctrl-C, 143 for SIGTERM), after a clean stop |

`asmq.services.cli.main` turns an `AsmqError` that reaches it into its line and its status.
"""

from __future__ import annotations

import contextlib

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2
EXIT_INCOMPLETE = 3  # `asmq verify` of a run stopped cleanly: nothing wrong, not finished


def exit_for_signal(signum: int) -> int:
    """The status of a process that stopped because of signal `signum` (the shell's rule)."""
    return 128 + int(signum)


class AsmqError(Exception):
    """An error worded for the user; `exit_code` is the status it gives."""

    exit_code = EXIT_FAULT


class UsageError(AsmqError):
    """Bad input from the user: printed as one line, exit status 2."""

    exit_code = EXIT_USAGE


class TransportError(AsmqError, RuntimeError):
    """A Zenoh problem worded for the user (port in use, nothing to connect to, ...)."""


class RunFileError(AsmqError):
    """A run file that is missing or unreadable; or no live run in time (a fault: 1)."""


class BadRunFile(RunFileError):
    """A file in the run file's place that is not one (bad input: 2)."""

    exit_code = EXIT_USAGE


class RecordingError(AsmqError, ValueError):
    """A recording that cannot be read (bad input: status 2) or written (see `exit_code`)."""

    exit_code = EXIT_USAGE


class RecordingWriteError(RecordingError):
    """A recording that cannot be written (a full disk, a vanished folder): an I/O fault."""

    exit_code = EXIT_FAULT


class DiskWriteError(AsmqError):
    """A file the run needs (its credentials, its segment counter) that the disk refused to
    write: full, read-only, gone. An I/O fault (1)."""


@contextlib.contextmanager
def disk_write(path):
    """Writing `path`: an OSError (ENOSPC, EROFS, EIO, ...) is one line, a DiskWriteError
    that says so and what to do, not a traceback."""
    try:
        yield
    except OSError as exc:
        raise DiskWriteError(f"the disk refused to write {path}: {exc.strerror or exc} (free "
                             "space, then resume the run)") from None


class DamagedRecording(RecordingError):
    """A recording whose bytes changed after they were written: a CRC that fails, a record
    that does not parse or does not match the summary's index of it. One line naming the
    file and what is damaged; a reader refuses it (bad input: 2), `asmq verify` says
    "not ok" (1)."""
