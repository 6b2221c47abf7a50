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
    config = RunConfig.model_validate(meta["config"])
    if episodes is not None:
        config = config.model_copy(update={"episodes": episodes})
    learner = make_learner(config, Dataset.from_dict(meta["dataset"]))
    with np.load(path) as data:
        learner.load_state_arrays({name.removeprefix(LEARNER_PREFIX): data[name]
                                   for name in data.files if name.startswith(LEARNER_PREFIX)})
    return learner, RunProgress(**meta["progress"])
