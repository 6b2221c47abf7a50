"""Zenoh sessions and key expressions, with the defaults measured in ARCHITECTURE.md.

- RELIABLE + BLOCK on every publisher: the Zenoh default (DROP) loses data.
- `wait_before_close` raised to 60 s, so a slow consumer stalls the trainer instead of
  having its link closed and its data dropped.
- Multicast scouting off and every endpoint on 127.0.0.1 unless the user gives another.

Keys: `{prefix}/run/{run_id}/{topic}`; `topic_of(key)` gives the MCAP topic (`/steps`, ...).
"""

from __future__ import annotations

import json
import socket
import time
from dataclasses import dataclass

import zenoh

DEFAULT_PREFIX = "asmq"
WAIT_BEFORE_CLOSE_US = 60_000_000
TOPICS = ("config", "steps", "episodes", "eval/steps", "eval/episodes", "end", "eval/end")


class TransportError(RuntimeError):
    """A Zenoh problem worded for the user (port in use, nothing to connect to, ...)."""


@dataclass(frozen=True)
class Endpoints:
    """Where a session listens and what it connects to (Zenoh locators)."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str = "peer"

    @classmethod
    def parse(cls, listen: list[str] | None, connect: list[str] | None, mode: str = "peer"):
        return cls(tuple(listen or ()), tuple(connect or ()), mode)


def run_key(prefix: str, run_id: str, topic: str = "") -> str:
    base = f"{prefix}/run/{run_id}"
    return f"{base}/{topic}" if topic else base


def topic_of(key: str, prefix: str, run_id: str) -> str:
    """The MCAP topic of a key: the part below the run, with a leading slash."""
    return "/" + str(key)[len(run_key(prefix, run_id)) + 1 :]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def check_port_free(locator: str) -> None:
    """Fail early, with a clear line, when a tcp/HOST:PORT locator is already taken."""
    if not locator.startswith("tcp/"):
        return
    host, _, port = locator[4:].rpartition(":")
    host = host.strip("[]")
    if not port.isdigit() or int(port) == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, int(port)))
        except OSError:
            raise TransportError(f"cannot listen on {locator}: the port is in use") from None


def make_config(endpoints: Endpoints) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(endpoints.mode))
    listen = list(endpoints.listen)
    if not listen and endpoints.mode in ("peer", "router"):
        # Peers reach each other directly (gossip tells them where), so each one listens.
        listen = ["tcp/127.0.0.1:0"]
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(list(endpoints.connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "true")
    config.insert_json5(
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        str(WAIT_BEFORE_CLOSE_US),
    )
    # A client or peer that lost its router keeps retrying quickly instead of giving up.
    config.insert_json5("connect/retry", json.dumps({"period_init_ms": 200, "period_max_ms": 2000}))
    return config


def open_session(endpoints: Endpoints) -> zenoh.Session:
    for locator in endpoints.listen:
        check_port_free(locator)
    try:
        return zenoh.open(make_config(endpoints))
    except zenoh.ZError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unknown error"
        raise TransportError(f"cannot open a Zenoh session: {first}") from None


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that never drops: RELIABLE, and BLOCK when the consumer is behind."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def alive_roles(session: zenoh.Session, prefix: str, run_id: str) -> set[str]:
    """The roles whose liveliness tokens are up for this run, right now."""
    roles = set()
    for reply in session.liveliness().get(run_key(prefix, run_id, "alive/*"), timeout=1.0):
        if reply.ok is not None:
            roles.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return roles


def wait_for_roles(session, prefix: str, run_id: str, roles: set[str], timeout: float) -> None:
    """Block until every role has a liveliness token, or raise with who is missing."""
    deadline = time.monotonic() + timeout
    while True:
        present = alive_roles(session, prefix, run_id)
        missing = roles - present
        if not missing:
            return
        if time.monotonic() >= deadline:
            raise TransportError(
                f"waited {timeout:g} s for {', '.join(sorted(missing))} on run {run_id}; "
                f"start them (asmq {' / asmq '.join(sorted(missing))} --run {run_id}) or "
                "check the endpoints"
            )
        time.sleep(0.1)


def discover_run(session, prefix: str, timeout: float) -> str:
    """The id of a run whose trainer is alive (the first one found)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(f"{prefix}/run/*/alive/trainer", timeout=1.0):
            if reply.ok is not None:
                return str(reply.ok.key_expr).split("/")[-3]
        time.sleep(0.1)
    raise TransportError(f"no trainer found under {prefix}/run/* within {timeout:g} s")


def add_network_flags(parser, run_required: bool = False) -> None:
    """--prefix, --run, --listen, --connect, --mode: the same on every service command."""
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix (default: asmq)")
    parser.add_argument("--run", required=run_required, metavar="RUN_ID",
                        help="run id" + ("" if run_required else " (default: the first run found)"))
    parser.add_argument("--listen", action="append", metavar="LOCATOR",
                        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", metavar="LOCATOR",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--mode", choices=("peer", "client"), default="peer",
                        help="Zenoh session mode (default: peer)")


def endpoints_from(args) -> Endpoints:
    return Endpoints.parse(args.listen, args.connect, args.mode)
