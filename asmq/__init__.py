"""ASMQ: Approximate State Matching Q-learning for a plant-protection UAV (Entropy 2021, 23, 737).

The science lives here and does no I/O beyond reading and writing datasets: configs, the
environment, the oracle, the learners and the metrics. The processes are in
`asmq.services`, the messages in `asmq.schemas`.

Importing `asmq` is cheap: the names below are loaded on first use (so `import asmq.config`
and `asmq --help` load no numba, torch, rerun or matplotlib), and the Gymnasium id
`asmq/PlantProtection-v0` is registered, its class imported only by `gymnasium.make`.

`asmq.open(path)` is a recorded run as tables, for notebooks (docs/notebooks.md): the one
door from here to the services, opened only when it is called.
"""

from __future__ import annotations

import importlib

import gymnasium

__version__ = "0.1.0"
GYM_ENV_ID = "asmq/PlantProtection-v0"

_LAZY = {
    "PRESETS": "asmq.config",
    "ConfigError": "asmq.config",
    "RunConfig": "asmq.config",
    "build_config": "asmq.config",
    "preset": "asmq.config",
    "Dataset": "asmq.dataset",
    "Task": "asmq.dataset",
    "generate_dataset": "asmq.dataset",
    "PlantProtectionEnv": "asmq.env",
    "StepOutcome": "asmq.env",
    "EpisodeScore": "asmq.metrics",
    "Scorer": "asmq.metrics",
    "score": "asmq.metrics",
    "evaluate": "asmq.oracle",
    "optimal_actions": "asmq.oracle",
    "optimal_steps": "asmq.oracle",
    "EpisodeResult": "asmq.learners.base",
    "Learner": "asmq.learners.base",
    "LearnerSummary": "asmq.learners.base",
    "make_learner": "asmq.training",
    "register_learner": "asmq.learners",
    "LearnerSpec": "asmq.learners",
    "train": "asmq.training",
}
__all__ = sorted(_LAZY)


def open(path):
    """A recorded run (`recordings/RUN.mcap`, or any segment of it; every segment is read
    as one) as tables: `.config`, `.dataset`, `.episodes` (an Arrow table, one row per
    finished episode: the learner's summary and the evaluator's score) and
    `.steps(episodes=...)` (one row per step, with E(s, a), read when asked for). Raises
    ValueError, in one line, for a file that is missing, not a recording, or damaged.

    The reading is the services' (`asmq.services.tools.notebook`), imported here, at the
    call, and nowhere else in the science (tests/test_architecture.py holds both)."""
    from asmq.services.tools.notebook import open_run

    return open_run(path)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'asmq' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


if GYM_ENV_ID not in gymnasium.registry:  # a reload must not register twice
    gymnasium.register(id=GYM_ENV_ID, entry_point="asmq.gym:PlantProtectionGymEnv")
