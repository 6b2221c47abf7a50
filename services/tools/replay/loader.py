"""`rerun-loader-asmq`: Rerun's external data loader for asmq recordings.

Rerun runs every `rerun-loader-*` executable on PATH for a file it is asked to open
(`rerun recordings/x.mcap`, drag and drop, File > Open): the file's path as argument, then
the settings of the recording it goes into (`--recording-id`, `--application-id`,
`--opened-recording-id`, `--opened-application-id`, `--entity-path-prefix`, `--static`,
`--time_sequence name=value`, ...). The loader writes an .rrd stream on stdout, or exits
66 when the file is not one it handles, so the viewer tries its other loaders. This one
handles asmq's MCAP recordings (every segment of the run is read, as `asmq replay` does)
and logs them with the replay's entities and blueprint.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

INCOMPATIBLE = 66  # Rerun's EXTERNAL_DATA_LOADER_INCOMPATIBLE_EXIT_CODE
MAGIC = b"\x89MCAP0\r\n"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rerun-loader-asmq",
        description="Rerun external data loader: an asmq MCAP recording -> .rrd on stdout "
        f"(exit {INCOMPATIBLE} for any other file).")
    p.add_argument("path")
    p.add_argument("--application-id")
    p.add_argument("--opened-application-id")
    p.add_argument("--recording-id")
    p.add_argument("--opened-recording-id")
    p.add_argument("--entity-path-prefix", default="")
    p.add_argument("--static", "--timeless", action="store_true")
    p.add_argument("--time_sequence", "--sequence", action="append", default=[])
    p.add_argument("--time_duration", action="append", default=[])
    p.add_argument("--time_timestamp", "--time", action="append", default=[])
    return p


def handles(path: Path) -> bool:
    """An MCAP file (its magic), cheaply: the viewer asks every loader about every file."""
    if path.suffix.lower() != ".mcap" or not path.is_file():
        return False
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def main(argv: list[str] | None = None) -> int:
    args, _ = parser().parse_known_args(argv)  # settings of later Rerun versions: ignored
    path = Path(args.path)
    if not handles(path):
        return INCOMPATIBLE
    from asmq.services.recording.errors import RecordingError
    from asmq.services.recording.reader import read_recording
    from asmq.services.recording.segments import segment_paths

    try:
        recording = read_recording(segment_paths(path))
    except RecordingError:
        return INCOMPATIBLE  # an MCAP file, not an asmq recording: Rerun's own loader's
    from asmq.services.tools.replay.write import APPLICATION_ID, blueprint_for, log_runs, new_stream

    rr_rec = new_stream(args.recording_id or args.opened_recording_id,
                        args.application_id or args.opened_application_id or APPLICATION_ID)
    rr_rec.stdout(default_blueprint=blueprint_for([recording], args.entity_path_prefix))
    try:
        log_runs(rr_rec, [recording], prefix=args.entity_path_prefix)
        rr_rec.flush()
    except BrokenPipeError:
        return 0  # the viewer stopped reading
    except RecordingError as exc:
        print(f"rerun-loader-asmq: {exc}", file=sys.stderr)
        return 1
    finally:
        rr_rec.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(main())
