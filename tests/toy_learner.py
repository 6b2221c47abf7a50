"""A learner registered from outside the package, in this one file: the check that a new
learner needs no edit anywhere else.

`toy` learns nothing: it flies straight to each field, sprays until the task is done and
recharges when energy runs low, with a random action now and then, from a SplitMix64
stream seeded by the run's seed (so a resumed run repeats itself exactly); how often is its
one hyperparameter, `learner.toy.explore`, whose model sits here beside its spec. A package would
name `SPEC` as an entry point of the group `asmq.learners`; `ASMQ_PLUGINS=tests.toy_learner`
loads it as an unpackaged module (tests/test_plugins.py does both).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from asmq.config import LearnerSettings
from asmq.dataset import generate_dataset
from asmq.env import PlantProtectionEnv
from asmq.learners import LearnerSpec, register_learner
from asmq.learners.base import Learner, LearnerSummary, greedy_seed
from asmq.records import empty_records
from asmq.rng import below, new_state, random01
from asmq.symbols import MARKER, E, F, P, R
from asmq.tree import child_keys


class ToySettings(LearnerSettings):
    explore: float = Field(0.05, ge=0, le=1, description="probability of a random action")


class ToyLearner(Learner):
    def __init__(self, config, dataset=None):
        self.config = config
        self.dataset = dataset if dataset is not None else generate_dataset(config)
        self.env = PlantProtectionEnv(self.dataset.tasks, self.dataset.battery_actions,
                                      self.dataset.reserve_actions, config.env.max_steps)
        self.rng = new_state(config.seed)
        self.episode = 0
        self._records = empty_records(config.env.max_steps)

    def start_episode(self, greedy: bool = False) -> None:
        self.env.reset()
        self.greedy = greedy
        self._stream = new_state(greedy_seed(self.config.seed, self.episode)) if greedy \
            else self.rng
        self._keys = (0, 0, 0, 0)
        self._reward = self._random = 0

    @property
    def episode_done(self) -> bool:
        return self.env.done

    def _plan(self) -> int:
        env, (k, y, x, _, used) = self.env, self.env.physical
        task = env.tasks[k]
        if env.battery_actions - used <= env.reserve_actions + task.forward + task.right + 1:
            return E
        if y < task.forward:
            return F
        return R if x < task.right else P

    def run_block(self, limit: int, out: np.ndarray | None = None) -> np.ndarray:
        out = self._records if out is None else out
        n = 0
        while n < min(limit, len(out)) and not self.env.done:
            explore = not self.greedy and random01(self._stream) < self.config.learner.toy.explore
            action = int(below(self._stream, 6)) if explore else self._plan()
            r = out[n]
            k, y, x, sprays, used = self.env.physical
            r["episode"], r["step"], r["node"] = self.episode, self.env.steps, -1
            r["history_length"], r["action"], r["random"] = len(self.env.history), action, explore
            (r["energy_key"], r["vertical_key"], r["horizontal_key"],
             r["task_key"]) = self._keys
            r["task"], r["y"], r["x"], r["sprays"], r["used"] = k, y, x, sprays, used
            r["t1"] = r["t2"] = np.nan
            outcome = self.env.step(action)
            r["reward"], r["bootstrap"] = outcome.reward, outcome.bootstrap
            r["completed"], r["crashed"] = outcome.completed, outcome.crashed
            self._keys = child_keys(self._keys, action)
            if outcome.completed:
                self._keys = child_keys(self._keys, MARKER)
            if outcome.crashed:
                self._keys = (0, 0, 0, self.env.physical.task_index)
            self._reward += outcome.reward
            self._random += explore
            n += 1
        return out[:n]

    def finish_episode(self) -> LearnerSummary:
        summary = LearnerSummary(
            episode=self.episode, greedy=self.greedy, total_steps=self.env.steps,
            total_reward=self._reward, tasks_completed=self.env.physical.task_index,
            crashes=self.env.crashes, guided_steps=0, random_steps=self._random,
            history_nodes=0, terminated=self.env.physical.task_index == len(self.env.tasks),
            wall_seconds=0.0)
        if not self.greedy:
            self.episode += 1
        return summary

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {"rng": self.rng.copy(), "episode": np.array(self.episode)}

    def load_state_arrays(self, arrays) -> None:
        self.rng[...] = arrays["rng"]
        self.episode = int(arrays["episode"])


SPEC = register_learner(LearnerSpec("toy", f"{__name__}:ToyLearner",
                                    "flies straight to each field (a test of the registry)",
                                    settings=f"{__name__}:ToySettings"))
