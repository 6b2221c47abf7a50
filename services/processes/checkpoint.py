"""Trainer checkpoints: the learner's whole state, saved atomically, loaded for `--resume`.

Saved between episodes: the learner's state (`Learner.state_arrays()`: for the tabular
learners the used part of the tree and index and the random stream), the run's counters,
and the config and dataset it ran with; one format for every learner. A
resumed trainer continues so that its steps are identical to an uninterrupted run's.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from asmq.config import RunConfig
from asmq.dataset import Dataset
from asmq.training import make_learner

# 2: one npz file for every learner, its state as the arrays the learner names.
FORMAT = "asmq-checkpoint-2"
LEARNER_PREFIX = "learner/"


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
    starts, so a segment stopped before its first checkpoint still gets a number of its own."""
    counter = path.with_name(path.name + ".segments")
    last = int(counter.read_text()) if counter.is_file() else progress.segment
    segment = max(last, progress.segment) + 1
    counter.write_text(str(segment))
    return segment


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
    with open(tmp, "wb") as fh:
        np.savez(fh, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def read_meta(path: Path) -> dict:
    """The checkpoint's description (config, dataset, episode, progress) without the state."""
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with np.load(path) as data:
            return json.loads(data["meta"].tobytes())
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None


def load(path: Path, episodes: int | None = None):
    """A learner that continues where the checkpoint left off (optionally with a new
    episode budget), and the run's counters."""
    meta = read_meta(path)
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an asmq checkpoint ({FORMAT})")
    # a checkpoint from before `learner.step_one` ran with T1 (its default since is
    # asm-bootstrap's task-cost): it resumes as it ran
    meta["config"].get("learner", {}).setdefault("step_one", "t1")
    config = RunConfig.model_validate(meta["config"])
    if episodes is not None:
        config = config.model_copy(update={"episodes": episodes})
    learner = make_learner(config, Dataset.from_dict(meta["dataset"]))
    with np.load(path) as data:
        learner.load_state_arrays({name.removeprefix(LEARNER_PREFIX): data[name]
                                   for name in data.files if name.startswith(LEARNER_PREFIX)})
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
    import zipfile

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


def load_intact(path: Path, episodes: int | None = None):
    """`load` of the checkpoint, or of the previous copy when the newest is damaged;
    (trainer, progress, note) where note says which was used when it was not `path`."""
    try:
        check_intact(path)
        return (*load(path, episodes), None)
    except CheckpointError as first:
        prev = previous_path(path)
        if not prev.is_file():
            raise
        try:
            check_intact(prev)
            trainer, progress = load(prev, episodes)
        except CheckpointError:
            raise first from None
        return trainer, progress, f"{first}; resuming from the previous copy {prev}"
