"""The history tree and the similarity index, as flat arrays.

A state is a history; histories share prefixes, so the states form a tree: node 0 is the
empty history and a node's parent is its history minus the last symbol (docs/spec.md §4). Each node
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

Growth copies nothing: each array is a view of a reservation of address space
(`RESERVE_ROWS` rows, which costs no memory until written), and growing writes the new
rows' fresh values and widens the view. Memory is the rows in use plus an eighth (and the
next growth's rows, where `write_ahead` wrote them early on another thread).
"""

from __future__ import annotations

import mmap
import resource
import sys
import threading

import numpy as np

from asmq.symbols import MARKER

N_KEYS = 4  # energy, vertical, horizontal, task
ENERGY, VERTICAL, HORIZONTAL, TASK = range(N_KEYS)
# counters[...] indices
N_NODES, N_VISITED, N_GROUPS = range(3)

# Per node and per position group: (dtype, shape of a row)
NODE_LAYOUT = {
    "parent": (np.int32, ()),
    "symbol": (np.int8, ()),
    "first_child": (np.int32, ()),
    "next_sibling": (np.int32, ()),
    "q": (np.float32, (6,)),
    "keys": (np.int16, (N_KEYS,)),
    "visited": (np.uint8, ()),
    "order": (np.int32, ()),
}
GROUP_LAYOUT = {"pos_count": (np.int64, ()), "pos_sum": (np.float64, (6,))}
NODE_ARRAYS, GROUP_ARRAYS = tuple(NODE_LAYOUT), tuple(GROUP_LAYOUT)
# Rows of address space set aside per node array (6.7 GB in all for 134 M nodes; a
# 10,000-episode paper run makes at most 60 M): none of it is memory until written.
RESERVE_ROWS = 1 << 27


def child_keys(keys, symbol: int) -> tuple[int, int, int, int]:
    """docs/spec.md §4's keys of history + [symbol], from the keys of history."""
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
        self.marker_chain = np.full(n_tasks + 1, -1, dtype=np.int32)
        self.ene_count = np.zeros(side, dtype=np.int64)
        self.ene_sum = np.zeros((side, 6), dtype=np.float64)
        self.pos_map = np.full((n_tasks + 1) * side * side, -1, dtype=np.int32)
        self._reserved: dict[str, np.ndarray] = {}
        self._written: dict[str, int] = {}  # rows of each reservation holding fresh values
        self._growing = threading.Lock()  # `write_ahead` on another thread, growth on this
        for name, (dtype, width) in NODE_LAYOUT.items():
            self._widen(name, _reserve(dtype, width, reserve_rows(), least=capacity), capacity)
        for name, (dtype, width) in GROUP_LAYOUT.items():  # a group per position key at most
            self._widen(name, _reserve(dtype, width, len(self.pos_map), least=1024), 1024)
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
        """Room for `new_nodes` more nodes and `new_groups` more position groups, so that the
        next episode cannot run out of it."""
        for names, used, new in self._sizes(new_nodes, new_groups):
            if used + new > len(getattr(self, names[0])):
                with self._growing:
                    for name in names:
                        self._widen(name, self._reserved[name], _grown(used + new))

    def write_ahead(self, new_nodes: int, new_groups: int) -> None:
        """Write the fresh values of the rows that the next growth (for episodes that need
        these counts) will take, so that it finds them written: the page faults of new
        memory are paid here, on another thread while an episode runs, if the caller likes.
        It touches no row in use, and holds growth up for one short write at most."""
        for names, _, new in self._sizes(new_nodes, new_groups):
            # growth comes once the rows in use pass len - new: it then asks for at most this
            target = _grown(len(getattr(self, names[0])) + new)
            for name in names:
                reserved = self._reserved[name]
                while True:
                    with self._growing:
                        start = self._written[name]
                        stop = min(target, len(reserved), start + WRITE_AHEAD_ROWS)
                        if reserved is not self._reserved[name] or start >= stop:
                            break
                        _write_fresh(name, reserved, start, stop)
                        self._written[name] = stop

    def _sizes(self, new_nodes: int, new_groups: int):
        """(arrays, rows in use, rows an episode may add) for the nodes, then the groups."""
        yield NODE_ARRAYS, self.n_nodes, new_nodes
        yield GROUP_ARRAYS, int(self.counters[N_GROUPS]), new_groups

    def _widen(self, name: str, reserved: np.ndarray, rows: int) -> None:
        """`self.name` becomes the first `rows` rows of `reserved` (or of a larger
        reservation, the rows so far copied into it), its new rows as in a fresh tree."""
        old = getattr(self, name, reserved[:0])
        written = self._written.get(name, 0)
        if rows > len(reserved):
            dtype, width = reserved.dtype, reserved.shape[1:]
            reserved = _reserve(dtype, width, max(rows, 2 * len(reserved)), least=rows)
            reserved[: len(old)] = old
            written = len(old)
        _write_fresh(name, reserved, max(len(old), written), rows)
        self._reserved[name], self._written[name] = reserved, max(rows, written)
        setattr(self, name, reserved[:rows])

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
WRITE_AHEAD_ROWS = 1 << 14  # rows written at a time by `write_ahead`, between two growths


def _fresh_value(name: str) -> int:
    return -1 if name in LINK_ARRAYS else 0


# madvise(2)'s MADV_POPULATE_WRITE (Linux 5.14; Python's mmap module names it from 3.13)
MADV_POPULATE_WRITE = getattr(mmap, "MADV_POPULATE_WRITE",
                              23 if sys.platform.startswith("linux") else None)


def _write_fresh(name: str, reserved: np.ndarray, start: int, stop: int) -> None:
    """Rows start..stop of a reservation, never written before, as in a fresh tree.

    Their pages become memory in one madvise call rather than one page fault each (a
    fault costs ~1 µs in this VM: 0.63 against 0.40 ns a byte here), and the rows whose
    fresh value is 0 are left as the kernel gives them, zeroed."""
    if start >= stop:
        return
    _populate(reserved, start, stop)
    value = _fresh_value(name)
    if value:
        reserved[start:stop] = value


def _populate(reserved: np.ndarray, start: int, stop: int) -> None:
    pages = reserved  # the mapping `_reserve` made, under the array's views
    while pages is not None and not isinstance(pages, mmap.mmap):
        pages = pages.obj if isinstance(pages, memoryview) else getattr(pages, "base", None)
    if pages is None or MADV_POPULATE_WRITE is None:
        return
    row = reserved.strides[0]
    low = start * row // mmap.PAGESIZE * mmap.PAGESIZE
    high = min(len(pages), -(-stop * row // mmap.PAGESIZE) * mmap.PAGESIZE)
    try:
        pages.madvise(MADV_POPULATE_WRITE, low, high - low)
    except OSError:  # an older kernel (EINVAL), or no memory left: the writes fault instead
        pass


def _grown(need: int) -> int:
    """The rows a growth to `need` takes: an eighth more, so that growth is rare."""
    return need + need // 8


def reserve_rows() -> int:
    """`RESERVE_ROWS`, or fewer where the process's address space is limited (`ulimit -v`,
    as some clusters set it): the tree's reservations then take at most a quarter of it."""
    limit, _ = resource.getrlimit(resource.RLIMIT_AS)
    if limit == resource.RLIM_INFINITY:
        return RESERVE_ROWS
    per_row = sum(_row_bytes(dtype, width) for dtype, width in NODE_LAYOUT.values())
    return max(1, min(RESERVE_ROWS, limit // 4 // per_row))


def _row_bytes(dtype, width) -> int:
    return np.dtype(dtype).itemsize * int(np.prod(width, dtype=np.int64))


def _reserve(dtype, width, rows: int, least: int = 0) -> np.ndarray:
    """An unwritten array of `rows` rows (of `width`), zeroed: address space, not yet
    memory (an anonymous mapping, whose pages become memory once written). Where the system
    refuses that much address space, less, but at least `least` rows (the tree grows past a
    reservation by copy).

    Not numpy's own allocation: numpy asks for transparent huge pages, and where the kernel
    must compact memory to make them (its default on a busy machine), writing fresh rows
    cost ~10x more in a new process (0.29 s against 0.03 for 300 paper episodes here)."""
    row = _row_bytes(dtype, width)
    while True:
        try:
            pages = mmap.mmap(-1, rows * row, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
            return np.frombuffer(pages, dtype=dtype).reshape(rows, *width)
        except OSError:
            if rows <= least:
                raise MemoryError(f"no room for {rows:,} rows of the history tree") from None
            rows = max(least, rows // 2)
