"""The fault matrix: bad messages on every key of a live run, each process killed,
stopped or signalled, `asmq run` itself killed, the disk filling up. After each: at most one
`asmq run --resume` and `asmq verify` calls the recording complete, and nothing was written
outside `--out`. Real processes, real Zenoh on 127.0.0.1, real MCAP files.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
import zenoh

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import TOPICS
from asmq.services import transport
from asmq.services.recording.reader import _iter_records
from tests.conftest import cli
from tests.conftest import run_asmq as asmq
from tests.helpers import SMALL, listening, spawn, wait_for

# The runs a fault hits: sampled similar sets make a step ~30x slower (its tree stays
# small), so the run is still going when the fault lands, on a quiet machine too.
SLOW = [*SMALL, "--set", "learner.similarity=sampled"]
EPISODES = "500"


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")}


def verify_ok(path: Path) -> str:
    result = asmq("verify", path)
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


def metadata(path: Path, name: str) -> dict | None:
    from mcap.records import Metadata

    for record in _iter_records(path):
        if isinstance(record, Metadata) and record.name == name:
            return dict(record.metadata)
    return None


# -- 1-3: what arrives over the network ----------------------------------------------------

class Attacker:
    """A local Zenoh client that knows the run's keys and nothing else."""

    def __init__(self, endpoint: str, run_id: str):
        self.session = transport.open_session(transport.Endpoints(connect=(endpoint,)))
        self.run_id = run_id
        self.blocks: list[bytes] = []
        self.evals: list[bytes] = []
        self.trainer = None  # the trainer's source_info, copied off its samples
        key = transport.run_key("asmq", run_id) + "/"
        self.subs = [
            self.session.declare_subscriber(key + "steps", self._on_block),
            self.session.declare_subscriber(key + "eval/steps",
                                            lambda s: self.evals.append(s.payload.to_bytes())),
        ]

    def _on_block(self, sample) -> None:
        if self.trainer is None and sample.source_info is not None:  # (not our own puts)
            self.trainer = sample.source_info
        self.blocks.append(sample.payload.to_bytes())

    def put(self, topic: str, payload: bytes) -> None:
        self.session.put(transport.run_key("asmq", self.run_id, topic), payload)

    def forge_ends(self) -> None:
        self.put("end", pb.RunEnd(run_id=self.run_id, blocks=0, episodes=0).SerializeToString())
        self.put("eval/end", pb.EvalEnd(blocks=0).SerializeToString())

    def attack(self) -> None:
        garbage = os.urandom(300)
        for topic in (*(t.key for t in TOPICS), "ack/evaluator"):
            self.put(topic, garbage)
            self.put(topic, b"\x08\x01\x12")  # decodes as some message, means nothing
        self.forge_ends()
        for topic in ("eval/end", "eval/episodes", "ack/recorder", "progress/recorder"):
            self.put(topic, b"")  # an empty payload is no message of the run
        for topic in ("ack/recorder", "progress/recorder"):
            self.put(topic, pb.Ack(role="recorder", blocks=10**9, steps=10**9).SerializeToString())
        for run in ("../../../escape", self.run_id, "*"):
            self.put("config", pb.RunConfig(run_id=run, config_json="{}").SerializeToString())
        block = pb.StepBlock.FromString(self.blocks[0])
        for seq in (999_999, 10**10, block.seq):  # far ahead, absurdly far, a replay
            block.seq = seq
            self.put("steps", block.SerializeToString())
        for payload in self.blocks[:3] + self.evals[:3]:  # replayed as they were
            self.put("steps" if payload in self.blocks else "eval/steps", payload)
        # In the trainer's name (its id is only a claim without authentication) and in
        # the seq window: a block whose steps no world has (they would take the
        # evaluator's lookups out of its tables), then one that does not fit its fields.
        for column, value in (("sprays", 30_000), ("task", 70_000)):
            block = pb.StepBlock.FromString(self.blocks[0])
            block.seq += 1000
            block.episode = int(EPISODES) - 1  # after any episode the trainer has sent
            getattr(block, column)[0] = value
            self.session.put(transport.run_key("asmq", self.run_id, "steps"),
                             block.SerializeToString(), source_info=zenoh.SourceInfo(
                                 self.trainer.source_id, 1))

    def close(self) -> None:
        self.session.close()


def test_garbage_forged_and_replayed_messages_are_dropped_and_counted(tmp_path):
    out = tmp_path / "out"
    endpoint = f"tcp/127.0.0.1:{transport.free_port()}"
    common = ["--run", "attacked", "--connect", endpoint]
    # An open run (--insecure): the message checks are all there is (a closed run refuses
    # the attacker at the handshake: tests/test_closed.py).
    trainer = spawn("trainer", *SMALL, "--episodes", EPISODES, "--run", "attacked", "--insecure",
                    "--listen", endpoint, "--checkpoint-dir", out / "checkpoints", "--out", out)
    wait_for(lambda: listening(endpoint), 30, "the trainer's endpoint")
    attacker = Attacker(endpoint, "attacked")
    time.sleep(0.5)  # the attacker is a peer like the others: let it join first
    evaluator = spawn("evaluator", *common)
    # The recorder held back 5 ms a block keeps the run going ~2.5 s after the attack (one
    # block per episode: unthrottled, a loaded machine could end the run, and the consumers
    # stop reading, before the last forged block is checked).
    recorder = spawn("recorder", *common, "--out", out, "--throttle-ms", "5")
    try:
        wait_for(lambda: attacker.blocks and attacker.evals, 60, "the first blocks")
        attacker.attack()
        # the forged ends once more: on a loaded machine the first ones can go out before
        # the attacker's session knows the consumers' end subscribers (Zenoh drops a put
        # with no known subscriber at its source), and the run is still going ~2.5 s
        time.sleep(0.5)
        attacker.forge_ends()
        codes = [p.wait(120) for p in (trainer, evaluator, recorder)]
        logs = {name: p.stderr.read() for name, p in
                (("trainer", trainer), ("evaluator", evaluator), ("recorder", recorder))}
    finally:
        attacker.close()
        for p in (trainer, evaluator, recorder):
            if p.poll() is None:
                p.kill()
    assert codes == [0, 0, 0], logs
    assert "Traceback" not in "".join(logs.values())
    path = out / "attacked.mcap"
    assert f"{int(EPISODES):,} episodes" in verify_ok(path)
    rejected = metadata(path, "asmq.rejected")
    assert rejected is not None and int(rejected["total"]) >= 20, rejected
    assert "rejected a message on asmq/run/attacked/steps from" in logs["recorder"]
    assert "rejected a message on asmq/run/attacked/end" in logs["evaluator"]
    for log in (logs["evaluator"], logs["recorder"]):
        assert "cannot happen in this run's world (task 0, y 0, x 0, sprays 30000" in log
        assert "column task holds values out of range" in log
    assert "rejected a message on asmq/run/attacked/ack/recorder" in logs["trainer"]
    assert {p.name for p in tmp_path.iterdir()} == {"out"}
    assert not list(tmp_path.parent.glob("escape*"))


def test_step_limits_refuse_the_first_step_no_world_has():
    """trust.StepLimits, what the consumers hold each step block to before acting on it."""
    import numpy as np

    from asmq.records import empty_records
    from asmq.services.trust import Rejected, StepLimits

    limits = StepLimits(need=np.array([2, 3]), battery=20, max_steps=50)
    records = empty_records(4)
    records["task"] = [0, 0, 1, 1]
    records["sprays"] = [0, 1, 0, 2]
    limits.check(records)  # every step one the world has
    for column, value in (("sprays", 3), ("task", 2), ("used", 20), ("y", 51), ("action", 6)):
        bad = records.copy()
        bad[column][3] = value
        with pytest.raises(Rejected, match=f"step 3 cannot happen.*{column} {value}"):
            limits.check(bad)


def test_seq_tracker_never_materialises_a_range():
    from asmq.services.processes.intake import SeqTracker
    from asmq.services.trust import Rejected

    warnings = []
    tracker = SeqTracker("step", 0, warnings.append)
    tracker.add(0)
    with pytest.raises(Rejected):
        tracker.admissible(10**10)
    tracker.add(10**10)  # even if it got in: a count, not a list
    assert tracker.missing_spans(None) == [(1, 10**10 - 1)]
    assert "9,999,999,999 blocks" in warnings[0]


def test_a_stalled_subscriber_gets_every_sample_whole_once_and_in_order():
    """A consumer descheduled for 0.25 s at a time (a loaded machine) still gets every
    100 kB sample intact, most of them in the trainer's shared memory (a fresh buffer per
    sample; the rest as copies when the pool stayed full). With Zenoh's automatic
    shared-memory optimization (its default, which `transport.make_config` turns off) this
    fails: samples arrive zeroed or as other samples (`python tests/stalled_subscriber.py`
    shows both)."""
    from tests.stalled_subscriber import intact, publish_to_stalled

    result = publish_to_stalled()
    assert intact(result), result
    assert result["shm"] > result["sent"] // 2, result  # the shared memory was exercised


def test_a_frozen_subscriber_costs_time_then_gets_the_rest_as_copies():
    """A consumer stopped for 3 s holds its channel and every buffer of the trainer's pool
    (16 MB: 160 of these samples); after 1 s of a full pool the next samples go as copies
    over TCP, which then wait on the link: when it runs again every sample arrives intact,
    once, in order, some through the pool and some as copies."""
    from tests.stalled_subscriber import intact, publish_to_stalled

    result = publish_to_stalled(samples=600, frozen_s=3.0)
    assert intact(result), result
    assert result["copies"] > 0 and result["shm"] > 0, result
    assert result["shm"] + result["copies"] == result["sent"], result


# -- 4-7: processes that die, stop or are told to stop ---------------------------------------

FAULTS = {
    "recorder SIGTERM": ("recorder", [signal.SIGTERM]),
    "recorder kill -9": ("recorder", [signal.SIGKILL]),
    "evaluator kill -9": ("evaluator", [signal.SIGKILL]),
    "evaluator SIGSTOP then SIGTERM": ("evaluator", [signal.SIGSTOP, signal.SIGTERM]),
    "trainer kill -9": ("trainer", [signal.SIGKILL]),
    "asmq run kill -9, immediate resume": ("run", [signal.SIGKILL]),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_fault_costs_time_never_data(tmp_path, fault):
    role, signals = FAULTS[fault]
    out = tmp_path / "out"
    run = spawn("run", *SLOW, "--episodes", EPISODES, "--run", "f", "--out", out, "--quiet",
                "--checkpoint-every", "50")
    ckpt = out / "checkpoints" / "f.ckpt.npz.prev"  # a second checkpoint: well into the run
    wait_for(lambda: ckpt.exists() or run.poll() is not None, 90, "a checkpoint")
    assert run.poll() is None, run.communicate()
    kids = KILL_MATRIX.children_of(run.pid)
    target = run.pid if role == "run" else kids[role]
    for sig in signals:
        os.kill(target, sig)
        time.sleep(0.5)
    if signal.SIGSTOP in signals:
        os.kill(target, signal.SIGCONT)  # the pending SIGTERM lands now
        started = time.monotonic()
        while Path(f"/proc/{target}").exists() and time.monotonic() - started < 10:
            try:
                if (Path(f"/proc/{target}/stat").read_text().rsplit(")", 1)[1].split()[0]
                        == "Z"):
                    break
            except OSError:
                break
            time.sleep(0.05)
        assert time.monotonic() - started < 10, "the evaluator did not stop on SIGTERM"
    out_text, err_text = run.communicate(timeout=180)
    if role == "run":
        time.sleep(0.2)
        assert not any(Path(f"/proc/{pid}").exists() and
                       "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]
                       for pid in kids.values()), "children outlived asmq run"
    elif role in ("evaluator", "recorder"):  # a consumer's fault costs no command at all
        assert run.returncode == 0, out_text + err_text + (out / "f.log").read_text()
        assert f"the {role} exited" in out_text and "starting it again (1 of 3)" in out_text
        assert f"{int(EPISODES):,} episodes" in verify_ok(out / "f.mcap")
        assert not list(out.glob("f.part*.mcap")), "one segment"
    else:  # the fault took hold (the run was a fifth of the way in): it says how to go on
        assert run.returncode != 0, out_text
        assert out_text.strip().splitlines()[-1] == \
            f"resume with: asmq run --resume --run f --out {out}", out_text
    if role not in ("evaluator", "recorder"):
        resumed = asmq("run", "--resume", "--run", "f", "--out", out, "--quiet")
        assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"{int(EPISODES):,} episodes" in verify_ok(out / "f.mcap")
    assert {p.name for p in tmp_path.iterdir()} == {"out"}
    again = asmq("run", "--resume", "--run", "f", "--out", out, "--quiet")
    assert again.returncode == 2 and "is finished" in again.stderr  # no empty segment


def test_a_trainer_starved_for_seconds_is_slow_not_gone(tmp_path):
    """A trainer stopped (SIGSTOP) for 5 s mid-run, longer than the evaluator's 3 s of
    silence and its 1 s query, shorter than Zenoh's 10 s lease, is a starved process, not a
    dead one: the run goes on and ends complete in one segment. The consumers read its
    token's state from a liveliness subscriber; when they read one unanswered query as its
    death, the evaluator stopped and the run needed a resume."""
    out = tmp_path / "out"
    run = spawn("run", *SLOW, "--episodes", EPISODES, "--run", "s", "--out", out, "--quiet",
                "--checkpoint-every", "50")
    ckpt = out / "checkpoints" / "s.ckpt.npz.prev"  # a second checkpoint: well into the run
    wait_for(lambda: ckpt.exists() or run.poll() is not None, 90, "a checkpoint")
    assert run.poll() is None, run.communicate()
    trainer = KILL_MATRIX.children_of(run.pid)["trainer"]
    os.kill(trainer, signal.SIGSTOP)
    try:
        time.sleep(5.0)
    finally:
        os.kill(trainer, signal.SIGCONT)
    out_text, err_text = run.communicate(timeout=180)
    log = (out / "s.log").read_text()
    assert run.returncode == 0, out_text + err_text + log
    assert "is gone" not in log and "gone; pausing" not in log, log
    assert f"{int(EPISODES):,} episodes" in verify_ok(out / "s.mcap")
    assert not list(out.glob("s.part*.mcap"))


def _kill_matrix():
    """benchmarks/kill_matrix.py, the script anyone can run, as a module."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "kill_matrix.py"
    spec = importlib.util.spec_from_file_location("kill_matrix", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up)
    spec.loader.exec_module(module)
    return module


KILL_MATRIX = _kill_matrix()
# The run's edges, where a fault used to leave a run id that never verified again: a
# consumer killed at the end message or as it starts, the trainer stopped before it
# listens, and a frozen evaluator (the run must end, resumable, within 30 s).
EDGES = [("evaluator", "kill -9", "end"), ("recorder", "kill -9", "end"),
         ("recorder", "kill -9", "start"), ("trainer", "SIGTERM", "start"),
         ("evaluator", "SIGSTOP+TERM+CONT", "mid-run")]


@pytest.mark.parametrize("edge", EDGES, ids=[" ".join(e) for e in EDGES])
def test_a_fault_at_a_runs_edge_ends_complete_after_one_command(tmp_path, edge):
    outcome = KILL_MATRIX.run_case(KILL_MATRIX.Case(*edge), tmp_path)
    assert outcome.complete, (outcome.detail, outcome.resumed)
    if edge[1].startswith("SIGSTOP") and outcome.hit:
        frozen_for = KILL_MATRIX.FROZEN_S
        assert outcome.run_seconds < frozen_for + 30, outcome.run_seconds
    if outcome.stop_seconds is not None:
        assert outcome.stop_seconds < 5.0, outcome.stop_seconds


@pytest.mark.parametrize("case", KILL_MATRIX.cases(), ids=lambda c: c.name)
def test_the_kill_matrix(tmp_path, case, request):
    if not request.config.getoption("--kill-matrix"):
        pytest.skip("the whole kill matrix: give --kill-matrix (benchmarks/kill_matrix.py)")
    outcome = KILL_MATRIX.run_case(case, tmp_path)
    assert outcome.complete, (outcome.detail, outcome.resumed)


def test_a_resume_killed_as_it_listens_burns_only_its_segment_number(tmp_path):
    """kill -9 of `asmq run --resume` as soon as its trainer listens: that segment never
    gets a file; the next resume takes the next number and the recording is whole."""
    out = tmp_path / "out"
    first = asmq("run", *SMALL, "--episodes", "60", "--run", "b", "--out", out, "--quiet")
    assert first.returncode == 0, first.stdout + first.stderr
    # extend it, and kill the extension as it listens
    resume = spawn("run", "--resume", "--run", "b", "--episodes", "90", "--out", out,
                   "--quiet")
    run_file = out / "b.json"
    wait_for(lambda: (run_file.exists() and json.loads(run_file.read_text())["segment"] == 1)
             or resume.poll() is not None, 60, "the resumed trainer listening")
    resume.kill()
    resume.communicate()
    assert not (out / "b.part1.mcap").exists() or (out / "b.part1.mcap").stat().st_size == 0
    again = asmq("run", "--resume", "--run", "b", "--episodes", "90", "--out", out, "--quiet")
    assert again.returncode == 0, again.stdout + again.stderr
    assert "90 episodes" in verify_ok(out / "b.mcap")
    assert (out / "b.part2.mcap").exists()


def test_one_trainer_per_run(tmp_path):
    from asmq.services.lock import RunLock

    with RunLock(tmp_path / "checkpoints", "busy", "trainer"):
        result = asmq("trainer", *SMALL, "--run", "busy", "--checkpoint-dir",
                      tmp_path / "checkpoints", "--wait", "1")
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "already has a trainer" in result.stderr


# -- 9: the disk fills up -----------------------------------------------------------------

def mounted_tmpfs(folder: Path, size: str) -> Path:
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                              str(folder)], capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    return folder


def test_the_run_files_last_write_lands_on_a_full_disk(tmp_path):
    from asmq.services import runfile

    disk = mounted_tmpfs(tmp_path / "disk", "1m")
    try:
        path = runfile.run_file_path(disk, "r")
        info = runfile.RunInfo(run_id="r", prefix="asmq", connect=["tcp/127.0.0.1:7447"],
                               topics=runfile.topic_encodings())
        runfile.write_run_file(path, info)
        runfile.reserve_room(path)
        with open(disk / "filler", "wb") as fh, pytest.raises(OSError):  # fill the disk
            while True:
                fh.write(b"x" * 65536)
                fh.flush()
        with pytest.raises(runfile.RunFileError, match="No space left"):  # no room ...
            runfile.update_run_file(path, pids={"recorder": 1})
        assert runfile.read_run_file(path).pids == {}  # ... and the file whole, as it was
        end = {"episodes": 3, "greedy_episodes": 0, "steps": 10, "blocks": 1,
               "interrupted": False}
        assert runfile.finish_run(path, "failed", end) is not None
        back = runfile.read_run_file(path)
        assert (back.state, back.end, back.pids) == ("failed", end, {})
        assert not runfile.spare_path(path).exists()  # the room is used once
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def fill_leaving_a_page(disk: Path) -> None:
    """Fill a tmpfs up to its last free page: a probe of the folder still passes (it takes
    the page and gives it back), a second new file does not fit."""
    page = os.sysconf("SC_PAGE_SIZE")
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        with pytest.raises(OSError):  # ENOSPC
            while True:
                os.write(fd, b"x" * page)
        os.ftruncate(fd, (-(-os.fstat(fd).st_size // page) - 1) * page)
    finally:
        os.close(fd)


def test_a_resume_on_a_still_full_disk_is_one_line_not_a_traceback(tmp_path):
    """The run's fresh credentials (`<out>/<run>.access/`) written on a full disk: an
    OSError from deep in the trainer was a traceback. One line, a fault (1), that says the
    disk refused the write and to free space; the checkpoint stands."""
    from asmq.config import build_config
    from asmq.dataset import generate_dataset
    from asmq.services.processes import checkpoint
    from asmq.training import make_learner

    config = build_config("small", overrides={"episodes": 20})
    ckpt = checkpoint.checkpoint_path(tmp_path / "checkpoints", "full")
    checkpoint.save_first(ckpt, make_learner(config, generate_dataset(config)),
                          checkpoint.RunProgress(run_id="full"))
    disk = mounted_tmpfs(tmp_path / "disk", "1m")
    try:
        fill_leaving_a_page(disk)
        result = asmq("trainer", "--resume", "--run", "full", "--checkpoint-dir",
                      ckpt.parent, "--out", disk, "--wait", "1", timeout=120)
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stdout + result.stderr, result.stderr
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("asmq trainer: error: the disk refused to write "), lines[0]
    assert "No space left on device" in lines[0] and "free space" in lines[0], lines[0]
    assert ckpt.exists()


def test_disk_full_costs_time_never_data(tmp_path):
    # 3 MB: the checkpoint is refused first (free-space check), then the recorder's and the
    # trainer's run-file writes fail; each must end cleanly, and the resume recover all.
    disk = mounted_tmpfs(tmp_path / "disk", "3m")
    try:
        out = disk / "out"
        full = asmq("run", *SMALL, "--episodes", "3000", "--run", "full", "--out", out,
                    "--quiet", "--checkpoint-every", "20", timeout=240)
        log = (out / "full.log").read_text() if (out / "full.log").exists() else ""
        assert full.returncode != 0, full.stdout
        assert "Traceback" not in log + full.stdout + full.stderr, log[-3000:]
        assert "No space left on device" in log, log[-2000:]
        # the run file's last write had its room reserved: it does not say running for ever
        assert json.loads((out / "full.json").read_text())["state"] != "running"
        grown = subprocess.run(["mount", "-o", "remount,size=200m", str(disk)],
                               capture_output=True, text=True)
        assert grown.returncode == 0, grown.stderr
        resumed = asmq("run", "--resume", "--run", "full", "--out", out, "--quiet",
                       timeout=240)
        assert resumed.returncode == 0, resumed.stdout + resumed.stderr
        assert "3,000 episodes" in verify_ok(out / "full.mcap")
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_no_room_for_the_first_checkpoint_leaves_nothing_and_the_printed_command_works(
        tmp_path):
    """A disk full before the run's first checkpoint: nothing of the run is published or
    recorded, the run says so and prints the command that starts it again, and that very
    command works once there is room (no '.mcap exists', no 'no checkpoint')."""
    disk = mounted_tmpfs(tmp_path / "disk", "600k")
    try:
        out = disk / "out"
        with open(disk / "filler", "wb") as fh:  # leave a few kB: the run file fits, no more
            fh.write(b"x" * (600 * 1024 - 64 * 1024))  # (a checkpoint asks for 1 MB more)
        full = asmq("run", *SMALL, "--episodes", "20", "--run", "first", "--out", out,
                    "--quiet", timeout=120)
        assert full.returncode == 1, full.stdout + full.stderr
        assert "Traceback" not in full.stdout + full.stderr
        assert "first checkpoint" in full.stdout, full.stdout
        assert not list(out.glob("first*.mcap"))
        last = full.stdout.strip().splitlines()[-1]
        assert "start it again with: asmq run" in last, last
        command = shlex.split(last.split("start it again with: ", 1)[1])
        grown = subprocess.run(["mount", "-o", "remount,size=200m", str(disk)],
                               capture_output=True, text=True)
        assert grown.returncode == 0, grown.stderr
        again = asmq(*command[1:], timeout=120)
        assert again.returncode == 0, again.stdout + again.stderr
        assert "20 episodes" in verify_ok(out / "first.mcap")
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_a_recorder_waiting_for_its_config_holds_a_bounded_backlog():
    """Messages that come before the run config are held up to a byte budget (40 of 50 MB
    grew a waiting recorder to 2.3 GB), the rest counted as rejected."""
    from asmq.services.processes import recorder as rec
    from asmq.services.signals import Signals

    options = rec.RecorderOptions("r1", "asmq", transport.Endpoints(), Path("."), 10.0)
    waiting = rec.Recorder(options, Signals())
    waiting.intake = None  # no config yet: nothing is checked, only held
    payload = b"x" * (4 << 20)
    for _ in range(40):
        waiting.handle("asmq/run/r1/steps", payload, 0, "someone")
    assert waiting.pending_bytes <= rec.PENDING_MAX_BYTES
    assert len(waiting.pending) == rec.PENDING_MAX_BYTES // len(payload)
    assert waiting.rejections.total == 40 - len(waiting.pending)


# -- 10: bad input is one line and exit status 2 -----------------------------------------

def _datasets(folder: Path) -> dict[str, Path]:
    base = folder / "ds.json"
    assert cli("dataset", *SMALL, "-o", base).returncode == 0
    data = json.loads(base.read_text())
    task = data["tasks"][0]
    made = {}
    for name, tasks in (("big", [task] * 10_000), ("none", []),
                        ("far", [dict(task, forward=500)] + data["tasks"][1:])):
        path = folder / f"{name}.json"
        path.write_text(json.dumps(dict(data, tasks=tasks)))
        made[name] = path
    return made


def _checkpoints(folder: Path) -> tuple[Path, bytes]:
    out = folder / "ck"
    assert asmq("run", *SMALL, "--episodes", "2", "--run", "ck", "--out", out,
                "--quiet").returncode == 0
    path = out / "checkpoints" / "ck.ckpt.npz"
    return out, path.read_bytes()


def _middle_of_largest_member(path: Path) -> int:
    """The offset of the middle byte of the checkpoint's largest member's stored data (a flip
    in a local header's size field, which zip readers take from the central directory,
    damages nothing)."""
    with zipfile.ZipFile(path) as zf:
        info = max(zf.infolist(), key=lambda i: i.compress_size)
    with path.open("rb") as fh:
        fh.seek(info.header_offset + 26)
        name_len, extra_len = struct.unpack("<HH", fh.read(4))
    return info.header_offset + 30 + name_len + extra_len + info.compress_size // 2


def bad_inputs(folder: Path):
    """(input, the asmq arguments, a word the one line must hold, how to break things)."""
    sets = _datasets(folder)
    ck_out, good = _checkpoints(folder)
    ck = ck_out / "checkpoints" / "ck.ckpt.npz"
    prev = ck.with_name(ck.name + ".prev")
    assert not prev.exists(), "a finished run keeps no checkpoint before its end"

    def both(data: bytes):  # newest and previous copy alike: no fallback left
        return lambda: (ck.write_bytes(data), prev.write_bytes(data))

    flipped = bytearray(good)
    flipped[_middle_of_largest_member(ck)] ^= 0x10  # in stored data, not in a header zip skips
    resume = ["run", "--resume", "--run", "ck", "--episodes", "4", "--out", ck_out, "--quiet"]
    train = ["train", *SMALL, "--episodes", "1", "--quiet"]
    odd = _odd_files(folder, good)

    def watch(field: str) -> list:
        return ["watch", "--run", "r", "--out", odd[f"rf-{field}"], "--timeout", "5"]

    cases = [
        ("dataset of 10,000 tasks", [*train, "--dataset", sets["big"]], "10,000 tasks", None),
        ("dataset with no tasks", [*train, "--dataset", sets["none"]], "no tasks", None),
        ("dataset with an unreachable task", [*train, "--dataset", sets["far"]],
         "out of reach", None),
        ("truncated checkpoint (and its .prev)", resume, "damaged", both(good[:1000])),
        ("empty checkpoint (and its .prev)", resume, "empty", both(b"")),
        ("random checkpoint (and its .prev)", resume, "damaged", both(os.urandom(5000))),
        ("bit-flipped checkpoint (and its .prev)", resume, "checksum", both(bytes(flipped))),
        ("resume of a finished run", ["run", "--resume", "--run", "ck", "--out", ck_out],
         "is finished", lambda: (ck.write_bytes(good), prev.unlink(missing_ok=True))),
        ("--set 'learner.alpha=[1'", [*train, "--set", "learner.alpha=[1"], "does not parse",
         None),
        ("--set uav.endurance_min=1e308", [*train, "--set", "uav.endurance_min=1e308"],
         "infinity", None),
        ("--seed 2**64", [*train, "--seed", str(2**64)], "too large", None),
        ("--run ../../escape", ["run", *SMALL, "--run", "../../escape", "--out", folder / "o"],
         "not a valid run id", None),
        ("--run /abs/path", ["run", *SMALL, "--run", "/abs/path", "--out", folder / "o"],
         "not a valid run id", None),
        ("--run '*'", ["recorder", "--run", "*", "--out", folder / "o"], "not a valid run id",
         None),
        ("--run x?y", ["evaluator", "--run", "x?y"], "not a valid run id", None),
        ("--run x#y", ["trainer", *SMALL, "--run", "x#y"], "not a valid run id", None),
        ("--run sub/dir", ["run", *SMALL, "--run", "sub/dir"], "not a valid run id", None),
        ("--run of 300 characters", ["run", *SMALL, "--run", "a" * 300], "not a valid run id",
         None),
        ("--zenoh-config missing.json5", ["recorder", "--run", "z", "--zenoh-config",
                                          folder / "missing.json5"], "no such file", None),
        ("--run r1.part1 (a segment's name)", ["run", *SMALL, "--run", "r1.part1", "--out",
                                               folder / "o"], "not a valid run id", None),
        ("--out an existing file", ["run", *SMALL, "--out", odd["file"]], "is a file", None),
        ("a config nested 5,000 deep", [*train, "--config", odd["deep.yaml"]], "too deep",
         None),
        ("a dataset nested 3,000 deep", [*train, "--dataset", odd["deep.json"]], "too deep",
         None),
        ("--episodes 2**63", [*train, "--episodes", str(2**63 - 1)], "less than or equal",
         None),
        ("lemmas --checkpoint of a truncated .npz", ["lemmas", "--checkpoint",
                                                     odd["cut.npz"]], "damaged", None),
        ("a run file with prefix ''", watch("prefix"), "not a key prefix", None),
        ("a run file with connect ['bogus']", watch("connect"), "holds no Zenoh locator",
         None),
        ("a run file with pid 10**20", watch("pid"), "not process ids", None),
        ("a run lock that is a symlink", ["run", *SMALL, "--run", "sym", "--out",
                                          odd["symlock"]], "is a symlink", None),
        ("a log that is a symlink", ["run", *SMALL, "--run", "sym", "--out", odd["symlog"]],
         "is a symlink", None),
        ("resume with a .segments counter holding 'abc'", resume, "not a segment number",
         lambda: (ck.write_bytes(good), prev.unlink(missing_ok=True),
                  ck.with_name(ck.name + ".segments").write_text("abc"))),
    ]
    return cases


def _odd_files(folder: Path, good_checkpoint: bytes) -> dict[str, Path]:
    """Inputs of odd shapes: nested too deep, cut short, symlinks where files go."""
    made = {"file": folder / "a-file", "deep.yaml": folder / "deep.yaml",
            "deep.json": folder / "deep.json", "cut.npz": folder / "cut.npz"}
    made["file"].write_text("not a folder")
    made["deep.yaml"].write_text("x: " + "[" * 5000 + "]" * 5000 + "\n")
    made["deep.json"].write_text('{"tasks": ' + "[" * 3000 + "]" * 3000 + "}")
    made["cut.npz"].write_bytes(good_checkpoint[:1000])
    target = folder / "precious"
    target.write_text("precious")
    for name, link in (("symlock", "sym.run.lock"), ("symlog", "sym.log")):
        made[name] = folder / name
        made[name].mkdir()
        (made[name] / link).symlink_to(target)
    for field, value in (("prefix", ""), ("connect", ["bogus"]), ("pid", 10**20)):
        out = folder / f"rf-{field}"
        out.mkdir()
        info = {"format": "asmq.run/1", "run_id": "r", "prefix": "asmq",
                "connect": ["tcp/127.0.0.1:7447"], "pids": {"trainer": 1}}
        info["pids" if field == "pid" else field] = {"trainer": value} if field == "pid" \
            else value
        (out / "r.json").write_text(json.dumps(info))
        made[f"rf-{field}"] = out
    return made


def in_process(*args):
    """`asmq ARGS...` in this process (tests.conftest.cli), its stop-signal handlers put back
    after (`asmq run` holds early signals as it starts)."""
    from asmq.services.signals import STOP_SIGNALS

    handlers = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    try:
        return cli(*args)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def _kind(args) -> str:
    return "run --resume" if args[:2] == ["run", "--resume"] else str(args[0])


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    """Every case through the command's own main, in this process (the message and the exit
    status are the point); the first case of each command also as a real process, as a user
    runs it (nothing else, such as a warning, may reach its stderr)."""
    table = []
    as_process: set[str] = set()
    for name, args, needle, prepare in bad_inputs(tmp_path):
        if prepare:
            prepare()
        results = [in_process(*args)]
        if _kind(args) not in as_process:
            as_process.add(_kind(args))
            results.append(asmq(*args, timeout=120))
        for result in results:
            lines = result.stderr.strip().splitlines()
            assert result.returncode == 2, (name, result.stdout, result.stderr)
            assert len(lines) == 1 and needle in lines[0], (name, result.stderr)
            assert "Traceback" not in result.stdout + result.stderr, name
        table.append(f"| {name} | `{lines[-1] if lines else ''}` | {result.returncode} |")
    assert as_process == {"train", "run", "run --resume", "recorder", "evaluator", "trainer",
                          "watch", "lemmas"}, as_process
    assert (tmp_path / "precious").read_text() == "precious"  # no symlink was followed
    ro = tmp_path / "ro"
    ro.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)],
                             capture_output=True)
    if mounted.returncode == 0:
        try:
            for name, args in (("read-only --out", ["run", *SMALL, "--out", ro / "x"]),
                               ("train --summary to a read-only path",
                                ["train", *SMALL, "--summary", ro / "s.json"])):
                result = in_process(*args)
                lines = result.stderr.strip().splitlines()
                table.append(f"| {name} | `{lines[-1] if lines else ''}` | "
                             f"{result.returncode} |")
                assert result.returncode == 2 and len(lines) == 1, (name, result.stderr)
                assert "Read-only file system" in lines[0]
        finally:
            subprocess.run(["umount", str(ro)], capture_output=True)
    report = os.environ.get("ASMQ_BAD_INPUT_TABLE")
    if report:
        Path(report).write_text("\n".join(table) + "\n")


# -- 11 is in tests/test_security.py ---------------------------------------------------------

def test_zenoh_config_reaches_the_session(tmp_path):
    config = tmp_path / "z.json5"
    config.write_text('{ "id": "aa11bb22cc33dd44" }')
    session = transport.open_session(transport.Endpoints(config_file=str(config)))
    try:
        assert str(session.zid()) == "aa11bb22cc33dd44"
    finally:
        session.close()
    assert isinstance(zenoh.Config(), zenoh.Config)
