"""ASMQ: Approximate State Matching Q-learning for a plant-protection UAV (Entropy 2021, 23, 737).

The science lives here and does no I/O beyond reading and writing datasets: configs, the
environment, the oracle, the learners and the metrics. The processes are in `services`.
"""

from asmq.config import PRESETS, ConfigError, RunConfig, build_config, preset
from asmq.dataset import Dataset, Task, generate_dataset
from asmq.env import PlantProtectionEnv, StepOutcome
from asmq.metrics import EpisodeScore, Scorer, score
from asmq.oracle import evaluate, optimal_actions, optimal_steps
from asmq.train import EpisodeResult, LearnerSummary, Trainer, train

__all__ = [
    "PRESETS",
    "ConfigError",
    "Dataset",
    "EpisodeResult",
    "EpisodeScore",
    "LearnerSummary",
    "PlantProtectionEnv",
    "RunConfig",
    "Scorer",
    "StepOutcome",
    "Task",
    "Trainer",
    "build_config",
    "evaluate",
    "generate_dataset",
    "optimal_actions",
    "optimal_steps",
    "preset",
    "score",
    "train",
]
__version__ = "0.1.0"
