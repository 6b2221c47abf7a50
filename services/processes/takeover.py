"""A recorder started again on a segment whose file exists: it takes that file over.

The recorder before it was killed (or died) mid-run; `asmq run` started this one, or a
user did by hand. What the old one flushed is read back (as far as the file reads: a
killed writer leaves its last chunk short), copied into a new file through the same checks
(without senders: it is the recorder's own), and the new file is renamed over the old one,
so a segment stays one file; the rest comes again from the producers' retention. Only a
file that is this run's segment, or one that holds nothing yet, is taken over: anything
else is refused, never overwritten.
"""

from __future__ import annotations

import os
from pathlib import Path

from asmq.schemas.topics import BY_MCAP_TOPIC, CONFIG
from asmq.services.errors import RecordingError, UsageError
from asmq.services.recording.reader import NothingReadable, iter_file_messages, segment_owner

SUFFIX = ".taking-over"


def takeover_path(path: Path) -> tuple[Path, tuple[str, int] | None] | None:
    """Where the new file is written when `path` is to be taken over, and whose segment
    `path` is (None: it holds nothing yet); None when `path` is new. One line, and nothing
    overwritten, when `path` is no recording."""
    if not path.exists():
        return None
    try:
        owner = segment_owner(path)
    except NothingReadable:
        owner = None  # empty, or cut before its run config: nothing in it to keep
    except RecordingError as exc:
        raise UsageError(f"{path} already exists and is no recording to take over ({exc}); "
                         "refusing to overwrite it") from None
    return path.with_name(path.name + SUFFIX), owner


def check_owner(path: Path, owner, run_id: str, segment: int) -> None:
    if owner is not None and owner != (run_id, segment):
        raise UsageError(f"{path} already exists and is run {owner[0]!r} segment {owner[1]}, "
                         f"not {run_id!r} segment {segment}; refusing to overwrite it")


def take_over(recorder, path: Path) -> int:
    """Copy what the file at `path` holds into the recorder's writer (its `handle`, `own`),
    then put the writer's file in its place. Returns the step blocks taken over."""
    try:
        for topic, message in iter_file_messages(path):
            if topic in BY_MCAP_TOPIC and topic != CONFIG.mcap_topic:
                recorder.handle(recorder.key_of(topic), message.data, message.log_time, None,
                                message.publish_time, own=True)
    except (RecordingError, OSError) as exc:
        recorder.warn(f"could not read all of {path} ({exc}); the rest comes from the "
                      "producers")
    writer = recorder.writer
    writer.flush()
    os.replace(writer.path, path)
    writer.path = path
    return writer.flushed_blocks
