"""The oracle against a breadth-first search over the real step rule."""

from collections import deque

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from asmq import PlantProtectionEnv, Task, optimal_actions, optimal_steps, score
from asmq.env import E, Physical, is_insufficient, physical_step
from asmq.metrics import Scorer
from asmq.oracle import OracleTables
from asmq.records import empty_records


def legal_moves(tasks, state, battery, reserve):
    for action in range(6):
        if action != E and is_insufficient(state.used, battery, reserve):
            continue
        yield action, physical_step(tasks, state, action, battery, reserve)[0]


def brute_force_steps(tasks, battery, reserve):
    """Shortest number of legal actions to finish, for every state reachable from the
    start: explore the whole graph, then search backwards from the finished states."""
    start = Physical(0, 0, 0, 0, 0)
    predecessors = {start: set()}
    queue = deque([start])
    while queue:
        state = queue.popleft()
        if state.task_index >= len(tasks):
            continue
        for _, nxt in legal_moves(tasks, state, battery, reserve):
            if nxt not in predecessors:
                predecessors[nxt] = set()
                queue.append(nxt)
            predecessors[nxt].add(state)
    done = [s for s in predecessors if s.task_index >= len(tasks)]
    steps = dict.fromkeys(done, 0)
    queue = deque(done)
    while queue:
        state = queue.popleft()
        for before in predecessors[state]:
            if before not in steps:
                steps[before] = steps[state] + 1
                queue.append(before)
    return steps


@st.composite
def worlds(draw):
    battery = draw(st.integers(6, 16))
    reserve = draw(st.integers(1, 3))
    usable = battery - reserve
    n = draw(st.integers(1, 3))
    tasks = []
    for _ in range(n):
        moves = draw(st.integers(1, min(4, usable - 1)))
        forward = draw(st.integers(0, moves))
        tasks.append(Task(forward, moves - forward, draw(st.integers(1, 3))))
    walk = draw(st.lists(st.integers(0, 5), max_size=25))
    return tasks, battery, reserve, walk


def walk_states(tasks, battery, reserve, walk):
    """The start and every state a random walk of legal actions passes through."""
    state = Physical(0, 0, 0, 0, 0)
    states = [state]
    for action in walk:
        if state.task_index >= len(tasks):
            break
        if is_insufficient(state.used, battery, reserve):
            action = E
        state, *_ = physical_step(tasks, state, action, battery, reserve)
        states.append(state)
    return states


@settings(max_examples=150, deadline=None)
@given(worlds())
def test_optimal_steps_and_actions_match_brute_force(world):
    tasks, battery, reserve, walk = world
    tables = OracleTables(tasks, battery, reserve)
    truth = brute_force_steps(tasks, battery, reserve)
    for state in walk_states(tasks, battery, reserve, walk):
        assert tables.optimal_steps(state) == truth[state]
        if state.task_index >= len(tasks):
            best = set()
        else:
            best = {
                a
                for a, nxt in legal_moves(tasks, state, battery, reserve)
                if 1 + truth[nxt] == truth[state]
            }
        assert tables.optimal_actions(state) == best


def test_public_functions_on_a_hand_checked_case():
    tasks = [Task(3, 1, 2), Task(1, 0, 1)]
    assert optimal_steps(tasks, (0, 0, 0, 0, 0)) == 8  # 4 moves, 2 sprays, 1 move, 1 spray
    assert optimal_actions(tasks, (0, 0, 0, 0, 0)) == {0, 3}  # f or r first
    assert optimal_actions(tasks, (0, 3, 1, 1, 171)) == {4}
    assert optimal_actions(tasks, (0, 3, 1, 1, 172)) == {5}  # insufficient: only e
    assert optimal_actions(tasks, (0, 3, 1, 0, 171)) == {4, 5}  # recharge now or later


def oracle_episode(tasks, battery, reserve, cap=10000):
    """Follow Π* (lowest action) and return the step records."""
    env = PlantProtectionEnv(tasks, battery, reserve, cap)
    tables = OracleTables(tasks, battery, reserve)
    records = empty_records(cap)
    n = 0
    while not env.done:
        before = env.physical
        action = min(tables.optimal_actions(before))
        out = env.step(action)
        r = records[n]
        r["task"], r["y"], r["x"], r["sprays"], r["used"] = before
        r["action"], r["completed"], r["crashed"] = action, out.completed, out.crashed
        n += 1
    return records[:n], env


def test_an_oracle_driven_episode_scores_t_star(small_dataset):
    ds = small_dataset
    records, env = oracle_episode(ds.tasks, ds.battery_actions, ds.reserve_actions)
    result = score(ds, records)
    assert env.physical.task_index == len(ds.tasks)
    assert result.total_steps == result.optimal_steps == len(records)
    assert result.total_score == result.optimal_steps
    assert result.average_score == 1.0
    assert result.tasks_completed == len(ds.tasks) and result.crashes == 0


def test_an_oracle_episode_with_recharges_scores_t_star():
    tasks = [Task(2, 1, 3), Task(1, 2, 2), Task(3, 0, 1)]
    records, env = oracle_episode(tasks, 10, 2)
    result = score(tasks, records, 10, 2)
    assert (records["action"] == E).sum() >= 2
    assert result.total_score == result.optimal_steps == len(records)


def test_compiled_scorer_agrees_with_the_plain_evaluation():
    tasks = [Task(2, 1, 2), Task(1, 1, 1)]
    battery, reserve = 12, 3
    tables = OracleTables(tasks, battery, reserve)
    rng = np.random.default_rng(5)
    records = empty_records(400)
    for r in records:
        state = Physical(
            int(rng.integers(0, 2)),
            int(rng.integers(0, 5)),
            int(rng.integers(0, 5)),
            0,
            int(rng.integers(0, 12)),
        )
        state = state._replace(sprays_done=int(rng.integers(0, tasks[state.task_index].sprays)))
        r["task"], r["y"], r["x"], r["sprays"], r["used"] = state
        r["action"] = rng.integers(0, 6)
    scores, masks = Scorer(tasks, battery, reserve).score_records(records)
    for r, s, m in zip(records, scores, masks):
        state = Physical(*(int(r[f]) for f in ("task", "y", "x", "sprays", "used")))
        assert s == tables.evaluate(state, int(r["action"]))
        assert {a for a in range(6) if m >> a & 1} == tables.optimal_actions(state)
    assert set(np.unique(scores)) == {-50, -1, 1}


def test_the_scorers_scalar_step_is_the_step_rule():
    """`oracle._after`, the step rule written on one task's scalars for the scorer's speed,
    gives the physical state `kernels.step_physical` gives, in every state of a small world
    (every task, position, spray count and charge, every action)."""
    from asmq.kernels import step_physical
    from asmq.oracle import _after

    forward = np.array([2, 1, 3], dtype=np.int64)
    right = np.array([1, 0, 2], dtype=np.int64)
    need = np.array([2, 1, 3], dtype=np.int64)
    battery, reserve = 12, 2
    checked = 0
    for k in range(len(need)):
        for y in range(5):
            for x in range(4):
                for sprays in range(need[k]):
                    for used in range(battery):
                        for action in range(6):
                            want = step_physical(forward, right, need, battery, reserve, k, y,
                                                 x, sprays, used, action)[:5]
                            got = _after(forward[k], right[k], need[k], battery, k, y, x,
                                         sprays, used, action)
                            assert tuple(got) == tuple(want), (k, y, x, sprays, used, action)
                            checked += 1
    assert checked == 6 * 5 * 4 * battery * int(need.sum())
