"""The history tree and the similarity index, as flat arrays.

A state is a history; histories share prefixes, so the states form a tree: node 0 is the
empty history and a node's parent is its history minus the last symbol (SPEC §4). Each node
stores its symbol, its parent, a first-child / next-sibling link (at most 7 children, so a
short scan finds one), its Q row in float32 and its four similarity keys (energy, vertical,
horizontal, task), computed from the parent's keys when the node is made.

The similarity index keeps, per energy key and per position key (task, vertical,
horizontal), how many visited states it holds and the running sums of Q (for T1) and of
max(Q, 0) (for T2), so the temporary tables cost O(1) per step in exact mode. Nodes that
are only prefixes (the history just before a task marker, or the markers-only chain used
after a crash) are in the tree but not in the index until the learner actually visits them.

About 50 bytes per node: 24 (Q) + 8 (keys) + 4 + 4 + 4 (links) + 1 (symbol) + 1 (visited)
+ 4 (the visit order, which sampled mode draws from).
"""

from __future__ import annotations

import numpy as np

from asmq.symbols import MARKER

N_KEYS = 4  # energy, vertical, horizontal, task
ENERGY, VERTICAL, HORIZONTAL, TASK = range(N_KEYS)
# counters[...] indices
N_NODES, N_VISITED, N_GROUPS = range(3)

NODE_ARRAYS = ("parent", "symbol", "first_child", "next_sibling", "q", "keys", "visited", "order")
GROUP_ARRAYS = ("pos_count", "pos_sum")


def child_keys(keys, symbol: int) -> tuple[int, int, int, int]:
    """SPEC §4's keys of history + [symbol], from the keys of history."""
    energy, vertical, horizontal, task = keys
    if symbol == MARKER:
        return energy, 0, 0, task + 1
    if symbol == 5:
        return 0, 0, 0, task
    energy += 1
    if symbol == 0:
        vertical += 1
    elif symbol == 1:
        vertical = max(0, vertical - 1)
    elif symbol == 3:
        horizontal += 1
    elif symbol == 2:
        horizontal = max(0, horizontal - 1)
    return energy, vertical, horizontal, task


def history_keys(history) -> tuple[int, int, int, int]:
    """The keys read off a whole history, as the paper's Algorithms 2 and 3 do."""
    energy = 0
    vertical: list[int] = []
    horizontal: list[int] = []
    markers = 0
    for symbol in history:
        if symbol == MARKER:
            markers += 1
            vertical.clear()
            horizontal.clear()
            continue
        if symbol == 5:
            energy = 0
            vertical.clear()
            horizontal.clear()
            continue
        energy += 1
        if symbol == 0:
            vertical.append(0)
        elif symbol == 1 and vertical:
            vertical.pop()
        elif symbol == 3:
            horizontal.append(3)
        elif symbol == 2 and horizontal:
            horizontal.pop()
    return energy, len(vertical), len(horizontal), markers


class LearnerState:
    """Everything a learner knows: tree, Q, index, and its random stream's state."""

    def __init__(self, n_tasks: int, battery_actions: int, capacity: int = 1 << 16):
        self.n_tasks = n_tasks
        self.battery = battery_actions
        side = battery_actions + 1
        self.counters = np.zeros(3, dtype=np.int64)
        self.parent = np.full(capacity, -1, dtype=np.int32)
        self.symbol = np.full(capacity, -1, dtype=np.int8)
        self.first_child = np.full(capacity, -1, dtype=np.int32)
        self.next_sibling = np.full(capacity, -1, dtype=np.int32)
        self.q = np.zeros((capacity, 6), dtype=np.float32)
        self.keys = np.zeros((capacity, N_KEYS), dtype=np.int16)
        self.visited = np.zeros(capacity, dtype=np.uint8)
        self.order = np.zeros(capacity, dtype=np.int32)
        self.marker_chain = np.full(n_tasks + 1, -1, dtype=np.int32)
        self.ene_count = np.zeros(side, dtype=np.int64)
        self.ene_sum = np.zeros((side, 6), dtype=np.float64)
        self.pos_map = np.full((n_tasks + 1) * side * side, -1, dtype=np.int32)
        self.pos_count = np.zeros(1024, dtype=np.int64)
        self.pos_sum = np.zeros((1024, 6), dtype=np.float64)
        # asm-bootstrap's `step_one = task-cost` (asmq.fast.learn_task_cost): the fewest
        # actions seen per task key, then the lowest energy key punished as insufficient
        self.task_cost = np.full(n_tasks + 1, -1, dtype=np.int64)
        # node 0: the empty history, visited at every episode start
        self.counters[N_NODES] = 1
        self.marker_chain[0] = 0
        self.visited[0] = 1
        self.counters[N_VISITED] = 1
        self.ene_count[0] = 1
        self.pos_map[0] = 0
        self.pos_count[0] = 1
        self.counters[N_GROUPS] = 1

    @property
    def n_nodes(self) -> int:
        return int(self.counters[N_NODES])

    @property
    def n_visited(self) -> int:
        return int(self.counters[N_VISITED])

    def tree_arrays(self) -> tuple:
        """The tree as the compiled loop takes it (rebuild after `ensure_room`)."""
        return (
            self.counters,
            self.parent,
            self.symbol,
            self.first_child,
            self.next_sibling,
            self.q,
            self.keys,
            self.visited,
            self.order,
            self.marker_chain,
        )

    def index_arrays(self) -> tuple:
        return (self.ene_count, self.ene_sum, self.pos_map, self.pos_count, self.pos_sum,
                self.task_cost)

    def ensure_room(self, new_nodes: int, new_groups: int) -> None:
        """Grow the arrays (doubling) so that the next episode cannot run out of room."""
        need = self.n_nodes + new_nodes
        if need > len(self.parent):
            size = max(need, 2 * len(self.parent))
            for name in NODE_ARRAYS:
                _grow_attribute(self, name, size)
        need = int(self.counters[N_GROUPS]) + new_groups
        if need > len(self.pos_count):
            size = max(need, 2 * len(self.pos_count))
            for name in GROUP_ARRAYS:
                _grow_attribute(self, name, size)

    def history(self, node: int) -> list[int]:
        """The symbols of a node's history, oldest first."""
        out = []
        while node > 0:
            out.append(int(self.symbol[node]))
            node = int(self.parent[node])
        return out[::-1]

    def bytes_per_node(self) -> float:
        """Memory of the per-node arrays divided by their capacity."""
        return sum(getattr(self, name).nbytes for name in NODE_ARRAYS) / len(self.parent)


# What an unused row holds, as a fresh tree has it: no parent, symbol or links; 0 elsewhere.
LINK_ARRAYS = ("parent", "symbol", "first_child", "next_sibling")


def _grow_attribute(owner, name: str, size: int) -> None:
    """Give `owner.name` room for `size` rows, the new rows as in a fresh tree.

    In place where nothing else holds the array: realloc moves a large block by remapping
    its pages, so nothing is copied (about 3x faster than a copy over a long run, most of
    that the page faults of fresh memory). Where a view of it is alive, numpy refuses, and
    a copy is made instead, so the view stays valid."""
    array = getattr(owner, name)
    old, shape = len(array), (size, *array.shape[1:])
    fill = -1 if name in LINK_ARRAYS else 0
    del array  # our own reference would make numpy refuse
    try:
        getattr(owner, name).resize(shape)  # the new rows come zeroed
    except ValueError:
        setattr(owner, name, _grow(getattr(owner, name), size, fill))
        return
    if fill:
        getattr(owner, name)[old:] = fill


def _grow(array: np.ndarray, size: int, fill: int) -> np.ndarray:
    """A copy with room for `size` rows, the new rows `fill`. Each byte is written once
    (zeros come from calloc, so untouched pages cost nothing)."""
    shape = (size, *array.shape[1:])
    if fill:
        out = np.empty(shape, dtype=array.dtype)
        out[len(array):] = fill
    else:
        out = np.zeros(shape, dtype=array.dtype)
    out[: len(array)] = array
    return out
