"""Decode every message of an ASMQ recording with stock tools only: the `mcap` reader and
`mcap-protobuf-support`, from the schemas embedded in the file (nothing from ASMQ).

    python examples/read_recording.py recordings/demo.mcap [--json]

Prints, per channel: the message count, the schema, and the first message's log and
publish times; with `--json` one object for the whole file instead (what the tests read):
{"topics": {topic: {"schema", "count", "first": {"log_time", "publish_time", "message"}}},
 "comments": how many proto comments the embedded descriptors keep}.

It reads the file from start to end (mcap's non-seeking reader), checking the CRCs its
writer wrote: every chunk's and the data section's (mcap's `validate_crcs`), and the
summary's (the footer's, below). A damaged or cut-short file is one line on stderr and
exit status 1, not a traceback.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import zlib

from google.protobuf import descriptor_pb2
from google.protobuf.json_format import MessageToDict
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader
from mcap_protobuf.decoder import DecoderFactory

FOOTER = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offsets' start, CRC


def check_summary_crc(f) -> None:
    """The footer's CRC-32 of the summary section and the footer's first fields."""
    f.seek(-(FOOTER + 8), 2)
    footer = f.read(FOOTER)
    start, _, crc = struct.unpack_from("<QQI", footer, 9)
    if crc == 0:
        return  # not computed
    end = f.seek(-(FOOTER + 8), 2)
    if start:
        f.seek(start)
        computed = zlib.crc32(f.read(end - start))
    else:
        computed = 0
    if zlib.crc32(footer[:-4], computed) != crc:
        raise ValueError("the summary fails its CRC")


def read(path: str) -> tuple[dict, int]:
    topics: dict = {}
    schemas: dict = {}
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=False):
            schemas[schema.id] = schema
            row = topics.setdefault(channel.topic, {"schema": schema.name, "count": 0})
            row["count"] += 1
            if "first" not in row:
                row["first"] = {"log_time": message.log_time,
                                "publish_time": message.publish_time,
                                "message": MessageToDict(
                                    decoded, preserving_proto_field_name=True,
                                    always_print_fields_with_no_presence=True)}
        check_summary_crc(f)  # the reader stopped at the footer and checked the magic
    comments = 0
    for schema in schemas.values():
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        comments = max(comments, sum(
            bool(loc.leading_comments or loc.trailing_comments)
            for file in fds.file for loc in file.source_code_info.location))
    return topics, comments


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="an .mcap file")
    parser.add_argument("--json", action="store_true", help="one JSON object")
    args = parser.parse_args()
    try:
        topics, comments = read(args.path)
    except OSError as exc:
        print(f"{parser.prog}: {args.path}: {exc.strerror}", file=sys.stderr)
        return 1
    except EndOfFile:
        print(f"{parser.prog}: {args.path}: cut short (it ends inside a record: its writer "
              "was killed, or is still writing)", file=sys.stderr)
        return 1
    except Exception as exc:  # a CRC that fails, a record that does not parse, ...
        print(f"{parser.prog}: {args.path}: damaged, or not an MCAP file "
              f"({type(exc).__name__}: {exc})".replace("\n", " "), file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"topics": topics, "comments": comments}))
        return 0
    for topic, row in sorted(topics.items()):
        first = row["first"]
        print(f"{topic:16} {row['schema']:24} {row['count']:>9,} messages; first at log "
              f"{first['log_time']}, published {first['publish_time']}")
    print(f"proto comments in the embedded schemas: {comments}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
