"""Trainer checkpoints: the learner's whole state, saved atomically, loaded for `--resume`.

Saved between episodes: the tree and index arrays (only the used part), the learner's
random stream, the episode and block counters, and the config and dataset it ran with. A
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
from asmq.train import Trainer
from asmq.tree import GROUP_ARRAYS, N_GROUPS, NODE_ARRAYS

FORMAT = "asmq-checkpoint-1"
WHOLE_ARRAYS = ("counters", "marker_chain", "ene_count", "ene_sum", "pos_map")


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


def save(path: Path, trainer: Trainer, progress: RunProgress) -> Path:
    st = trainer.state
    n_nodes, n_groups = st.n_nodes, int(st.counters[N_GROUPS])
    arrays = {name: getattr(st, name)[:n_nodes] for name in NODE_ARRAYS}
    arrays |= {name: getattr(st, name)[:n_groups] for name in GROUP_ARRAYS}
    arrays |= {name: getattr(st, name) for name in WHOLE_ARRAYS}
    meta = {
        "format": FORMAT,
        "episode": trainer.episode,
        "config": trainer.config.model_dump(mode="json"),
        "dataset": trainer.dataset.to_dict(),
        "progress": progress.__dict__,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, rng=trainer.rng, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
                 **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def load(path: Path, episodes: int | None = None) -> tuple[Trainer, RunProgress]:
    """A trainer that continues where the checkpoint left off (optionally with a new
    episode budget)."""
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = np.load(path)
        meta = json.loads(data["meta"].tobytes())
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an asmq checkpoint")
    config = RunConfig.model_validate(meta["config"])
    if episodes is not None:
        config = config.model_copy(update={"episodes": episodes})
    trainer = Trainer(config, Dataset.from_dict(meta["dataset"]))
    st = trainer.state
    n_nodes = len(data["parent"])
    n_groups = len(data["pos_count"])
    st.ensure_room(n_nodes, n_groups)
    for name in NODE_ARRAYS:
        getattr(st, name)[:n_nodes] = data[name]
    for name in GROUP_ARRAYS:
        getattr(st, name)[:n_groups] = data[name]
    for name in WHOLE_ARRAYS:
        getattr(st, name)[...] = data[name]
    trainer.rng[...] = data["rng"]
    trainer.episode = int(meta["episode"])
    return trainer, RunProgress(**meta["progress"])
