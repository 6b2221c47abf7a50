"""`asmq router` relays between clients; `asmq watch` prints a live run and stops at its end.

Real Zenoh sessions on 127.0.0.1, the commands as subprocesses.
"""

from __future__ import annotations

import json
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.services.transport import Endpoints, free_port, open_session, publisher, run_key
from tests.conftest import cli

ROOT = Path(__file__).resolve().parents[1]


def asmq(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "asmq", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def read_line(proc: subprocess.Popen, timeout: float) -> str:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(timeout):
        proc.kill()
        raise AssertionError(f"no line within {timeout} s; stderr: {proc.stderr.read()}")
    return proc.stdout.readline()


def wait_matching(pubs, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in pubs):
        assert time.monotonic() < deadline, "the subscriber never showed up"
        time.sleep(0.05)


@pytest.fixture
def router():
    """`asmq router` on a free loopback port: (endpoint, process, its first line)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = asmq("router", "--listen", endpoint)
    try:
        line = read_line(proc, 20)
        yield endpoint, proc, line
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_router_relays_between_two_clients(router):
    endpoint, proc, line = router
    assert endpoint in line and "listening" in line
    a = open_session(Endpoints(connect=(endpoint,), mode="client"))
    b = open_session(Endpoints(connect=(endpoint,), mode="client"))
    try:
        # Clients only ever talk to a router: both are attached to this one.
        assert len(list(a.info.routers_zid())) == 1 and len(list(b.info.routers_zid())) == 1
        got: list[bytes] = []
        b.declare_subscriber("asmq/run/relay/**", lambda s: got.append(s.payload.to_bytes()))
        pub = publisher(a, "asmq/run/relay/episodes")
        wait_matching([pub])
        sent = [f"message {i}".encode() for i in range(200)]
        for payload in sent:
            pub.put(payload)
        deadline = time.monotonic() + 10
        while len(got) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got == sent
    finally:
        a.close()
        b.close()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(20) == -signal.SIGINT


def test_router_port_in_use_is_one_line_and_exit_1():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "asmq", "router", "--listen",
                              f"tcp/127.0.0.1:{port}"], cwd=ROOT, capture_output=True,
                             text=True, timeout=30)
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "in use" in lines[0] and str(port) in lines[0], out.stderr
    assert out.stdout == ""


def test_router_rejects_a_bad_locator():
    out = cli("router", "--listen", "7447")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


class FakeRun:
    """A test session publishing a run's episode summaries, scores and end, as the trainer
    and evaluator do; `asmq watch` connects to it."""

    def __init__(self, run_id: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.run_id = run_id
        self.session = open_session(Endpoints(listen=(self.endpoint,)))
        self.pubs = {t: publisher(self.session, run_key("asmq", run_id, t))
                     for t in ("episodes", "eval/episodes", "end")}

    def wait_for_watcher(self) -> None:
        wait_matching(self.pubs.values())

    def episode(self, episode: int, greedy: bool = False, scored: bool = True) -> None:
        steps, tasks = 100 + episode, episode % 4
        self.pubs["episodes"].put(pb.LearnerEpisode(
            episode=episode, greedy=greedy, total_steps=steps, tasks_completed=tasks,
            total_reward=3 * episode, first_seq=episode, last_seq=episode,
        ).SerializeToString())
        if scored:
            self.pubs["eval/episodes"].put(pb.EpisodeScore(
                episode=episode, greedy=greedy, total_score=-10 * episode, total_steps=steps,
                average_score=-10 * episode / steps, tasks_completed=tasks, crashes=1,
                optimal_steps=42, tasks_total=2, frontier_task=tasks if tasks < 2 else None,
            ).SerializeToString())

    def end(self, episodes: int, greedy: int, steps: int) -> None:
        self.pubs["end"].put(pb.RunEnd(run_id=self.run_id, episodes=episodes,
                                       greedy_episodes=greedy, steps=steps,
                                       blocks=episodes + greedy).SerializeToString())

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def fake_run():
    run = FakeRun("watched")
    yield run
    run.close()


def test_watch_prints_each_episode_and_exits_at_the_end(fake_run):
    proc = asmq("watch", "--connect", fake_run.endpoint, "--run", "watched", "--linger", "1")
    try:
        fake_run.wait_for_watcher()
        fake_run.episode(0)
        fake_run.episode(1)
        fake_run.episode(2, greedy=True)
        fake_run.episode(2, scored=False)  # never scored: printed as such after --linger
        fake_run.end(episodes=3, greedy=1, steps=100 + 101 + 102 + 102)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    lines = [" ".join(line.split()) for line in out.strip().splitlines()]
    assert lines == [
        "watched T* 42 (the optimal episode length, the same for every episode from this start)",
        "watched episode 0 learn steps 100 crashes 1 score 0 avg 0.000 tasks 0/2 frontier 0",
        "watched episode 1 learn steps 101 crashes 1 score -10 avg -0.099 tasks 1/2 frontier 1",
        "watched episode 2 greedy steps 102 crashes 1 score -20 avg -0.196 tasks 2/2 2.429xT*",
        "watched episode 2 learn steps 102 tasks 2 crashes 0 (no score received)",
        "watched end: finished, 3 episodes (+1 greedy), 405 steps in 4 blocks, segment 0",
    ], out


def test_watch_json_prints_one_object_per_message(fake_run):
    proc = asmq("watch", "--connect", fake_run.endpoint, "--run", "watched", "--json")
    try:
        fake_run.wait_for_watcher()
        fake_run.episode(0)
        fake_run.episode(1)
        fake_run.end(episodes=2, greedy=0, steps=201)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    rows = [json.loads(line) for line in out.strip().splitlines()]
    assert [r["type"] for r in rows] == ["asmq.v1.LearnerEpisode", "asmq.v1.EpisodeScore"] * 2 \
        + ["asmq.v1.RunEnd"]
    assert {r["run"] for r in rows} == {"watched"}
    assert rows[1]["key"] == "asmq/run/watched/eval/episodes"
    assert rows[3]["message"]["total_score"] == -10 and rows[3]["message"]["optimal_steps"] == 42
    assert rows[4]["message"] == {"run_id": "watched", "episodes": 2, "greedy_episodes": 0,
                                  "steps": 201, "blocks": 2, "interrupted": False, "segment": 0}


def test_watch_exits_1_when_the_trainer_leaves_without_an_end(fake_run):
    token = fake_run.session.liveliness().declare_token(run_key("asmq", "watched",
                                                                "alive/trainer"))
    proc = asmq("watch", "--connect", fake_run.endpoint)  # no --run: finds the live trainer
    try:
        fake_run.wait_for_watcher()
        fake_run.episode(0)
        token.undeclare()
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1
    assert out.splitlines()[1].split()[:3] == ["watched", "episode", "0"]
    assert "left without an end message" in err


def test_watch_run_and_all_together_is_a_usage_error():
    out = cli("watch", "--run", "x", "--all")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
