"""The per-step record: one row per action, the fields of ARCHITECTURE.md's data flow.

Both implementations (compiled and plain) fill rows of this dtype, the evaluator scores them
and the recorder stores them, so its field names are a contract. The physical state is the
one *before* the action (what the evaluator scores); `node` is the learner's state then.
"""

from __future__ import annotations

import numpy as np

STEP_DTYPE = np.dtype(
    [
        ("episode", np.int32),
        ("step", np.int32),  # within the episode, from 0
        ("node", np.int32),  # history-tree node of the state s
        ("history_length", np.int32),
        ("action", np.int8),
        ("random", np.bool_),  # an exploration action
        ("guided", np.bool_),  # some Q(s, a) != 0 (Definition 6)
        ("energy_key", np.int16),
        ("vertical_key", np.int16),
        ("horizontal_key", np.int16),
        ("task_key", np.int16),
        ("task", np.int16),  # physical state before the action ...
        ("y", np.int16),
        ("x", np.int16),
        ("sprays", np.int16),
        ("used", np.int16),  # ... energy used since the last recharge
        ("reward", np.int8),
        ("bootstrap", np.bool_),
        ("completed", np.bool_),
        ("crashed", np.bool_),
        ("q", np.float32, (6,)),  # Q(s, .) before the update
        ("t1", np.float32, (6,)),  # temporary table from S_ene; NaN when s is guided
        ("t2", np.float32, (6,)),  # temporary table from S_pos; NaN when s is guided
        ("ene_size", np.int32),  # |S_ene|, 0 when s is guided
        ("pos_size", np.int32),  # |S_pos|, 0 when s is guided
    ]
)


def empty_records(n: int) -> np.ndarray:
    return np.zeros(n, dtype=STEP_DTYPE)
