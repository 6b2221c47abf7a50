"""The plain-Python learners: the same rules as `asmq.fast`, written to be read.

Dictionaries instead of arrays, `PlantProtectionEnv` instead of the compiled step, and the
same random stream (`SplitMix64`) drawn in the same order (see `asmq.fast`'s docstring), so
that on identical seeds both produce the same actions, rewards and Q values. Q is stored
rounded to float32, as in the compiled tables. It is slow; the tests use it on small runs
and the benchmark reports how much faster the compiled loop is.
"""

from __future__ import annotations

import numpy as np

from asmq.config import RunConfig
from asmq.dataset import Dataset
from asmq.env import E, PlantProtectionEnv
from asmq.records import STEP_DTYPE
from asmq.rng import SplitMix64
from asmq.symbols import MARKER
from asmq.tree import child_keys


def as_float32(value: float) -> float:
    return float(np.float32(value))


def argmax_ties(values, rng: SplitMix64, n: int = 6) -> int:
    """The argmax of values[:n], ties broken by one draw."""
    best = max(values[:n])
    ties = [a for a in range(n) if values[a] == best]
    return ties[rng.below(len(ties))] if len(ties) > 1 else ties[0]


class ReferenceLearner:
    """`q`, `asm` or `asm-bootstrap` over history states, literally."""

    def __init__(self, config: RunConfig, dataset: Dataset):
        self.config = config
        self.learner = config.learner
        self.env = PlantProtectionEnv(
            dataset.tasks, dataset.battery_actions, dataset.reserve_actions, config.env.max_steps
        )
        self.rng = SplitMix64(config.seed)
        self.children: dict[tuple[int, int], int] = {}
        self.q: list[list[float]] = [[0.0] * 6]
        self.keys: list[tuple[int, int, int, int]] = [(0, 0, 0, 0)]
        self.visited_order: list[int] = []
        self.ene: dict[int, list] = {}  # energy key -> [count, sums of Q]
        self.pos: dict[tuple[int, int, int], list] = {}  # (task, v, h) -> [count, sums of Q+]
        self.markers: list[int] = [0]  # node of k markers
        self.visited: set[int] = set()
        self._visit(0)
        # step_one = task-cost: the fewest actions seen per task key, and the lowest
        # energy key at which an action was punished as insufficient (None: not yet seen)
        self.task_cost: list[int | None] = [None] * len(dataset.tasks)
        self.insufficient_from: int | None = None
        self.decided_by_cost = {False: 0, True: 0}  # step one's answers by task cost: e?

    # -- the tree and the index ------------------------------------------------------
    def _child(self, node: int, symbol: int) -> int:
        if (node, symbol) not in self.children:
            self.children[(node, symbol)] = len(self.q)
            self.q.append([0.0] * 6)
            self.keys.append(child_keys(self.keys[node], symbol))
        return self.children[(node, symbol)]

    def _pos_key(self, node: int) -> tuple[int, int, int]:
        energy, vertical, horizontal, task = self.keys[node]
        return task, vertical, horizontal

    def _visit(self, node: int) -> None:
        if node in self.visited:
            return
        self.visited.add(node)
        self.visited_order.append(node)
        self.ene.setdefault(self.keys[node][0], [0, [0.0] * 6])[0] += 1
        self.pos.setdefault(self._pos_key(node), [0, [0.0] * 6])[0] += 1

    def _known_child(self, node: int, symbol: int) -> int:
        """A greedy episode adds nothing: -1 for a state the tree does not hold."""
        return self.children.get((node, symbol), -1)

    def guided(self, node: int) -> bool:
        return node >= 0 and any(value != 0 for value in self.q[node])

    def temporary_tables(self, keys, rng: SplitMix64):
        """(T1, T2, |S_ene|, |S_pos|) for an unguided state with these keys."""
        energy, vertical, horizontal, task = keys
        if self.learner.similarity == "exact":
            n_ene, ene_sums = self.ene.get(energy, [0, [0.0] * 6])
            n_pos, pos_sums = self.pos.get((task, vertical, horizontal), [0, [0.0] * 6])
            t1 = [v / n_ene for v in ene_sums] if n_ene else [0.0] * 6
            t2 = [v / n_pos for v in pos_sums] if n_pos else [0.0] * 6
            return t1, t2, n_ene, n_pos
        n_visited = len(self.visited_order)
        limit = self.learner.match_limit
        if n_visited <= limit:
            examined = list(self.visited_order)
        else:
            examined = [self.visited_order[rng.below(n_visited)] for _ in range(limit)]
        same_energy = [o for o in examined if self.keys[o][0] == energy]
        same_place = [o for o in examined if self._pos_key(o) == (task, vertical, horizontal)]
        t1, t2 = [0.0] * 6, [0.0] * 6
        for other in same_energy:
            for a in range(6):
                t1[a] += self.q[other][a]
        for other in same_place:
            for a in range(6):
                t2[a] += max(self.q[other][a], 0.0)
        if same_energy:
            t1 = [v / len(same_energy) for v in t1]
        if same_place:
            t2 = [v / len(same_place) for v in t2]
        return t1, t2, len(same_energy), len(same_place)

    def _update(self, node: int, action: int, target: float) -> None:
        old = self.q[node][action]
        new = as_float32(old + self.learner.alpha * (target - old))
        self.q[node][action] = new
        if new != old:
            self.ene[self.keys[node][0]][1][action] += new - old
            self.pos[self._pos_key(node)][1][action] += max(new, 0.0) - max(old, 0.0)

    # -- choosing -------------------------------------------------------------------------
    def _values(self, node: int, t2) -> list[float]:
        """Q(s, .), with asm-bootstrap's `untried = t2` an action whose Q is 0 valued by T2."""
        q_here = self.q[node] if node >= 0 else [0.0] * 6
        if not self._untried_t2:
            return list(q_here)
        return [q if q != 0 else t for q, t in zip(q_here, t2)]

    def _explores(self, learn: bool, rng: SplitMix64) -> bool:
        return learn and rng.random() >= self._exploit

    @property
    def _plans(self) -> bool:
        return self.learner.algo == "asm-bootstrap" and self.learner.step_one == "task-cost"

    def _recharge_plan(self, task: int, energy: int) -> bool | None:
        """At a task's base point: is e needed? True when the energy key plus the task's
        fewest actions seen would reach the energy punished as insufficient; None while
        either is unknown (then T1 decides)."""
        cost = self.task_cost[task]
        if cost is None or self.insufficient_from is None:
            return None
        return energy + cost > self.insufficient_from

    def _learn_task_cost(self, task: int, energy: int, start: int | None, out) -> None:
        """What `_recharge_plan` knows, from one step of a learning episode (energy key
        before it; `start`: at the task's base point)."""
        if out.completed and start is not None:
            cost = energy + 1 - start
            if self.task_cost[task] is None or cost < self.task_cost[task]:
                self.task_cost[task] = cost
        if out.reward < 0 and (self.insufficient_from is None or energy < self.insufficient_from):
            self.insufficient_from = energy

    def _step_one(self, plan: bool | None, t1, rng: SplitMix64) -> int:
        """Line 13's answer: e, or another action (step two picks which)."""
        if plan is None:
            return argmax_ties(t1, rng)
        return E if plan else 0

    def _choose(self, values, tabled: bool, t1, t2, learn: bool, rng: SplitMix64,
                plan: bool | None = None):
        """(action, explored): Algorithm 4's lines 8-19 under the learner's readings
        (`plan`: step one's answer by the task's cost, None to ask T1)."""
        two = 6 if self.learner.step_two == "all" else 5
        if not tabled:  # line 9 (and the whole of `q`)
            if self._explores(learn, rng):
                return rng.below(6), True
            return argmax_ties(values, rng), False
        if self.learner.exploration == "per-step":
            if self._explores(learn, rng):
                return rng.below(6), True
            action = self._step_one(plan, t1, rng)
            return (action if action == E else argmax_ties(t2, rng, two)), False
        explored = self._explores(learn, rng)  # line 13: is e needed?
        action = rng.below(6) if explored else self._step_one(plan, t1, rng)
        if action != E:  # line 17
            second = self._explores(learn, rng)
            action = rng.below(two) if second else argmax_ties(t2, rng, two)
            explored = explored or second
        return action, explored

    @property
    def _untried_t2(self) -> bool:
        return self.learner.algo == "asm-bootstrap" and self.learner.untried == "t2"

    def _next_value(self, node: int, keys, rng: SplitMix64) -> float:
        """max Q(s') for the target; asm-bootstrap reads T2 where s' has no information."""
        if self.learner.algo == "asm-bootstrap" and (self._untried_t2 or not self.guided(node)):
            t2 = self.temporary_tables(keys, rng)[1]
            return max(self._values(node, t2) if self.guided(node) else t2)
        return max(self.q[node])

    # -- one episode -------------------------------------------------------------------
    def run_episode(self, episode: int, greedy_rng: SplitMix64 | None = None) -> np.ndarray:
        """A learning episode, or with `greedy_rng` a frozen greedy one (see `asmq.fast`)."""
        learn = greedy_rng is None
        self._exploit = self.learner.exploit_at(episode)  # docs/spec.md §4's schedule, per episode
        env, rng, algo = self.env, (self.rng if learn else greedy_rng), self.learner.algo
        budget = self.learner.greedy_task_budget
        env.reset()
        node, keys = 0, (0, 0, 0, 0)
        rows = []
        task_steps = 0
        task_start: int | None = 0  # the energy key at the task's base point
        while not env.done:
            if not learn and budget and task_steps >= budget:
                break
            guided = self.guided(node)
            q_here = self.q[node] if node >= 0 else [0.0] * 6
            tabled = algo != "q" and not guided
            shown = tabled or (guided and self._untried_t2)
            t1 = t2 = [float("nan")] * 6
            n_ene = n_pos = 0
            if shown:
                t1, t2, n_ene, n_pos = self.temporary_tables(keys, rng)
            values = self._values(node, t2) if guided else list(q_here)
            plan = None
            if self._plans and tabled and keys[0] == task_start:
                plan = self._recharge_plan(keys[3], keys[0])
                if plan is not None:
                    self.decided_by_cost[plan] += 1
            action, explore = self._choose(values, tabled, t1, t2, learn, rng, plan)
            before = env.physical
            row = dict(
                episode=episode,
                step=env.steps,
                node=node,
                history_length=len(env.history),
                action=action,
                random=explore,
                guided=guided,
                energy_key=keys[0],
                vertical_key=keys[1],
                horizontal_key=keys[2],
                task_key=keys[3],
                task=before.task_index,
                y=before.y,
                x=before.x,
                sprays=before.sprays_done,
                used=before.used,
                q=list(q_here),
                t1=t1,
                t2=t2,
                ene_size=n_ene,
                pos_size=n_pos,
            )
            out = env.step(action)
            row.update(
                reward=out.reward,
                bootstrap=out.bootstrap,
                completed=out.completed,
                crashed=out.crashed,
            )
            rows.append(row)
            if self._plans:
                if learn:
                    self._learn_task_cost(keys[3], keys[0], task_start, out)
                task_start = next_task_start(keys[0], task_start, action, out)

            follow = self._child if learn else self._known_child
            nxt, keys = follow(node, action), child_keys(keys, action)
            if out.completed:
                nxt, keys = follow(nxt, MARKER), child_keys(keys, MARKER)
            if out.crashed:
                k = env.physical.task_index
                while learn and len(self.markers) <= k:
                    self.markers.append(self._child(self.markers[-1], MARKER))
                nxt = self.markers[k] if k < len(self.markers) else -1
                keys = (0, 0, 0, k)
            node = nxt
            task_steps = 0 if out.completed else task_steps + 1
            if not learn:
                continue
            self._visit(nxt)

            target = float(out.reward) - self.learner.step_cost
            if out.bootstrap:
                target += self.learner.gamma * self._next_value(nxt, keys, rng)
            self._update(row["node"], action, target)
        return rows_to_records(rows)


def next_task_start(energy: int, start: int | None, action: int, out) -> int | None:
    """The energy key at the task's base point after this step (energy key before it):
    the next task's base point on a completion, a recharge taken at the base point, None
    once the task was broken off (a recharge elsewhere, a crash)."""
    if out.crashed:
        return 0 if out.completed else None
    if out.completed:
        return energy + 1
    if action == E:
        return 0 if energy == start else None
    return start


def rows_to_records(rows: list[dict]) -> np.ndarray:
    records = np.zeros(len(rows), dtype=STEP_DTYPE)
    for i, row in enumerate(rows):
        for name, value in row.items():
            records[i][name] = value
    return records
