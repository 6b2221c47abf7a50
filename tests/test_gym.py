"""The Gymnasium wrapper keeps the API contract and the rules of `asmq.env` (docs/spec.md §5)."""

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from asmq.config import build_config
from asmq.dataset import generate_dataset
from asmq.gym import ENV_ID, PlantProtectionGymEnv
from asmq.oracle import optimal_actions, optimal_steps


@pytest.fixture(scope="module")
def small():
    config = build_config("small")
    return config, generate_dataset(config)


def strict_check(env):
    # check_env reports many problems only as warnings; make them fail the test.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)


def test_check_env_small(small):
    config, dataset = small
    strict_check(PlantProtectionGymEnv(config, dataset))
    strict_check(PlantProtectionGymEnv(config, dataset, with_physical=True, with_evaluation=True))


def test_check_env_paper_preset_by_default():
    env = PlantProtectionGymEnv()
    assert len(env.world.tasks) == build_config("paper").farm.tasks
    assert env.world.max_steps == 6000
    assert (env.world.battery_actions, env.world.reserve_actions) == (180, 8)
    strict_check(env)


def test_make_after_import():
    assert ENV_ID in gymnasium.registry
    env = gymnasium.make(ENV_ID)
    obs, info = env.reset(seed=3)
    assert isinstance(env.unwrapped, PlantProtectionGymEnv)
    assert obs.shape == (0,)
    obs, reward, terminated, truncated, info = env.step(0)
    assert list(obs) == [0] and reward == 0 and not terminated and not truncated
    env.close()


def test_importing_twice_does_not_register_twice():
    # `import asmq` registers the environment. A second, unguarded register() only warns,
    # so reload the package with warnings as errors, in a fresh interpreter so that the
    # reloaded modules do not leak into the other tests.
    code = ("import importlib, gymnasium, asmq; importlib.reload(asmq); "
            f"assert list(gymnasium.registry).count({ENV_ID!r}) == 1")
    subprocess.run([sys.executable, "-W", "error", "-c", code], check=True)


def test_optimal_episode_scores_one_every_step(small):
    config, dataset = small
    battery, reserve = dataset.battery_actions, dataset.reserve_actions
    env = PlantProtectionGymEnv(config, dataset, with_physical=True, with_evaluation=True)
    obs, info = env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        best = optimal_actions(dataset.tasks, info["physical"], battery, reserve)
        assert info["optimal_actions"] == best
        obs, reward, terminated, truncated, info = env.step(min(best))
        steps += 1
        assert info["score"] == 1
        assert list(obs) == env.world.history
        assert info["physical"] == env.world.physical
    assert terminated and not truncated
    assert info["optimal_actions"] == set()
    assert steps == optimal_steps(dataset.tasks, (0, 0, 0, 0, 0), battery, reserve)


def test_wrong_action_scores_below_one(small):
    config, dataset = small
    env = PlantProtectionGymEnv(config, dataset, with_evaluation=True)
    env.reset()
    _, _, _, _, info = env.step(1)  # `b` at the base point goes nowhere
    assert info["score"] == -1


def test_observation_is_history_including_markers_and_crashes(small):
    config, dataset = small
    env = PlantProtectionGymEnv(config, dataset)
    obs, _ = env.reset()
    crashed = False
    for _ in range(dataset.battery_actions):  # fly ahead until the battery runs out
        obs, _, _, _, info = env.step(0)
        assert obs.dtype == np.int64 and list(obs) == env.world.history
        crashed = crashed or info["crashed"]
    assert crashed and list(obs) == env.world.history


def test_extra_info_only_when_asked(small):
    config, dataset = small
    plain = PlantProtectionGymEnv(config, dataset)
    for info in (plain.reset()[1], plain.step(0)[4]):
        assert set(info) == {"bootstrap", "completed", "crashed"}

    full = PlantProtectionGymEnv(config, dataset, with_physical=True, with_evaluation=True)
    _, info = full.reset()
    assert set(info) == {"bootstrap", "completed", "crashed", "physical", "optimal_actions"}
    assert tuple(info["physical"]) == (0, 0, 0, 0, 0)
    info = full.step(0)[4]
    assert set(info) == {
        "bootstrap",
        "completed",
        "crashed",
        "physical",
        "optimal_actions",
        "score",
    }
    assert tuple(info["physical"]) == (0, 1, 0, 0, 1)


def test_reward_and_flags_match_the_plain_env(small):
    config, dataset = small
    env = PlantProtectionGymEnv(config, dataset)
    env.reset()
    _, reward, terminated, truncated, info = env.step(0)
    assert (reward, info["bootstrap"], terminated, truncated) == (0, True, False, False)


def test_seed_seeds_np_random_only(small):
    config, dataset = small
    env = PlantProtectionGymEnv(config, dataset)
    obs_a, _ = env.reset(seed=1)
    draw_a = env.np_random.integers(1 << 30)
    obs_b, _ = env.reset(seed=1)
    assert env.np_random.integers(1 << 30) == draw_a
    assert list(obs_a) == list(obs_b) == []


def test_render_ansi(small):
    config, dataset = small
    env = PlantProtectionGymEnv(config, dataset, render_mode="ansi")
    env.reset()
    env.step(0)
    line = env.render()
    assert isinstance(line, str) and "\n" not in line
    assert "task 1/10" in line and "y=1 x=0" in line
    assert PlantProtectionGymEnv(config, dataset).render() is None
    with pytest.raises(ValueError):
        PlantProtectionGymEnv(config, dataset, render_mode="human")
