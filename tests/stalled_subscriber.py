"""A subscriber that stalls while a publisher sends samples the size of step blocks: does
every sample arrive whole, once and in order?

The publisher is this process, the subscriber a child process that is stopped (SIGSTOP) for
0.25 s of every 0.35 s, as a loaded machine deschedules a consumer; both sessions are made by
`asmq.services.transport` on 127.0.0.1, the publisher is the services' own (RELIABLE, BLOCK).
Each sample carries its number and the SHA-256 of its body, checked on arrival.

    python tests/stalled_subscriber.py            # our config, and Zenoh's SHM on, 3 runs each

`tests/test_faults.py` runs our config once. With Zenoh's shared-memory transport
optimization on (its default) samples arrive zeroed, as another sample, or not at all.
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
BODY_BYTES = 100_000  # about a paper-preset step block


def session(shm: bool | None, listen=(), connect=()):
    """A session as the services open one (`shm` None), or with Zenoh's shared memory
    forced on or off."""
    import zenoh

    from asmq.services import transport

    endpoints = transport.Endpoints(listen=tuple(listen), connect=tuple(connect))
    config = transport.make_config(endpoints)
    if shm is not None:
        config.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
    return zenoh.open(config)


def subscribe(port: int, samples: int, shm: bool | None) -> None:
    """The child: count what arrives, print one JSON line at the end."""
    got: list[int] = []
    bad = 0
    lock = threading.Lock()

    def on_sample(sample) -> None:
        nonlocal bad
        data = sample.payload.to_bytes()
        number = int.from_bytes(data[:8], "little")
        with lock:
            got.append(number)
            bad += hashlib.sha256(data[40:]).digest() != data[8:40]

    s = session(shm, connect=[f"tcp/127.0.0.1:{port}"])
    s.declare_subscriber(KEY, on_sample)
    print("ready", flush=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(got) < samples:
        time.sleep(0.05)
    time.sleep(0.5)  # anything more (a duplicate) would count
    with lock:
        print(json.dumps({"received": len(got), "corrupt": bad,
                          "distinct": len(set(got)), "in_order": got == sorted(got)}),
              flush=True)
    s.close()


def publish_to_stalled(samples: int = 4000, shm: bool | None = None) -> dict:
    """Send `samples` samples to a stalling child subscriber; what it received."""
    from asmq.services import transport

    port = transport.free_port()
    s = session(shm, listen=[f"tcp/127.0.0.1:{port}"])
    pub = transport.publisher(s, KEY)
    child = subprocess.Popen([sys.executable, __file__, "subscribe", str(port), str(samples),
                              json.dumps(shm)], stdout=subprocess.PIPE, text=True)
    done = threading.Event()

    def stall() -> None:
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
    return result


def intact(result: dict) -> bool:
    return (result["received"] == result["distinct"] == result["sent"]
            and result["corrupt"] == 0 and result["in_order"])


if __name__ == "__main__":
    if sys.argv[1:2] == ["subscribe"]:
        subscribe(int(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4]))
    else:
        for label, shm in (("asmq's config (no shared memory)", None),
                           ("Zenoh's shared memory on", True)):
            for _ in range(3):
                started = time.monotonic()
                result = publish_to_stalled(shm=shm)
                print(f"{label}: {'intact' if intact(result) else 'NOT intact'} {result} "
                      f"{time.monotonic() - started:.1f} s", flush=True)
