"""The study table names a planning extension as such (docs/spec.md §4): beside the state-matching
rows of the same learner, never folded into them."""

from asmq.services.tools.study.report import results_table


def row(run: str, step_one: str, world: int = 0) -> dict:
    config = {"learner.algo": "asm-bootstrap", "learner.step_one": step_one,
              "learner.untried": "t2", "seed": world, "dataset_seed": world}
    return {"run": run, "config": config, "algo": "asm-bootstrap", "seed": world,
            "world": world, "cap": 6000, "similarity": "exact", "episodes": 10, "tasks": 80,
            "t_star": 721, "first_all_tasks": 5, "tail_steps": 900.0, "tail_average": 0.8,
            "tail_tasks": 80.0, "last_greedy_tasks": 80, "last_greedy_ratio": 1.01,
            "best_greedy_ratio": 1.01, "first_greedy_all": 5}


def test_task_cost_rows_are_labelled_a_planning_extension():
    table = results_table([row("p-asm-bootstrap-s0", "t1"),
                           row("p-asm-bootstrap-taskcost-s0", "task-cost")])
    lines = table.splitlines()[2:]
    assert len(lines) == 2
    assert "planning extension" not in lines[0] and "step_one=t1" in lines[0]
    assert "step_one=task-cost" in lines[1] and "**planning extension**" in lines[1]


def test_a_study_of_the_planning_rule_alone_still_says_so():
    """No variant key (every run has task-cost): the label still names it."""
    table = results_table([row("p-asm-bootstrap-s0", "task-cost"),
                           row("p-asm-bootstrap-w1-s1", "task-cost", world=1)])
    lines = table.splitlines()[2:]
    assert len(lines) == 3 and all("step_one=task-cost" in line and "planning extension" in line
                                   for line in lines)


def test_an_exploration_ramp_is_one_setting_in_the_label():
    ramped = row("p-asm-bootstrap-ramp-s0", "t1")
    ramped["config"] = ramped["config"] | {"learner.exploit_start": 0.0,
                                           "learner.exploit": 0.9, "learner.exploit_ramp": 5300}
    plain = row("p-asm-bootstrap-s0", "t1")
    plain["config"] = plain["config"] | {"learner.exploit_start": 0.9, "learner.exploit": 0.9,
                                         "learner.exploit_ramp": 0}
    lines = results_table([plain, ramped]).splitlines()[2:]
    assert len(lines) == 2 and "exploit" not in lines[0]
    assert "exploit 0 -> 0.9 over 5,300 episodes" in lines[1] and "exploit_start" not in lines[1]


def test_a_ramp_written_as_points_is_the_same_variant_and_a_step_is_labelled():
    """exploit_start/exploit_ramp and the same ramp as a schedule make one line; the literal
    reading (a step) its own, in words, with neither field name in it."""
    ramped = row("p-asm-bootstrap-ramp-s0", "t1")
    ramped["config"] = ramped["config"] | {"learner.exploit_start": 0.0,
                                           "learner.exploit": 0.9, "learner.exploit_ramp": 5300}
    points = row("p-asm-bootstrap-ramp-s1", "t1")
    points["config"] = points["config"] | {
        "learner.exploit_start": 0.0, "learner.exploit": 0.9, "learner.exploit_ramp": 0,
        "learner.exploit_schedule": [{"episode": 0, "exploit": 0.0, "segment": "linear"},
                                     {"episode": 5300, "exploit": 0.9, "segment": "linear"}]}
    step = row("p-asm-bootstrap-step-s0", "t1")
    step["config"] = step["config"] | {
        "learner.exploit_start": 0.1, "learner.exploit": 0.9, "learner.exploit_ramp": 0,
        "learner.exploit_schedule": [{"episode": 0, "exploit": 0.1, "segment": "linear"},
                                     {"episode": 2750, "exploit": 0.9, "segment": "step"}]}
    lines = results_table([ramped, points, step]).splitlines()[2:]
    assert len(lines) == 2, lines
    assert "exploit 0 -> 0.9 over 5,300 episodes" in lines[0] and "| 2 |" in lines[0]
    assert "exploit 0.1, 0.9 from 2,750" in lines[1] and "exploit_" not in lines[1]
