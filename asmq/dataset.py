"""Tasks and datasets (docs/spec.md §1): what the UAV must do, generated from one seed, kept as a file.

A task is a field `forward` moves ahead and `right` moves to the right of its base point,
needing `sprays` spray actions. A dataset is the task list plus the figures it came from, so
a recording or a results file can say exactly what world it was made in.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from asmq.config import FarmSpec, RunConfig, UAVSpec

DATASET_FORMAT = "asmq-dataset"
DATASET_VERSION = 1


class DatasetError(ValueError):
    """A dataset file that cannot be used, worded as one line."""


@dataclass(frozen=True)
class Task:
    """One plant-protection job: where its field lies from its base point and how much spray."""

    forward: int
    right: int
    sprays: int
    distance_m: float = 0.0
    area_m2: float = 0.0
    theta: float = 0.0

    def __post_init__(self):
        if self.forward < 0 or self.right < 0:
            raise ValueError(
                f"task moves must be >= 0, got forward={self.forward}, right={self.right}"
            )
        if self.forward + self.right < 1:
            raise ValueError("a task's field must be at least one move from its base point")
        if self.sprays < 1:
            raise ValueError(f"a task needs at least one spray, got {self.sprays}")

    @property
    def moves(self) -> int:
        """Moves from the base point to the field."""
        return self.forward + self.right


@dataclass(frozen=True)
class Dataset:
    tasks: tuple[Task, ...]
    uav: UAVSpec
    farm: FarmSpec
    seed: int

    @property
    def battery_actions(self) -> int:
        return self.uav.battery_actions

    @property
    def reserve_actions(self) -> int:
        return self.uav.reserve_actions

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """forward, right, sprays as int64 arrays, for the compiled code."""
        return task_arrays(self.tasks)

    def to_dict(self) -> dict:
        return {
            "format": DATASET_FORMAT,
            "version": DATASET_VERSION,
            "seed": self.seed,
            "uav": self.uav.model_dump(),
            "farm": self.farm.model_dump(),
            "tasks": [asdict(t) for t in self.tasks],
        }

    @classmethod
    def from_dict(cls, data: dict) -> Dataset:
        if not isinstance(data, dict) or data.get("format") != DATASET_FORMAT:
            raise DatasetError("not an asmq dataset (missing format: asmq-dataset)")
        if data.get("version") != DATASET_VERSION:
            raise DatasetError(f"unsupported dataset version {data.get('version')!r}")
        try:
            tasks = tuple(Task(**t) for t in data["tasks"])
            return cls(
                tasks=tasks,
                uav=UAVSpec.model_validate(data["uav"]),
                farm=FarmSpec.model_validate(data["farm"]),
                seed=int(data["seed"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0]
            raise DatasetError(f"invalid dataset: {first}") from None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"dataset file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(f"dataset file is not valid JSON: {path}: {exc}") from None
        except RecursionError:
            raise DatasetError(f"dataset file {path} is nested too deep for a dataset") from None
        return cls.from_dict(data)


def task_arrays(tasks) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    forward = np.array([t.forward for t in tasks], dtype=np.int64)
    right = np.array([t.right for t in tasks], dtype=np.int64)
    sprays = np.array([t.sprays for t in tasks], dtype=np.int64)
    return forward, right, sprays


def generate_tasks(farm: FarmSpec, uav: UAVSpec, seed: int) -> tuple[Task, ...]:
    """docs/spec.md §1: distance, area and heading drawn per task from one seeded generator."""
    rng = np.random.default_rng(seed)
    step = uav.move_length_m
    tasks = []
    for _ in range(farm.tasks):
        distance = float(rng.uniform(farm.distance_min_m, farm.distance_max_m))
        area = float(rng.uniform(farm.area_min_m2, farm.area_max_m2))
        theta = float(rng.uniform(0.0, math.pi / 2)) if farm.layout == "2d" else 0.0
        forward = math.ceil(distance * math.cos(theta) / step - 1e-9)
        right = math.ceil(distance * math.sin(theta) / step - 1e-9)
        if forward == 0 and right == 0:
            forward = 1
        sprays = math.ceil(area / uav.spray_area_m2 - 1e-9)
        tasks.append(Task(forward, right, sprays, distance, area, theta))
    return tuple(tasks)


def generate_dataset(config: RunConfig) -> Dataset:
    tasks = generate_tasks(config.farm, config.uav, config.dataset_seed)
    return Dataset(tasks=tasks, uav=config.uav, farm=config.farm, seed=config.dataset_seed)
