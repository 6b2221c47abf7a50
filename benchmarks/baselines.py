"""Two yardsticks for the compiled learner, on the same world (docs/spec.md §2) as `asmq train`.

- `PlainASM`: the `asm` learner (docs/spec.md §4, exact similarity sets) as a Python user would
  write it: the history tree as a dict of (node, symbol) -> child, Q as a dict of node ->
  list of six floats, the similarity index as dicts of running sums, `random` for the draws,
  no step records. It is not `asmq.reference` (which mirrors the compiled loop field by
  field and fills records); it is the baseline "plain Python" means in the speed targets.
- `bare_q_episode`: tabular Q-learning over the same history states in numba, nothing else:
  the world's step rule, the tree (first-child / next-sibling arrays), epsilon-greedy with
  random ties and the update, written out in one function (no records, no similarity index,
  no helper that takes arrays). It is the limit for one step of this kind: what the compiled
  `asm` loop costs beyond it is its temporary tables, its records and how it is written.
  `bare_q_episode_with_helper` is the same loop calling `asmq.kernels.step_physical` (three
  array arguments) for the step rule, which shows what one such call costs a step in numba.

Both follow the rules of the compiled loop for markers, crashes and the reward, so an
episode of either has the same kind of steps; neither is held to the compiled loop's
random stream (they are yardsticks of speed, not of results).
"""

from __future__ import annotations

import random

import numba
import numpy as np

from asmq.kernels import step_physical

MARKER = 6
E = 5


class PlainASM:
    """`asm` (or `asm-bootstrap`) in plain Python: dicts and lists, no records."""

    def __init__(self, dataset, max_steps: int, alpha: float = 0.1, exploit: float = 0.9,
                 bootstrap: bool = False, seed: int = 0):
        self.tasks = [(t.forward, t.right, t.sprays) for t in dataset.tasks]
        self.battery = dataset.battery_actions
        self.reserve = dataset.reserve_actions
        self.max_steps = max_steps
        self.alpha, self.exploit, self.bootstrap = alpha, exploit, bootstrap
        self.rng = random.Random(seed)
        self.children: dict[tuple[int, int], int] = {}
        self.q: dict[int, list[float]] = {0: [0.0] * 6}
        self.keys: dict[int, tuple[int, int, int, int]] = {0: (0, 0, 0, 0)}
        self.visited: set[int] = set()
        self.ene: dict[int, list] = {}  # energy key -> [count, [sum of Q per action]]
        self.pos: dict[tuple[int, int, int], list] = {}  # (task, v, h) -> [count, [sum max(Q, 0)]]
        self.markers = [0]  # the markers-only chain: markers[k] is the node after k markers

    def child(self, node: int, symbol: int) -> int:
        c = self.children.get((node, symbol))
        if c is None:
            c = len(self.q)
            self.children[(node, symbol)] = c
            self.q[c] = [0.0] * 6
            e, v, h, t = self.keys[node]
            if symbol == MARKER:
                self.keys[c] = (e, 0, 0, t + 1)
            elif symbol == E:
                self.keys[c] = (0, 0, 0, t)
            else:
                if symbol == 0:
                    v += 1
                elif symbol == 1:
                    v = max(v - 1, 0)
                elif symbol == 3:
                    h += 1
                elif symbol == 2:
                    h = max(h - 1, 0)
                self.keys[c] = (e + 1, v, h, t)
        return c

    def visit(self, node: int) -> None:
        if node in self.visited:
            return
        self.visited.add(node)
        e, v, h, t = self.keys[node]
        ene = self.ene.setdefault(e, [0, [0.0] * 6])
        ene[0] += 1
        pos = self.pos.setdefault((t, v, h), [0, [0.0] * 6])
        pos[0] += 1

    def tables(self, node: int):
        e, v, h, t = self.keys[node]
        ene = self.ene.get(e)
        t1 = [s / ene[0] for s in ene[1]] if ene else [0.0] * 6
        pos = self.pos.get((t, v, h))
        t2 = [s / pos[0] for s in pos[1]] if pos else [0.0] * 6
        return t1, t2

    def argmax(self, values) -> int:
        best = max(values)
        ties = [a for a in range(6) if values[a] == best]
        return ties[0] if len(ties) == 1 else self.rng.choice(ties)

    def run_episode(self) -> int:
        """One learning episode; returns its number of steps."""
        rng, tasks = self.rng, self.tasks
        battery, reserve = self.battery, self.reserve
        k = y = x = sprays = used = 0
        node = 0
        self.visit(node)
        steps = 0
        while steps < self.max_steps and k < len(tasks):
            q = self.q[node]
            guided = any(q)
            if rng.random() >= self.exploit:
                a = rng.randrange(6)
            elif guided:
                a = self.argmax(q)
            else:
                t1, t2 = self.tables(node)
                a = self.argmax(t1)
                if a != E:
                    a = self.argmax(t2)
            # the world (docs/spec.md §2)
            forward, right, need = tasks[k]
            insufficient = battery - used <= reserve
            completed = False
            if a == 0:
                y += 1
            elif a == 1:
                y = max(y - 1, 0)
            elif a == 2:
                x = max(x - 1, 0)
            elif a == 3:
                x += 1
            elif a == 4:
                if y == forward and x == right and sprays < need:
                    sprays += 1
                    completed = sprays == need
            else:
                y = x = used = 0
            if a != E:
                used += 1
            if insufficient:
                reward, boot = (0 if a == E else -1), False
            elif completed:
                reward, boot = 1, False
            else:
                reward, boot = 0, True
            nxt = self.child(node, a)
            if completed:
                k += 1
                y = x = sprays = 0
                nxt = self.child(nxt, MARKER)
            if used >= battery:  # crashed: back to the markers
                y = x = used = 0
                while len(self.markers) <= k:
                    self.markers.append(self.child(self.markers[-1], MARKER))
                nxt = self.markers[k]
            self.visit(nxt)
            # the update, and the index's running sums
            target = float(reward)
            if boot:
                q_next = self.q[nxt]
                if self.bootstrap and not any(q_next):
                    target += max(self.tables(nxt)[1])
                else:
                    target += max(q_next)
            old = q[a]
            new = old + self.alpha * (target - old)
            if new != old:
                q[a] = new
                e, v, h, t = self.keys[node]
                self.ene[e][1][a] += new - old
                self.pos[(t, v, h)][1][a] += max(new, 0.0) - max(old, 0.0)
            node = nxt
            steps += 1
        return steps


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@numba.njit(cache=True, inline="always")
def _mix(s):
    z = (s ^ (s >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def _make_bare(with_helper: bool):
    @numba.njit(cache=True)
    def episode(forward, right, need, battery, reserve, max_steps, alpha, exploit, tree, q,
                rng):
        """One learning episode of tabular Q-learning over history states; returns steps.
        tree = int64[n + 1, 4]: row 0 holds the node count, row 1 + i node i's parent,
        symbol, first child and next sibling; q = float32[n, 6]; rng = uint64[1]."""
        n_tasks = len(forward)
        s_rng = rng[0]
        k = 0
        y = 0
        x = 0
        sprays = 0
        used = 0
        node = 0
        steps = 0
        chain = np.full(n_tasks + 1, -1, dtype=np.int64)
        chain[0] = 0
        while steps < max_steps and k < n_tasks:
            s_rng += _GOLDEN
            draw = np.float64(_mix(s_rng) >> np.uint64(11)) * (1.0 / 9007199254740992.0)
            if draw >= exploit:
                s_rng += _GOLDEN
                a = np.int64(((_mix(s_rng) >> np.uint64(32)) * np.uint64(6)) >> np.uint64(32))
            else:
                best = q[node, 0]
                for j in range(1, 6):
                    if q[node, j] > best:
                        best = q[node, j]
                n_best = 0
                for j in range(6):
                    if q[node, j] == best:
                        n_best += 1
                pick = 0
                if n_best > 1:
                    s_rng += _GOLDEN
                    pick = np.int64(((_mix(s_rng) >> np.uint64(32)) * np.uint64(n_best))
                                    >> np.uint64(32))
                a = 0
                for j in range(6):
                    if q[node, j] == best:
                        if pick == 0:
                            a = j
                            break
                        pick -= 1
            # the world
            if with_helper:
                k, y, x, sprays, used, reward, boot, completed, crashed = step_physical(
                    forward, right, need, battery, reserve, k, y, x, sprays, used, a)
            else:
                insufficient = battery - used <= reserve
                completed = False
                if a == 0:
                    y += 1
                elif a == 1:
                    if y > 0:
                        y -= 1
                elif a == 2:
                    if x > 0:
                        x -= 1
                elif a == 3:
                    x += 1
                elif a == 4:
                    if y == forward[k] and x == right[k] and sprays < need[k]:
                        sprays += 1
                        completed = sprays == need[k]
                else:
                    y = 0
                    x = 0
                    used = 0
                if a != 5:
                    used += 1
                if insufficient:
                    reward = 0 if a == 5 else -1
                    boot = False
                elif completed:
                    reward = 1
                    boot = False
                else:
                    reward = 0
                    boot = True
                if completed:
                    k += 1
                    y = 0
                    x = 0
                    sprays = 0
                crashed = used >= battery
                if crashed:
                    y = 0
                    x = 0
                    used = 0
            # the next state: through a, then the marker, or back to the markers
            nxt = node
            for sym in (a, MARKER):
                if sym == MARKER and not completed:
                    break
                c = tree[nxt + 1, 2]
                while c >= 0 and tree[c + 1, 1] != sym:
                    c = tree[c + 1, 3]
                if c < 0:
                    c = tree[0, 0]
                    tree[0, 0] = c + 1
                    tree[c + 1, 0] = nxt
                    tree[c + 1, 1] = sym
                    tree[c + 1, 2] = -1
                    tree[c + 1, 3] = tree[nxt + 1, 2]
                    tree[nxt + 1, 2] = c
                    for j in range(6):
                        q[c, j] = 0.0
                nxt = c
            if crashed:
                for j in range(1, k + 1):
                    if chain[j] < 0:  # the markers-only path, made as needed
                        p = chain[j - 1]
                        c = tree[p + 1, 2]
                        while c >= 0 and tree[c + 1, 1] != MARKER:
                            c = tree[c + 1, 3]
                        if c < 0:
                            c = tree[0, 0]
                            tree[0, 0] = c + 1
                            tree[c + 1, 0] = p
                            tree[c + 1, 1] = MARKER
                            tree[c + 1, 2] = -1
                            tree[c + 1, 3] = tree[p + 1, 2]
                            tree[p + 1, 2] = c
                            for jj in range(6):
                                q[c, jj] = 0.0
                        chain[j] = c
                nxt = chain[k]
            target = np.float64(reward)
            if boot:
                best = np.float64(q[nxt, 0])
                for j in range(1, 6):
                    if q[nxt, j] > best:
                        best = np.float64(q[nxt, j])
                target += best
            old = np.float64(q[node, a])
            q[node, a] = np.float32(old + alpha * (target - old))
            node = nxt
            steps += 1
        rng[0] = s_rng
        return steps

    return episode


bare_q_episode = _make_bare(False)
bare_q_episode_with_helper = _make_bare(True)


class BareQ:
    """Holds the arrays of `bare_q_episode` for a run of episodes."""

    def __init__(self, dataset, max_steps: int, episodes: int, alpha: float = 0.1,
                 exploit: float = 0.9, seed: int = 0, with_helper: bool = False):
        capacity = 2 * max_steps * episodes + len(dataset.tasks) + 2
        self.tree = np.full((capacity + 1, 4), -1, dtype=np.int64)
        self.tree[0, 0] = 1  # node 0, the empty history
        self.q = np.zeros((capacity, 6), dtype=np.float32)
        self.rng = np.array([seed], dtype=np.uint64)
        self.world = dataset.arrays()
        self.args = (dataset.battery_actions, dataset.reserve_actions, max_steps, alpha, exploit)
        self.run = bare_q_episode_with_helper if with_helper else bare_q_episode

    def run_episode(self) -> int:
        return self.run(*self.world, *self.args, self.tree, self.q, self.rng)
