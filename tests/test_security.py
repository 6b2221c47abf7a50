"""Security recipes of docs/security.md, tested: mutual TLS with certificates made here,
user/password authentication, and the access-control list of `security.run_acl`. A router
(`asmq router --zenoh-config FILE`, a real process) in the middle, clients on 127.0.0.1. A
client without credentials gets nothing and can publish nothing.

Separate hosts: where the machine allows it (root, `ip netns`), the router runs in a network
namespace made by the test, reached over a veth pair of addresses made by the test; else
that test is skipped with the reason.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from asmq.services import security, transport

KEY = "asmq/run/sec/steps"


def router(config: dict, folder: Path, netns: str | None = None) -> subprocess.Popen:
    path = folder / "router.json5"
    path.write_text(json.dumps(config))
    listen = config["listen"]["endpoints"][0]
    cmd = [sys.executable, "-m", "asmq", "router", "--listen", listen, "--zenoh-config", path]
    if netns:
        cmd = ["ip", "netns", "exec", netns, *cmd]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert "listening on" in line, line + proc.stderr.read()
    return proc


def client(endpoint: str, extra: dict | None = None) -> zenoh.Session:
    config = {"mode": "client", "connect": {"endpoints": [endpoint]}}
    config.update(extra or {})
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def exchange(publisher: zenoh.Session, listeners: list[zenoh.Session],
             canary: zenoh.Session, key: str = KEY):
    """What each listener received of one put by `publisher`. No fixed sleeps: `canary` (a
    session allowed to publish on `key`) first puts until every listener that may receive
    has heard it (their subscriptions are in place), then once more right after the put;
    the put is judged once that last canary has arrived, so a refused put is told from a
    slow one."""
    got: list[list[bytes]] = [[] for _ in listeners]
    subs = [s.declare_subscriber(key, lambda sample, g=g: g.append(sample.payload.to_bytes()))
            for s, g in zip(listeners, got)]
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not all(b"warm" in g for g in got):
        canary.put(key, b"warm")
        time.sleep(0.05)
    hearing = [b"warm" in g for g in got]
    publisher.put(key, b"payload")
    canary.put(key, b"canary")
    deadline = time.monotonic() + 10.0
    while not all(b"canary" in g for g, h in zip(got, hearing) if h):
        assert time.monotonic() < deadline, "the canary never arrived"
        time.sleep(0.01)
    del subs
    return [[p for p in g if p == b"payload"] for g in got]


def refused(endpoint: str, extra: dict | None = None) -> bool:
    try:
        session = client(endpoint, extra)
    except zenoh.ZError:
        return True
    session.close()
    return False


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: no certificates can be made")
    d = tmp_path_factory.mktemp("certs")

    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=asmq-test-ca")
    for name in ("router", "trainer", "recorder"):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.csr", "-subj", f"/CN={name}")
        (d / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1,IP:10.203.0.2\n")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
    return d


def tls_client(certs: Path, name: str | None) -> dict:
    tls = {"root_ca_certificate": str(certs / "ca.pem")}
    if name:
        tls |= {"enable_mtls": True, "connect_private_key": str(certs / f"{name}.key"),
                "connect_certificate": str(certs / f"{name}.pem")}
    return {"transport": {"link": {"tls": tls}}}


def tls_router(certs: Path, listen: str) -> dict:
    return {"mode": "router", "listen": {"endpoints": [listen]},
            "transport": {"link": {"tls": {
                "root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                "listen_private_key": str(certs / "router.key"),
                "listen_certificate": str(certs / "router.pem")}}}}


def test_mutual_tls_admits_only_clients_with_a_certificate(tmp_path, certs):
    port = transport.free_port()
    proc = router(tls_router(certs, f"tls/127.0.0.1:{port}"), tmp_path)
    endpoint = f"tls/localhost:{port}"
    try:
        assert refused(endpoint, tls_client(certs, None)), "a client without a certificate"
        trainer = client(endpoint, tls_client(certs, "trainer"))
        recorder = client(endpoint, tls_client(certs, "recorder"))
        assert exchange(trainer, [recorder], canary=trainer) == [[b"payload"]]
        trainer.close()
        recorder.close()
    finally:
        proc.terminate()
        assert proc.wait(20) == -signal.SIGTERM


def usrpwd_router(tmp_path: Path, listen: str) -> dict:
    (tmp_path / "credentials.txt").write_text("trainer:t-secret\nevaluator:e-secret\n"
                                              "recorder:r-secret\nsnoop:s-secret\n")
    return {"mode": "router", "listen": {"endpoints": [listen]},
            "transport": {"auth": {"usrpwd": {
                "dictionary_file": str(tmp_path / "credentials.txt")}}},
            "access_control": security.run_acl("asmq")}


def user(name: str, password: str) -> dict:
    return {"transport": {"auth": {"usrpwd": {"user": name, "password": password}}}}


def test_user_password_and_acl_let_only_the_run_roles_publish(tmp_path):
    port = transport.free_port()
    proc = router(usrpwd_router(tmp_path, f"tcp/127.0.0.1:{port}"), tmp_path)
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        assert refused(endpoint), "a client without credentials"
        assert refused(endpoint, user("trainer", "wrong")), "a wrong password"
        trainer = client(endpoint, user("trainer", "t-secret"))
        recorder = client(endpoint, user("recorder", "r-secret"))
        snoop = client(endpoint, user("snoop", "s-secret"))  # authenticated, in no policy
        second = client(endpoint, user("trainer", "t-secret"))  # a canary for the trainer
        assert exchange(trainer, [recorder, snoop], canary=trainer) == [[b"payload"], []]
        assert exchange(snoop, [recorder], canary=trainer) == [[]], \
            "a put from outside the roles went through"
        # the recorder may not speak for the trainer either
        assert exchange(recorder, [trainer], canary=second) == [[]]
        for s in (trainer, recorder, snoop, second):
            s.close()
    finally:
        proc.terminate()
        assert proc.wait(20) == -signal.SIGTERM


def test_the_compose_router_config_is_the_run_acl():
    """compose.yaml's router uses deploy/zenoh/router.json5: its ACL is `run_acl()`."""
    root = Path(__file__).resolve().parents[1]
    config = json.loads((root / "deploy" / "zenoh" / "router.json5").read_text())
    assert config["access_control"] == security.run_acl("asmq")
    assert "usrpwd" in config["transport"]["auth"]


NS = "asmq-test-sec"


@pytest.fixture
def netns():
    """A network namespace with a veth pair (10.203.0.1 here, 10.203.0.2 there)."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command: cannot make a network namespace")

    def ip(*args):
        return subprocess.run(["ip", *args], capture_output=True, text=True)

    made = ip("netns", "add", NS)
    if made.returncode != 0:
        pytest.skip(f"cannot make a network namespace here: {made.stderr.strip()}")
    try:
        steps = [("link", "add", "asmqsec0", "type", "veth", "peer", "name", "asmqsec1"),
                 ("link", "set", "asmqsec1", "netns", NS),
                 ("addr", "add", "10.203.0.1/30", "dev", "asmqsec0"),
                 ("link", "set", "asmqsec0", "up"),
                 ("-n", NS, "addr", "add", "10.203.0.2/30", "dev", "asmqsec1"),
                 ("-n", NS, "link", "set", "asmqsec1", "up"),
                 ("-n", NS, "link", "set", "lo", "up")]
        for step in steps:
            result = ip(*step)
            if result.returncode != 0:
                pytest.skip(f"cannot wire the namespace ({' '.join(step)}): "
                            f"{result.stderr.strip()}")
        yield NS
    finally:
        ip("link", "del", "asmqsec0")
        ip("netns", "del", NS)


def test_across_hosts_a_client_without_credentials_gets_nothing(tmp_path, netns):
    proc = router(usrpwd_router(tmp_path, "tcp/10.203.0.2:7447"), tmp_path, netns=netns)
    endpoint = "tcp/10.203.0.2:7447"
    try:
        assert refused(endpoint), "a client without credentials"
        trainer = client(endpoint, user("trainer", "t-secret"))
        recorder = client(endpoint, user("recorder", "r-secret"))
        snoop = client(endpoint, user("snoop", "s-secret"))
        assert exchange(trainer, [recorder, snoop], canary=trainer) == [[b"payload"], []]
        assert exchange(snoop, [recorder], canary=trainer) == [[]]
        for s in (trainer, recorder, snoop):
            s.close()
    finally:
        proc.terminate()
        proc.wait(20)
