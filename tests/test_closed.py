"""Closed by default: a run admits its own processes and the watchers its user lets in.

A real `asmq run` on 127.0.0.1 with its default settings, and around it, as a stranger on
the same machine would try: a Zenoh client with no credentials, a watcher that tries to
publish, and each role's own credentials used to speak for another role. None of them
changes the recording, which verifies complete with no message rejected (nothing forged
ever reached a consumer), and the stranger hears nothing at all.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest
import zenoh

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import (
    ACK,
    CONFIG,
    END,
    EVAL_END,
    EVAL_EPISODES,
    EVAL_STEPS,
    RECORDED,
    RECORDER_PROGRESS,
    STEPS,
    TOPICS,
    alive_key,
)
from asmq.services import runfile
from tests.conftest import run_asmq as asmq
from tests.helpers import SMALL, spawn, wait_for

# One worker builds the module's `attacked_run` fixture once (with -n, tests spread over
# workers would each build it: a module scope is per process).
pytestmark = pytest.mark.xdist_group("closed")

SLOW = [*SMALL, "--set", "learner.similarity=sampled"]  # a few seconds of run to attack


def client(config: dict | str) -> zenoh.Session:
    if isinstance(config, str):
        conf = zenoh.Config.from_file(config)
    else:
        conf = zenoh.Config.from_json5(json.dumps(config))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


@pytest.fixture(scope="module")
def attacked_run(tmp_path_factory):
    """A closed run, attacked while it runs; what each attacker saw, and the run's end."""
    out = tmp_path_factory.mktemp("closed")
    run = spawn("run", *SLOW, "--episodes", "300", "--run", "c", "--out", out, "--quiet")
    seen: dict[str, list] = {"stranger": [], "watcher": [], "second watcher": []}
    sessions = []
    try:
        wait_for(lambda: (out / "c.json").exists() or run.poll() is not None, 60, "the run")
        info = runfile.read_run_file(out / "c.json")
        key = info.key
        access = Path(info.client_config).parent
        # 1. no credentials: refused at the handshake, in either mode
        for mode in ("client", "peer"):
            config = {"mode": mode, "connect": {"endpoints": info.connect}}
            if mode == "peer":
                config["listen"] = {"endpoints": ["tcp/127.0.0.1:0"]}
            try:
                stranger = client(config)
            except zenoh.ZError:
                continue
            sessions.append(stranger)
            stranger.put(f"{key}/{EVAL_END.key}", b"")  # (before it listens: not its own)
            stranger.declare_subscriber(f"{key}/**", lambda s: seen["stranger"].append(1))
            assert not [r for r in stranger.get(f"{key}/{CONFIG.key}", timeout=1.0) if r.ok]
        # 2. the watcher follows every topic, and its puts go nowhere
        watcher = client(info.client_config)
        second = client(info.client_config)
        sessions += [watcher, second]
        for name, session in (("watcher", watcher), ("second watcher", second)):
            session.declare_subscriber(f"{key}/**", lambda s, n=name: seen[n].append(
                (str(s.key_expr).removeprefix(key + "/"), str(s.encoding),
                 s.payload.to_bytes())))
        wait_for(lambda: any(k == EVAL_EPISODES.key for k, _, _ in seen["watcher"]), 60,
                 "scores, seen by the watcher")
        forged = b"\x08\x01\x12\x02no"
        for topic in TOPICS:
            watcher.put(f"{key}/{topic.key}", forged)
        fake_token = watcher.liveliness().declare_token(f"{key}/{alive_key('recorder')}")
        # 3. each role's own credentials, used for another role's keys
        evaluator_creds = client(str(access / "evaluator.json5"))
        recorder_creds = client(str(access / "recorder.json5"))
        sessions += [evaluator_creds, recorder_creds]
        for topic in (STEPS, END, CONFIG, ACK, RECORDER_PROGRESS):
            evaluator_creds.put(f"{key}/{topic.key}", forged)
        for topic in (EVAL_STEPS, EVAL_END, EVAL_EPISODES, STEPS, END):
            recorder_creds.put(f"{key}/{topic.key}", forged)
        evaluator_token = evaluator_creds.liveliness().declare_token(
            f"{key}/{alive_key('recorder')}")
        tokens = [str(r.ok.key_expr) for r in
                  second.liveliness().get(f"{key}/{alive_key('*')}", timeout=1.0) if r.ok]
        out_text, err_text = run.communicate(timeout=240)
        del fake_token, evaluator_token
    finally:
        for session in sessions:
            session.close()
        if run.poll() is None:
            run.kill()
            run.wait()
    return {"out": out, "code": run.returncode, "stdout": out_text, "stderr": err_text,
            "seen": seen, "forged": forged, "tokens": tokens, "info": info}


def test_a_client_without_credentials_hears_nothing(attacked_run):
    assert attacked_run["seen"]["stranger"] == []


def test_nothing_forged_reaches_the_run_and_it_verifies_complete(attacked_run):
    out = attacked_run["out"]
    assert attacked_run["code"] == 0, attacked_run["stdout"] + attacked_run["stderr"]
    verify = asmq("verify", out / "c.mcap")
    assert verify.returncode == 0 and "300 episodes" in verify.stdout, verify.stdout
    log = (out / "c.log").read_text()
    assert "rejected" not in log, log  # refused by the listener, never seen by a consumer
    forged = attacked_run["forged"]
    assert all(p != forged for _, _, p in attacked_run["seen"]["second watcher"])
    # a token another role declared in the recorder's name was never admitted
    assert sorted(attacked_run["tokens"]) == sorted(
        f"{attacked_run['info'].key}/{alive_key(r)}" for r in ("trainer", "evaluator",
                                                                "recorder"))


def test_the_watcher_follows_and_decodes_every_topic(attacked_run):
    seen = attacked_run["seen"]["second watcher"]
    keys = {k for k, _, _ in seen}
    assert {t.key for t in RECORDED} - {CONFIG.key} <= keys, keys  # config: one put, early
    by_key = {t.key: t for t in TOPICS}
    for key, encoding, payload in seen:
        topic = by_key[key]
        assert encoding == topic.encoding
        topic.message.FromString(payload)  # decodes as the message its encoding names


def test_the_credentials_are_this_users_alone(attacked_run):
    info = attacked_run["info"]
    folder = Path(info.client_config).parent
    assert stat.S_IMODE(os.stat(folder).st_mode) == 0o700
    for path in folder.iterdir():
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, path
    config = json.loads(Path(info.client_config).read_text())
    assert config["mode"] == "client" and config["connect"]["endpoints"] == info.connect


def test_an_insecure_run_says_so_first(tmp_path):
    result = asmq("run", *SMALL, "--episodes", "2", "--run", "open", "--out", tmp_path,
                  "--quiet", "--insecure")
    assert result.returncode == 0, result.stdout + result.stderr
    first = result.stdout.splitlines()[0]
    assert "OPEN" in first and "--insecure" in first
    assert runfile.read_run_file(tmp_path / "open.json").client_config is None
    assert not (tmp_path / "open.access").exists()


def test_empty_and_foreign_payloads_are_no_message():
    from asmq.services import trust

    for payload in (b"", b"\x08\x01"):
        with pytest.raises(trust.Rejected):
            trust.check_ack(payload, "recorder", "r1", 0, 10)
    ack = pb.Ack(role="recorder", blocks=3, run_id="r1", segment=0).SerializeToString()
    assert trust.check_ack(ack, "recorder", "r1", 0, 10).blocks == 3
    with pytest.raises(trust.Rejected, match="segment"):
        trust.check_ack(ack, "recorder", "r1", 1, 10)
    with pytest.raises(trust.Rejected, match="role"):
        trust.check_ack(ack, "evaluator", "r1", 0, 10)
