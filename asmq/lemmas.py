"""The paper's Theorem 1 and Lemmas 1-5 (§4) checked on a learned Q table.

The lemmas are statements about every state of a table "learned by Algorithm 4". Here each
is checked on the states a learner has actually been in (the visited nodes of its history
tree), with the physical state of each node rebuilt by replaying its history through the
rules, and Π* from the exact oracle. A counterexample is a state where the premise holds and
the conclusion does not. States after a crash are left out: their history (the markers
alone) does not say how many sprays the current field already had.

- Lemma 1: some Q(s, a) >= 0.
- Lemma 2: Q(s, p) > 0 => p is optimal (the paper writes π = e; its proof shows p) and
  every other Q(s, a) = 0.
- Lemma 3: Q(s, f) > 0 => f is optimal and every other Q(s, a) = 0.
- Lemma 4: Q(s, b) <= 0.
- Lemma 5: Q(s, e) = 0.
- Theorem 1, the part its proof's cases use: in a guided state, acting on Q (the greedy
  action, every one of a tie) is optimal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from asmq.kernels import step_physical
from asmq.metrics import Scorer
from asmq.symbols import MARKER, B, E, F, P


@dataclass(frozen=True)
class LemmaCheck:
    name: str
    statement: str
    premise: int  # examined states where the premise holds
    counterexamples: int

    @property
    def holds(self) -> bool:
        return self.counterexamples == 0


@numba.njit(cache=True)
def _node_physical(parent, symbol, n, forward, right, need, battery, reserve):
    """The physical state at each node (the state before acting from it) and whether it is
    known: -1 rows for prefix nodes (an action that completed a task, before its marker),
    crashed actions, and the marker chain after a crash."""
    phys = np.full((n, 5), -1, dtype=np.int64)
    after = np.full((n, 5), -1, dtype=np.int64)  # a completing action's node: the state after
    phys[0, :] = 0
    for c in range(1, n):
        p = parent[c]
        sym = symbol[c]
        if sym == MARKER:
            if after[p, 0] >= 0:  # the marker of a completed task
                phys[c, :] = after[p, :]
            continue
        if phys[p, 0] < 0 or phys[p, 0] >= len(forward):
            continue
        k, y, x, sp, used, _, _, completed, crashed = step_physical(
            forward, right, need, battery, reserve,
            phys[p, 0], phys[p, 1], phys[p, 2], phys[p, 3], phys[p, 4], sym)
        if crashed:
            continue
        row = after[c] if completed else phys[c]
        row[0], row[1], row[2], row[3], row[4] = k, y, x, sp, used
    return phys


def check_lemmas(learner) -> list[LemmaCheck]:
    """Every lemma's counts over the visited states of a tabular learner."""
    st, dataset = learner.state, learner.dataset
    n = st.n_nodes
    forward, right, need = dataset.arrays()
    phys = _node_physical(st.parent[:n], st.symbol[:n], n, forward, right, need,
                          dataset.battery_actions, dataset.reserve_actions)
    keep = (st.visited[:n] == 1) & (phys[:, 0] >= 0) & (phys[:, 0] < len(forward))
    phys, q = phys[keep], st.q[:n][keep].astype(np.float64)
    columns = dict(zip(("task", "y", "x", "sprays", "used"), phys.T, strict=True))
    columns["action"] = np.zeros(len(phys), dtype=np.int64)
    _, optimal, _ = Scorer(dataset.tasks, dataset.battery_actions,
                           dataset.reserve_actions).score_columns(columns)
    is_optimal = (optimal[:, None] >> np.arange(6)) & 1 == 1

    def others_zero(a: int) -> np.ndarray:
        return (np.delete(q, a, axis=1) == 0).all(axis=1)

    guided = (q != 0).any(axis=1)
    greedy = q == q.max(axis=1, keepdims=True)
    p_premise, f_premise = q[:, P] > 0, q[:, F] > 0
    checks = [
        ("Lemma 1", "some Q(s, a) >= 0", np.ones(len(q), bool), q.max(axis=1) < 0),
        ("Lemma 2", "Q(s, p) > 0 => p optimal, other Q(s, a) = 0", p_premise,
         p_premise & ~(is_optimal[:, P] & others_zero(P))),
        ("Lemma 3", "Q(s, f) > 0 => f optimal, other Q(s, a) = 0", f_premise,
         f_premise & ~(is_optimal[:, F] & others_zero(F))),
        ("Lemma 4", "Q(s, b) <= 0", np.ones(len(q), bool), q[:, B] > 0),
        ("Lemma 5", "Q(s, e) = 0", np.ones(len(q), bool), q[:, E] != 0),
        ("Theorem 1", "guided s => every greedy action is optimal", guided,
         guided & (greedy & ~is_optimal).any(axis=1)),
    ]
    return [LemmaCheck(name, text, int(premise.sum()), int(bad.sum()))
            for name, text, premise, bad in checks]


def report(checks: list[LemmaCheck]) -> str:
    """One line per lemma; the first check (Lemma 1) counts every examined state."""
    lines = [f"{checks[0].premise:,} learned states examined (visited, physical state known)"]
    for c in checks:
        verdict = "holds" if c.holds else f"{c.counterexamples:,} counterexamples"
        lines.append(f"{c.name:<9}  {c.statement:<46} premise in {c.premise:>10,}: {verdict}")
    return "\n".join(lines)
