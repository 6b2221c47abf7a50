"""Zenoh sessions and key expressions, with the defaults measured in docs/architecture.md.

- RELIABLE + BLOCK on every publisher: the Zenoh default (DROP) loses data.
- `wait_before_close` at 8 s (Zenoh's default is 5 s). A link closed by it, or by Zenoh's
  lease under a paused consumer, has lost what it held: the producers' retention and the
  consumers' catching up (`services/processes/retention.py`, `reorder.py`) make that up.
- A send queue of 16 batches for data (Zenoh's default is 2, less than one step block).
- Multicast scouting off and every endpoint on 127.0.0.1 unless the user gives another.
- Timestamping on: every sample carries its sender's HLC timestamp (`sample.timestamp`),
  and `publisher()` / `put()` set each sample's encoding to the protobuf message its topic
  carries (`application/protobuf;asmq.v1.StepBlock`, ...), from `asmq.schemas.topics`.
- A listening session never listens on port 0: `open_session_listening` picks the port,
  binds it, retries with another if something took it meanwhile, and returns the locators
  it really listens on (zenoh-python 1.10 reports them only through the admin space, which
  would be readable by every peer; see docs/services.md).
- A Zenoh config file (`--zenoh-config FILE` or `ZENOH_CONFIG`, see `services.security`) is
  the base every one of these defaults is laid over; what the file sets, it keeps. A
  listening trainer's own access settings (`security.RunAccess`) go over both.
- Every sample names its sender (`source_info`), so receivers can check who sent it.

Keys: `{prefix}/run/{run_id}/{topic}`; `topic_of(key)` gives the MCAP topic (`/steps`, ...).
"""

from __future__ import annotations

import dataclasses
import errno
import json
import socket
import time
from dataclasses import dataclass
from functools import cache

import zenoh

from asmq.schemas.topics import ALIVE_ANY, TRAINER, alive_key
from asmq.services.errors import TransportError, UsageError
from asmq.services.patience import Patience

DEFAULT_PREFIX = "asmq"
WAIT_BEFORE_CLOSE_US = 8_000_000
TX_QUEUE_KEY = "transport/link/tx/queue/size/data"
TX_QUEUE_BATCHES = 16
SHM_OPTIMIZATION_KEY = "transport/shared_memory/transport_optimization/enabled"


@dataclass(frozen=True)
class Endpoints:
    """Where a session listens and what it connects to (Zenoh locators)."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str | None = None  # None: the config file's, else peer
    config_file: str | None = None  # a Zenoh config (JSON5) the defaults are laid over
    # Zenoh config keys and JSON values set last (a closed run's listener: its user file
    # and access rules, `security.RunAccess.listener_settings`)
    settings: tuple[tuple[str, str], ...] = ()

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


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on `host` that nothing listens on right now. It is free only until someone
    takes it: `open_session_listening` retries when that happens."""
    family, kind, proto, _, address = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0]
    with socket.socket(family, kind, proto) as sock:
        sock.bind(address)
        return sock.getsockname()[1]


def _topic_below_run(key: str) -> str | None:
    """`eval/steps` for `asmq/run/r1/eval/steps`; None for a key that is not a run's."""
    _, sep, rest = str(key).rpartition("/run/")
    if not sep or "/" not in rest:
        return None
    return rest.partition("/")[2]


@cache
def encoding_of(key: str) -> str | None:
    """The encoding of a run key's samples: `application/protobuf;<message full name>` from
    the one topic table; None for keys outside it."""
    from asmq.schemas.topics import BY_KEY

    topic = BY_KEY.get(_topic_below_run(key) or "")
    return None if topic is None else topic.encoding


def message_of_encoding(encoding) -> str | None:
    """The protobuf message a sample's encoding names (`asmq.v1.StepBlock`), or None."""
    head, _, schema = str(encoding).partition(";")
    return (schema or None) if head == "application/protobuf" else None


def timestamp_ns(timestamp) -> int | None:
    """A Zenoh HLC timestamp (NTP64 since the UNIX epoch) as UNIX nanoseconds."""
    if timestamp is None:
        return None
    ntp = int(str(timestamp).partition("/")[0])
    return (ntp >> 32) * 1_000_000_000 + (((ntp & 0xFFFFFFFF) * 1_000_000_000) >> 32)


# Zenoh's links: those whose address is HOST:PORT, then the others.
HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
PROTOCOLS = (*HOST_PORT_PROTOCOLS, "unixsock-stream", "unixpipe", "serial", "vsock")


def _parts(locator: str) -> tuple[str, str, str, str]:
    """(protocol, host, port, tail) of `PROTO/HOST:PORT` and Zenoh's `?metadata#config`
    after it (`tail`); an IPv6 host keeps its brackets; host is "" with no colon."""
    proto, _, rest = locator.partition("/")
    cut = min((i for i in (rest.find("?"), rest.find("#")) if i >= 0), default=len(rest))
    host, _, port = rest[:cut].rpartition(":")
    return proto, host, port, rest[cut:]


def check_locators(locators, flag: str = "--listen", listen: bool = True) -> None:
    """One line (UsageError, exit 2) for a locator of the flags that cannot work, before
    anything starts: PROTO/ADDRESS with one of Zenoh's protocols; for tcp, udp, tls, quic
    and ws, HOST:PORT with PORT in 1..65535 (0 too where it listens: a free one) and an IPv6
    HOST in brackets; where it listens, a HOST that resolves to an address of this machine
    (a port in use is `check_port_free`'s to say). Other addresses are Zenoh's to judge."""
    for locator in map(str, locators or ()):
        proto, sep, address = locator.partition("/")
        say = f"{flag} {locator[:80]}"
        if not sep or not proto or not address:
            raise UsageError(f"{flag} expects a Zenoh locator such as tcp/127.0.0.1:7447, "
                             f"got {locator[:80]!r}")
        if proto not in PROTOCOLS:
            raise UsageError(f"{say}: {proto[:20]!r} is not a Zenoh protocol "
                             f"({', '.join(PROTOCOLS)})")
        if proto not in HOST_PORT_PROTOCOLS:
            continue
        _, host, port, _ = _parts(locator)
        lowest = 0 if listen else 1
        if not host:
            raise UsageError(f"{say}: expected {proto}/HOST:PORT, such as tcp/127.0.0.1:7447")
        if not (port.isascii() and port.isdigit() and lowest <= int(port) <= 65535):
            raise UsageError(f"{say}: the port must be a number in {lowest}..65535"
                             f"{' (0: a free one)' if listen else ''}, got {port[:20]!r}")
        bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        if not bare or (":" in bare and bare == host):
            raise UsageError(f"{say}: {host[:60]!r} is not a host (an IPv6 address goes in "
                             "brackets: tcp/[::1]:7447)")
        if listen:
            _check_local_host(say, bare)


def _check_local_host(say: str, host: str) -> None:
    """A host to listen on resolves, to an address of this machine (bound here to port 0)."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, 0,
                                                             type=socket.SOCK_STREAM)[0]
    except (OSError, ValueError) as exc:  # ValueError: a name IDNA refuses (too long)
        raise UsageError(f"{say}: host {host[:60]!r} does not resolve "
                         f"({getattr(exc, 'strerror', None) or exc})") from None
    try:
        with socket.socket(family, kind, proto) as sock:
            sock.bind(address)
    except OSError as exc:  # anything else (no IPv6 here, ...): Zenoh says it as it binds
        if exc.errno == errno.EADDRNOTAVAIL:
            raise UsageError(f"{say}: {host[:60]} is not an address of this machine") from None


def check_port_free(locator: str) -> None:
    """Fail early, with a clear line, when a tcp/HOST:PORT locator is already taken (or
    cannot be bound). A port not in 1..65535 is `check_locators`' to refuse."""
    proto, host, port, _ = _parts(locator)
    if proto not in ("tcp", "tls") or not (port.isascii() and port.isdigit()) \
            or not 0 < int(port) <= 65535:
        return
    host = host.strip("[]")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, int(port)))
    except (OSError, ValueError) as exc:  # ValueError: a host name IDNA refuses
        why = "the port is in use" if getattr(exc, "errno", None) == errno.EADDRINUSE else \
            getattr(exc, "strerror", None) or exc
        raise TransportError(f"cannot listen on {locator}: {why}") from None


def make_config(endpoints: Endpoints) -> zenoh.Config:
    """Our defaults over the user's config file (if any): a key the file sets is kept,
    except multicast scouting, which is always off, and the flags, which always win. A
    locator or setting Zenoh refuses is one line (UsageError)."""
    try:
        return _make_config(endpoints)
    except zenoh.ZError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "refused"
        raise UsageError(f"Zenoh refuses these endpoints or settings: {first[:200]}") from None


def _make_config(endpoints: Endpoints) -> zenoh.Config:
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
    if unset("timestamping/enabled"):  # every sample carries its sender's clock (and
        config.insert_json5("timestamping/enabled", "true")  # zenoh.ext's history needs it)
    # Shared memory: on (Zenoh's default; a file may turn it off), so that the step blocks,
    # which the trainer puts in buffers of its own pool (`SharedMemory`), reach a local
    # consumer of the same user without a copy through TCP. Zenoh's automatic optimization
    # (copying any sample over 3 kB into a pool of its own) stays off whatever a file says:
    # a subscriber stalled for ~100 ms (a loaded machine) then reads a chunk that Zenoh has
    # already invalidated and reused, so a sample arrives zeroed, or as another sample, or
    # not at all (eclipse-zenoh/zenoh#2628; tests/stalled_subscriber.py shows it).
    if unset("transport/shared_memory/enabled"):
        config.insert_json5("transport/shared_memory/enabled", "true")
    config.insert_json5(SHM_OPTIMIZATION_KEY, "false")
    block = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    if unset(block):
        config.insert_json5(block, str(WAIT_BEFORE_CLOSE_US))
    # Zenoh's send queue for data holds 2 batches of 64 kB by default, less than one step
    # block: the trainer then waits on the link's thread for every batch. 16 batches hold
    # a whole block (measured: docs/core-results.md, "Recording at the speed of the machine").
    if unset(TX_QUEUE_KEY):
        config.insert_json5(TX_QUEUE_KEY, str(TX_QUEUE_BATCHES))
    # A client or peer that lost its router keeps retrying quickly instead of giving up.
    if unset("connect/retry"):
        config.insert_json5("connect/retry",
                            json.dumps({"period_init_ms": 200, "period_max_ms": 2000}))
    for key, value in endpoints.settings:
        config.insert_json5(key, value)
    return config


BIND_ATTEMPTS = 8


def _with_port(locator: str) -> tuple[str, bool]:
    """`tcp/HOST:0` with a free port of HOST in place of 0 (and True); others unchanged."""
    proto, host, port, tail = _parts(locator)
    if proto != "tcp" or port != "0":
        return locator, False
    return f"tcp/{host}:{free_port(host.strip('[]'))}{tail}", True


def open_session_listening(endpoints: Endpoints) -> tuple[zenoh.Session, tuple[str, ...]]:
    """A session and the locators it listens on, every port a real one. A peer or router
    with no `listen` listens on a port of 127.0.0.1; a `tcp/HOST:0` gets a free port of
    HOST. Such a port is picked, then bound by Zenoh: if another process took it in
    between, another is picked (so no race loses the session)."""
    config = make_config(endpoints)  # what the flags and the config file make of it
    file_listens = endpoints.config_file is not None and not endpoints.listen and \
        json.loads(config.get_json("listen/endpoints")) != ["tcp/127.0.0.1:0"]
    if file_listens:  # the file says where: as it says
        listen = tuple(json.loads(config.get_json("listen/endpoints")))
        return _open(config), listen
    mode = json.loads(config.get_json("mode"))
    listen = endpoints.listen or (("tcp/127.0.0.1:0",) if mode in ("peer", "router") else ())
    for locator in listen:
        check_port_free(locator)
    for attempt in range(BIND_ATTEMPTS):
        chosen = [_with_port(locator) for locator in listen]
        concrete = tuple(locator for locator, _ in chosen)
        try:
            session = zenoh.open(make_config(dataclasses.replace(endpoints, listen=concrete)))
            return session, concrete
        except zenoh.ZError as exc:
            text = str(exc).strip()
            if "in use" in text and any(p for _, p in chosen) and attempt + 1 < BIND_ATTEMPTS:
                continue  # a port we picked was taken meanwhile: pick again
            first = text.splitlines()[0] if text else "unknown error"
            raise TransportError(f"cannot open a Zenoh session: {first}") from None
    raise AssertionError("unreachable")


def effective_mode(endpoints: Endpoints) -> str:
    """The session mode the flags and the config file give: `peer` when neither says."""
    return json.loads(make_config(endpoints).get_json("mode"))


def _open(config: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unknown error"
        raise TransportError(f"cannot open a Zenoh session: {first}") from None


def open_session(endpoints: Endpoints) -> zenoh.Session:
    return open_session_listening(endpoints)[0]


class Publisher:
    """A publisher that never drops (RELIABLE, and BLOCK when the consumer is behind), names
    its sender on every sample (`source_info`: its entity id and a counter), and names the
    protobuf message of its samples in their encoding (`encoding_of`). With `shm` (a
    `shared_memory.SharedMemory`), each sample goes in a fresh buffer of that pool."""

    def __init__(self, session: zenoh.Session, key: str, shm=None):
        self._pub = session.declare_publisher(
            key,
            encoding=encoding_of(str(key)),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.id = self._pub.id
        self.key_expr = self._pub.key_expr
        self.shm = shm
        self._sn = 0

    def put(self, payload: bytes) -> None:
        self._sn += 1
        if self.shm is not None and payload:
            payload = self.shm.payload(payload)
        self._pub.put(payload, source_info=zenoh.SourceInfo(self.id, self._sn & 0xFFFFFFFF))

    @property
    def matching(self) -> bool:
        """Whether a subscriber of this key is reachable right now."""
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        self._pub.undeclare()

    def __getattr__(self, name: str):
        return getattr(self._pub, name)  # matching_status, ... as on zenoh.Publisher


def publisher(session: zenoh.Session, key: str, shm=None) -> Publisher:
    return Publisher(session, key, shm)


def history_size(episodes: int) -> int:
    """How many episode summaries a segment can send: every learning episode and a greedy
    one after each (the most `--greedy-every 1` gives), and some room."""
    return 2 * int(episodes) + 16


HEARTBEAT_S = 1  # a history publisher's heartbeat: how a subscriber notices a lost tail


def history_publisher(session: zenoh.Session, key: str, max_samples: int):
    """`publisher()` that also keeps its last `max_samples` samples for late joiners
    (zenoh.ext AdvancedPublisher: a joiner's `declare_advanced_subscriber(history=...)` gets
    them, and with `detect_late_publishers` also from a publisher that comes after it).
    For the episode summaries: a late joiner gets every one of the segment so far."""
    import zenoh.ext as zx

    return zx.declare_advanced_publisher(
        session,
        key,
        encoding=encoding_of(str(key)),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        cache=zx.CacheConfig(max_samples=max(1, max_samples), replies_config=zx.RepliesConfig(
            congestion_control=zenoh.CongestionControl.BLOCK)),
        publisher_detection=True,
        # Sequenced, so every sample (history included) carries source_info: the sender
        # check of asmq.services.trust needs it (AdvancedPublisher.put takes none itself).
        # and heartbeats every second, so that a subscriber whose link closed and came back
        # (a paused consumer) learns what it missed, even the last sample, and asks the
        # cache for it (`history_subscriber`'s recovery)
        sample_miss_detection=zx.MissDetectionConfig(heartbeat=HEARTBEAT_S),
    )


def history_subscriber(session: zenoh.Session, key: str, handler):
    """A subscriber that first gets what `history_publisher`s on `key` keep, then lives on;
    publishers that appear later are asked for theirs too, and a sample missed (a link that
    closed and came back) is asked for again from the publisher's cache."""
    import zenoh.ext as zx

    return zx.declare_advanced_subscriber(
        session, key, handler, history=zx.HistoryConfig(detect_late_publishers=True),
        recovery=zx.RecoveryConfig(heartbeat=True))


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    """One sample, BLOCK, with the session's id as its sender and its message's encoding."""
    session.put(key, payload, encoding=encoding_of(str(key)),
                congestion_control=zenoh.CongestionControl.BLOCK,
                source_info=zenoh.SourceInfo(session.id, 0))


def alive_roles(session: zenoh.Session, prefix: str, run_id: str) -> set[str]:
    """The roles whose liveliness tokens are up for this run, right now."""
    roles = set()
    for reply in session.liveliness().get(run_key(prefix, run_id, ALIVE_ANY), timeout=1.0):
        if reply.ok is not None:
            roles.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return roles


UNSEEN_GRACE_S = 5.0


class Presence:
    """The roles of a run whose liveliness tokens are up, as Zenoh reports them (a liveliness
    subscriber with history). A role seen once is gone only when its token goes: undeclared,
    or its session's link closed or silent past Zenoh's lease (10 s). A query unanswered
    within its timeout is not that: a live process starved of CPU answers late, and
    reading that as its death stopped runs that were only slow."""

    def __init__(self, session: zenoh.Session, prefix: str, run_id: str):
        self._session, self._prefix, self._run_id = session, prefix, run_id
        self.roles: set[str] = set()
        self.seen: set[str] = set()
        self.generations: dict[str, int] = {}  # how many times each role's token came up
        self._started = time.monotonic()
        self._sub = session.liveliness().declare_subscriber(
            run_key(prefix, run_id, ALIVE_ANY), self._on_sample, history=True)

    def _on_sample(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            if role not in self.roles:
                self.generations[role] = self.generations.get(role, 0) + 1
            self.roles.add(role)
            self.seen.add(role)
        else:
            self.roles.discard(role)

    def __contains__(self, role: str) -> bool:
        return role in self.roles

    def generation(self, role: str) -> int:
        """How many times `role`'s token has come up: a restart, or a link that closed and
        came back, makes it one more."""
        return self.generations.get(role, 0)

    def gone(self, role: str) -> bool:
        """A role seen and since gone. One not seen yet is gone only when it stays unseen
        for `UNSEEN_GRACE_S` and a query finds no token either: right after a trainer
        answers its config query, its own token may not be up yet."""
        if role in self.seen:
            return role not in self.roles
        if time.monotonic() - self._started < UNSEEN_GRACE_S:
            return False
        return role not in alive_roles(self._session, self._prefix, self._run_id)

    def undeclare(self) -> None:
        self._sub.undeclare()


def wait_for_roles(session, prefix: str, run_id: str, roles: set[str], timeout: float,
                   stop=None, patience=None) -> bool:
    """Block until every role has a liveliness token (True), or `stop()` is true (False);
    raise with who is missing when the time is up: `timeout` seconds of `patience` (a
    `services.patience.Patience`: the wall clock less the time the awaited processes were
    starved), else of the wall clock."""
    patience = patience or Patience()
    while True:
        present = alive_roles(session, prefix, run_id)
        missing = roles - present
        if not missing:
            return True
        if stop is not None and stop():
            return False
        if patience.elapsed() >= timeout:
            raise TransportError(
                f"waited {timeout:g} s{patience.said()} for {', '.join(sorted(missing))} on "
                f"run {run_id}; "
                f"start them (asmq {' / asmq '.join(sorted(missing))} --run {run_id}) or "
                "check the endpoints"
            )
        time.sleep(0.1)


def discover_run(session, prefix: str, timeout: float, stop=None) -> str | None:
    """The id of a run whose trainer is alive (the first one found with a safe id); None
    if `stop()` became true first."""
    from asmq.services.trust import is_run_id

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if stop is not None and stop():
            return None
        for reply in session.liveliness().get(run_key(prefix, "*", alive_key(TRAINER)),
                                              timeout=1.0):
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
    """The endpoints of the flags; also checks --run against the run id rule and the
    locators of --listen and --connect (`check_locators`)."""
    from asmq.services.trust import check_run_id

    if getattr(args, "run", None) is not None:
        check_run_id(args.run)
    check_locators(args.listen, "--listen", listen=True)
    check_locators(args.connect, "--connect", listen=False)
    return Endpoints.parse(args.listen, args.connect, args.mode, config_file_from(args))
