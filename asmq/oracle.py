"""The exact oracle of docs/spec.md §3: C* (fewest actions to finish), Π* (optimal actions), E(s, a).

Why it is small: within a task only three things matter, the Manhattan distance d to the
field, the sprays still needed s and the energy used u. Moving away from the field or
spraying off it never helps, and `e` from anywhere lands on the same state (the base point,
u = 0), so from any state a plan either recharges now or flies straight to the field:

    C*(d, s, u) = min(1 + X[s], d + L[s](u + d))     (the second only if u + d <= T)

where T = battery - reserve (non-e actions need u < T), L[s](u) is the cost at the field and
X[s] the cost from a fresh battery at the base point. L, X and W (the cost at the start of
a task) are filled backwards from the last task in O(tasks x sprays x battery).

`tests/test_oracle.py` checks all of it against a breadth-first search over the real step
rule on many small random instances.

Scoring runs at the learner's speed: `score_block` scores a whole block of steps in one
compiled call, about 20-40 ns a step (`score_steps`, its readable twin built from `c_star`
and `kernels.step_physical`, costs 0.5 µs a step, and the tests hold the two equal on every
step). The difference is numba, not arithmetic: every call of a compiled helper that takes
arrays (`c_star(at_field, ...)`, `step_physical(forward, ...)`) increments and decrements
each array's reference count, and that churn, not the O(1) lookups, was the cost of a step.
So `score_block` calls no helper with array arguments: it reads the task's figures once and
writes out the step rule and the C* lookup on scalars. A training loop needs less than the
evaluator (no Π* masks, only E and its totals): `score_taken` makes two lookups a step and
counts the steps per task in the same pass.
"""

from __future__ import annotations

import numba
import numpy as np

from asmq.dataset import task_arrays
from asmq.env import E, Physical, is_insufficient, physical_step
from asmq.kernels import step_physical

INF = 1 << 40
IMPOSSIBLE_SCORE = -50
WRONG_SCORE = -1
OPTIMAL_SCORE = 1


class OracleTables:
    """The per-dataset tables behind C*; build once, query in O(1)."""

    def __init__(self, tasks, battery_actions: int, reserve_actions: int):
        self.tasks = tuple(tasks)
        self.battery = int(battery_actions)
        self.reserve = int(reserve_actions)
        self.forward, self.right, self.need = task_arrays(self.tasks)
        self.at_field, self.fresh = build_tables(
            self.forward, self.right, self.need, self.battery, self.reserve
        )

    def optimal_steps(self, physical) -> int:
        k, y, x, sprays, used = physical
        value = c_star(
            self.at_field,
            self.fresh,
            self.forward,
            self.right,
            self.need,
            self.battery - self.reserve,
            k,
            y,
            x,
            sprays,
            used,
        )
        if value >= INF:
            raise ValueError(f"no plan completes the tasks from {tuple(physical)}")
        return int(value)

    def optimal_actions(self, physical) -> set[int]:
        physical = Physical(*physical)
        if physical.task_index >= len(self.tasks):
            return set()
        here = self.optimal_steps(physical)
        best = set()
        for action in range(6):
            if action != E and is_insufficient(physical.used, self.battery, self.reserve):
                continue
            nxt, *_ = physical_step(self.tasks, physical, action, self.battery, self.reserve)
            if 1 + self.optimal_steps(nxt) == here:
                best.add(action)
        return best

    def evaluate(self, physical, action: int) -> int:
        """E(s, a) of docs/spec.md §3."""
        if action in self.optimal_actions(physical):
            return OPTIMAL_SCORE
        if action != E and is_insufficient(physical[4], self.battery, self.reserve):
            return IMPOSSIBLE_SCORE
        return WRONG_SCORE


def optimal_steps(tasks, physical, battery_actions: int = 180, reserve_actions: int = 8) -> int:
    """C*: the fewest actions that complete every remaining task from `physical`."""
    return OracleTables(tasks, battery_actions, reserve_actions).optimal_steps(physical)


def optimal_actions(tasks, physical, battery_actions: int = 180, reserve_actions: int = 8):
    """Π*: every action after which the plan can still finish in C* - 1 more actions."""
    return OracleTables(tasks, battery_actions, reserve_actions).optimal_actions(physical)


def evaluate(tasks, physical, action, battery_actions: int = 180, reserve_actions: int = 8):
    """E(s, a): +1 optimal, -50 a non-e action on insufficient energy, -1 otherwise."""
    return OracleTables(tasks, battery_actions, reserve_actions).evaluate(physical, action)


def build_tables(forward, right, need, battery: int, reserve: int):
    """at_field[k, s, u]: cost at task k's field with s sprays to go and u used;
    fresh[k, s]: cost from task k's base point on a fresh battery with s sprays to go."""
    n_tasks = len(forward)
    top = battery - reserve  # non-e actions need u < top
    width = battery + 2
    at_field = np.full((n_tasks, int(need.max()) + 1, width), INF, dtype=np.int64)
    fresh = np.full((n_tasks, int(need.max()) + 1), INF, dtype=np.int64)
    u = np.arange(width)
    next_start = np.zeros(width + 1, dtype=np.int64)  # after the last task: nothing to do
    for k in range(n_tasks - 1, -1, -1):
        moves = int(forward[k] + right[k])
        for s in range(1, int(need[k]) + 1):
            after = at_field[k, s - 1] if s > 1 else next_start[:width]
            after_shift = np.append(after[1:], INF)  # after(u + 1)
            if moves < top:
                fresh[k, s] = min(INF, moves + 1 + after[moves + 1])
            spray = np.where(u < top, 1 + after_shift, INF)
            at_field[k, s] = np.minimum(np.minimum(spray, 1 + fresh[k, s]), INF)
        s = int(need[k])
        reach = np.full(width + 1, INF, dtype=np.int64)
        ok = np.arange(width + 1) + moves <= top
        idx = np.nonzero(ok)[0]
        reach[idx] = moves + at_field[k, s, idx + moves]
        next_start = np.minimum(np.minimum(reach, 1 + fresh[k, s]), INF)
    return at_field, fresh


@numba.njit(cache=True, inline="always")
def c_star(at_field, fresh, forward, right, need, top, k, y, x, sprays, used):
    if k >= len(forward):
        return 0
    s = need[k] - sprays
    d = abs(y - forward[k]) + abs(x - right[k])
    best = 1 + fresh[k, s]
    if used + d <= top:
        straight = d + at_field[k, s, used + d]
        if straight < best:
            best = straight
    return min(best, INF)


@numba.njit(cache=True)
def score_steps(at_field, fresh, forward, right, need, battery, reserve, k, y, x, sp, used, act):
    """E(s, a), the Π* bitmask and C* for every step of arrays of physical states."""
    n = len(act)
    top = battery - reserve
    scores = np.empty(n, dtype=np.int16)
    optimal = np.empty(n, dtype=np.uint8)
    remaining = np.empty(n, dtype=np.int64)
    for i in range(n):
        here = c_star(at_field, fresh, forward, right, need, top, k[i], y[i], x[i], sp[i], used[i])
        remaining[i] = here
        insufficient = battery - used[i] <= reserve
        mask = 0
        if k[i] < len(forward):
            for a in range(6):
                if insufficient and a != 5:
                    continue
                nk, ny, nx, ns, nu, _, _, _, _ = step_physical(
                    forward, right, need, battery, reserve, k[i], y[i], x[i], sp[i], used[i], a
                )
                if (
                    1 + c_star(at_field, fresh, forward, right, need, top, nk, ny, nx, ns, nu)
                    == here
                ):
                    mask |= 1 << a
        optimal[i] = mask
        if mask & (1 << act[i]):
            scores[i] = OPTIMAL_SCORE
        elif insufficient and act[i] != 5:
            scores[i] = IMPOSSIBLE_SCORE
        else:
            scores[i] = WRONG_SCORE
    return scores, optimal, remaining


@numba.njit(cache=True, inline="always")
def _after(forward_k, right_k, need_k, battery, k, y, x, sprays, used, action):
    """The physical state after `action` (docs/spec.md §2, as `kernels.step_physical`), on the
    task's scalars, so no array reference is taken per call."""
    if action == 0:
        y += 1
    elif action == 1:
        if y > 0:
            y -= 1
    elif action == 2:
        if x > 0:
            x -= 1
    elif action == 3:
        x += 1
    elif action == 4:
        if y == forward_k and x == right_k and sprays < need_k:
            sprays += 1
            if sprays == need_k:
                k += 1
                y = 0
                x = 0
                sprays = 0
    else:
        y = 0
        x = 0
        used = 0
    if action != 5:
        used += 1
    if used >= battery:
        y = 0
        x = 0
        used = 0
    return k, y, x, sprays, used


@numba.njit(cache=True, inline="always")
def impossible(need, battery, reach, last_task, k, y, x, sprays, used, action) -> bool:
    """No step of this world starts in this state or takes this action: a task past
    `last_task` (len(need) - 1 for a step record; the scorer also takes len(need), every
    task done), sprays not short of the task's need, energy used not short of the battery,
    a position off 0..reach, an action that is not one of the six."""
    if k < 0 or k > last_task or y < 0 or x < 0 or y > reach or x > reach:
        return True
    if sprays < 0 or used < 0 or used >= battery or action < 0 or action > 5:
        return True
    return k < len(need) and sprays >= need[k]


@numba.njit(cache=True, inline="always")
def step_state(i, k, y, x, sprays, used, action):
    """Step i's (task, y, x, sprays, used, action) as int64: the columns come as they are
    (strided int16 and int8 views of step records), read once each."""
    return (np.int64(k[i]), np.int64(y[i]), np.int64(x[i]), np.int64(sprays[i]),
            np.int64(used[i]), np.int64(action[i]))


@numba.njit(cache=True)
def first_impossible(need, battery, reach, last_task, k, y, x, sprays, used, action):
    """The first step of these columns that `impossible` rules out, or -1."""
    for i in range(len(action)):
        k0, y0, x0, s0, u0, a = step_state(i, k, y, x, sprays, used, action)
        if impossible(need, battery, reach, last_task, k0, y0, x0, s0, u0, a):
            return i
    return -1


@numba.njit(cache=True, _nrt=False)  # no reference counting: c_star's array arguments
def score_block(at_field, fresh, forward, right, need, battery, reserve, k, y, x, sp, used,
                act, scores, optimal, remaining):
    """`score_steps` into preallocated outputs (int16 E, uint8 Π* mask, int64 C*), at
    the learner's speed: the seven C* lookups of a step, the state's and its six
    successors' (`c_star` each, the four moves' from one row of the tables when they do
    not end the charge: `_move_mask`). Returns -1, or the first step
    whose state or action no step of this world can have (nothing is scored from it on:
    the lookups would leave the tables)."""
    n = len(act)
    n_tasks = len(forward)
    top = battery - reserve
    for i in range(n):
        k0, y0, x0, s0, u0, taken = step_state(i, k, y, x, sp, used, act)
        if impossible(need, battery, INF, n_tasks, k0, y0, x0, s0, u0, taken):
            return i
        insufficient = battery - u0 <= reserve
        here = np.int64(0)
        mask = 0
        if k0 < n_tasks:
            f0 = np.int64(forward[k0])
            r0 = np.int64(right[k0])
            n0 = np.int64(need[k0])
            here = c_star(at_field, fresh, forward, right, need, top, k0, y0, x0, s0, u0)
            first = 0  # the actions whose successor `_after` makes, from this one on
            if insufficient:
                first = 5  # only e is allowed
            elif u0 + 1 < battery:  # the four moves stay on task k0's row of the tables
                mask = _move_mask(at_field[k0, n0 - s0], fresh[k0, n0 - s0], top, y0, x0,
                                  f0, r0, u0 + 1, here)
                first = 4
            for a in range(first, 6):
                ck, cy, cx, cs, cu = _after(f0, r0, n0, battery, k0, y0, x0, s0, u0, a)
                value = c_star(at_field, fresh, forward, right, need, top, ck, cy, cx, cs, cu)
                mask |= np.int64(1 + value == here) << a
        remaining[i] = here
        optimal[i] = mask
        scores[i] = step_score(mask & (1 << taken) != 0, insufficient, taken)
    return -1


@numba.njit(cache=True, inline="always")
def _move_mask(row, fresh_here, top, y, x, forward_k, right_k, used, here):
    """Π*'s bits among the moves f, b, l, r (0 to 3) from (y, x) when none of them ends
    the charge (`used`: the energy used after the move): each successor's C* is
    `c_star` on the same task and sprays, so one table row (`row`: at_field[k, s]) and
    one fresh-start value serve the four, and each distance follows from this one's.
    A third less time per step than four `c_star` calls."""
    base = min(1 + fresh_here, INF)
    dy, dx = abs(y - forward_k), abs(x - right_k)
    mask = 0
    for a in range(4):
        if a == 0:
            d = abs(y + 1 - forward_k) + dx
        elif a == 1:
            d = (abs(y - 1 - forward_k) if y > 0 else dy) + dx
        elif a == 2:
            d = dy + (abs(x - 1 - right_k) if x > 0 else dx)
        else:
            d = dy + abs(x + 1 - right_k)
        value = base
        if used + d <= top:
            value = min(value, d + row[used + d])
        mask |= np.int64(1 + value == here) << a
    return mask


@numba.njit(cache=True, inline="always")
def step_score(optimal: bool, insufficient: bool, action: int) -> int:
    """E(s, a) of docs/spec.md §3, from whether a is in Π*(s)."""
    if optimal:
        return OPTIMAL_SCORE
    if insufficient and action != 5:
        return IMPOSSIBLE_SCORE
    return WRONG_SCORE


@numba.njit(cache=True, _nrt=False, nogil=True)  # as score_block; and run beside the loop
def score_taken(at_field, fresh, forward, right, need, battery, reserve, k, y, x, sp, used,
                act, completed, crashed, scores, counts):
    """What a training loop needs of an episode, in one pass over its steps: E(s, a)
    into `scores` from two C* lookups a step (the state's, and the one after the action
    taken: one less means optimal), and the steps per task added into `counts`. Returns
    (the first step no step of this world can have, or -1; the total of E; tasks
    completed; crashes): two lookups where score_block makes up to seven, and no second
    pass for the tally."""
    n_tasks = len(forward)
    top = battery - reserve
    total = 0
    done = 0
    crashes = 0
    for i in range(len(act)):
        k0, y0, x0, s0, u0, a = step_state(i, k, y, x, sp, used, act)
        if impossible(need, battery, INF, n_tasks, k0, y0, x0, s0, u0, a):
            return i, total, done, crashes
        insufficient = battery - u0 <= reserve
        optimal = False
        if k0 < n_tasks:
            counts[k0] += 1
            if not (insufficient and a != 5):  # (else no action but e is in Π*)
                here = c_star(at_field, fresh, forward, right, need, top, k0, y0, x0, s0, u0)
                ck, cy, cx, cs, cu = _after(np.int64(forward[k0]), np.int64(right[k0]),
                                            np.int64(need[k0]), battery, k0, y0, x0, s0, u0,
                                            a)
                optimal = 1 + c_star(at_field, fresh, forward, right, need, top, ck, cy, cx,
                                     cs, cu) == here
        scores[i] = step_score(optimal, insufficient, a)
        total += scores[i]
        done += completed[i] != 0
        crashes += crashed[i] != 0
    return -1, total, done, crashes


@numba.njit(cache=True)
def tally_tasks(task, completed, crashed, counts):
    """One pass over an episode's columns (strided record fields as they come): steps per
    task index into `counts`; returns (tasks completed, crashes)."""
    done = 0
    crashes = 0
    for i in range(len(task)):
        if 0 <= task[i] < len(counts):  # (a step past the last task counts for none)
            counts[task[i]] += 1
        done += completed[i] != 0
        crashes += crashed[i] != 0
    return done, crashes
