"""Follow a live ASMQ run with nothing from ASMQ: eclipse-zenoh, protobuf, the run's .proto.

    python examples/subscribe_run.py recordings/demo.json
    python examples/subscribe_run.py recordings/demo.json --proto path/to/asmq_v1.proto

What it does, as any third party can:
1. reads the run file (`<out>/<run_id>.json`): the key below which its topics live (`key`)
   and, for a closed run (the default), `client_config`: a Zenoh client config, readable by
   the run's user only, with the endpoints and the read-only watcher's credentials, which
   `zenoh.Config.from_file` loads as it is (an open run, `--insecure`: `connect`);
2. compiles the .proto with protoc (grpcio-tools' `grpc_tools.protoc`, or `protoc` on
   PATH) into a temporary folder and loads the generated module;
3. connects, asks the config queryable for the run config, and declares zenoh.ext
   AdvancedSubscribers with history on the episode keys, so it gets every episode summary
   sent so far (from the publishers' caches) and then every new one;
4. decodes each sample by the message its encoding names
   (`application/protobuf;asmq.v1.EpisodeScore` -> class `asmq.v1.EpisodeScore`) and prints
   one JSON line per sample: key, encoding, sender timestamp (UNIX ns), message.
It exits 0 once the run's end and the evaluator's end are in and every learner summary has
its score (asking the caches once more if one is still missing then), 1 if `--timeout`
passes first. The step topics are left alone by default (a
subscriber that cannot keep up with a RELIABLE + BLOCK publisher holds the run back);
`--steps` adds them.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import queue
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh
import zenoh.ext
from google.protobuf import message_factory
from google.protobuf.json_format import MessageToDict

HERE = Path(__file__).resolve().parent
DEFAULT_PROTO = HERE.parent / "schemas" / "asmq_v1.proto"
EPISODE_TOPICS = ("episodes", "eval/episodes", "end", "eval/end")


def compile_proto(proto: Path, out: Path):
    """The protoc-generated Python module of `proto`, built in `out` and imported."""
    args = [f"-I{proto.parent}", f"--python_out={out}", str(proto)]
    try:
        from grpc_tools import protoc

        code = protoc.main(["protoc", *args])
    except ImportError:
        binary = shutil.which("protoc")
        if binary is None:
            sys.exit("needs protoc: pip install grpcio-tools, or a protoc on PATH")
        code = subprocess.run([binary, *args]).returncode
    if code != 0:
        sys.exit(f"protoc failed on {proto}")
    generated = out / (proto.stem + "_pb2.py")
    spec = importlib.util.spec_from_file_location(proto.stem + "_pb2", generated)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def decoder(module):
    """encoding -> decoded message, by the message full name after `application/protobuf;`."""
    classes = {}

    def decode(encoding: str, payload: bytes):
        kind, _, name = encoding.partition(";")
        if kind != "application/protobuf" or not name:
            raise ValueError(f"not a protobuf encoding: {encoding!r}")
        if name not in classes:
            classes[name] = message_factory.GetMessageClass(
                module.DESCRIPTOR.pool.FindMessageTypeByName(name))
        return classes[name].FromString(payload)

    return decode


def sender_time_ns(timestamp) -> int | None:
    """A Zenoh timestamp (NTP64: seconds << 32 | fraction, since 1970) in UNIX ns."""
    if timestamp is None:
        return None
    ntp = int(str(timestamp).partition("/")[0])
    return (ntp >> 32) * 1_000_000_000 + (((ntp & 0xFFFFFFFF) * 1_000_000_000) >> 32)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_file", type=Path, help="the run's <out>/<run_id>.json")
    parser.add_argument("--proto", type=Path, default=DEFAULT_PROTO,
                        help=f"the messages' .proto (default: {DEFAULT_PROTO})")
    parser.add_argument("--steps", action="store_true", help="the step topics too")
    parser.add_argument("--timeout", type=float, default=120.0,
                        help="give up after this many seconds (default 120)")
    args = parser.parse_args()

    run = json.loads(args.run_file.read_text())
    key = run["key"]
    with tempfile.TemporaryDirectory() as tmp:
        decode = decoder(compile_proto(args.proto, Path(tmp)))

    if run.get("client_config"):  # closed: the watcher's credentials and endpoints
        config = zenoh.Config.from_file(run["client_config"])
    else:  # open: any client may connect where the trainer listens
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps(run["connect"]))
        config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("timestamping/enabled", "true")  # needed by zenoh.ext
    inbox: queue.Queue = queue.Queue()
    counts = {"episodes": set(), "scores": set(), "end": False, "eval_end": False}

    def show(sample) -> None:
        encoding = str(sample.encoding)
        msg = decode(encoding, sample.payload.to_bytes())
        inbox.put(json.dumps({
            "key": str(sample.key_expr), "encoding": encoding,
            "sent_unix_ns": sender_time_ns(sample.timestamp),
            "message": MessageToDict(msg, preserving_proto_field_name=True)}))
        name = msg.DESCRIPTOR.full_name
        if name == "asmq.v1.LearnerEpisode":
            counts["episodes"].add((msg.episode, msg.greedy))
        elif name == "asmq.v1.EpisodeScore":
            counts["scores"].add((msg.episode, msg.greedy))
        elif name == "asmq.v1.RunEnd":
            counts["end"] = True
        elif name == "asmq.v1.EvalEnd":
            counts["eval_end"] = True

    with zenoh.open(config) as session:
        def with_history(topic: str):
            return zenoh.ext.declare_advanced_subscriber(
                session, f"{key}/{topic}", show,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True))

        subs = [with_history(topic) for topic in EPISODE_TOPICS]
        if args.steps:
            subs += [session.declare_subscriber(f"{key}/{t}", show)
                     for t in ("steps", "eval/steps")]
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline:  # the config, from the trainer's queryable
            replies = [r.ok for r in session.get(f"{key}/config", timeout=2.0) if r.ok]
            if replies:
                show(replies[0])
                break
        asked_again = False
        while time.monotonic() < deadline:
            try:
                print(inbox.get(timeout=0.2), flush=True)
                continue
            except queue.Empty:
                pass
            ended = counts["end"] and counts["eval_end"]
            if ended and counts["episodes"] == counts["scores"]:
                break
            if ended and not asked_again:
                # Both ends are in and an episode lacks its summary or score. Seen under
                # load: a joiner got a publisher's live samples but not the older ones its
                # cache held (the history reply and the live samples race in zenoh.ext).
                # The run is over, so nothing races now: ask the caches again (a sample
                # that comes twice is counted once).
                subs += [with_history(topic) for topic in ("episodes", "eval/episodes")]
                asked_again = True
        while not inbox.empty():
            print(inbox.get(), flush=True)
        for sub in subs:
            sub.undeclare()
    done = counts["end"] and counts["eval_end"] and counts["episodes"] == counts["scores"]
    print(f"{len(counts['episodes'])} episode summaries, {len(counts['scores'])} scores, "
          f"end {'in' if counts['end'] else 'missing'}", file=sys.stderr)
    return 0 if done else 1


if __name__ == "__main__":
    sys.exit(main())
