"""`asmq runs`: which runs a folder holds, which finished, which resume, which are broken
(and why); pruning them, never a running run's files; comparing two. Over real small runs,
through the real command."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import pytest

from asmq.services.lock import RunLock
from tests.conftest import run_asmq
from tests.helpers import SMALL, spawn, wait_for

# One worker builds the module's `made` fixture once (with -n, tests spread over
# workers would each build it: a module scope is per process).
pytestmark = pytest.mark.xdist_group("runs")

CACHE = ".asmq-runs-cache.json"


def runs(*args, code: int = 0):
    """`asmq runs ARGS...` as a user runs it; never a traceback, and the status expected."""
    out = run_asmq("runs", *args, timeout=120)
    assert "Traceback" not in out.stderr + out.stdout, out.stderr
    assert out.returncode == code, out.stdout + out.stderr
    return out


def listing(folder) -> dict[str, dict]:
    return {r["run_id"]: r for r in json.loads(runs(folder, "--json").stdout)}


def record(folder: Path, run_id: str, *args) -> None:
    done = run_asmq("run", *SMALL, "--run", run_id, "--out", folder, "--quiet", *args)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A folder with a run stopped by Ctrl-C and two finished runs; and what `asmq runs` said
    of the first while it ran (a listing, a prune that must leave it whole)."""
    folder = tmp_path_factory.mktemp("runs")
    run = spawn("run", *SMALL, "--episodes", "100000", "--checkpoint-every", "20", "--run",
                "cut", "--out", folder, "--quiet")
    path = folder / "cut.mcap"
    wait_for(lambda: (path.exists() and path.stat().st_size > 600_000) or
             run.poll() is not None, 120, "a recording under way")
    assert run.poll() is None, run.communicate()
    live = {}
    try:
        live["listing"] = listing(folder)["cut"]
        # the run's own files (its checkpoint's .pending and .prev come and go as it runs)
        own = [folder / n for n in ("cut.mcap", "cut.json", "cut.log", "cut.access",
                                    "cut.run.lock", "cut.recorder.lock",
                                    "checkpoints/cut.trainer.lock")]
        assert all(p.exists() for p in own), [p for p in own if not p.exists()]
        (folder / "doomed.mcap").write_bytes(path.read_bytes()[:50_000])  # broken, not running
        run_file = (folder / "cut.json").read_text()
        (folder / "cut.json").write_text("{cut short")  # broken, were it not running
        live["prune"] = runs(folder, "--prune", "--older-than", "0", "--yes")
        live["gone"] = [p for p in own if not p.exists()]
        live["listing after"] = listing(folder)["cut"]
        (folder / "cut.json").write_text(run_file)
    finally:
        run.send_signal(signal.SIGINT)
        out, err = run.communicate(timeout=120)
    assert run.returncode == -signal.SIGINT, out + err
    record(folder, "fin", "--episodes", "20")
    record(folder, "other", "--episodes", "10", "--algo", "asm-bootstrap")
    return folder, live


def test_a_running_run_is_listed_from_its_locks_and_never_pruned(made):
    _, live = made
    row = live["listing"]
    assert row["state"] == "running" and row["verify"] == "being written", row
    assert {"run", "trainer", "recorder"} <= set(row["pids"]), row
    assert "holding its locks" in row["why"]
    assert row["planned"] == 100000 and row["steps"] > 0
    assert live["gone"] == [], live["gone"]  # nothing of it went
    pruned = live["prune"].stdout
    assert "left alone, running: cut" in pruned and "cut:" not in pruned, pruned
    assert "doomed: broken" in pruned and not (made[0] / "doomed.mcap").exists()
    after = live["listing after"]  # a run file that is not one: still running, by its locks
    assert after["state"] == "running" and "its run file" not in after["why"], after


def test_finished_stopped_and_broken_runs_each_say_so(made, tmp_path):
    folder = tmp_path / "recordings"
    shutil.copytree(made[0], folder)
    flip = folder / "flip.mcap"
    shutil.copy(folder / "fin.mcap", flip)
    with open(flip, "r+b") as f:  # one byte changed in the middle: damaged
        f.seek(flip.stat().st_size // 2)
        byte = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([byte[0] ^ 0xFF]))
    data = (folder / "fin.mcap").read_bytes()
    (folder / "short.mcap").write_bytes(data[: len(data) * 2 // 3])  # its recorder killed
    (folder / "half.json").write_text((folder / "fin.json").read_text()[:200])
    (folder / "notes.txt").write_text("mine\n")
    (folder / "tasks.json").write_text('{"tasks": []}\n')  # someone's JSON: not a run
    (folder / "bag.mcap").write_text("not an MCAP file\n")  # nor someone's file named so
    (folder / "figures").mkdir()
    (folder / "gone.run.lock").write_text("1\n")

    rows = listing(folder)
    assert set(rows) == {"fin", "other", "cut", "flip", "short", "half"}, sorted(rows)
    fin = rows["fin"]
    assert (fin["state"], fin["verify"], fin["episodes"], fin["planned"]) == \
        ("finished", "ok", 20, 20)
    assert fin["learner"] == "asm" and fin["preset"] == "custom"  # SMALL changes the world
    assert fin["recording_bytes"] == (folder / "fin.mcap").stat().st_size
    assert rows["other"]["learner"] == "asm-bootstrap"
    cut = rows["cut"]
    assert cut["state"] == "stopped" and cut["resumable"], cut
    assert cut["verify"] == "incomplete, resumable"
    assert cut["resume"] == f"asmq run --resume --run cut --out {folder}", cut
    assert "stopped cleanly; checkpoint at episode " in cut["why"], cut
    assert rows["flip"]["state"] == "broken" and rows["flip"]["verify"] == "damaged"
    assert "is damaged" in rows["flip"]["why"]
    assert rows["short"]["state"] == "broken" and "cut short" in rows["short"]["why"]
    assert rows["half"]["state"] == "broken" and "half-written run file" in rows["half"]["why"]
    when = [r["last_activity_unix_ns"] for r in json.loads(runs(folder, "--json").stdout)]
    assert when == sorted(when, reverse=True)  # newest first

    text = runs(folder).stdout
    lines = text.splitlines()
    assert lines[0].split()[:3] == ["RUN", "STATE", "LEARNER"]
    by_run = {line.split()[0]: line for line in lines[1:7]}
    assert set(by_run) == set(rows)
    assert "stopped, resumable" in by_run["cut"] and "asmq run --resume --run cut" in by_run["cut"]
    assert " finished " in by_run["fin"] and " 20/20 " in by_run["fin"]
    assert "damaged" in by_run["flip"]
    assert "6 runs in" in text and "2 finished, 1 stopped (resumable), 3 broken" in text
    assert "not runs, left alone: bag.mcap, figures/, notes.txt, tasks.json" in text
    assert "left of runs that are gone: gone.run.lock" in text

    # what verify said is cached, and a file changed since (same size and mtime) is read again
    assert (folder / CACHE).is_file()
    st = (folder / "fin.mcap").stat()
    with open(folder / "fin.mcap", "r+b") as f:
        f.seek(st.st_size // 2)
        byte = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([byte[0] ^ 0xFF]))
    os.utime(folder / "fin.mcap", ns=(st.st_atime_ns, st.st_mtime_ns))
    assert listing(folder)["fin"]["verify"] == "damaged"
    (folder / CACHE).write_text("{not json")  # a broken cache is no cache
    assert listing(folder)["other"]["verify"] == "ok"
    assert json.loads((folder / CACHE).read_text())["format"] == "asmq.runs-cache/1"


def test_a_resume_finishes_a_stopped_run_and_a_missing_segment_is_broken(made, tmp_path):
    folder = tmp_path / "recordings"
    shutil.copytree(made[0], folder)
    cut = listing(folder)["cut"]
    reached = cut["episodes"]
    done = run_asmq("run", "--resume", "--run", "cut", "--out", folder, "--episodes",
                    reached + 2, "--quiet")
    assert done.returncode == 0, done.stdout + done.stderr
    shutil.copy(folder / "cut.part1.mcap", folder / "gap.part1.mcap")  # its segment 0 lost
    rows = listing(folder)
    cut = rows["cut"]
    assert (cut["state"], cut["verify"], cut["segments"]) == ("finished", "ok", 2), cut
    assert cut["recording_bytes"] == sum((folder / n).stat().st_size
                                         for n in ("cut.mcap", "cut.part1.mcap"))
    gap = rows["gap"]
    assert gap["state"] == "broken" and "missing step blocks" in gap["why"], gap


def test_prune_says_first_and_removes_with_yes(made, tmp_path):
    folder = tmp_path / "recordings"
    shutil.copytree(made[0], folder)
    data = (folder / "fin.mcap").read_bytes()
    (folder / "short.mcap").write_bytes(data[: len(data) // 2])
    (folder / "notes.txt").write_text("mine\n")
    (folder / "gone.recorder.lock").write_text("1\n")
    ckpt = folder / "checkpoints"
    checkpoints = sorted(p.name for p in ckpt.glob("fin.ckpt.npz*"))
    assert checkpoints == ["fin.ckpt.npz"]  # a finished run keeps no .prev

    runs(folder, "--prune", code=2)  # what to remove must be said
    runs(folder, "--checkpoints", code=2)
    dry = runs(folder, "--prune", "--checkpoints", "--broken").stdout
    assert dry.startswith("would remove "), dry
    assert "--prune --checkpoints --broken --yes" in dry
    assert "checkpoints/fin.ckpt.npz" in dry and "short.mcap" in dry
    assert "cut" not in dry.replace("cut short", "")  # stopped: its checkpoint is its resume
    assert (ckpt / "fin.ckpt.npz").exists() and (folder / "short.mcap").exists()

    with RunLock(folder, "other", "run"):  # "other" runs, by its lock: never touched
        done = runs(folder, "--prune", "--checkpoints", "--broken", "--yes").stdout
        assert "left alone, running: other" in done, done
        assert (ckpt / "other.ckpt.npz").exists()
    assert "removed" in done
    assert not list(ckpt.glob("fin.ckpt.npz*")) and not (ckpt / "fin.trainer.lock").exists()
    assert not (folder / "short.mcap").exists() and not (folder / "gone.recorder.lock").exists()
    assert (folder / "fin.mcap").exists() and (folder / "notes.txt").exists()
    assert (ckpt / "cut.ckpt.npz").exists()
    rows = listing(folder)
    assert rows["fin"]["state"] == "finished" and rows["cut"]["state"] == "stopped"
    assert "short" not in rows

    old = runs(folder, "--prune", "--older-than", "0", "--yes").stdout
    assert "removed" in old and not (folder / "fin.mcap").exists()
    assert (folder / "notes.txt").exists()  # not a run's
    assert listing(folder) == {}


def test_compare_prints_config_differences_and_numbers_side_by_side(made):
    folder = made[0]
    out = runs(folder, "--compare", "fin", "other").stdout
    numbers, config = out.split("\nconfig: ", 1)
    head = {line.split()[0]: line for line in numbers.splitlines()[1:]}
    assert "20 of 20" in head["episodes"] and "10 of 10" in head["episodes"], out
    for row in ("steps", "verify", "T*", "best", "last", "wall", "time"):
        assert row in head, (row, out)
    assert "ok" in head["verify"] and "13,000" in head["steps"]
    differ = {line.split()[0]: line.split()[1:] for line in config.splitlines()[2:]
              if line.startswith("  ")}
    assert differ["learner.algo"] == ["asm", "asm-bootstrap"], config
    assert differ["episodes"] == ["20", "10"]
    assert f"asmq replay {folder / 'fin.mcap'} {folder / 'other.mcap'} --spawn" in out
    missing = runs(folder, "--compare", "fin", "nope", code=2)
    assert missing.stderr.count("\n") == 1 and "no recording of run nope" in missing.stderr


def test_bad_input_is_one_line(tmp_path):
    out = runs(tmp_path / "nowhere", code=2)
    assert out.stderr == f"asmq runs: error: no folder {tmp_path / 'nowhere'}\n"
    (tmp_path / "file").write_text("x")
    assert "is not a folder" in runs(tmp_path / "file", code=2).stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    assert runs(empty).stdout.startswith("0 runs in ")
    assert runs(empty, "--json").stdout.strip() == "[]"
    assert "go with --prune" in runs(empty, "--yes", code=2).stderr
    assert "days" in runs(empty, "--prune", "--older-than", "-1", code=2).stderr


def test_a_lock_file_removed_as_it_is_taken_is_taken_again(tmp_path, monkeypatch):
    """`asmq runs --prune` removes the lock files of runs that are over: a process that
    opened one just before it went takes the file now at its path, never the removed one
    (else two could hold the same run's lock)."""
    from asmq.services import lock

    path = lock.lock_path(tmp_path, "r", "run")
    held = lock.RunLock(tmp_path, "r", "run")
    assert not lock.remove_if_free(path)  # held by a live owner: stays
    held.release()
    real_open, opened = lock.open_fd, []

    def open_then_lose_it(where, flags, mode=0o644):
        fd = real_open(where, flags, mode)
        opened.append(fd)
        if len(opened) == 1:  # the remover's unlink lands between this open and the flock
            monkeypatch.setattr(lock, "open_fd", real_open)
            assert lock.remove_if_free(where)
            monkeypatch.setattr(lock, "open_fd", open_then_lose_it)
        return fd

    monkeypatch.setattr(lock, "open_fd", open_then_lose_it)
    taken = lock.RunLock(tmp_path, "r", "run", wait=0.0)
    assert len(opened) == 2 and os.fstat(taken._fd).st_ino == os.stat(path).st_ino
    monkeypatch.undo()
    assert lock.holder(tmp_path, "r", "run") == os.getpid()
    taken.remove()
    assert not path.exists() and lock.holder(tmp_path, "r", "run") is None
