"""The compiled tabular learners `q`, `asm` and `asm-bootstrap` (docs/spec.md §4).

One class for the three: the compiled loop (`asmq.fast.run_steps`) takes the learner's
code from the registry (`asmq.learners`), and the history tree and similarity index
(`asmq.tree.LearnerState`) are its whole state. The plain-Python twin, which the tests hold
this one to, is `asmq.reference`.
"""

from __future__ import annotations

import time

import numpy as np

from asmq import fast
from asmq.config import RunConfig
from asmq.dataset import Dataset, generate_dataset
from asmq.env import PlantProtectionEnv
from asmq.fast import EP_FIELDS, NODE, REWARD, STEPS, K, run_steps, scratch_rows
from asmq.learners.base import Learner, LearnerSummary, greedy_seed
from asmq.records import empty_records
from asmq.rng import new_state
from asmq.tree import GROUP_ARRAYS, N_GROUPS, NODE_ARRAYS, LearnerState

# Arrays a checkpoint keeps whole (the rest is cut to the nodes and groups in use).
WHOLE_ARRAYS = ("counters", "marker_chain", "ene_count", "ene_sum", "pos_map", "task_cost")
# ... of which a checkpoint of an earlier version may have none (it stays as new)
ADDED_ARRAYS = ("task_cost",)


def reading_array(learner) -> np.ndarray:
    """The learner's readings and extensions as `run_steps` takes them."""
    return np.array(
        [
            learner.step_two == "all",
            learner.exploration == "per-choice",
            learner.untried == "t2",
            learner.gamma,
            learner.step_cost,
            learner.greedy_task_budget,
            learner.step_one == "task-cost",
        ],
        dtype=np.float64,
    )


class TabularLearner(Learner):
    """`q`, `asm` and `asm-bootstrap`: the compiled loop (`asmq.fast`) and its history tree,
    advanced one episode (or block) at a time."""

    def __init__(self, config: RunConfig, dataset: Dataset | None = None, *, loop_code: int):
        self.config = config
        self.dataset = dataset if dataset is not None else generate_dataset(config)
        # Validates that every task can be done on one charge.
        PlantProtectionEnv(
            self.dataset.tasks,
            self.dataset.battery_actions,
            self.dataset.reserve_actions,
            config.env.max_steps,
        )
        self.world = self.dataset.arrays()
        self.loop_code = loop_code
        self.state = LearnerState(len(self.dataset.tasks), self.dataset.battery_actions)
        self.rng = new_state(config.seed)
        self.episode = 0  # learning episodes finished
        self.ep = np.zeros(len(EP_FIELDS), dtype=np.int64)
        self.greedy = False
        self._episode_rng = self.rng
        self._records = empty_records(config.env.max_steps)
        self._wall = 0.0
        self._open = False
        self._reading = reading_array(config.learner)
        self._scratch, self._q_here = scratch_rows()

    # -- block by block ----------------------------------------------------------------
    def start_episode(self, greedy: bool = False) -> None:
        """Begin a learning episode, or a frozen greedy one (no exploration, no learning)."""
        self.state.ensure_room(*self._episode_growth())
        self.ep[:] = 0
        self.ep[NODE] = 0
        self.greedy = greedy
        self._episode_rng = (
            new_state(greedy_seed(self.config.seed, self.episode)) if greedy else self.rng
        )
        self._wall = 0.0
        self._open = True

    def _episode_growth(self) -> tuple[int, int]:
        """The most nodes and position groups one episode can add to the tree."""
        max_steps = self.config.env.max_steps
        return 2 * max_steps + len(self.world[0]) + 2, max_steps + 1

    def write_ahead(self, episodes: int = 1) -> None:
        nodes, groups = self._episode_growth()
        self.state.write_ahead(episodes * nodes, episodes * groups)

    @property
    def episode_done(self) -> bool:
        finished = self.ep[K] >= len(self.world[0])
        capped = self.ep[STEPS] >= self.config.env.max_steps
        return bool(finished or capped or self.ep[fast.STOPPED])

    def run_block(self, limit: int, out: np.ndarray | None = None) -> np.ndarray:
        """Run at most `limit` more steps of the open episode; return their records (a view
        of `out`, or of an internal buffer that the next call overwrites)."""
        if not self._open:
            raise RuntimeError("start_episode() first")
        out = self._records if out is None else out
        cfg, st = self.config, self.state
        started = time.perf_counter()
        n = run_steps(
            st.tree_arrays(), st.index_arrays(), self.world,
            self.dataset.battery_actions, self.dataset.reserve_actions, cfg.env.max_steps,
            self.loop_code, cfg.learner.similarity == "sampled",
            cfg.learner.match_limit, cfg.learner.alpha, cfg.learner.exploit_at(self.episode),
            self._reading,
            not self.greedy,
            self._episode_rng, self.episode, self.ep, min(limit, len(out)), out,
            self._scratch, self._q_here,
        )  # fmt: skip
        self._wall += time.perf_counter() - started
        return out[:n]

    def prepare(self) -> None:
        """Load the compiled loop (numba's cache; a compilation the first time in an
        environment) with a block of no steps, between episodes."""
        if not self._open:
            self.start_episode(False)
            self.run_block(0)
            self._open = False

    def finish_episode(self) -> LearnerSummary:
        summary = LearnerSummary(
            episode=self.episode,
            greedy=self.greedy,
            total_steps=int(self.ep[STEPS]),
            total_reward=int(self.ep[REWARD]),
            tasks_completed=int(self.ep[K]),
            crashes=int(self.ep[fast.CRASHES]),
            guided_steps=int(self.ep[fast.GUIDED_STEPS]),
            random_steps=int(self.ep[fast.RANDOM_STEPS]),
            history_nodes=self.history_nodes,
            terminated=int(self.ep[K]) == len(self.world[0]),
            wall_seconds=self._wall,
            stopped=bool(self.ep[fast.STOPPED]),
        )
        if not self.greedy:
            self.episode += 1
        self._open = False
        return summary

    @property
    def history_nodes(self) -> int:
        return self.state.n_nodes

    # -- checkpoints ---------------------------------------------------------------------
    def state_arrays(self) -> dict[str, np.ndarray]:
        """The used part of the tree and index arrays, the random stream and the episode."""
        st = self.state
        n_nodes, n_groups = st.n_nodes, int(st.counters[N_GROUPS])
        arrays = {name: getattr(st, name)[:n_nodes] for name in NODE_ARRAYS}
        arrays |= {name: getattr(st, name)[:n_groups] for name in GROUP_ARRAYS}
        arrays |= {name: getattr(st, name) for name in WHOLE_ARRAYS}
        return arrays | {"rng": self.rng, "episode": np.array(self.episode)}

    def load_state_arrays(self, arrays) -> None:
        st = self.state
        n_nodes, n_groups = len(arrays["parent"]), len(arrays["pos_count"])
        st.ensure_room(n_nodes, n_groups)
        for name in NODE_ARRAYS:
            getattr(st, name)[:n_nodes] = arrays[name]
        for name in GROUP_ARRAYS:
            getattr(st, name)[:n_groups] = arrays[name]
        for name in WHOLE_ARRAYS:
            if name in arrays or name not in ADDED_ARRAYS:
                getattr(st, name)[...] = arrays[name]
        self.rng[...] = arrays["rng"]
        self.episode = int(arrays["episode"])
