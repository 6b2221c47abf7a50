"""docs/spec.md §4's exploration over time: the greedy-choice probability of each learning episode
comes from `LearnerConfig.exploit_at`, in the compiled loop and the reference alike, and
survives a checkpoint mid-ramp; the defaults leave every run as it was."""

import numpy as np
import pytest

from asmq.config import build_config
from asmq.dataset import generate_dataset
from asmq.reference import ReferenceLearner
from asmq.rng import SplitMix64
from asmq.training import greedy_seed, make_learner
from tests.conftest import short_battery_config
from tests.test_learners import assert_same_records

# every choice random at first, the paper's 0.9 after six learning episodes
RAMP = {"learner.exploit_start": 0.0, "learner.exploit": 0.9, "learner.exploit_ramp": 6}
LEARNERS = [
    {"learner.algo": "q"},
    {"learner.algo": "asm"},
    {"learner.algo": "asm", "learner.step_two": "all", "learner.exploration": "per-step"},
    {"learner.algo": "asm-bootstrap", "learner.step_one": "t1"},
    {"learner.algo": "asm-bootstrap", "learner.step_one": "t1", "learner.untried": "t2"},
    {"learner.algo": "asm-bootstrap", "learner.step_one": "task-cost", "learner.untried": "t2"},
]


def ids(case):
    return ",".join(f"{k.split('.')[-1]}={v}" for k, v in case.items())


def records(config, episodes):
    learner = make_learner(config)
    return [learner.run_episode().records for _ in range(episodes)]


@pytest.mark.parametrize("learner", LEARNERS, ids=ids)
def test_defaults_give_the_runs_of_a_constant_exploit(learner):
    """No schedule given, or the defaults written out (start = exploit, no ramp), or a
    start with no ramp: the same records, bit for bit."""
    base = short_battery_config(**learner, seed=5)
    same = [
        short_battery_config(**learner, seed=5, **{"learner.exploit_start": 0.3,
                                                   "learner.exploit_ramp": 0}),
        short_battery_config(**learner, seed=5, **{"learner.exploit_start": 0.1,
                                                   "learner.exploit_ramp": 0}),
    ]
    assert base.learner.exploit == 0.3 and base.learner.exploit_start == 0.3  # the fixture's
    expected = records(base, 4)
    for config in same:
        for a, b in zip(records(config, 4), expected):
            assert_same_records(a, b)


def test_a_ramp_changes_the_run_and_its_share_of_random_choices():
    """The schedule is read: with exploit rising from 0 the first episodes explore almost
    every step, the ones after the ramp as often as without it."""
    plain = short_battery_config(**{"learner.algo": "asm-bootstrap", "learner.exploit": 0.9})
    ramped = short_battery_config(**{"learner.algo": "asm-bootstrap", **RAMP})
    first = records(ramped, 1)[0]
    assert first["random"].mean() > 0.9  # exploit 0.0: every u draw explores
    assert not np.array_equal(first["action"], records(plain, 1)[0]["action"])
    learner = make_learner(ramped)
    shares = [learner.run_episode().records["random"].mean() for _ in range(10)]
    assert shares[0] > 0.9 and max(shares[7:]) < 0.4, shares


@pytest.mark.parametrize("learner", LEARNERS, ids=ids)
@pytest.mark.parametrize("similarity", ["exact", "sampled"])
def test_fast_loop_matches_reference_along_a_ramp(learner, similarity):
    """Step for step, through the ramp and past its end, greedy episodes between."""
    config = short_battery_config(**learner, **RAMP, seed=7, **{
        "learner.similarity": similarity, "learner.match_limit": 50})
    dataset = generate_dataset(config)
    fast, plain = make_learner(config, dataset), ReferenceLearner(config, dataset)
    for episode in range(9):
        assert_same_records(fast.run_episode().records, plain.run_episode(episode))
        if episode % 3 == 2:  # a greedy episode never explores, whatever the schedule says
            greedy = fast.run_episode(greedy=True).records
            assert not greedy["random"].any()
            seed = SplitMix64(greedy_seed(config.seed, episode + 1))
            assert_same_records(greedy, plain.run_episode(episode + 1, seed))
    np.testing.assert_array_equal(fast.state.q[: fast.state.n_nodes],
                                  np.array(plain.q, np.float32))


@pytest.mark.parametrize("algo", ["asm", "asm-bootstrap"])
def test_a_checkpoint_mid_ramp_resumes_identically(tmp_path, algo):
    """Saved after 3 of the 6 ramp episodes: the resumed learner goes on at episode 3's
    exploit, not at the start of the ramp, and makes the same records as a straight run."""
    from asmq.services.processes import checkpoint

    config = short_battery_config(**{"learner.algo": algo, **RAMP})
    straight, saved = make_learner(config), make_learner(config)
    for _ in range(3):
        assert_same_records(saved.run_episode().records, straight.run_episode().records)
    path = checkpoint.save(tmp_path / "r.ckpt.npz", saved, checkpoint.RunProgress("r"))
    resumed, _ = checkpoint.load(path)
    assert resumed.episode == 3
    assert (resumed.config.learner.exploit_start, resumed.config.learner.exploit_ramp) == (0.0, 6)
    for _ in range(5):  # past the ramp's end
        assert_same_records(resumed.run_episode().records, straight.run_episode().records)


def test_drqn_reads_the_schedule_too():
    """The deep baseline explores by the same formula: every step random at exploit 0,
    then its share falls as the ramp goes on."""
    pytest.importorskip("torch")
    config = short_battery_config(**{"learner.algo": "drqn", "learner.drqn.hidden": 8,
                                     "learner.drqn.embedding": 4, "env.max_steps": 200,
                                     "learner.exploit_start": 0.0, "learner.exploit": 1.0,
                                     "learner.exploit_ramp": 4})
    learner = make_learner(config)
    shares = [learner.run_episode().records["random"].mean() for _ in range(5)]
    assert shares[0] == 1.0 and shares[4] == 0.0, shares  # exploit 0, then 1 after the ramp
    assert 0.0 < shares[2] < 1.0


def old_exploit_at(learner, episode):
    """`LearnerConfig.exploit_at` before the piecewise schedule (commit f6ddf5f), verbatim."""
    if learner.exploit_ramp <= 0 or episode >= learner.exploit_ramp:
        return learner.exploit
    return learner.exploit_start + (learner.exploit - learner.exploit_start) * (
        max(episode, 0) / learner.exploit_ramp)


@pytest.mark.parametrize("start, end, ramp", [(0.0, 0.9, 5300), (0.1, 0.9, 4400),
                                              (0.3, 0.95, 7), (0.9, 0.2, 1000), (0.2, 0.9, 0)])
def test_a_ramp_is_one_case_of_the_schedule_bit_for_bit(start, end, ramp):
    """exploit_start / exploit_ramp and the two-point schedule [[0, start], [ramp, end]]
    give the same exploit_at, and both the formula of before, to the last bit."""
    ramped = build_config("paper", overrides={
        "learner.exploit_start": start, "learner.exploit": end, "learner.exploit_ramp": ramp})
    written = build_config("paper", overrides={"learner.exploit_schedule": [[0, start], [ramp, end]]}
                           if ramp else {"learner.exploit_schedule": [[0, end]]})
    for episode in [-3, *range(0, ramp + 50, max(1, ramp // 700)), ramp - 1, 10**9]:
        want = old_exploit_at(ramped.learner, episode)
        assert ramped.learner.exploit_at(episode) == want  # == on floats: the same bits
        assert written.learner.exploit_at(episode) == want


@pytest.mark.parametrize("algo", ["asm", "asm-bootstrap"])
def test_a_ramp_written_as_a_schedule_trains_the_same(algo):
    """The ramp both ways: the same records every episode and the same Q table."""
    ramp = {"learner.exploit_start": 0.0, "learner.exploit": 0.9, "learner.exploit_ramp": 6}
    schedule = {"learner.exploit_schedule": [[0, 0.0], [6, 0.9, "linear"]],
                "learner.exploit": 0.9}  # the fixture's 0.3 would contradict the schedule
    one = make_learner(short_battery_config(**{"learner.algo": algo, **ramp}, seed=4))
    two = make_learner(short_battery_config(**{"learner.algo": algo, **schedule}, seed=4))
    assert one.config.learner.exploit_points() == two.config.learner.exploit_points()
    for _ in range(9):
        assert_same_records(one.run_episode().records, two.run_episode().records)
    greedy = one.run_episode(greedy=True).records
    assert_same_records(greedy, two.run_episode(greedy=True).records)
    assert one.state.n_nodes == two.state.n_nodes
    np.testing.assert_array_equal(one.state.q[: one.state.n_nodes],
                                  two.state.q[: two.state.n_nodes])


# the paper's ε read literally, shortened: 90 % random, then 10 % from learning episode 4
STEP = {"learner.exploit_schedule": [[0, 0.1], [4, 0.9, "step"]], "learner.exploit": 0.9}


@pytest.mark.parametrize("learner", LEARNERS[1:4], ids=ids)
def test_fast_loop_matches_reference_across_a_step(learner):
    config = short_battery_config(**learner, **STEP, seed=3)
    dataset = generate_dataset(config)
    fast, plain = make_learner(config, dataset), ReferenceLearner(config, dataset)
    for episode in range(7):
        assert_same_records(fast.run_episode().records, plain.run_episode(episode))
    np.testing.assert_array_equal(fast.state.q[: fast.state.n_nodes],
                                  np.array(plain.q, np.float32))


def test_a_step_switches_the_share_of_random_choices_at_its_episode():
    learner = make_learner(short_battery_config(**{"learner.algo": "asm-bootstrap", **STEP}))
    shares = [learner.run_episode().records["random"].mean() for _ in range(8)]
    assert min(shares[:4]) > 0.6 and max(shares[4:]) < 0.4, shares


def test_a_checkpoint_before_the_step_resumes_on_the_same_schedule(tmp_path):
    """Saved at episode 2, resumed: the schedule comes back from the checkpoint's config
    (not the defaults), so the switch still comes at episode 4, as in a straight run."""
    from asmq.services.processes import checkpoint

    config = short_battery_config(**{"learner.algo": "asm-bootstrap", **STEP})
    straight, saved = make_learner(config), make_learner(config)
    for _ in range(2):
        assert_same_records(saved.run_episode().records, straight.run_episode().records)
    path = checkpoint.save(tmp_path / "r.ckpt.npz", saved, checkpoint.RunProgress("r"))
    resumed, _ = checkpoint.load(path)
    assert resumed.config == config
    assert resumed.config.learner.exploit_points() == ((0, 0.1, "linear"), (4, 0.9, "step"))
    for _ in range(4):  # across the step
        assert_same_records(resumed.run_episode().records, straight.run_episode().records)


def test_drqn_reads_a_step_schedule():
    pytest.importorskip("torch")
    config = short_battery_config(**{"learner.algo": "drqn", "learner.drqn.hidden": 8,
                                     "learner.drqn.embedding": 4, "env.max_steps": 200,
                                     "learner.exploit_schedule": [[0, 0.0], [2, 1.0, "step"]],
                                     "learner.exploit": 1.0})
    learner = make_learner(config)
    shares = [learner.run_episode().records["random"].mean() for _ in range(4)]
    assert shares[:2] == [1.0, 1.0] and shares[2:] == [0.0, 0.0], shares


def test_the_view_plots_the_run_configs_schedule():
    """The Rerun view's exploit series comes from the recording's run config: a step where the
    schedule has one; an older config (no schedule fields) its constant exploit."""
    import json

    from asmq.services.tools.replay.episodes import exploit_schedule

    config = short_battery_config(**{"learner.algo": "asm-bootstrap", **STEP})
    at = exploit_schedule(config.model_dump_json())
    assert [at(e) for e in range(6)] == [0.1] * 4 + [0.9] * 2
    old = json.loads(config.model_dump_json())
    for name in ("exploit_schedule", "exploit_start", "exploit_ramp"):
        del old["learner"][name]
    assert {exploit_schedule(json.dumps(old))(e) for e in range(6)} == {0.9}
