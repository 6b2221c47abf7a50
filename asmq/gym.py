"""A Gymnasium face for the plant-protection world (docs/spec.md §5), so outside agents can use it.

The rules are those of `asmq.env.PlantProtectionEnv`, which this wraps rather than restates.
As in the paper, the agent sees only the history of its own actions (symbols 0..6, oldest
first); the physical state and the oracle's verdict go into `info`, and only when asked
for, so a learner cannot read what it is not meant to know by accident.

The observation space is `Sequence(Discrete(7), stack=True)`: the history has no fixed
length (it grows by one or two symbols a step and shrinks to the markers on a crash), and
Gymnasium's checker accepts a stacked sequence, so no padding is needed. An observation is
a 1-D int64 array.

`import asmq` registers it as `asmq/PlantProtection-v0` (`asmq.GYM_ENV_ID`).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from asmq import GYM_ENV_ID
from asmq.config import RunConfig, build_config
from asmq.dataset import Dataset, generate_dataset
from asmq.env import PlantProtectionEnv
from asmq.oracle import OracleTables
from asmq.symbols import ACTIONS, MARKER

ENV_ID = GYM_ENV_ID


class PlantProtectionGymEnv(gymnasium.Env):
    """`PlantProtectionEnv` behind the `gymnasium.Env` API.

    `info` always holds `bootstrap`, `completed` and `crashed` (all False after a reset).
    With `with_physical`, it also holds `physical` (task_index, y, x, sprays_done, used).
    With `with_evaluation`, it holds `optimal_actions` (Π* of the state now) and, after a
    step, `score` (E(s, a) of the action just taken, judged in the state before it).
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self,
        config: RunConfig | None = None,
        dataset: Dataset | None = None,
        with_physical: bool = False,
        with_evaluation: bool = False,
        render_mode: str | None = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        config = config if config is not None else build_config("paper")
        dataset = dataset if dataset is not None else generate_dataset(config)
        self.config = config
        self.dataset = dataset
        self.with_physical = with_physical
        self.with_evaluation = with_evaluation
        self.render_mode = render_mode
        self.world = PlantProtectionEnv(
            tasks=dataset.tasks,
            battery_actions=dataset.battery_actions,
            reserve_actions=dataset.reserve_actions,
            max_steps=config.env.max_steps,
        )
        # The oracle's tables cost O(tasks x sprays x battery): build them once, not per step.
        self.oracle = (
            OracleTables(dataset.tasks, dataset.battery_actions, dataset.reserve_actions)
            if with_evaluation
            else None
        )
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = spaces.Sequence(spaces.Discrete(MARKER + 1), stack=True)

    def _observation(self) -> np.ndarray:
        # A fresh array each time, so a caller keeping an observation never sees it change.
        return np.array(self.world.history, dtype=np.int64)

    def _info(self, bootstrap: bool, completed: bool, crashed: bool) -> dict:
        info = {"bootstrap": bootstrap, "completed": completed, "crashed": crashed}
        if self.with_physical:
            info["physical"] = self.world.physical
        if self.oracle is not None:
            info["optimal_actions"] = self.oracle.optimal_actions(self.world.physical)
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start again from the first task; the world is deterministic, so `seed` only
        seeds `self.np_random` (for agents that draw from it)."""
        super().reset(seed=seed)
        self.world.reset()
        return self._observation(), self._info(False, False, False)

    def step(self, action):
        action = int(action)
        before = self.world.physical
        out = self.world.step(action)
        info = self._info(out.bootstrap, out.completed, out.crashed)
        if self.oracle is not None:
            info["score"] = self.oracle.evaluate(before, action)
        return self._observation(), out.reward, out.terminated, out.truncated, info

    def render(self) -> str | None:
        """One line of the hidden physical state, for people watching an episode."""
        if self.render_mode != "ansi":
            return None
        k, y, x, sprays, used = self.world.physical
        tasks = self.world.tasks
        where = (
            f"task {k + 1}/{len(tasks)} sprays {sprays}/{tasks[k].sprays}"
            if k < len(tasks)
            else f"all {len(tasks)} tasks done"
        )
        return (
            f"step {self.world.steps}: {where}, at y={y} x={x}, "
            f"energy {used}/{self.world.battery_actions}, crashes {self.world.crashes}"
        )

