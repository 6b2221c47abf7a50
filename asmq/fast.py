"""The compiled hot loop: environment and learner together, one episode per call.

Rules: docs/spec.md §2 (through `asmq.kernels.step_physical`) and §4. The plain-Python twin is
`asmq.reference`; `tests/test_learners.py` and `tests/test_readings.py` hold the two to
the same actions, rewards and Q values, step for step, on identical seeds.

The loop runs in blocks: `run_steps` advances the episode held in `ep` by at most `limit`
steps and returns, so the trainer can publish a block at a time (at most `BLOCK_STEPS`,
16,384, in `services/processes/trainer.py`).

The learner's flags (`LearnerConfig`, docs/spec.md §4): `step_two_all` (step two chooses among all
six actions, Algorithm 4's line 16 read literally; otherwise among f, b, l, r, p),
`per_choice` (epsilon-greedy at each of lines 9, 13 and 17; otherwise one draw per step),
and asm-bootstrap's extensions `untried_t2` (an action of a guided state whose Q is still 0
is valued by T2), `gamma` and `step_cost` (target = r - step_cost + gamma max Q(s')), and
`step_one = task-cost` (at a task's base point, step one answers "is e needed?" from the
fewest actions the task has been seen to take and the lowest energy key an action was
punished at as insufficient, both learned from the history and its rewards; T1 answers
while either is unknown: `recharge_plan`).

The order of random draws in a step, which both implementations follow ("u" is one uniform
draw, "explore" means u >= exploit, "pick n" one draw among n choices, "tie" one draw only
when an argmax has several maxima):
1. the temporary tables T1, T2, when the learner matches states and s is not guided, or s is
   guided and `untried_t2` is on (sampled mode draws `match_limit` past states);
2. the choice. Greedy episodes make no u draw and never explore. Learning episodes:
   - s guided, or `q`: u; explore -> pick 6, else tie over Q(s) (with `untried_t2`: Q,
     and T2 where Q = 0). Both readings agree here.
   - s not guided, per step: u; explore -> pick 6 and done; else tie over T1, and if that
     is not e, tie over T2 (over five actions with not-e, six with all).
   - s not guided, per choice: u; explore -> pick 6, else tie over T1 (step one). If that
     is not e: u again; explore -> pick 5 (not-e) or 6 (all), else tie over T2 (step two).
   - Where `step_one = task-cost` answers step one, its "tie over T1" makes no draw.
   The step's `random` flag says that some choice in it explored.
3. learning episodes of asm-bootstrap only, when the step bootstraps: T2(s') for an
   unguided next state, or for a guided one with `untried_t2` (sampled mode draws again).

`exploit`, the probability of the greedy choice, is the episode's own: the caller reads it
from `LearnerConfig.exploit_at(episode)` (docs/spec.md §4, "exploration over time"), so a schedule
changes nothing inside the loop, and greedy episodes, which never explore, ignore it.

A greedy episode also stops once it has spent `task_budget` steps on one task (0: never),
so a policy with no information does not random-walk to the step cap; `ep[STOPPED]` says so.

A greedy episode (`learn=False`) is frozen: no exploration, no update, and no new nodes. A
state it reaches that the tree does not hold has node -1 and Q = 0; its keys are carried
along in `ep`, so the temporary tables still work. It draws its tie-breaks from its own
stream, so greedy episodes leave the learning run exactly as it would be without them.
"""

from __future__ import annotations

import numba
import numpy as np

from asmq.kernels import step_physical
from asmq.rng import below, random01
from asmq.symbols import MARKER, E

# `algo`, the learner's code from the registry (asmq.learners, LearnerSpec.options):
# 0 q (no temporary tables), 1 asm, 2 asm-bootstrap (T2 bootstrap targets).
Q_LEARNING, ASM, ASM_BOOTSTRAP = 0, 1, 2
# ep[...]: the episode in progress
EP_FIELDS = ("task", "y", "x", "sprays", "used", "node", "history_length", "total_reward",
             "crashes", "steps", "energy_key", "vertical_key", "horizontal_key", "task_key",
             "task_steps", "stopped", "task_start", "guided_steps", "random_steps")
(K, Y, X, SPRAYS, USED, NODE, HLEN, REWARD, CRASHES, STEPS, KE, KV, KH, KT, TASK_STEPS,
 STOPPED, TASK_START, GUIDED_STEPS, RANDOM_STEPS) = range(len(EP_FIELDS))
# step one's answer under `task_cost` (asm-bootstrap's `step_one`): ask T1, recharge now,
# or go on (step two picks the action)
ASK_T1, RECHARGE, GO_ON = -1, 1, 0


@numba.njit(cache=True, inline="always")
def argmax_ties(values, rng, n=6):
    """The argmax of values[:n], ties broken by one draw."""
    best = values[0]
    for a in range(1, n):
        if values[a] > best:
            best = values[a]
    n_best = 0
    for a in range(n):
        if values[a] == best:
            n_best += 1
    pick = below(rng, n_best) if n_best > 1 else 0
    for a in range(n):
        if values[a] == best:
            if pick == 0:
                return a
            pick -= 1
    return 0


@numba.njit(cache=True, inline="always")
def fill_untried(q_row, t2, out):
    """Q(s, .) with every action whose Q is still 0 valued by T2 (asm-bootstrap's `untried`)."""
    for a in range(6):
        out[a] = q_row[a] if q_row[a] != 0 else t2[a]


@numba.njit(cache=True, inline="always")
def step_one(plan, t1, rng):
    """Is e needed? e, or another action (step two picks which): by the task's cost
    where `plan` knows (RECHARGE, GO_ON), else by T1 (one tie draw at most)."""
    if plan == RECHARGE:
        return E
    if plan == GO_ON:
        return 0
    return argmax_ties(t1, rng)


@numba.njit(cache=True, inline="always")
def recharge_plan(task_cost, task, energy):
    """asm-bootstrap's `step_one = task-cost`, at a task's base point: RECHARGE when the
    energy key plus the fewest actions this task has been seen to take would reach the
    lowest energy key at which an action was punished as insufficient; GO_ON when it
    would not; ASK_T1 while either is unknown (-1). Both come from the history and its
    rewards only (`learn_task_cost`)."""
    cost = task_cost[task]
    insufficient = task_cost[len(task_cost) - 1]
    if cost < 0 or insufficient < 0:
        return ASK_T1
    return RECHARGE if energy + cost > insufficient else GO_ON


@numba.njit(cache=True, inline="always")
def learn_task_cost(task_cost, task, energy, start, reward, completed):
    """What `recharge_plan` knows, from one step of a learning episode (energy key before
    it; `start`: the energy key at the task's base point, -1 once it was broken off): a
    task completed with no recharge or crash since its base point costs the energy keys
    between; an action punished as insufficient (-1) at a lower energy key than any
    before lowers that bound."""
    if completed and start >= 0:
        cost = energy + 1 - start
        if task_cost[task] < 0 or cost < task_cost[task]:
            task_cost[task] = cost
    last = len(task_cost) - 1
    if reward < 0 and (task_cost[last] < 0 or energy < task_cost[last]):
        task_cost[last] = energy


@numba.njit(cache=True, inline="always")
def next_task_start(energy, start, action, completed, crashed):
    """The energy key at the task's base point after this step (energy key before it):
    the next task's base point on a completion, a recharge taken at the base point, -1
    once the task was broken off (a recharge elsewhere, a crash)."""
    if crashed:
        return 0 if completed else -1
    if completed:
        return energy + 1
    if action == E:
        return 0 if energy == start else -1
    return start


@numba.njit(cache=True, inline="always")
def choose_action(values, tabled, t1, t2, plan, learn, exploit, per_choice, step_two_all,
                  rng):
    """(action, explored) by the order of draws in the module docstring. `values` are the
    guided state's action values; `tabled` says s is unguided and T1, T2 decide, `plan`
    whether step one asks T1 (`recharge_plan`)."""
    n_two = 6 if step_two_all else 5
    if not tabled:
        if learn and random01(rng) >= exploit:
            return below(rng, 6), True
        return argmax_ties(values, rng), False
    if not per_choice:
        if learn and random01(rng) >= exploit:
            return below(rng, 6), True
        a = step_one(plan, t1, rng)
        if a != E:
            a = argmax_ties(t2, rng, n_two)
        return a, False
    explored = learn and random01(rng) >= exploit
    a = below(rng, 6) if explored else step_one(plan, t1, rng)
    if a != E:
        second = learn and random01(rng) >= exploit
        a = below(rng, n_two) if second else argmax_ties(t2, rng, n_two)
        explored = explored or second
    return a, explored


@numba.njit(cache=True, inline="always")
def is_guided(q, node):
    if node < 0:
        return False
    for a in range(6):
        if q[node, a] != 0:
            return True
    return False


@numba.njit(cache=True)
def next_keys(energy, vertical, horizontal, task, sym):
    """docs/spec.md §4's keys of history + [sym] from those of history (as `tree.child_keys`)."""
    if sym == MARKER:
        return energy, 0, 0, task + 1
    if sym == 5:
        return 0, 0, 0, task
    if sym == 0:
        vertical += 1
    elif sym == 1:
        vertical = max(vertical - 1, 0)
    elif sym == 3:
        horizontal += 1
    elif sym == 2:
        horizontal = max(horizontal - 1, 0)
    return energy + 1, vertical, horizontal, task


@numba.njit(cache=True, inline="always")
def find_child(node, sym, symbol, first_child, next_sibling):
    """The child of `node` through `sym`, or -1 if the tree does not hold it."""
    if node < 0:
        return -1
    c = first_child[node]
    while c >= 0:
        if symbol[c] == sym:
            return c
        c = next_sibling[c]
    return -1


@numba.njit(cache=True, inline="always")
def pos_slot(side, task, vertical, horizontal):
    return (task * side + vertical) * side + horizontal


@numba.njit(cache=True, inline="always")
def child(node, sym, counters, parent, symbol, first_child, next_sibling, q, keys):
    """The child of `node` through `sym`, made (with its keys) if it is new."""
    c = find_child(node, sym, symbol, first_child, next_sibling)
    if c >= 0:
        return c
    c = counters[0]
    counters[0] = c + 1
    parent[c] = node
    symbol[c] = sym
    first_child[c] = -1
    next_sibling[c] = first_child[node]
    first_child[node] = c
    for a in range(6):
        q[c, a] = 0.0
    ce, cv, ch, ct = next_keys(keys[node, 0], keys[node, 1], keys[node, 2], keys[node, 3], sym)
    keys[c, 0] = ce
    keys[c, 1] = cv
    keys[c, 2] = ch
    keys[c, 3] = ct
    return c


@numba.njit(cache=True, inline="always")
def visit(node, side, counters, keys, visited, order, ene_count, pos_map, pos_count, pos_sum):
    """Put a node into the similarity index the first time the learner is in it."""
    if visited[node]:
        return
    visited[node] = 1
    order[counters[1]] = node
    counters[1] += 1
    ene_count[keys[node, 0]] += 1
    slot = pos_slot(side, keys[node, 3], keys[node, 1], keys[node, 2])
    g = pos_map[slot]
    if g < 0:
        g = counters[2]
        counters[2] = g + 1
        pos_map[slot] = g
        pos_count[g] = 0
        for a in range(6):
            pos_sum[g, a] = 0.0
    pos_count[g] += 1


@numba.njit(cache=True, inline="always")
def temporary_tables(e, v, h, t, side, sampled, match_limit, rng, tree, index, t1, t2):
    """Fill T1 (mean Q over S_ene) and T2 (sum of max(Q, 0) over S_pos / |S_pos|) for the
    state with keys (e, v, h, t). Returns (|S_ene|, |S_pos|) as examined."""
    counters, q, keys, order = tree[0], tree[5], tree[6], tree[8]
    ene_count, ene_sum, pos_map, pos_count, pos_sum = index[:5]
    for a in range(6):
        t1[a] = 0.0
        t2[a] = 0.0
    if not sampled:
        n_ene = ene_count[e]
        if n_ene > 0:
            for a in range(6):
                t1[a] = ene_sum[e, a] / n_ene
        n_pos = 0
        g = pos_map[pos_slot(side, t, v, h)]
        if g >= 0:
            n_pos = pos_count[g]
            for a in range(6):
                t2[a] = pos_sum[g, a] / n_pos
        return n_ene, n_pos
    n_visited = counters[1]
    n_draws = n_visited if n_visited <= match_limit else match_limit
    n_ene = 0
    n_pos = 0
    for i in range(n_draws):
        j = i if n_visited <= match_limit else below(rng, n_visited)
        other = order[j]
        if keys[other, 0] == e:
            n_ene += 1
            for a in range(6):
                t1[a] += q[other, a]
        if keys[other, 1] == v and keys[other, 2] == h and keys[other, 3] == t:
            n_pos += 1
            for a in range(6):
                value = np.float64(q[other, a])
                if value > 0:
                    t2[a] += value
    for a in range(6):
        if n_ene > 0:
            t1[a] /= n_ene
        if n_pos > 0:
            t2[a] /= n_pos
    return n_ene, n_pos


def scratch_rows() -> tuple[np.ndarray, np.ndarray]:
    """The working rows `run_steps` fills: T1, T2, T2(s') and values; Q(s, .)."""
    return np.zeros((4, 6)), np.zeros(6, dtype=np.float32)


# Reference counting off: every call of an inlined helper that takes arrays would otherwise
# increment and decrement each array it is given, which cost ~6x the loop's arithmetic
# (benchmarks/bench_all.py). So the loop allocates nothing: its scratch rows come in.
# No GIL held: `asmq train` scores one episode on another thread while this runs the next.
@numba.njit(cache=True, _nrt=False, nogil=True)
def run_steps(tree, index, world, battery, reserve, max_steps, algo, sampled, match_limit,
              alpha, exploit, reading, learn, rng, episode, ep, limit, rec, scratch, q_here):
    """Advance the episode in `ep` by at most `limit` steps; fill `rec[:n]`; return n.

    tree = (counters, parent, symbol, first_child, next_sibling, q, keys, visited, order,
    marker_chain), index = (ene_count, ene_sum, pos_map, pos_count, pos_sum, task_cost),
    world = (forward, right, need), reading = [step_two_all, per_choice, untried_t2, gamma,
    step_cost, task_budget, task_cost_step_one] as a float array
    (`asmq.learners.tabular.reading_array`),
    scratch = float64 (4, 6) and q_here = float32 (6,), working rows (`scratch_rows()`)."""
    counters, parent, symbol, first_child, next_sibling, q, keys, visited, order, chain = tree
    ene_count, ene_sum, pos_map, pos_count, pos_sum, task_cost = index
    forward, right, need = world
    step_two_all, per_choice = reading[0] != 0, reading[1] != 0
    untried_t2 = algo == ASM_BOOTSTRAP and reading[2] != 0
    gamma, step_cost, task_budget = reading[3], reading[4], int(reading[5])
    plans = algo == ASM_BOOTSTRAP and reading[6] != 0
    side = battery + 1
    n_tasks = len(forward)
    t1, t2, t2_next, values = scratch[0], scratch[1], scratch[2], scratch[3]
    k, y, x, sprays, used = ep[K], ep[Y], ep[X], ep[SPRAYS], ep[USED]
    s, hlen, e, v, h, t = ep[NODE], ep[HLEN], ep[KE], ep[KV], ep[KH], ep[KT]
    guided_steps, random_steps = ep[GUIDED_STEPS], ep[RANDOM_STEPS]
    n = 0
    while n < limit and ep[STEPS] < max_steps and k < n_tasks:
        r = rec[n]
        guided = is_guided(q, s)
        tabled = algo != Q_LEARNING and not guided
        n_ene = 0
        n_pos = 0
        if tabled or (guided and untried_t2):
            n_ene, n_pos = temporary_tables(e, v, h, t, side, sampled, match_limit, rng, tree,
                                            index, t1, t2)
        for j in range(6):
            q_here[j] = q[s, j] if s >= 0 else 0.0
            values[j] = q_here[j]
        if guided and untried_t2:
            fill_untried(q_here, t2, values)
        plan = ASK_T1
        if plans and tabled and e == ep[TASK_START]:  # at the task's base point
            plan = recharge_plan(task_cost, t, e)
        a, explore = choose_action(values, tabled, t1, t2, plan, learn, exploit, per_choice,
                                   step_two_all, rng)
        shown = tabled or (guided and untried_t2)

        r.episode = episode
        r.step = ep[STEPS]
        r.node = s
        r.history_length = hlen
        r.action = a
        r.random = explore
        r.guided = guided
        guided_steps += guided
        random_steps += explore
        r.energy_key = e
        r.vertical_key = v
        r.horizontal_key = h
        r.task_key = t
        r.task = k
        r.y = y
        r.x = x
        r.sprays = sprays
        r.used = used
        for j in range(6):
            r.q[j] = q_here[j]
            r.t1[j] = t1[j] if shown else np.nan
            r.t2[j] = t2[j] if shown else np.nan
        r.ene_size = n_ene
        r.pos_size = n_pos

        k, y, x, sprays, used, reward, boot, completed, crashed = step_physical(
            forward, right, need, battery, reserve, k, y, x, sprays, used, a
        )
        r.reward = reward
        r.bootstrap = boot
        r.completed = completed
        r.crashed = crashed

        if plans:
            if learn:
                learn_task_cost(task_cost, t, e, ep[TASK_START], reward, completed)
            ep[TASK_START] = next_task_start(e, ep[TASK_START], a, completed, crashed)
        e, v, h, t = next_keys(e, v, h, t, a)
        hlen += 1
        if learn:
            nxt = child(s, a, counters, parent, symbol, first_child, next_sibling, q, keys)
        else:
            nxt = find_child(s, a, symbol, first_child, next_sibling)
        if completed:
            e, v, h, t = next_keys(e, v, h, t, MARKER)
            hlen += 1
            if learn:
                nxt = child(nxt, MARKER, counters, parent, symbol, first_child, next_sibling,
                            q, keys)
            else:
                nxt = find_child(nxt, MARKER, symbol, first_child, next_sibling)
        if crashed:
            ep[CRASHES] += 1
            hlen = k
            e, v, h, t = 0, 0, 0, k
            if learn:
                for j in range(1, k + 1):
                    if chain[j] < 0:
                        chain[j] = child(chain[j - 1], MARKER, counters, parent, symbol,
                                         first_child, next_sibling, q, keys)
            nxt = chain[k]

        if learn:
            visit(nxt, side, counters, keys, visited, order, ene_count, pos_map, pos_count,
                  pos_sum)
            target = np.float64(reward) - step_cost
            if boot:
                next_guided = is_guided(q, nxt)
                for j in range(6):
                    values[j] = q[nxt, j]
                if algo == ASM_BOOTSTRAP and (not next_guided or untried_t2):
                    temporary_tables(e, v, h, t, side, sampled, match_limit, rng, tree, index,
                                     t1, t2_next)
                    if next_guided:
                        fill_untried(q[nxt], t2_next, values)
                    else:
                        for j in range(6):
                            values[j] = t2_next[j]
                best = values[0]
                for j in range(1, 6):
                    if values[j] > best:
                        best = values[j]
                target += gamma * best
            old = np.float64(q[s, a])
            q[s, a] = np.float32(old + alpha * (target - old))
            new = np.float64(q[s, a])
            if algo != Q_LEARNING and new != old:  # keep the index's running sums current
                g = pos_map[pos_slot(side, keys[s, 3], keys[s, 1], keys[s, 2])]
                ene_sum[keys[s, 0], a] += new - old
                pos_sum[g, a] += max(new, 0.0) - max(old, 0.0)

        ep[REWARD] += reward
        ep[STEPS] += 1
        ep[TASK_STEPS] = 0 if completed else ep[TASK_STEPS] + 1
        s = nxt
        n += 1
        # Stopped by the step that spends the budget (the step cap, reached at once, wins),
        # so the block it ends is the episode's last, even a full one: a check before the
        # next step would give an empty block, which the trainer would publish.
        if (not learn and task_budget > 0 and ep[TASK_STEPS] >= task_budget
                and ep[STEPS] < max_steps):
            ep[STOPPED] = 1
            break
    ep[K], ep[Y], ep[X], ep[SPRAYS], ep[USED] = k, y, x, sprays, used
    ep[NODE], ep[HLEN], ep[KE], ep[KV], ep[KH], ep[KT] = s, hlen, e, v, h, t
    ep[GUIDED_STEPS], ep[RANDOM_STEPS] = guided_steps, random_steps
    return n
