import pytest

from asmq import PlantProtectionEnv, Task
from asmq.env import B, E, F, L, P, Physical, R, physical_step
from asmq.symbols import MARKER

TASKS = [Task(forward=2, right=1, sprays=2), Task(forward=1, right=0, sprays=1)]


def make(**kw):
    return PlantProtectionEnv(
        tasks=TASKS,
        battery_actions=kw.pop("battery", 20),
        reserve_actions=kw.pop("reserve", 3),
        max_steps=kw.pop("cap", 100),
    )


def test_moves_clamp_at_the_base_point_and_cost_energy():
    env = make()
    env.step(B)
    env.step(L)
    assert env.physical == Physical(0, 0, 0, 0, 2)
    env.step(F)
    env.step(R)
    assert env.physical == Physical(0, 1, 1, 0, 4)
    out = env.step(E)
    assert env.physical == Physical(0, 0, 0, 0, 0) and out.reward == 0 and out.bootstrap


def test_spraying_completes_a_task_and_moves_the_base_point():
    env = make()
    for a in (F, F, R, P):
        out = env.step(a)
        assert out.reward == 0 and out.bootstrap and not out.completed
    assert env.physical.sprays_done == 1
    out = env.step(P)
    assert out.completed and out.reward == 1 and not out.bootstrap
    assert env.physical == Physical(1, 0, 0, 0, 5)
    assert env.history == [F, F, R, P, P, MARKER]
    out = env.step(F)
    out = env.step(P)
    assert out.terminated and not out.truncated and env.done


def test_spraying_off_the_field_is_legal_and_wasted():
    env = make()
    env.step(F)
    out = env.step(P)
    assert env.physical.sprays_done == 0 and out.reward == 0 and env.physical.used == 2


def test_insufficient_energy_rewards_take_precedence():
    # battery 20, reserve 3: insufficient once used >= 17
    state = Physical(0, 2, 1, 1, 17)
    nxt, reward, bootstrap, completed, crashed = physical_step(TASKS, state, P, 20, 3)
    assert completed and reward == -1 and not bootstrap  # -1 beats +1
    _, reward, bootstrap, *_ = physical_step(TASKS, state, E, 20, 3)
    assert reward == 0 and not bootstrap
    _, reward, bootstrap, *_ = physical_step(TASKS, Physical(0, 2, 1, 1, 16), P, 20, 3)
    assert reward == 1 and not bootstrap


def test_crash_clears_history_to_markers_and_keeps_sprays():
    env = make(battery=8, reserve=1)
    for a in (F, F, R, P, P):  # task 0 done, used 5
        env.step(a)
    env.step(F)
    env.step(B)
    out = env.step(F)
    assert out.crashed and env.crashes == 1
    assert env.history == [MARKER]
    assert env.physical == Physical(1, 0, 0, 0, 0)

    env = make(battery=8, reserve=1)
    for a in (F, F, R, P, B, B, F, F):
        out = env.step(a)
    assert out.crashed and env.history == [] and env.physical == Physical(0, 0, 0, 1, 0)


def test_truncation_at_the_step_cap():
    env = make(cap=3)
    for _ in range(2):
        assert not env.step(E).truncated
    out = env.step(E)
    assert out.truncated and not out.terminated
    with pytest.raises(RuntimeError):
        env.step(E)


def test_constructor_rejects_impossible_worlds():
    with pytest.raises(ValueError, match="usable"):
        PlantProtectionEnv([Task(10, 0, 1)], battery_actions=10, reserve_actions=2)
    with pytest.raises(ValueError, match="reserve"):
        PlantProtectionEnv(TASKS, battery_actions=10, reserve_actions=0)
    with pytest.raises(ValueError, match="unknown action"):
        make().step(9)
