"""Damaged, cut-short and stopped recordings: real runs' files, one byte changed or the end
cut off with nothing else touched, given to every reader as a user gives them.

A byte changed anywhere in a finished recording is damage: `asmq verify` says "not ok"
(exit 1), `asmq replay`, `asmq figures` and `asmq export` refuse the file in one line (exit
2), and so does examples/read_recording.py (exit 1); never "ok", never a traceback. A file cut short
(its recorder killed, or still writing) reads up to the cut, as it always did. A run
stopped cleanly verifies "incomplete, resumable" with its own exit status.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from asmq.services.errors import EXIT_FAULT, EXIT_INCOMPLETE, DamagedRecording, RecordingError
from asmq.services.recording.reader import read_recording
from asmq.services.recording.verify import check
from tests.conftest import cli, run_asmq
from tests.helpers import SMALL, spawn, wait_for

# One worker builds the module's `fresh` fixture once (with -n, tests spread over
# workers would each build it: a module scope is per process).
pytestmark = pytest.mark.xdist_group("damage")

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample.mcap"
EXAMPLE = ROOT / "examples" / "read_recording.py"


def _bench_damage():
    """benchmarks/bench_damage.py, the script anyone can run, as a module (its places)."""
    path = ROOT / "benchmarks" / "bench_damage.py"
    spec = importlib.util.spec_from_file_location("bench_damage", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # for its dataclasses
    spec.loader.exec_module(module)
    return module


BENCH = _bench_damage()


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> Path:
    """A small finished run, written by today's writer (which computes the data CRC)."""
    out = tmp_path_factory.mktemp("fresh")
    done = run_asmq("run", *SMALL, "--episodes", "3", "--greedy-every", "2", "--run", "fresh",
                    "--out", out, "--quiet")
    assert done.returncode == 0, done.stdout + done.stderr
    return out / "fresh.mcap"


def variants(source: Path, folder: Path, masks=(0x01, 0xFF), spread: int = 6):
    """(place, mask, path) of each one-byte change of `source`, each file in a folder of
    its own (no sibling segments)."""
    data = source.read_bytes()
    out = []
    for name, offset in BENCH.places(data, spread):
        for mask in masks:
            changed = bytearray(data)
            changed[offset] ^= mask
            path = folder / f"v{len(out)}" / source.name
            path.parent.mkdir(parents=True)
            path.write_bytes(changed)
            out.append((name, mask, path))
    return out


def refused_in_one_line(result, code: int, what: str) -> None:
    assert result.returncode == code, f"{what}: {result.returncode}\n{result.stdout}" \
                                      f"{result.stderr}"
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, f"{what}: {result.stderr}"


def readers_refuse(name: str, mask: int, path: Path, example: bool | str = True) -> None:
    what = f"{name} ^ {mask:#04x}"
    verify = cli("verify", path)
    assert verify.returncode == EXIT_FAULT, f"{what}: {verify.stdout}{verify.stderr}"
    lines = verify.stdout.strip().splitlines()
    assert not verify.stdout.startswith(("ok", "incomplete")), f"{what}: {verify.stdout}"
    assert lines[-1].startswith("not ok:"), f"{what}: {verify.stdout}"
    assert f"{path} is damaged: " in verify.stdout, f"{what}: {verify.stdout}"
    refused_in_one_line(cli("replay", path, "-o", path.with_suffix(".rrd"), "--quiet"), 2,
                        f"replay, {what}")
    assert not path.with_suffix(".rrd").exists()
    refused_in_one_line(cli("figures", path, "--out", path.parent / "figures"), 2,
                        f"figures, {what}")
    refused_in_one_line(cli("export", path, "--parquet", path.parent / "pq"), 2,
                        f"export, {what}")
    assert not list((path.parent / "pq").glob("*.parquet"))
    if example:
        refused_in_one_line(example_in_process(path, "--json"), 1, f"read_recording.py, {what}")
    if example == "as a process":
        done = subprocess.run([sys.executable, str(EXAMPLE), str(path), "--json"],
                              capture_output=True, text=True, timeout=120)
        refused_in_one_line(done, 1, f"read_recording.py as a process, {what}")


def example_in_process(*args) -> subprocess.CompletedProcess:
    """examples/read_recording.py's main in this process (its stderr and exit status)."""
    spec = importlib.util.spec_from_file_location("read_recording_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out, err = io.StringIO(), io.StringIO()
    argv = [str(EXAMPLE), *map(str, args)]
    with mock_argv(argv), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = module.main()
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


@contextlib.contextmanager
def mock_argv(argv: list[str]):
    saved, sys.argv = sys.argv, argv
    try:
        yield
    finally:
        sys.argv = saved


def test_every_reader_refuses_a_byte_changed_anywhere(fresh, tmp_path):
    """Today's files: every byte is under a CRC (the data section's, the chunks', the
    summary's) or is the magic, so every reader, the stock-tools example included, refuses
    every change."""
    assert cli("verify", fresh).returncode == 0
    found = variants(fresh, tmp_path)
    places = {name for name, _, _ in found}
    assert {"chunk: CRC", "chunk: compressed bytes", "summary: schema", "leading magic",
            "footer: summary CRC", "message index: a time"} <= places, places
    for i, (name, mask, path) in enumerate(found):
        # the example's main in this process for every change, and as a real process (as a
        # user runs it) for every fifth
        readers_refuse(name, mask, path, example="as a process" if i % 5 == 0 else True)


def test_the_sample_written_before_data_crcs_is_checked_against_its_index(tmp_path):
    """The shipped sample has no data CRC (0: not computed): a change in a chunk's header,
    a message index, the metadata or the attachment is found by the other CRCs and by
    holding the data section against the summary's index. Only its header record (the
    profile and library strings) is under no check at all."""
    assert cli("verify", SAMPLE).returncode == 0
    for name, mask, path in variants(SAMPLE, tmp_path, spread=4):
        if name.startswith("header"):
            continue
        readers_refuse(name, mask, path, example=False)  # mcap alone: chunks and summary
    example = subprocess.run([sys.executable, str(EXAMPLE), str(SAMPLE)], capture_output=True,
                             text=True, timeout=120)
    assert example.returncode == 0, example.stderr


def test_a_changed_chunk_is_named_in_one_line(fresh, tmp_path):
    """Inside a chunk's compressed bytes: the messages read back would differ (mcap's
    reader without checks gives other bytes); every asmq reader names the chunk."""
    data = fresh.read_bytes()
    name, offset = next((n, o) for n, o in BENCH.places(data, 0)
                        if n == "chunk: compressed bytes")
    changed = bytearray(data)
    changed[offset] ^= 0x01
    path = tmp_path / "run.mcap"
    path.write_bytes(changed)
    with pytest.raises(DamagedRecording, match=r"the chunk at byte [\d,]+ (fails its CRC|does "
                                               r"not decompress)"):
        read_recording(path)
    for args in (["verify", path], ["replay", path, "-o", tmp_path / "r.rrd"],
                 ["figures", path, "--out", tmp_path]):
        done = run_asmq(*args)
        assert done.returncode != 0 and "Traceback" not in done.stderr, done.stderr
        text = (done.stdout if args[0] == "verify" else done.stderr).strip()
        assert f"{path} is damaged: the chunk at byte" in text, text


def plain_messages(path: Path) -> list[tuple[str, bytes]]:
    """What mcap's stream reader, without checks, reads of a file before it stops."""
    out, topics = [], {}
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, record_size_limit=1 << 31).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    out.append((topics[record.channel_id], record.data))
    except Exception:  # the end of the cut file, however it shows
        pass
    return out


@pytest.mark.parametrize("source", ["fresh", "sample"])
def test_a_recording_cut_anywhere_reads_up_to_the_cut(source, fresh, tmp_path):
    """A killed recorder leaves a file cut at any byte: never damage. Every message of the
    complete chunks reads, the file is truncated, and verify says it was cut short."""
    data = (fresh if source == "fresh" else SAMPLE).read_bytes()
    path = tmp_path / "run.mcap"
    cuts = [len(data) * i // 41 for i in range(1, 41)] + [len(data) - k for k in (1, 8, 9, 30)]
    for cut in cuts:
        path.write_bytes(data[:cut])
        try:
            rec = read_recording(path)
        except DamagedRecording as exc:
            pytest.fail(f"cut at {cut:,} of {len(data):,}: {exc}")
        except RecordingError as exc:  # cut before its run config: nothing of the run
            assert "cut short before its run config" in str(exc), exc
            continue
        assert rec.truncated == [path], cut
        got = [(raw.topic, raw.data) for raw in rec.iter_raw()]
        assert got == plain_messages(path), cut
    verify = cli("verify", path)
    assert verify.returncode == EXIT_FAULT and "file cut short" in verify.stdout, verify.stdout


def test_a_stopped_run_is_incomplete_resumable(tmp_path):
    """Ctrl-C of `asmq run`: the recording holds every block up to the stop and an end
    message that says interrupted: not ok, not a fault: "incomplete, resumable", exit 3,
    and `--resume` continues it."""
    run = spawn("run", *SMALL, "--episodes", "100000", "--greedy-every", "2", "--run", "cut",
                "--out", tmp_path, "--quiet")
    path = tmp_path / "cut.mcap"
    wait_for(lambda: (path.exists() and path.stat().st_size > 100_000) or
             run.poll() is not None, 120, "a recording under way")
    assert run.poll() is None, run.communicate()
    run.send_signal(signal.SIGINT)
    out, err = run.communicate(timeout=120)
    assert run.returncode == -signal.SIGINT, out + err
    report = check(read_recording(path))
    assert report.interrupted and report.resumable and not report.ok, report.problems
    assert report.state == "incomplete, resumable"
    verify = cli("verify", path)
    assert verify.returncode == EXIT_INCOMPLETE == 3, verify.stdout + verify.stderr
    assert verify.stdout.startswith("incomplete, resumable: cut, "), verify.stdout
    assert "--resume --run cut" in verify.stdout
    # with a complete run beside it, the worst of the two; with a damaged one, not ok
    assert cli("verify", path, SAMPLE).returncode == EXIT_INCOMPLETE
    damaged = tmp_path / "other" / "sample.mcap"
    damaged.parent.mkdir()
    shutil.copy(SAMPLE, damaged)
    with open(damaged, "r+b") as f:
        f.seek(-3, 2)
        f.write(b"\x00")
    both = cli("verify", path, damaged)
    assert both.returncode == EXIT_FAULT, both.stdout
    assert both.stdout.splitlines()[0].startswith("incomplete, resumable: cut")
    assert both.stdout.strip().splitlines()[-1] == f"not ok: {damaged}: damaged"
