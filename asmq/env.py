"""The plant-protection world of docs/spec.md §2, in plain Python.

This is the readable statement of the rules. The compiled training loop (`asmq.fast`)
implements the same rules again for speed, and the tests hold the two to the same steps.

The learner's state is the history of its own actions; the physical state (task index,
position relative to the task's base point, sprays done, energy used) is hidden from it and
known only to the evaluator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from asmq.dataset import Task
from asmq.symbols import MARKER

F, B, L, R, P, E = range(6)


class Physical(NamedTuple):
    task_index: int
    y: int
    x: int
    sprays_done: int
    used: int


@dataclass(frozen=True)
class StepOutcome:
    reward: int
    bootstrap: bool
    completed: bool
    crashed: bool
    terminated: bool
    truncated: bool


def is_insufficient(used: int, battery_actions: int, reserve_actions: int) -> bool:
    """Energy is insufficient when what is left is no more than the reserve."""
    return battery_actions - used <= reserve_actions


def physical_step(tasks, state: Physical, action: int, battery_actions: int, reserve_actions: int):
    """Apply one action to a physical state (docs/spec.md §2 steps 1-3 and 5).

    Returns (next_state, reward, bootstrap, completed, crashed). The history is not touched
    here: the environment appends the symbols.
    """
    k, y, x, sprays, used = state
    insufficient = is_insufficient(used, battery_actions, reserve_actions)
    completed = False
    if action == F:
        y += 1
    elif action == B:
        y = max(0, y - 1)
    elif action == R:
        x += 1
    elif action == L:
        x = max(0, x - 1)
    elif action == P:
        task = tasks[k]
        if (y, x) == (task.forward, task.right) and sprays < task.sprays:
            sprays += 1
            completed = sprays == task.sprays
    elif action == E:
        y = x = used = 0
    else:
        raise ValueError(f"unknown action {action!r}; actions are 0..5 (f b l r p e)")
    if action != E:
        used += 1

    if insufficient:
        reward, bootstrap = (0 if action == E else -1), False
    elif completed:
        reward, bootstrap = 1, False
    else:
        reward, bootstrap = 0, True

    if completed:
        k, y, x, sprays = k + 1, 0, 0, 0
    crashed = used >= battery_actions
    if crashed:
        y = x = used = 0
    return Physical(k, y, x, sprays, used), reward, bootstrap, completed, crashed


class PlantProtectionEnv:
    """The paper's environment with docs/spec.md §5's API."""

    def __init__(
        self,
        tasks: list[Task] | tuple[Task, ...],
        battery_actions: int = 180,
        reserve_actions: int = 8,
        max_steps: int = 6000,
    ):
        if not tasks:
            raise ValueError("an environment needs at least one task")
        if not 1 <= reserve_actions < battery_actions:
            raise ValueError(
                f"need 1 <= reserve_actions < battery_actions, got {reserve_actions} and "
                f"{battery_actions}"
            )
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        usable = battery_actions - reserve_actions
        for i, task in enumerate(tasks):
            if task.moves + 1 > usable:
                raise ValueError(
                    f"task {i} needs {task.moves} moves and a spray on one charge, but only "
                    f"{usable} actions are usable"
                )
        self.tasks = tuple(tasks)
        self.battery_actions = battery_actions
        self.reserve_actions = reserve_actions
        self.max_steps = max_steps
        self.reset()

    def reset(self) -> list[int]:
        self.physical = Physical(0, 0, 0, 0, 0)
        self.history: list[int] = []
        self.steps = 0
        self.crashes = 0
        return self.history

    @property
    def insufficient(self) -> bool:
        return is_insufficient(self.physical.used, self.battery_actions, self.reserve_actions)

    @property
    def done(self) -> bool:
        return self.physical.task_index >= len(self.tasks) or self.steps >= self.max_steps

    def step(self, action: int) -> StepOutcome:
        if self.done:
            raise RuntimeError("the episode is over; call reset()")
        nxt, reward, bootstrap, completed, crashed = physical_step(
            self.tasks, self.physical, action, self.battery_actions, self.reserve_actions
        )
        self.history.append(action)
        if completed:
            self.history.append(MARKER)
        if crashed:
            self.history = [MARKER] * nxt.task_index
            self.crashes += 1
        self.physical = nxt
        self.steps += 1
        terminated = nxt.task_index >= len(self.tasks)
        truncated = not terminated and self.steps >= self.max_steps
        return StepOutcome(reward, bootstrap, completed, crashed, terminated, truncated)
