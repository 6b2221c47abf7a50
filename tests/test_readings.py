"""Algorithm 4's readings and asm-bootstrap's extensions as flags, and episodes judged as
docs/spec.md §3 says: steps against T*, the frontier task, per-task steps against C*."""

import numpy as np
import pytest

from asmq import Task
from asmq.config import ConfigError, RunConfig, build_config
from asmq.metrics import TASK_BUDGET_FACTOR, Scorer
from asmq.training import make_learner
from tests.conftest import short_battery_config
from tests.test_oracle import oracle_episode


def test_asm_follows_the_paper_and_asm_bootstrap_its_measured_defaults():
    asm = build_config("paper").learner
    assert (asm.step_two, asm.exploration, asm.untried, asm.gamma, asm.step_cost) == (
        "not-e", "per-choice", "zero", 1.0, 0.0)
    boot = build_config("paper", overrides={"learner.algo": "asm-bootstrap"}).learner
    # step one stays the paper's T1: task cost is a planning extension, never the default
    assert (boot.untried, boot.step_one) == ("t2", "t1")
    chosen = build_config("paper", overrides={"learner.algo": "asm-bootstrap",
                                              "learner.untried": "zero"})
    assert chosen.learner.untried == "zero"
    assert RunConfig.model_validate(chosen.model_dump()) == chosen


@pytest.mark.parametrize("overrides, needle", [
    ({"learner.gamma": 0.9}, "extension of asm-bootstrap"),
    ({"learner.algo": "q", "learner.untried": "t2"}, "extension of asm-bootstrap"),
    ({"learner.step_one": "task-cost"}, "extension of asm-bootstrap"),
    ({"learner.algo": "asm-bootstrap", "learner.step_one": "t3"}, "learner.step_one"),
    ({"learner.step_two": "some"}, "learner.step_two"),
    ({"learner.exploration": "never"}, "learner.exploration"),
    ({"learner.algo": "asm-bootstrap", "learner.gamma": 0}, "learner.gamma"),
    ({"learner.algo": "asm-bootstrap", "learner.step_cost": -1}, "learner.step_cost"),
    ({"learner.greedy_task_budget": -1}, "learner.greedy_task_budget"),
])
def test_bad_reading_flags_give_one_line(overrides, needle):
    with pytest.raises(ConfigError) as err:
        build_config("small", overrides=overrides)
    assert needle in str(err.value) and "\n" not in str(err.value)


def e_chosen_against_step_one(step_two: str, exploration: str) -> int:
    """Unguided, non-random steps whose action is e although T1 did not pick e."""
    config = short_battery_config(**{"learner.algo": "asm", "learner.step_two": step_two,
                                     "learner.exploration": exploration, "seed": 5})
    trainer = make_learner(config)
    records = np.concatenate([trainer.run_episode().records for _ in range(8)])
    mine = records[~records["guided"] & ~records["random"] & (records["action"] == 5)]
    return int((mine["t1"][:, 5] < mine["t1"].max(axis=1)).sum())


@pytest.mark.parametrize("exploration", ["per-choice", "per-step"])
def test_step_two_picks_e_only_when_it_may(exploration):
    assert e_chosen_against_step_one("not-e", exploration) == 0
    assert e_chosen_against_step_one("all", exploration) > 0


def actions(preset: str, episodes: int, **overrides) -> np.ndarray:
    config = (short_battery_config if preset == "short" else
              lambda **o: build_config(preset, overrides=o))(**overrides)
    trainer = make_learner(config)
    return np.concatenate([trainer.run_episode().records["action"] for _ in range(episodes)])


def differ(a: np.ndarray, b: np.ndarray) -> bool:
    return len(a) != len(b) or not np.array_equal(a, b)


def test_exploration_reading_and_discount_change_the_run():
    base = {"learner.algo": "asm-bootstrap", "learner.untried": "zero", "seed": 3}
    ref = actions("short", 6, **base)
    assert differ(actions("short", 6, **base, **{"learner.exploration": "per-step"}), ref)

    def q_table(**overrides):
        trainer = make_learner(short_battery_config(**base, **overrides))
        for _ in range(6):
            trainer.run_episode()
        return trainer.state.q[: trainer.state.n_nodes]

    undiscounted, discounted = q_table(), q_table(**{"learner.gamma": 0.5})
    assert undiscounted.shape == discounted.shape  # the same actions, other values
    assert np.clip(discounted, 0, None).sum() < np.clip(undiscounted, 0, None).sum()


def test_untried_actions_valued_by_t2_change_the_run():
    # untried actions only matter once some T2 is positive where a state is guided: on the
    # paper preset from about episode 20
    base = {"learner.algo": "asm-bootstrap"}
    zero = actions("paper", 30, **base, **{"learner.untried": "zero"})
    assert differ(actions("paper", 30, **base, **{"learner.untried": "t2"}), zero)


def test_step_one_by_task_cost_changes_the_run():
    # it answers once a task was done without a break and an action was punished as
    # insufficient: on the short battery within a few episodes
    base = {"learner.algo": "asm-bootstrap", "learner.exploit": 0.9, "seed": 3}
    t1 = actions("short", 10, **base, **{"learner.step_one": "t1"})
    assert differ(actions("short", 10, **base, **{"learner.step_one": "task-cost"}), t1)


def trained_with_task_cost(episodes: int = 300):
    config = build_config("paper", overrides={"learner.algo": "asm-bootstrap", "seed": 7,
                                              "dataset_seed": 7,
                                              "learner.step_one": "task-cost"})
    trainer = make_learner(config)
    for _ in range(episodes):
        trainer.run_episode(copy_records=False)
    return trainer


def test_step_one_learns_each_tasks_cost_and_the_insufficient_energy_from_the_history():
    trainer = trained_with_task_cost()
    world = trainer.dataset
    fewest = np.array([t.forward + t.right + t.sprays for t in world.tasks])
    learned, insufficient = trainer.state.task_cost[:-1], trainer.state.task_cost[-1]
    # an observed cost is a real way through the task, so never below the fewest actions
    assert (learned >= fewest).all()
    assert (learned == fewest).mean() >= 0.9
    assert insufficient == world.battery_actions - world.reserve_actions


def test_a_greedy_episode_recharges_at_the_base_point_exactly_when_the_task_would_not_fit():
    trainer = trained_with_task_cost()
    world = trainer.dataset
    top = world.battery_actions - world.reserve_actions
    cost = trainer.state.task_cost[:-1]
    records = trainer.run_episode(greedy=True).records
    # a task's base point: the episode's first step, the step after a completion, and the
    # step after a recharge taken at a base point
    base = np.zeros(len(records), dtype=bool)
    base[0] = True
    for i in range(1, len(records)):
        base[i] = records["completed"][i - 1] or (base[i - 1] and records["action"][i - 1] == 5)
    decided = base & ~records["guided"]
    assert decided.sum() >= 40  # most of the 80 tasks start in a state no learning reached
    rows = records[decided]
    would_not_fit = rows["used"] + cost[rows["task"]] > top
    assert would_not_fit.any() and not would_not_fit.all()
    np.testing.assert_array_equal(rows["action"] == 5, would_not_fit)
    # so no recharge comes a flight too late: no step where only e was optimal took another
    _, optimal = Scorer.for_dataset(world).score_records(records)
    assert not ((optimal == 1 << 5) & (records["action"] != 5)).any()


def test_an_optimal_episode_is_one_t_star_and_has_no_frontier():
    tasks = [Task(2, 1, 3), Task(1, 2, 2), Task(3, 0, 1)]
    records, _ = oracle_episode(tasks, 10, 2)
    scored = Scorer(tasks, 10, 2).score_episode(records)
    assert scored.steps_ratio == 1.0 and scored.steps_over_optimal == 0
    assert scored.frontier_task is None
    assert scored.task_steps.sum() == scored.optimal_steps == len(records)
    assert (scored.task_steps <= TASK_BUDGET_FACTOR * scored.task_optimal).all()


def test_a_wandering_task_is_the_frontier():
    tasks = [Task(2, 1, 1), Task(1, 2, 1), Task(3, 0, 1)]
    records, _ = oracle_episode(tasks, 180, 8)
    second = np.nonzero(records["task"] == 1)[0][0]
    # the same episode with 40 useless steps (b at the base point) on task 1 ...
    wander = np.repeat(records[second : second + 1], 40)
    wander["action"] = 1
    slow = np.concatenate([records[:second], wander, records[second:]])
    scored = Scorer(tasks, 180, 8).score_episode(slow)
    assert scored.frontier_task == 1 and scored.steps_over_optimal == 40
    assert scored.task_steps[1] - scored.task_optimal[1] == 40
    # ... and cut short on task 1: unfinished, so no steps / T* at all
    cut = Scorer(tasks, 180, 8).score_episode(records[: second + 1])
    assert cut.frontier_task == 1 and cut.steps_ratio is None and cut.tasks_completed == 1


def test_a_greedy_episode_without_information_stops_at_its_task_budget():
    config = build_config("paper", overrides={"learner.algo": "asm",
                                              "learner.greedy_task_budget": 300})
    trainer = make_learner(config)
    greedy = trainer.run_episode(greedy=True)
    assert greedy.summary.stopped and greedy.summary.tasks_completed < 80
    last = greedy.records["task"][-1]
    assert (greedy.records["task"] == last).sum() == 300
    scored = Scorer.for_dataset(trainer.dataset).score_episode(greedy.records)
    assert scored.frontier_task is not None and scored.frontier_task <= last
    learning = trainer.run_episode()  # learning episodes are never stopped
    assert not learning.summary.stopped
    never = make_learner(config.model_copy(update={"learner": config.learner.model_copy(
        update={"greedy_task_budget": 0})}))
    assert never.run_episode(greedy=True).summary.total_steps == config.env.max_steps


@pytest.mark.parametrize("block", [100, 300, 1024])
def test_a_budget_that_runs_out_at_a_block_boundary_ends_the_episode(block):
    """Block by block, as the trainer runs it: the block in which the budget runs out is the
    last, even when it is full (an empty block after it would be dropped by every consumer,
    a hole in the recording for ever)."""
    config = build_config("paper", overrides={"learner.algo": "asm",
                                              "learner.greedy_task_budget": 300})
    trainer = make_learner(config)
    trainer.start_episode(True)
    sizes = []
    while not trainer.episode_done:
        sizes.append(len(trainer.run_block(block)))
    assert 0 not in sizes and sum(sizes) == 300
    assert trainer.finish_episode().stopped
