"""Decode every message of an ASMQ recording with stock tools only: the `mcap` reader and
`mcap-protobuf-support`, from the schemas embedded in the file (nothing from ASMQ).

    python examples/read_recording.py recordings/demo.mcap [--json]

Prints, per channel: the message count, the schema, and the first message's log and
publish times; with `--json` one object for the whole file instead (what the tests read):
{"topics": {topic: {"schema", "count", "first": {"log_time", "publish_time", "message"}}},
 "comments": how many proto comments the embedded descriptors keep}.
"""

from __future__ import annotations

import argparse
import json
import sys

from google.protobuf import descriptor_pb2
from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="an .mcap file")
    parser.add_argument("--json", action="store_true", help="one JSON object")
    args = parser.parse_args()
    topics: dict = {}
    with open(args.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=False):
            row = topics.setdefault(channel.topic, {"schema": schema.name, "count": 0})
            row["count"] += 1
            if "first" not in row:
                row["first"] = {"log_time": message.log_time,
                                "publish_time": message.publish_time,
                                "message": MessageToDict(
                                    decoded, preserving_proto_field_name=True,
                                    always_print_fields_with_no_presence=True)}
        comments = 0
        for schema in reader.get_summary().schemas.values():
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            comments = max(comments, sum(
                bool(loc.leading_comments or loc.trailing_comments)
                for file in fds.file for loc in file.source_code_info.location))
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
