"""The per-step record: one row per action, the fields of docs/architecture.md's data flow.

`STEP_FIELDS` is the one table of the record's fields. `STEP_DTYPE` (what both learner
implementations fill, the evaluator scores and the recorder stores) and the codec's
columns (`asmq.schemas.codec`) are built from it, and `tests/test_schemas.py` holds it to
the `StepBlock` message of `asmq_v1.proto`. A new per-step field is a row here, a field in
the proto, and the code that fills it.

The physical state is the one *before* the action (what the evaluator scores); `node` is
the learner's state then.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StepField:
    name: str  # the record field and the StepBlock field of the same name
    dtype: type
    wire: str  # how StepBlock carries it: "block" (the block's header), or a column kind
    about: str
    width: int = 1  # values per step (6 for per-action tables)

    @property
    def column(self) -> bool:
        """Carried as a per-step column of the block (not in the block's header)."""
        return self.wire != "block"


# wire kinds: "int32" / "uint32" / "enum" (varints), "sint32" (zigzag varints), "bool",
# "guided-float" (6 per guided step: an unguided state's Q is 0 for every action),
# "tabled-float" (6 per step where a temporary table was built) and "nonzero-tabled-float"
# (the same, less the tables that are +0 for every action, which the `t2_zero` flags mark).
STEP_FIELDS: tuple[StepField, ...] = (
    StepField("episode", np.int32, "block", "episode number (learning episodes from 0)"),
    StepField("step", np.int32, "block", "step within the episode, from 0"),
    StepField("node", np.int32, "int32", "history-tree node of the state s (-1: not in the tree)"),
    StepField("history_length", np.int32, "uint32", "symbols in the history, markers included"),
    StepField("action", np.int8, "enum", "the action taken: f b l r p e = 0..5 (enum Action)"),
    StepField("random", np.bool_, "bool", "an exploration action"),
    StepField("guided", np.bool_, "bool", "some Q(s, a) != 0 (Definition 6)"),
    StepField("energy_key", np.int16, "uint32", "actions since the last e"),
    StepField("vertical_key", np.int16, "uint32", "the f/b stack's depth"),
    StepField("horizontal_key", np.int16, "uint32", "the r/l stack's depth"),
    StepField("task_key", np.int16, "uint32", "task markers in the history"),
    StepField("task", np.int16, "uint32", "physical state before the action: task index"),
    StepField("y", np.int16, "uint32", "... moves forward of the base point"),
    StepField("x", np.int16, "uint32", "... moves right of the base point"),
    StepField("sprays", np.int16, "uint32", "... sprays done on the task"),
    StepField("used", np.int16, "uint32", "... energy used since the last recharge"),
    StepField("reward", np.int8, "sint32", "the reward of docs/spec.md §2"),
    StepField("bootstrap", np.bool_, "bool", "the update bootstraps from s'"),
    StepField("completed", np.bool_, "bool", "the action completed a task"),
    StepField("crashed", np.bool_, "bool", "the UAV ran out of energy"),
    StepField("q", np.float32, "guided-float", "Q(s, .) before the update", 6),
    StepField("t1", np.float32, "tabled-float", "T1 from S_ene; NaN when s is guided", 6),
    StepField("t2", np.float32, "nonzero-tabled-float", "T2 from S_pos; NaN when s is guided",
              6),
    StepField("ene_size", np.int32, "uint32", "|S_ene|, 0 when s is guided"),
    StepField("pos_size", np.int32, "uint32", "|S_pos|, 0 when s is guided"),
)

STEP_DTYPE = np.dtype(
    [(f.name, f.dtype, (f.width,)) if f.width > 1 else (f.name, f.dtype) for f in STEP_FIELDS]
)
FLOAT_WIRES = ("guided-float", "tabled-float", "nonzero-tabled-float")  # 6 a step, some steps
# The integer and bool columns, which travel as packed varints.
VARINT_FIELDS = tuple(f for f in STEP_FIELDS
                      if f.wire in ("int32", "uint32", "enum", "sint32", "bool"))


def empty_records(n: int) -> np.ndarray:
    return np.zeros(n, dtype=STEP_DTYPE)
