"""DRQN's hyperparameters, beside its registration (`LearnerSpec.settings`) and without torch:
every config that names drqn is validated where torch is not installed, as a study's
planner or a replay of a drqn recording is."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from asmq.config import LearnerSettings


class DRQNConfig(LearnerSettings):
    """The deep-RL baseline's hyperparameters: the run config's `learner.drqn` section.

    A tick is one symbol fed to the LSTM: one per step, one more for a task marker, and the
    markers again after a crash. The replay ratio is 1 / train_every updates per environment
    step (batch * segment / train_every replayed ticks per step). The defaults (8
    environments, an update of 64 segments every 256 steps: 8 replayed ticks per step) were
    chosen by measurement: ~30 k learning steps/s on the paper preset on one core, and a
    learning curve per wall-clock second on the small preset no worse than the others tried
    (docs/core-results.md, "DRQN at the paper's budget"). Before: 1 environment, 16 segments
    every 16 steps (32 ticks per step, ~4 k steps/s).
    """

    envs: int = Field(8, ge=1, le=4096, description="environments stepped together")
    embedding: int = Field(16, ge=1, le=1024, description="symbol embedding size")
    hidden: int = Field(64, ge=1, le=4096, description="LSTM hidden size")
    lr: float = Field(5e-4, gt=0, le=1, description="Adam learning rate")
    batch: int = Field(64, ge=1, le=4096, description="history segments per update")
    segment: int = Field(32, ge=2, le=4096, description="ticks per replayed segment")
    replay_capacity: int = Field(100_000, ge=1, description="replay size in ticks (about steps)")
    learning_starts: int = Field(1000, ge=0, description="ticks stored before the first update")
    train_every: int = Field(256, ge=1, description="one update every N learning steps (of all "
                             "environments together): the replay ratio")
    target_every: int = Field(250, ge=1, description="copy to the target network every N updates")
    device: Literal["auto", "cpu", "cuda"] = Field("cpu", description="auto: CUDA when available")
    threads: int = Field(1, ge=0, le=1024, description="torch CPU threads (0: torch's default)")

    @model_validator(mode="after")
    def _replay_holds_segments(self) -> DRQNConfig:
        if self.replay_capacity // self.envs < 2 * (self.segment + 1):
            raise ValueError(
                f"replay_capacity ({self.replay_capacity}) must hold at least two segments of "
                f"{self.segment} ticks for each of the {self.envs} environments"
            )
        return self
