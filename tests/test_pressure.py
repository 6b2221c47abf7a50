"""A paused consumer costs time, never a block and no command (docs/services.md, "Catching
up"). SIGSTOP for 12 s is past Zenoh's 10 s lease: the consumer's link closes and what it
held on the way is gone, so only the trainer's retention and the consumer asking again make
the run whole. The whole matrix (12 and 30 s, at start-up, mid-run and at the end message,
kills, cold caches, starvation) is `python benchmarks/whole_under_pressure.py`."""

from __future__ import annotations

import json
import os
import re
import signal
import time

import pytest

from tests.helpers import SMALL, spawn, wait_for
from tests.test_faults import verify_ok

SLOW = [*SMALL, "--set", "learner.similarity=sampled"]  # faults land mid-run
EPISODES = 500
PAUSE_S = 12.0
DATED = r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3}"  # a run log line's time


def pid_of(out, run: str, role: str) -> int | None:
    try:
        return json.loads((out / f"{run}.json").read_text())["pids"].get(role)
    except (OSError, ValueError, KeyError):
        return None


@pytest.mark.parametrize("role", ["evaluator", "recorder"])
def test_a_consumer_paused_past_zenohs_lease_costs_time_only(tmp_path, role):
    out = tmp_path / "out"
    run = spawn("run", *SLOW, "--episodes", str(EPISODES), "--run", "p", "--out", out,
                "--quiet", "--checkpoint-every", "50")
    ckpt = out / "checkpoints" / "p.ckpt.npz.prev"  # a second checkpoint: well into the run
    wait_for(lambda: ckpt.exists() or run.poll() is not None, 90, "a checkpoint")
    assert run.poll() is None, run.communicate()
    pid = pid_of(out, "p", role)
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(PAUSE_S)
    finally:
        os.kill(pid, signal.SIGCONT)
    out_text, err_text = run.communicate(timeout=240)
    log = (out / "p.log").read_text()
    assert run.returncode == 0, out_text + err_text + log
    again = re.search(r"sent (\d+) blocks again to a consumer", log)
    assert again and int(again.group(1)) > 0, log  # its link closed: it asked again
    # one log, three writers: each line says when and which process (services/logs.py)
    trainer = pid_of(out, "p", "trainer")
    assert re.search(rf"^{DATED} pid {trainer} trainer: finished run p ", log, re.M), log
    assert re.search(rf"^{DATED} pid {pid} trainer: ", log, re.M) is None, log
    assert "starting it again" not in out_text  # paused, not dead: nothing was restarted
    assert f"{EPISODES:,} episodes" in verify_ok(out / "p.mcap")
    assert not list(out.glob("p.part*.mcap")), "one segment"


def test_the_retention_keeps_the_episode_a_consumer_is_in_and_answers_from_a_seq():
    from asmq.services.processes.retention import Retention, parse_from

    kept = Retention(window_bytes=100)
    for seq, first in ((0, 0), (1, 1), (2, 1), (3, 1), (4, 4)):  # episodes 0, 1-3, 4
        kept.add(seq, bytes([seq]) * 10, first)
    assert not kept.has_room(51) and kept.has_room(50)
    kept.release(2)  # both consumers hold 0 and 1: episode 1 (from block 1) stays whole
    assert kept.first() == 1 and kept.bytes == 40
    assert kept.since(3) == [b"\x03" * 10, b"\x04" * 10]
    assert kept.since(0, limit=15) == [b"\x01" * 10]  # from the oldest kept; at least one
    kept.release(4)
    assert kept.first() == 4
    assert parse_from("from=12") == 12 and parse_from("x=1;from=3") == 3
    assert parse_from("") is None and parse_from("from=-1") is None


def test_blocks_are_handed_on_in_order_once_and_a_refused_one_is_asked_for_again():
    from asmq.services.processes.reorder import InOrder

    order = InOrder(5)
    assert order.offer(4, "old", 1) == [] and order.duplicates == 1
    assert order.offer(7, "c", 1) == [] and order.behind  # 5 and 6 were lost on the way
    assert order.offer(6, "b", 1) == []
    assert order.offer(7, "c again", 1) == [] and order.duplicates == 2
    assert order.offer(5, "a", 1) == ["a", "b", "c"] and not order.behind
    assert order.next == 8
    order.rewind(6)  # 6 was refused: expect it again, and ask
    assert order.next == 6 and order.behind and order.should_ask(idle=0.0)
    assert not order.should_ask(idle=10.0)  # at most every ASK_EVERY_S
    small = InOrder(0, early_bytes=2)
    small.offer(1, "x", 2)
    small.offer(2, "y", 2)  # past the bound: dropped (its producer still has it)
    assert small.offer(0, "w", 1) == ["w", "x"] and small.next == 2


def test_the_gate_checks_an_early_block_and_asks_again_for_a_refused_one():
    """`InOrder.take`, the one path of both consumers: an early block is checked before it
    is kept (a duplicate dropped, a rejection to the caller); a refused one is asked for
    again and what was after it waits."""
    from asmq.schemas import asmq_v1_pb2 as pb
    from asmq.services import trust
    from asmq.services.processes.reorder import InOrder

    def item(seq):
        return (f"k{seq}", pb.StepBlockHeader(seq=seq).SerializeToString())

    handled, checked = [], []
    order = InOrder(0)

    def early(seq, outcome=None):
        def check():
            checked.append(seq)
            if outcome is not None:
                raise outcome
        return check

    order.take(1, item(1), 1, early(1), lambda k, p: handled.append(k) or True)
    order.take(2, item(2), 1, early(2, trust.Duplicate()), lambda k, p: True)
    with pytest.raises(trust.Rejected):
        order.take(3, item(3), 1, early(3, trust.Rejected("forged")), lambda k, p: True)
    assert checked == [1, 2, 3] and order.early.keys() == {1}  # only the good one kept
    refuse_first = iter([False, True, True])
    order.take(0, item(0), 1, early(0), lambda k, p: handled.append(k) or next(refuse_first))
    assert handled == ["k0"] and order.next == 0 and order.behind  # refused: asked again
    order.take(0, item(0), 1, early(0), lambda k, p: handled.append(k) or True)
    assert handled == ["k0", "k0"] and checked == [1, 2, 3]  # on time: no early check
