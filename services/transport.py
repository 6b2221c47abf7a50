"""Zenoh sessions and key expressions, with the defaults measured in ARCHITECTURE.md.

- RELIABLE + BLOCK on every publisher: the Zenoh default (DROP) loses data.
- `wait_before_close` raised to 60 s, so a slow consumer stalls the trainer instead of
  having its link closed and its data dropped.
- Multicast scouting off and every endpoint on 127.0.0.1 unless the user gives another.
- A Zenoh config file (`--zenoh-config FILE` or `ZENOH_CONFIG`, see `services.security`) is
  the base every one of these defaults is laid over; what the file sets, it keeps.
- Every sample names its sender (`source_info`), so receivers can check who sent it.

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
    mode: str | None = None  # None: the config file's, else peer
    config_file: str | None = None  # a Zenoh config (JSON5) the defaults are laid over

    @classmethod
    def parse(cls, listen: list[str] | None, connect: list[str] | None,
              mode: str | None = None, config_file: str | None = None):
        return cls(tuple(listen or ()), tuple(connect or ()), mode, config_file)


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
    if not locator.startswith(("tcp/", "tls/")):
        return
    host, _, port = locator[4:].split("#", 1)[0].rpartition(":")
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
    """Our defaults over the user's config file (if any): a key the file sets is kept,
    except multicast scouting, which is always off, and the flags, which always win."""
    from asmq.services.security import load_config

    config = load_config(endpoints.config_file) if endpoints.config_file else zenoh.Config()
    default = zenoh.Config()

    def unset(key: str) -> bool:
        return endpoints.config_file is None or config.get_json(key) == default.get_json(key)

    if endpoints.mode is not None or unset("mode"):
        config.insert_json5("mode", json.dumps(endpoints.mode or "peer"))
    mode = json.loads(config.get_json("mode"))
    listen = list(endpoints.listen)
    if not listen and mode in ("peer", "router") and unset("listen/endpoints"):
        # Peers reach each other directly (gossip tells them where), so each one listens.
        listen = ["tcp/127.0.0.1:0"]
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if endpoints.connect or unset("connect/endpoints"):
        config.insert_json5("connect/endpoints", json.dumps(list(endpoints.connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    if unset("scouting/gossip/enabled"):
        config.insert_json5("scouting/gossip/enabled", "true")
    block = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    if unset(block):
        config.insert_json5(block, str(WAIT_BEFORE_CLOSE_US))
    # A client or peer that lost its router keeps retrying quickly instead of giving up.
    if unset("connect/retry"):
        config.insert_json5("connect/retry",
                            json.dumps({"period_init_ms": 200, "period_max_ms": 2000}))
    return config


def open_session(endpoints: Endpoints) -> zenoh.Session:
    for locator in endpoints.listen:
        check_port_free(locator)
    try:
        return zenoh.open(make_config(endpoints))
    except zenoh.ZError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unknown error"
        raise TransportError(f"cannot open a Zenoh session: {first}") from None


class Publisher:
    """A publisher that never drops (RELIABLE, and BLOCK when the consumer is behind) and
    names its sender on every sample (`source_info`: its entity id and a counter)."""

    def __init__(self, session: zenoh.Session, key: str):
        self._pub = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.id = self._pub.id
        self.key_expr = self._pub.key_expr
        self._sn = 0

    def put(self, payload: bytes) -> None:
        self._sn += 1
        self._pub.put(payload, source_info=zenoh.SourceInfo(self.id, self._sn & 0xFFFFFFFF))

    @property
    def matching(self) -> bool:
        """Whether a subscriber of this key is reachable right now."""
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        self._pub.undeclare()

    def __getattr__(self, name: str):
        return getattr(self._pub, name)  # matching_status, ... as on zenoh.Publisher


def publisher(session: zenoh.Session, key: str) -> Publisher:
    return Publisher(session, key)


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    """One sample, BLOCK, with the session's id as its sender."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                source_info=zenoh.SourceInfo(session.id, 0))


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
    """The id of a run whose trainer is alive (the first one found with a safe id)."""
    from asmq.services.trust import is_run_id

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(f"{prefix}/run/*/alive/trainer", timeout=1.0):
            if reply.ok is not None:
                run_id = str(reply.ok.key_expr).split("/")[-3]
                if is_run_id(run_id):
                    return run_id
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
    parser.add_argument("--mode", choices=("peer", "client"), default=None,
                        help="Zenoh session mode (default: the config file's, else peer)")
    add_config_flag(parser)


def add_config_flag(parser) -> None:
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="a Zenoh config file (JSON5: TLS, user/password, access control, "
                        "endpoints) under the asmq defaults; default: $ZENOH_CONFIG")


def config_file_from(args) -> str | None:
    """--zenoh-config, else $ZENOH_CONFIG, checked to load (one line if it does not)."""
    import os

    from asmq.services.security import load_config

    path = getattr(args, "zenoh_config", None) or os.environ.get("ZENOH_CONFIG") or None
    if path:
        load_config(path)
    return path


def endpoints_from(args) -> Endpoints:
    """The endpoints of the flags; also checks --run against the run id rule."""
    from asmq.services.trust import check_run_id

    if getattr(args, "run", None) is not None:
        check_run_id(args.run)
    return Endpoints.parse(args.listen, args.connect, args.mode, config_file_from(args))
