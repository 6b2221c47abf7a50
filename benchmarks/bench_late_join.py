"""Late joiners: zenoh.ext's AdvancedPublisher history against a hand-written queryable.

    python benchmarks/bench_late_join.py --episodes 11000 --blocks 20000

A run publishes one LearnerEpisode and one EpisodeScore per episode (a paper run: 10,000
learning + 1,000 greedy episodes); a consumer that joins late wants all of them. Two ways,
both measured here with two processes on loopback (this one publishes, a child joins):
- `history`: `zenoh.ext.declare_advanced_publisher(cache=CacheConfig(N))`, and the joiner
  declares `declare_advanced_subscriber(history=HistoryConfig(detect_late_publishers=True))`.
- `queryable`: a plain publisher, the payloads kept in a list, a queryable on the same key
  answering with all of them; the joiner subscribes, then `get`s, and drops what it has.
For each: the publisher's cost per put, and the joiner's time from declaring its subscriber
to holding every summary. Then the step-block throughput of a plain publisher against an
AdvancedPublisher with sample-miss detection (what replacing the hand-written sequence
numbers would cost), blocks of 1024 steps' size.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import zenoh
import zenoh.ext as zx

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services.transport import Endpoints, make_config, open_session_listening, publisher

KEY = "bench/run/late/episodes"


def summary(i: int) -> bytes:
    return pb.LearnerEpisode(episode=i, total_steps=6000, total_reward=-40, tasks_completed=3,
                             crashes=2, guided_steps=5000, random_steps=600,
                             history_nodes=10_000_000 + i, wall_seconds=0.01,
                             first_seq=6 * i, last_seq=6 * i + 5).SerializeToString()


def joiner(endpoint: str, how: str, n: int) -> None:
    session = zenoh.open(make_config(Endpoints(connect=(endpoint,), mode="client")))
    got: set[int] = set()
    started = time.perf_counter()

    def on(sample) -> None:
        got.add(pb.LearnerEpisode.FromString(sample.payload.to_bytes()).episode)

    if how == "history":
        sub = zx.declare_advanced_subscriber(
            session, KEY, on, history=zx.HistoryConfig(detect_late_publishers=True))
    else:
        sub = session.declare_subscriber(KEY, on)
        for reply in session.get(KEY, timeout=30,
                                 consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                on(reply.ok)
    while len(got) < n and time.perf_counter() - started < 60:
        time.sleep(0.001)
    print(f"{len(got)} {time.perf_counter() - started:.4f}", flush=True)
    del sub
    session.close()


def late_join(how: str, n: int) -> tuple[float, float]:
    session, (endpoint,) = open_session_listening(Endpoints())
    payloads = [summary(i) for i in range(n)]
    if how == "history":
        pub = zx.declare_advanced_publisher(
            session, KEY, encoding="application/protobuf;asmq.v1.LearnerEpisode",
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, cache=zx.CacheConfig(max_samples=n))
        keep = None
    else:
        pub = publisher(session, KEY)
        keep: list[bytes] = []
        queryable = session.declare_queryable(
            KEY, lambda q: [q.reply(KEY, p) for p in list(keep)])
    started = time.perf_counter()
    for payload in payloads:
        pub.put(payload)
        if keep is not None:
            keep.append(payload)
    put_us = (time.perf_counter() - started) / n * 1e6
    child = subprocess.run([sys.executable, __file__, "--join", endpoint, how, str(n)],
                           capture_output=True, text=True, timeout=120)
    count, seconds = child.stdout.split()
    assert int(count) == n, f"{how}: the joiner got {count} of {n}: {child.stderr}"
    if keep is not None:
        queryable.undeclare()
    pub.undeclare()
    session.close()
    return put_us, float(seconds)


def throughput(advanced: bool, blocks: int, size: int) -> float:
    session, (endpoint,) = open_session_listening(Endpoints())
    key = "bench/run/late/steps"
    if advanced:
        pub = zx.declare_advanced_publisher(
            session, key, congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            sample_miss_detection=zx.MissDetectionConfig(heartbeat=0.5))
    else:
        pub = publisher(session, key)
    child = subprocess.Popen([sys.executable, __file__, "--sink", endpoint, key, str(blocks),
                              "1" if advanced else "0"], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    payload = bytes(size)
    for _ in range(blocks):
        pub.put(payload)
    out = child.communicate(timeout=120)[0].split()
    session.close()
    assert int(out[0]) == blocks, f"sink got {out[0]} of {blocks}"
    return blocks / float(out[1])


def sink(endpoint: str, key: str, blocks: int, advanced: bool) -> None:
    session = zenoh.open(make_config(Endpoints(connect=(endpoint,), mode="client")))
    count, first = [0], [0.0]

    def on(_sample) -> None:
        if count[0] == 0:
            first[0] = time.perf_counter()
        count[0] += 1

    if advanced:
        sub = zx.declare_advanced_subscriber(session, key, on,
                                             recovery=zx.RecoveryConfig(heartbeat=True))
    else:
        sub = session.declare_subscriber(key, on)
    print("ready", flush=True)
    deadline = time.perf_counter() + 60
    while count[0] < blocks and time.perf_counter() < deadline:
        time.sleep(0.001)
    print(f"{count[0]} {time.perf_counter() - first[0]:.4f}", flush=True)
    del sub
    session.close()


def main() -> None:
    if sys.argv[1:2] == ["--join"]:
        return joiner(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    if sys.argv[1:2] == ["--sink"]:
        return sink(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5] == "1")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=11_000, help="summaries to join late")
    parser.add_argument("--blocks", type=int, default=20_000, help="step blocks to send")
    parser.add_argument("--block-bytes", type=int, default=30_000, help="bytes per block")
    args = parser.parse_args()
    for how in ("history", "queryable"):
        put_us, seconds = late_join(how, args.episodes)
        print(f"late join, {how:9}: {put_us:5.1f} us per put, joiner has all "
              f"{args.episodes:,} summaries {seconds * 1000:7.1f} ms after subscribing")
    for advanced in (False, True):
        rate = throughput(advanced, args.blocks, args.block_bytes)
        name = "AdvancedPublisher + miss detection" if advanced else "plain publisher"
        print(f"step blocks, {name:34}: {rate:8,.0f} blocks/s "
              f"({rate * 1024 / 1e6:5.1f} M steps/s at 1024 steps a block)")


if __name__ == "__main__":
    main()
