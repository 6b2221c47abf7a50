"""`asmq lemmas`: the paper's lemmas counted on learned tables, each count able to move."""

import numpy as np
import pytest

from asmq.lemmas import _node_physical, check_lemmas
from asmq.symbols import E
from asmq.training import make_learner
from tests.conftest import cli, short_battery_config


@pytest.fixture(scope="module")
def learned():
    learner = make_learner(short_battery_config(**{"learner.algo": "asm-bootstrap", "seed": 3}))
    records = np.concatenate([learner.run_episode().records for _ in range(6)])
    return learner, records


def physical_at_nodes(learner):
    st, ds = learner.state, learner.dataset
    return _node_physical(st.parent[: st.n_nodes], st.symbol[: st.n_nodes], st.n_nodes,
                          *ds.arrays(), ds.battery_actions, ds.reserve_actions)


def test_each_nodes_physical_state_is_the_one_the_records_saw_there(learned):
    learner, records = learned
    assert records["crashed"].any() and records["completed"].any()
    phys = physical_at_nodes(learner)
    seen = records[records["node"] >= 0]
    rows = phys[seen["node"]]
    known = rows[:, 0] >= 0
    assert known.mean() > 0.5  # only states after a crash are unknown
    want = np.stack([seen[f] for f in ("task", "y", "x", "sprays", "used")], axis=1)[known]
    np.testing.assert_array_equal(rows[known], want)


def test_a_planted_counterexample_is_counted(learned):
    learner, _ = learned
    before = {c.name: c.counterexamples for c in check_lemmas(learner)}
    phys = physical_at_nodes(learner)
    q = learner.state.q
    node = next(n for n in range(1, learner.state.n_nodes)
                if learner.state.visited[n] and 0 <= phys[n, 0] < 5 and not q[n].any())
    saved = q[node].copy()
    try:
        q[node] = -0.5  # every Q < 0 (Lemma 1) and Q(s, e) != 0 (Lemma 5)
        after = {c.name: c.counterexamples for c in check_lemmas(learner)}
    finally:
        q[node] = saved
    assert after["Lemma 1"] == before["Lemma 1"] + 1
    assert after["Lemma 5"] == before["Lemma 5"] + 1
    assert q[node, E] == 0


def test_the_command_prints_every_lemma_and_rejects_a_missing_checkpoint(tmp_path):
    out = cli("lemmas", "--preset", "small", "--algo", "asm", "--episodes", "3")
    assert out.returncode == 0, out.stderr
    for name in ("Lemma 1", "Lemma 2", "Lemma 3", "Lemma 4", "Lemma 5", "Theorem 1"):
        assert name in out.stdout
    bad = cli("lemmas", "--checkpoint", tmp_path / "none.ckpt.npz")
    assert bad.returncode == 2 and "no checkpoint" in bad.stderr
