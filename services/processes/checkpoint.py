"""Trainer checkpoints: the learner's whole state, saved atomically, loaded for `--resume`.

Saved between episodes: the learner's state (`Learner.state_arrays()`: for the tabular
learners the used part of the tree and index and the random stream), the run's counters,
and the config and dataset it ran with; one format for every learner. A
resumed trainer continues so that its steps are identical to an uninterrupted run's.

The file is a zip (as numpy's `.npz`): the description as `meta.npy`, and each array as
its `.npy` bytes compressed by zstd at level 1 (`NAME.npy.zst`, stored: zip's CRC covers
them, and each zstd frame has its own checksum). The tree compresses to about a fifth
(a 2,000-episode paper run: 101 MB as `.npz`, 18 MB so), at ~450 MB/s on one core here,
so the checkpoint of a long run costs less disk and less time to write. Checkpoints of
format 2 (plain `.npz`) still load.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zstandard
from pydantic import ValidationError

from asmq.config import RunConfig, describe_validation_error
from asmq.dataset import Dataset
from asmq.services.errors import disk_write
from asmq.services.files import open_fd, replace_atomically
from asmq.training import make_learner

# 2: one npz file for every learner, its state as the arrays the learner names.
# 3: the same arrays, each compressed (zstd).
FORMAT = "asmq-checkpoint-3"
READABLE = ("asmq-checkpoint-2", FORMAT)
LEARNER_PREFIX = "learner/"
COMPRESSED = ".npy.zst"
ZSTD_LEVEL = 1  # level 3 is 1.4x slower here and 2 % smaller


class CheckpointError(ValueError):
    """A checkpoint that is missing or cannot be used, worded as one line."""


@dataclass
class RunProgress:
    """Counters that travel with the learner state."""

    run_id: str
    segment: int = 0
    next_seq: int = 0
    steps: int = 0
    greedy_episodes: int = 0
    greedy_every: int | None = None  # the run's --greedy-every, which a resume keeps


def checkpoint_path(folder: str | Path, run_id: str) -> Path:
    return Path(folder) / f"{run_id}.ckpt.npz"


def next_segment(path: Path, progress: RunProgress) -> int:
    """The segment number for a new trainer start of this run. A sidecar file counts the
    starts, so a segment stopped before its first checkpoint still gets a number of its own
    (one that never got a file is skipped by the readers: segment numbers need not be
    consecutive, only the blocks)."""
    last = segment_counter(path)
    segment = max(progress.segment if last is None else last, progress.segment) + 1
    counter = path.with_name(path.name + ".segments")
    with disk_write(counter):  # a full disk: one line, a fault (not bad input)
        replace_atomically(counter, str(segment).encode())
    return segment


def segment_counter(path: Path) -> int | None:
    """The last segment number the sidecar counter holds (None: no counter yet)."""
    counter = path.with_name(path.name + ".segments")
    if not (counter.is_file() or counter.is_symlink()):
        return None
    try:
        text = counter.read_text(errors="replace").strip()
    except OSError as exc:
        raise CheckpointError(f"cannot read {counter}: {exc.strerror}") from None
    if not text.isdigit() or len(text) > 9:
        raise CheckpointError(f"{counter} holds {text[:20]!r}, not a segment number: remove "
                              "it (the next segment is then counted from the checkpoint)")
    return int(text)


def save(path: Path, trainer, progress: RunProgress) -> Path:
    """Write the learner's state arrays and the run's description, atomically."""
    meta = {
        "format": FORMAT,
        "episode": trainer.episode,
        "config": trainer.config.model_dump(mode="json"),
        "dataset": trainer.dataset.to_dict(),
        "progress": progress.__dict__,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    arrays = {LEARNER_PREFIX + name: value for name, value in trainer.state_arrays().items()}
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()  # a stale one (or a symlink): never written through
    with os.fdopen(open_fd(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL), "wb") as fh:
        with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            zf.writestr("meta.npy", _npy(np.frombuffer(json.dumps(meta).encode(), np.uint8)))
            compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_checksum=True)
            for name, value in arrays.items():
                with zf.open(name + COMPRESSED, "w", force_zip64=True) as member:
                    _write_compressed(member, np.asarray(value), compressor)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def _npy(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.lib.format.write_array(out, array, allow_pickle=False)
    return out.getvalue()


def _write_compressed(out, array: np.ndarray, compressor) -> None:
    """`array` as `.npy` bytes through `compressor` into `out`, read from the array's own
    memory (no copy of a tree of hundreds of MB)."""
    if not array.flags.c_contiguous:
        array = array.copy(order="C")  # (np.ascontiguousarray would make a 0-d array 1-d)
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(
        array))
    stream = compressor.compressobj()
    out.write(stream.compress(header.getvalue()))
    if array.size:
        out.write(stream.compress(memoryview(array).cast("B")))
    out.write(stream.flush())


def _arrays(path: Path) -> dict[str, np.ndarray]:
    """The learner's arrays by their names, from either format."""
    arrays = {}
    with zipfile.ZipFile(path) as zf:
        for member in zf.namelist():
            if not member.startswith(LEARNER_PREFIX):
                continue
            name = member.removesuffix(COMPRESSED).removesuffix(".npy")
            with zf.open(member) as stored:  # read in chunks: no second copy of the tree
                source = (zstandard.ZstdDecompressor().stream_reader(stored)
                          if member.endswith(COMPRESSED) else stored)
                arrays[name.removeprefix(LEARNER_PREFIX)] = np.lib.format.read_array(
                    source, allow_pickle=False)
    return arrays


def read_meta(path: Path) -> dict:
    """The checkpoint's description (config, dataset, episode, progress) without the state."""
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with np.load(path) as data:
            return json.loads(data["meta"].tobytes())
    except (OSError, ValueError, KeyError, EOFError, RecursionError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None


def load(path: Path, episodes: int | None = None):
    """A learner that continues where the checkpoint left off (optionally with a new
    episode budget), and the run's counters. A damaged file is one CheckpointError."""
    check_intact(path)
    return _load(path, episodes)


def _load(path: Path, episodes: int | None):
    meta = read_meta(path)
    if meta.get("format") not in READABLE:
        raise CheckpointError(f"{path} is not an asmq checkpoint ({', '.join(READABLE)})")
    # a checkpoint from before `learner.step_one` ran with T1 (its default since is
    # asm-bootstrap's task-cost): it resumes as it ran
    meta["config"].get("learner", {}).setdefault("step_one", "t1")
    if episodes is not None:  # validated as any config is (a budget has its bounds)
        meta["config"]["episodes"] = episodes
    try:
        config = RunConfig.model_validate(meta["config"])
    except ValidationError as exc:
        raise CheckpointError(describe_validation_error(exc)) from None
    learner = make_learner(config, Dataset.from_dict(meta["dataset"]))
    try:
        learner.load_state_arrays(_arrays(path))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zstandard.ZstdError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    return learner, RunProgress(**meta["progress"])


# -- keeping checkpoints trustworthy (kept apart from the save/load mechanics above) ---------
#
# A trainer saves to `RUN.ckpt.npz.pending`; `promote` makes that the checkpoint once the
# recorder has acknowledged every block up to it (so a resume never starts past a hole),
# keeping the one before as `RUN.ckpt.npz.prev`. Both formats are zip files whose members
# carry a CRC-32: `check_intact` reads them all, so a truncated, empty, random or bit-flipped
# file is one line, and `load_intact` falls back to the previous copy.

FREE_SPACE_MARGIN = 1 << 20


def pending_path(path: Path) -> Path:
    return path.with_name(path.name + ".pending")


def previous_path(path: Path) -> Path:
    return path.with_name(path.name + ".prev")


def estimated_size(trainer, path: Path) -> int:
    """About what the next checkpoint takes on disk: the last one's size, or the arrays'."""
    sizes = [p.stat().st_size for p in (path, pending_path(path)) if p.is_file()]
    if sizes:
        return int(max(sizes) * 1.25)
    return sum(a.nbytes for a in trainer.state_arrays().values()) + (1 << 20)


def check_free_space(folder: Path, need: int) -> None:
    import shutil

    free = shutil.disk_usage(folder).free
    if free < need + FREE_SPACE_MARGIN:
        raise CheckpointError(f"not enough space in {folder} for a checkpoint: about "
                              f"{(need + FREE_SPACE_MARGIN) >> 20} MB needed, {free >> 20} MB "
                              "free")


def save_first(path: Path, trainer, progress: RunProgress) -> None:
    """A fresh run's checkpoint at episode 0, before anything is published: with it, a run
    killed at any moment after it resumes; without it (no room), nothing of the run exists
    but its run file and log, and the same command starts it again."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        check_free_space(path.parent, estimated_size(trainer, path))
        save(path, trainer, progress)
    except CheckpointError as exc:
        raise CheckpointError(f"cannot save run {progress.run_id}'s first checkpoint: "
                              f"{exc}") from None
    except OSError as exc:
        path.with_name(path.name + ".tmp").unlink(missing_ok=True)
        raise CheckpointError(f"cannot save run {progress.run_id}'s first checkpoint in "
                              f"{path.parent}: {exc.strerror or exc}") from None


def resume_point(folder: Path, run_id: str, episodes: int | None = None
                 ) -> tuple[int, int, RunConfig]:
    """(episode budget, episode reached, run config) of the checkpoint a resume would load:
    the newest intact one, or its previous copy. CheckpointError says why there is none."""
    newest = checkpoint_path(folder, run_id)
    if not newest.is_file() and not previous_path(newest).is_file():
        raise CheckpointError(f"run {run_id} has no checkpoint in {folder}")
    path, _ = intact_copy(newest)  # what the trainer will load
    meta = read_meta(path)
    segment_counter(newest)  # a resume takes the next number: it must be readable
    try:
        config = dict(meta["config"])
        if episodes is not None:
            config["episodes"] = episodes
        config = RunConfig.model_validate(config)
        return config.episodes, int(meta["episode"]), config
    except ValidationError as exc:
        raise CheckpointError(describe_validation_error(exc)) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path} cannot be used: {exc}") from None


def save_pending(path: Path, trainer, progress: RunProgress) -> int:
    """Save a candidate checkpoint after a free-space check; its block count (next_seq).
    A failed write leaves no partial file behind and the checkpoints before untouched."""
    path.parent.mkdir(parents=True, exist_ok=True)
    check_free_space(path.parent, estimated_size(trainer, path))
    pending = pending_path(path)
    try:
        save(pending, trainer, progress)
    except OSError as exc:
        pending.with_name(pending.name + ".tmp").unlink(missing_ok=True)
        raise CheckpointError(f"cannot save a checkpoint in {path.parent}: "
                              f"{exc.strerror or exc}") from None
    return progress.next_seq


def promote(path: Path) -> bool:
    """The pending checkpoint becomes the checkpoint; the old one is kept as .prev."""
    pending = pending_path(path)
    if not pending.is_file():
        return False
    if path.is_file():
        os.replace(path, previous_path(path))
    os.replace(pending, path)
    return True


def discard_pending(path: Path) -> None:
    pending_path(path).unlink(missing_ok=True)


def check_intact(path: Path) -> None:
    """One line unless `path` is a whole checkpoint file (every member's CRC checks)."""
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except zipfile.BadZipFile:
        raise CheckpointError(f"checkpoint {path} is damaged or not a checkpoint "
                              "(truncated or overwritten: not a whole zip file)") from None
    except (OSError, EOFError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {path} is damaged ({exc})") from None
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is damaged (member {bad} fails its "
                              "checksum)")


def intact_copy(path: Path) -> tuple[Path, str | None]:
    """The checkpoint to use: `path` when it is whole, else its previous copy when that is;
    with a note when it is the copy. CheckpointError (the newest one's) when neither is."""
    try:
        check_intact(path)
        return path, None
    except CheckpointError as first:
        prev = previous_path(path)
        if not prev.is_file():
            raise
        try:
            check_intact(prev)
        except CheckpointError:
            raise first from None
        return prev, f"{first}; resuming from the previous copy {prev}"


def load_intact(path: Path, episodes: int | None = None):
    """`load` of the checkpoint, or of the previous copy when the newest is damaged;
    (trainer, progress, note) where note says which was used when it was not `path`."""
    used, note = intact_copy(path)
    return (*_load(used, episodes), note)
