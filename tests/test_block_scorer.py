"""The per-block scorer (`asmq.oracle.score_block`, what `Scorer` and so the evaluator use)
against the existing scorers: the compiled `score_steps` and the plain-Python oracle
(`OracleTables.optimal_steps`, `optimal_actions`, `evaluate`), on every step."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asmq.env import Physical
from asmq.metrics import SCORED_COLUMNS, Scorer
from asmq.oracle import OracleTables, score_steps
from asmq.records import empty_records
from asmq.training import make_learner
from tests.conftest import short_battery_config


def reference_scores(tables: OracleTables, records):
    """E, Π* mask and C* per step, one plain-Python oracle query at a time."""
    scores, masks, remaining = [], [], []
    for r in records:
        state = Physical(*(int(r[f]) for f in ("task", "y", "x", "sprays", "used")))
        optimal = tables.optimal_actions(state)
        scores.append(tables.evaluate(state, int(r["action"])))
        masks.append(sum(1 << a for a in optimal))
        remaining.append(tables.optimal_steps(state))
    return np.array(scores), np.array(masks), np.array(remaining)


def compiled_scores(tables: OracleTables, records):
    physical = [np.asarray(records[n], dtype=np.int64) for n in SCORED_COLUMNS]
    return score_steps(tables.at_field, tables.fresh, tables.forward, tables.right,
                       tables.need, tables.battery, tables.reserve, *physical)


def assert_same(scorer: Scorer, records, plain: bool = True) -> None:
    got = scorer.score_columns(records)
    for name, mine, theirs in zip(("E", "mask", "C*"), got,
                                  compiled_scores(scorer.tables, records)):
        np.testing.assert_array_equal(mine, theirs, err_msg=name)
    if plain:
        for name, mine, theirs in zip(("E", "mask", "C*"), got,
                                      reference_scores(scorer.tables, records)):
            np.testing.assert_array_equal(mine, theirs, err_msg=name)
    # the training loop's lean pass: the same E from two lookups a step, and the tally
    counts = scorer.new_counts()
    lean, total, done, crashes = scorer.score_taken(records, counts)
    np.testing.assert_array_equal(lean, got[0], err_msg="lean E")
    expected = scorer.new_counts()
    assert (total, done, crashes) == (int(got[0].sum()), *scorer.tally(records, expected))
    np.testing.assert_array_equal(counts, expected, err_msg="lean tally")


@pytest.mark.parametrize("algo", ["q", "asm", "asm-bootstrap"])
def test_every_step_of_real_episodes_scores_as_before(algo):
    """Learning and greedy episodes of a world where tasks complete and the UAV crashes."""
    config = short_battery_config(**{"learner.algo": algo, "episodes": 6})
    learner = make_learner(config)
    scorer = Scorer.for_dataset(learner.dataset)
    outcomes = {"completed": 0, "crashed": 0, "insufficient": 0}
    for episode in range(6):
        for greedy in (False, True) if episode % 3 == 2 else (False,):
            records = learner.run_episode(greedy=greedy).records
            assert_same(scorer, records)
            outcomes["completed"] += int(records["completed"].sum())
            outcomes["crashed"] += int(records["crashed"].sum())
            battery, reserve = scorer.tables.battery, scorer.tables.reserve
            outcomes["insufficient"] += int((battery - records["used"] <= reserve).sum())
    assert outcomes["completed"] and outcomes["insufficient"]
    assert outcomes["crashed"] or algo != "q"  # q wanders: its episodes crash


def test_a_paper_preset_episode_scores_as_before():
    from asmq.config import build_config

    learner = make_learner(build_config("paper", overrides={"learner.algo": "asm-bootstrap"}))
    scorer = Scorer.for_dataset(learner.dataset)
    for _ in range(3):
        assert_same(scorer, learner.run_episode().records, plain=False)


@st.composite
def states(draw):
    """Any physical state of a small world, finished ones and empty batteries included."""
    battery = draw(st.integers(6, 20))
    reserve = draw(st.integers(1, 4))
    n = draw(st.integers(1, 4))
    tasks = []
    from asmq import Task

    for _ in range(n):
        moves = draw(st.integers(1, max(1, battery - reserve - 2)))
        forward = draw(st.integers(0, moves))
        tasks.append(Task(forward, moves - forward, draw(st.integers(1, 3))))
    rows = draw(st.lists(st.tuples(st.integers(0, n), st.integers(0, 8), st.integers(0, 8),
                                   st.integers(0, 2), st.integers(0, battery - 1),
                                   st.integers(0, 5)), min_size=1, max_size=40))
    return tasks, battery, reserve, rows


@settings(max_examples=120, deadline=None)
@given(states())
def test_any_state_scores_as_before(world):
    tasks, battery, reserve, rows = world
    records = empty_records(len(rows))
    for r, (k, y, x, sprays, used, action) in zip(records, rows):
        sprays = min(sprays, tasks[k].sprays - 1) if k < len(tasks) else 0
        r["task"], r["y"], r["x"], r["sprays"], r["used"], r["action"] = (
            k, y, x, sprays, used, action)
    assert_same(Scorer(tasks, battery, reserve), records)


def test_an_empty_block_scores_nothing():
    scorer = Scorer.for_dataset(make_learner(short_battery_config()).dataset)
    scores, optimal, remaining = scorer.score_columns(empty_records(0))
    assert len(scores) == len(optimal) == len(remaining) == 0


def test_an_episode_scored_without_masks_has_the_same_totals():
    config = short_battery_config(**{"learner.algo": "asm-bootstrap", "episodes": 4})
    learner = make_learner(config)
    scorer = Scorer.for_dataset(learner.dataset)
    for _ in range(4):
        records = learner.run_episode().records
        full, lean = scorer.score_episode(records), scorer.score_episode(records, masks=False)
        assert lean.optimal_mask is None and full.optimal_mask is not None
        for name in ("total_score", "total_steps", "tasks_completed", "crashes",
                     "frontier_task"):
            assert getattr(lean, name) == getattr(full, name), name
        np.testing.assert_array_equal(lean.task_steps, full.task_steps)
        assert full.tasks_completed == int(records["completed"].sum())
        assert full.crashes == int(records["crashed"].sum())
        assert full.task_steps.sum() == len(records)


@pytest.mark.parametrize("column, value", [("sprays", 30_000), ("sprays", -3), ("used", 180),
                                           ("task", -1), ("task", 81), ("y", -2),
                                           ("action", 6)])
def test_a_step_no_world_has_is_an_error_not_a_read_outside_the_tables(column, value):
    """score_block looks C* up by (task, sprays to go, energy used + distance): a state
    outside the world would read outside its tables (a crash, or a wrong score). It
    stops at that step instead, and score_columns (and score_taken) names it."""
    scorer = Scorer.for_dataset(make_learner(short_battery_config()).dataset)
    records = empty_records(5)
    records["used"] = 3
    scorer.score_columns(records)  # a sane block scores
    records[column][2] = value
    for score in (scorer.score_columns, lambda r: scorer.score_taken(r, scorer.new_counts())):
        with pytest.raises(ValueError, match=f"step 2 of the block cannot happen.*{column} "
                                             f"{value}"):
            score(records)
