"""The compiled hot loop: environment and learner together, one episode per call.

Rules: SPEC §2 (through `asmq.kernels.step_physical`) and §4. The plain-Python twin is
`asmq.reference`; `tests/test_fast_vs_reference.py` holds the two to the same actions,
rewards and Q values, step for step, on identical seeds.

The order of random draws in a step, which both implementations follow:
1. if the learner matches states and s is not guided: build the temporary tables T1, T2
   (in sampled mode this draws `match_limit` past states);
2. one uniform draw: at or above `exploit` -> a random action (one more draw);
3. otherwise the greedy action, ties broken by one draw when there are several;
4. asm-bootstrap only: T2(s') for an unguided next state (sampled mode draws again).
"""

from __future__ import annotations

import numba
import numpy as np

from asmq.kernels import step_physical
from asmq.rng import below, random01

ALGO_CODES = {"q": 0, "asm": 1, "asm-bootstrap": 2}
MARKER = 6


@numba.njit(cache=True, inline="always")
def argmax_ties(values, rng):
    best = values[0]
    for a in range(1, 6):
        if values[a] > best:
            best = values[a]
    n_best = 0
    for a in range(6):
        if values[a] == best:
            n_best += 1
    pick = below(rng, n_best) if n_best > 1 else 0
    for a in range(6):
        if values[a] == best:
            if pick == 0:
                return a
            pick -= 1
    return 0


@numba.njit(cache=True, inline="always")
def is_guided(q, node):
    for a in range(6):
        if q[node, a] != 0:
            return True
    return False


@numba.njit(cache=True, inline="always")
def pos_slot(side, task, vertical, horizontal):
    return (task * side + vertical) * side + horizontal


@numba.njit(cache=True, inline="always")
def child(node, sym, counters, parent, symbol, first_child, next_sibling, q, keys):
    """The child of `node` through `sym`, made (with its keys) if it is new."""
    c = first_child[node]
    while c >= 0:
        if symbol[c] == sym:
            return c
        c = next_sibling[c]
    c = counters[0]
    counters[0] = c + 1
    parent[c] = node
    symbol[c] = sym
    first_child[c] = -1
    next_sibling[c] = first_child[node]
    first_child[node] = c
    for a in range(6):
        q[c, a] = 0.0
    e = keys[node, 0]
    v = keys[node, 1]
    h = keys[node, 2]
    t = keys[node, 3]
    if sym == MARKER:
        v = 0
        h = 0
        t += 1
    elif sym == 5:
        e = 0
        v = 0
        h = 0
    else:
        e += 1
        if sym == 0:
            v += 1
        elif sym == 1:
            if v > 0:
                v -= 1
        elif sym == 3:
            h += 1
        elif sym == 2:
            if h > 0:
                h -= 1
    keys[c, 0] = e
    keys[c, 1] = v
    keys[c, 2] = h
    keys[c, 3] = t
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
def temporary_tables(node, side, sampled, match_limit, rng, counters, q, keys, order,
                     ene_count, ene_sum, pos_map, pos_count, pos_sum, t1, t2):
    """Fill T1 (mean Q over S_ene) and T2 (sum of max(Q, 0) over S_pos / |S_pos|).

    Returns (|S_ene|, |S_pos|) as examined."""
    e = keys[node, 0]
    if not sampled:
        g = pos_map[pos_slot(side, keys[node, 3], keys[node, 1], keys[node, 2])]
        n_ene = ene_count[e]
        n_pos = pos_count[g]
        for a in range(6):
            t1[a] = ene_sum[e, a] / n_ene
            t2[a] = pos_sum[g, a] / n_pos
        return n_ene, n_pos
    n_visited = counters[1]
    n_draws = n_visited if n_visited <= match_limit else match_limit
    n_ene = 0
    n_pos = 0
    for a in range(6):
        t1[a] = 0.0
        t2[a] = 0.0
    for i in range(n_draws):
        j = i if n_visited <= match_limit else below(rng, n_visited)
        other = order[j]
        if keys[other, 0] == e:
            n_ene += 1
            for a in range(6):
                t1[a] += q[other, a]
        if keys[other, 1] == keys[node, 1] and keys[other, 2] == keys[node, 2] \
                and keys[other, 3] == keys[node, 3]:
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


@numba.njit(cache=True)
def run_episode(counters, parent, symbol, first_child, next_sibling, q, keys, visited, order,
                marker_chain, ene_count, ene_sum, pos_map, pos_count, pos_sum,
                forward, right, need, battery, reserve, max_steps,
                algo, sampled, match_limit, alpha, exploit, rng, episode, rec):
    """Run one learning episode from the empty history; fill `rec[:steps]`.

    Returns (steps, total_reward, tasks_completed, crashes)."""
    side = battery + 1
    n_tasks = len(forward)
    t1 = np.zeros(6)
    t2 = np.zeros(6)
    t2_next = np.zeros(6)
    k = 0
    y = 0
    x = 0
    sprays = 0
    used = 0
    s = 0
    hlen = 0
    total_reward = 0
    crashes = 0
    steps = 0
    while steps < max_steps and k < n_tasks:
        r = rec[steps]
        guided = is_guided(q, s)
        n_ene = 0
        n_pos = 0
        if algo != 0 and not guided:
            n_ene, n_pos = temporary_tables(s, side, sampled, match_limit, rng, counters, q,
                                            keys, order, ene_count, ene_sum, pos_map,
                                            pos_count, pos_sum, t1, t2)
        explore = random01(rng) >= exploit
        if explore:
            a = below(rng, 6)
        elif algo == 0 or guided:
            a = argmax_ties(q[s], rng)
        else:
            a = argmax_ties(t1, rng)
            if a != 5:
                a = argmax_ties(t2, rng)

        r.episode = episode
        r.step = steps
        r.node = s
        r.history_length = hlen
        r.action = a
        r.random = explore
        r.guided = guided
        r.energy_key = keys[s, 0]
        r.vertical_key = keys[s, 1]
        r.horizontal_key = keys[s, 2]
        r.task_key = keys[s, 3]
        r.task = k
        r.y = y
        r.x = x
        r.sprays = sprays
        r.used = used
        for j in range(6):
            r.q[j] = q[s, j]
            if algo != 0 and not guided:
                r.t1[j] = t1[j]
                r.t2[j] = t2[j]
            else:
                r.t1[j] = np.nan
                r.t2[j] = np.nan
        r.ene_size = n_ene
        r.pos_size = n_pos

        k, y, x, sprays, used, reward, boot, completed, crashed = step_physical(
            forward, right, need, battery, reserve, k, y, x, sprays, used, a
        )
        r.reward = reward
        r.bootstrap = boot
        r.completed = completed
        r.crashed = crashed

        nxt = child(s, a, counters, parent, symbol, first_child, next_sibling, q, keys)
        hlen += 1
        if completed:
            nxt = child(nxt, MARKER, counters, parent, symbol, first_child, next_sibling, q, keys)
            hlen += 1
        if crashed:
            crashes += 1
            hlen = k
            for j in range(1, k + 1):
                if marker_chain[j] < 0:
                    marker_chain[j] = child(marker_chain[j - 1], MARKER, counters, parent,
                                            symbol, first_child, next_sibling, q, keys)
            nxt = marker_chain[k]
        visit(nxt, side, counters, keys, visited, order, ene_count, pos_map, pos_count, pos_sum)

        target = np.float64(reward)
        if boot:
            if algo == 2 and not is_guided(q, nxt):
                temporary_tables(nxt, side, sampled, match_limit, rng, counters, q, keys,
                                 order, ene_count, ene_sum, pos_map, pos_count, pos_sum,
                                 t1, t2_next)
                best = t2_next[0]
                for j in range(1, 6):
                    if t2_next[j] > best:
                        best = t2_next[j]
            else:
                best = np.float64(q[nxt, 0])
                for j in range(1, 6):
                    if q[nxt, j] > best:
                        best = np.float64(q[nxt, j])
            target += best
        old = np.float64(q[s, a])
        q[s, a] = np.float32(old + alpha * (target - old))
        new = np.float64(q[s, a])
        if algo != 0 and new != old:  # keep the index's running sums current
            g = pos_map[pos_slot(side, keys[s, 3], keys[s, 1], keys[s, 2])]
            ene_sum[keys[s, 0], a] += new - old
            pos_sum[g, a] += max(new, 0.0) - max(old, 0.0)

        total_reward += reward
        s = nxt
        steps += 1
    return steps, total_reward, k, crashes
