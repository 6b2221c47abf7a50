"""A subscriber that stalls while a publisher sends samples the size of step blocks: does
every sample arrive whole, once and in order?

The publisher is this process, the subscriber a child process that is stopped (SIGSTOP) for
0.25 s of every 0.35 s, as a loaded machine deschedules a consumer; both sessions are made by
`asmq.services.transport` on 127.0.0.1, the publisher is the services' own (RELIABLE, BLOCK)
and, as the trainer's step publisher, puts each sample in a fresh buffer of its shared
memory pool (`shared_memory.SharedMemory`). The subscriber takes samples as the consumers do,
from a bounded FIFO channel on its main thread, and holds a few before it reads them (as a
consumer's queue does). Each sample carries its number and the SHA-256 of its body, checked
on arrival; `shm` counts the samples that arrived in shared memory.

    python tests/stalled_subscriber.py     # the services' way, and Zenoh's automatic SHM, 3 runs each

`tests/test_faults.py` runs the services' way once. With Zenoh's automatic shared-memory
optimization on (its default, which `transport.make_config` turns off) samples arrive
zeroed, as another sample, or not at all (eclipse-zenoh/zenoh#2628).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time

KEY = "asmq/test/stalled"
BODY_BYTES = 100_000  # a sixth of a paper-preset step block
HELD = 8  # samples the subscriber holds before it reads them
CHANNEL = 16  # its FIFO channel's capacity


def session(automatic: bool, listen=(), connect=()):
    """A session as the services open one, or with Zenoh's automatic SHM optimization on."""
    import zenoh

    from asmq.services import transport

    endpoints = transport.Endpoints(listen=tuple(listen), connect=tuple(connect))
    config = transport.make_config(endpoints)
    if automatic:
        config.insert_json5(transport.SHM_OPTIMIZATION_KEY, "true")
    return zenoh.open(config)


def subscribe(port: int, samples: int, automatic: bool) -> None:
    """The child: count what arrives, print one JSON line at the end."""
    import zenoh

    got: list[int] = []
    bad = shm = 0

    def check(sample) -> None:
        nonlocal bad, shm
        shm += sample.payload.as_shm() is not None
        data = sample.payload.to_bytes()
        got.append(int.from_bytes(data[:8], "little"))
        bad += hashlib.sha256(data[40:]).digest() != data[8:40]

    s = session(automatic, connect=[f"tcp/127.0.0.1:{port}"])
    sub = s.declare_subscriber(KEY, zenoh.handlers.FifoChannel(CHANNEL))
    print("ready", flush=True)
    held: list = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(got) < samples:
        sample = sub.try_recv()
        if sample is None:
            if len(got) + len(held) >= samples:
                for h in held:
                    check(h)
                held.clear()
            time.sleep(0.001)
            continue
        held.append(sample)
        if len(held) > HELD:
            check(held.pop(0))
    time.sleep(0.5)
    while (sample := sub.try_recv()) is not None:  # anything more (a duplicate) counts
        check(sample)
    print(json.dumps({"received": len(got), "corrupt": bad, "distinct": len(set(got)),
                      "in_order": got == sorted(got), "shm": shm}), flush=True)
    s.close()


def publish_to_stalled(samples: int = 4000, automatic: bool = False,
                       frozen_s: float = 0.0) -> dict:
    """Send `samples` samples to a stalling child subscriber; what it received. With
    `frozen_s`, the child is stopped once for that long instead, right at the start (its
    channel and the pool fill: the rest go as copies until it runs again)."""
    from asmq.services import shared_memory, transport

    port = transport.free_port()
    s = session(automatic, listen=[f"tcp/127.0.0.1:{port}"])
    pool = None if automatic else shared_memory.SharedMemory.open()
    pub = transport.publisher(s, KEY, pool)
    child = subprocess.Popen([sys.executable, __file__, "subscribe", str(port), str(samples),
                              json.dumps(automatic)], stdout=subprocess.PIPE, text=True)
    done = threading.Event()

    def stall() -> None:
        if frozen_s:
            child.send_signal(signal.SIGSTOP)
            time.sleep(frozen_s)
            child.send_signal(signal.SIGCONT)
            return
        while not done.wait(0.1):
            child.send_signal(signal.SIGSTOP)
            time.sleep(0.25)
            child.send_signal(signal.SIGCONT)

    try:
        assert child.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 10
        while not pub.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        threading.Thread(target=stall, daemon=True).start()
        body = bytearray(os.urandom(BODY_BYTES))
        for number in range(samples):
            body[number % BODY_BYTES] ^= 0xFF  # every body differs
            pub.put(number.to_bytes(8, "little") + hashlib.sha256(body).digest() + bytes(body))
    finally:
        done.set()
        time.sleep(0.4)
        child.send_signal(signal.SIGCONT)
        out, _ = child.communicate(timeout=150)
        s.close()
    result = json.loads(out.strip().splitlines()[-1])
    result["sent"] = samples
    result["copies"] = pool.copies if pool is not None else None
    return result


def intact(result: dict) -> bool:
    return (result["received"] == result["distinct"] == result["sent"]
            and result["corrupt"] == 0 and result["in_order"])


if __name__ == "__main__":
    if sys.argv[1:2] == ["subscribe"]:
        subscribe(int(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4]))
    else:
        for label, automatic in (("asmq's way (a fresh SHM buffer per sample)", False),
                                 ("Zenoh's automatic SHM optimization", True)):
            for _ in range(3):
                started = time.monotonic()
                result = publish_to_stalled(automatic=automatic)
                print(f"{label}: {'intact' if intact(result) else 'NOT intact'} {result} "
                      f"{time.monotonic() - started:.1f} s", flush=True)
