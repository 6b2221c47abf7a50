"""docs/spec.md §2's step rule, compiled, shared by the training loop and the oracle's scorer.

`asmq.env.physical_step` is the same rule in plain Python; the tests run both on the same
actions and compare every field.
"""

from __future__ import annotations

import numba

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)


@numba.njit(cache=True, inline="always")
def step_physical(forward, right, need, battery, reserve, k, y, x, sprays, used, action):
    """One action on the physical state -> (k, y, x, sprays, used, reward, bootstrap,
    completed, crashed)."""
    insufficient = battery - used <= reserve
    completed = False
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
        if y == forward[k] and x == right[k] and sprays < need[k]:
            sprays += 1
            completed = sprays == need[k]
    else:
        y = 0
        x = 0
        used = 0
    if action != 5:
        used += 1

    if insufficient:
        reward = 0 if action == 5 else -1
        bootstrap = False
    elif completed:
        reward = 1
        bootstrap = False
    else:
        reward = 0
        bootstrap = True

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
    return k, y, x, sprays, used, reward, bootstrap, completed, crashed
