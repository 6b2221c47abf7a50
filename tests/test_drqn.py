"""The DRQN baseline (`asmq.drqn`): the records keep the rules, the actor is the network,
runs are seeded, greedy episodes are frozen, several environments hand over whole episodes
in the order they end, checkpoints carry the environments in flight, and it learns a tiny
world."""

import io

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from asmq import drqn_lanes  # noqa: E402
from asmq.config import ConfigError, build_config  # noqa: E402
from asmq.env import PlantProtectionEnv  # noqa: E402
from asmq.learners.drqn import START, DRQNLearner  # noqa: E402
from asmq.learners.tabular import TabularLearner  # noqa: E402
from asmq.training import (  # noqa: E402
    EpisodeResult,
    make_learner,  # noqa: E402
    train,
)
from asmq.tree import history_keys  # noqa: E402
from tests.conftest import cli, run_asmq, short_battery_config  # noqa: E402

# small and quick: updates start after a few dozen ticks
FAST = {
    "learner.algo": "drqn",
    "learner.drqn.hidden": 16,
    "learner.drqn.embedding": 8,
    "learner.drqn.segment": 8,
    "learner.drqn.batch": 4,
    "learner.drqn.replay_capacity": 2000,
    "learner.drqn.learning_starts": 50,
    "learner.drqn.train_every": 4,
    "learner.drqn.target_every": 10,
}


# fields one move ahead needing one or two sprays: completions and crashes in every episode
NEAR = {"farm.layout": "1d", "farm.distance_max_m": 120.0, "farm.area_max_m2": 450.0}


def drqn_config(**overrides):
    return short_battery_config(**(FAST | {"env.max_steps": 400} | overrides))


def assert_same_records(a, b):
    assert a.dtype == b.dtype and len(a) == len(b)
    for name in a.dtype.names:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def replay_through_env(trainer, records):
    """Check every record against PlantProtectionEnv driven by the recorded actions."""
    env = PlantProtectionEnv(
        trainer.dataset.tasks,
        trainer.dataset.battery_actions,
        trainer.dataset.reserve_actions,
        trainer.config.env.max_steps,
    )
    for i, r in enumerate(records):
        assert r["step"] == i and r["node"] == -1
        assert tuple(r[["task", "y", "x", "sprays", "used"]].item()) == tuple(env.physical)
        assert r["history_length"] == len(env.history)
        keys = tuple(r[["energy_key", "vertical_key", "horizontal_key", "task_key"]].item())
        assert keys == history_keys(env.history)
        out = env.step(int(r["action"]))
        assert (r["reward"], r["bootstrap"], r["completed"], r["crashed"]) == (
            out.reward,
            out.bootstrap,
            out.completed,
            out.crashed,
        )
    assert env.done
    assert np.isnan(records["t1"]).all() and np.isnan(records["t2"]).all()
    assert (records["ene_size"] == 0).all() and (records["pos_size"] == 0).all()
    np.testing.assert_array_equal(records["guided"], (records["q"] != 0).any(axis=1))
    return env


LANES = pytest.mark.parametrize("envs", [1, 4])


@LANES
def test_records_obey_the_rules_and_carry_the_history_keys(envs):
    trainer = DRQNLearner(drqn_config(**NEAR, **{"learner.exploit": 0.8, "seed": 1,
                                                 "learner.drqn.envs": envs}))
    completed = crashed = 0
    for episode in range(6):
        result = trainer.run_episode()
        records = result.records
        assert (records["episode"] == episode).all()
        env = replay_through_env(trainer, records)
        s = result.summary
        assert s.total_steps == len(records) == env.steps
        assert s.total_reward == records["reward"].sum()
        assert s.tasks_completed == records["completed"].sum() and s.crashes == env.crashes
        assert s.random_steps == records["random"].sum() and s.history_nodes == 0
        completed += records["completed"].sum()
        crashed += records["crashed"].sum()
    assert completed > 0 and crashed > 0 and trainer.updates > 0
    assert trainer.history_nodes == 0


@pytest.mark.parametrize("envs", [1, 3])
def test_the_actor_is_the_network_read_over_the_whole_history(envs):
    """Q in the records (the actor's carried LSTM state) equals the torch network run from a
    zero state over the start symbol and the history, markers and crash resets included."""
    config = drqn_config(
        **NEAR, **{"learner.drqn.learning_starts": 10**6, "learner.exploit": 0.8, "seed": 1,
                   "learner.drqn.envs": envs}
    )  # no update: one network for the whole episode
    trainer = DRQNLearner(config)
    learned = [trainer.run_episode().records for _ in range(envs)][-1]  # from the last lane
    greedy = trainer.run_episode(greedy=True).records  # the greedy lane's own state
    assert learned["completed"].sum() >= 3
    for records in (learned, greedy):
        assert_q_is_the_network(trainer, records)


def assert_q_is_the_network(trainer, records):
    assert records["crashed"].sum() >= 3
    env = PlantProtectionEnv(trainer.dataset.tasks, 30, 8, trainer.config.env.max_steps)
    hidden = trainer.config.learner.drqn.hidden
    zero = (torch.zeros(1, 1, hidden), torch.zeros(1, 1, hidden))
    checked = 0
    for i, r in enumerate(records):
        if i % 5 == 0 or r["crashed"] or (i and records["crashed"][i - 1]):
            symbols = torch.tensor([[START, *env.history]])
            with torch.no_grad():
                q = trainer.online(symbols, zero)[0, -1].numpy()
            np.testing.assert_allclose(r["q"], q, rtol=1e-4, atol=1e-5)
            checked += 1
        env.step(int(r["action"]))
    assert checked > 20


@LANES
def test_same_seed_same_run_other_seed_other_run(envs):
    config = drqn_config(**{"learner.drqn.envs": envs})
    first, again = DRQNLearner(config), DRQNLearner(config)
    for _ in range(2 * envs):
        assert_same_records(first.run_episode().records, again.run_episode().records)
    assert first.updates > 0
    assert all(
        torch.equal(a, b) for a, b in zip(first.online.parameters(), again.online.parameters())
    )
    other = DRQNLearner(config.model_copy(update={"seed": 5}))
    other.run_episode()
    assert not np.array_equal(
        other.run_episode().records["action"], first.run_episode().records["action"]
    )


@LANES
def test_blocks_join_up_to_the_whole_episode(envs):
    config = drqn_config(**{"learner.drqn.envs": envs})
    whole, blocks = DRQNLearner(config), DRQNLearner(config)
    whole.run_episode()
    blocks.run_episode()
    expected = whole.run_episode().records
    blocks.start_episode()
    parts = []
    while not blocks.episode_done:
        parts.append(blocks.run_block(37).copy())
    blocks.finish_episode()
    assert max(len(p) for p in parts) == 37
    assert_same_records(np.concatenate(parts), expected)


def parameters(trainer):
    return {k: v.clone() for k, v in trainer.online.state_dict().items()} | {
        "target." + k: v.clone() for k, v in trainer.target.state_dict().items()
    }


@LANES
def test_greedy_episodes_are_frozen_and_leave_the_learning_run_unchanged(envs):
    config = drqn_config(**{"learner.drqn.envs": envs})
    mixed, alone = DRQNLearner(config), DRQNLearner(config)
    for _ in range(3):
        assert_same_records(mixed.run_episode().records, alone.run_episode().records)
        before = parameters(mixed)
        counters = (mixed.learn_steps, mixed.updates, mixed.episode, mixed.started)
        lanes = mixed.lanes.lane.copy(), mixed.lanes.h.copy()
        replay = mixed.replay.symbol.copy(), mixed.replay.action.copy()
        rng = mixed.rng.bit_generator.state, int(mixed.act_rng[0])
        greedy = mixed.run_episode(greedy=True)
        assert greedy.summary.greedy and not greedy.records["random"].any()
        assert greedy.summary.random_steps == 0
        replay_through_env(mixed, greedy.records)
        after = parameters(mixed)
        assert all(torch.equal(before[k], after[k]) for k in before)
        assert (mixed.learn_steps, mixed.updates, mixed.episode, mixed.started) == counters
        assert np.array_equal(mixed.lanes.lane, lanes[0])
        assert np.array_equal(mixed.lanes.h, lanes[1])
        assert np.array_equal(mixed.replay.symbol, replay[0])
        assert np.array_equal(mixed.replay.action, replay[1])
        assert (mixed.rng.bit_generator.state, int(mixed.act_rng[0])) == rng
    assert_same_records(mixed.run_episode().records, alone.run_episode().records)


@LANES
def test_state_dict_round_trip_continues_the_run_exactly(envs):
    """Saved between episodes with environments in flight (mid-episode, or ended and not
    yet handed over), a resumed learner hands over exactly the episodes that follow."""
    config = drqn_config(**{"learner.drqn.envs": envs, "farm.tasks": 1, "env.max_steps": 300,
                            "learner.exploit": 0.2})
    straight, saved = DRQNLearner(config), DRQNLearner(config)
    for _ in range(envs + 2):
        straight.run_episode()
        saved.run_episode()
    status = saved.lanes.lane[:, drqn_lanes.STATUS]
    if envs > 1:
        assert (status == drqn_lanes.RUNNING).any() and (saved.lanes.lane[:, drqn_lanes.STEPS] > 0).all()
    buffer = io.BytesIO()
    torch.save(saved.state_dict(), buffer)
    buffer.seek(0)
    resumed = DRQNLearner(config)
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    assert resumed.episode == envs + 2
    for _ in range(envs + 2):
        assert_same_records(resumed.run_episode().records, straight.run_episode().records)
        assert_same_records(resumed.run_episode(greedy=True).records,
                            straight.run_episode(greedy=True).records)
    other = DRQNLearner(config.model_copy(update={"learner": config.learner.model_copy(
        update={"drqn": config.learner.drqn.model_copy(update={"envs": envs + 1})})}))
    with pytest.raises(ValueError, match="environments"):
        other.load_state_dict(saved.state_dict())


def random_walk_config(envs, episodes=40, **overrides):
    """The tiny world explored at random: episodes end after a few to a hundred steps."""
    return tiny_world_config(0).model_copy(update={"episodes": episodes}).model_copy(
        update={"learner": tiny_world_config(0).learner.model_copy(update={
            "exploit": 0.0, "drqn": tiny_world_config(0).learner.drqn.model_copy(
                update={"envs": envs, **overrides})})})


def test_lanes_hand_over_episodes_in_the_order_they_end():
    """Episodes are handed over in the order they end (on the lanes' common clock of ticks;
    lanes that end on the same tick in lane order), a lane beginning its next episode on the
    tick its last one ended; every episode keeps the rules, and every learning step is in
    some episode's records, no episode begun past the budget."""
    envs = 6
    trainer = DRQNLearner(random_walk_config(envs, episodes=25))
    clock = [0] * envs  # the tick each lane's episode began
    ends, steps = [], 0
    for episode in range(25):
        trainer.start_episode()
        records = trainer.run_block(10**6).copy()
        lane = trainer._serving
        summary = trainer.finish_episode()
        assert summary.episode == episode and (records["episode"] == episode).all()
        replay_through_env(trainer, records)
        ends.append((clock[lane] + len(records), lane))
        clock[lane] += len(records)
        steps += len(records)
    assert ends == sorted(ends) and len({lane for _, lane in ends}) == envs, ends
    assert len({tick for tick, _ in ends[:envs]}) > 2
    assert trainer.started == 25 == trainer.episode
    assert (trainer.lanes.lane[:, drqn_lanes.STATUS] == drqn_lanes.IDLE).all()
    assert trainer.learn_steps == steps and trainer.updates > 0


def test_lanes_that_end_on_the_same_tick_are_handed_over_in_lane_order():
    """Every episode runs to a cap too short to finish the tasks: the lanes start together
    and end together, and their episodes are numbered in lane order, round after round,
    each episode the whole cap (every step taken is in the records)."""
    envs = 4
    config = drqn_config(**{"learner.drqn.envs": envs, "env.max_steps": 20, "episodes": 3 * envs})
    trainer = DRQNLearner(config)
    served = []
    for episode in range(3 * envs):
        trainer.start_episode()
        records = trainer.run_block(10**6).copy()
        served.append(trainer._serving)
        assert trainer.finish_episode().episode == episode and len(records) == 20
        assert (records["episode"] == episode).all() and (records["step"] == np.arange(20)).all()
    assert served == list(range(envs)) * 3
    assert trainer.learn_steps == 3 * envs * 20 and trainer.started == 3 * envs


def test_the_replay_holds_each_lane_history_and_its_state():
    """Each lane's ring is its own stream of ticks (the start symbol, the actions, markers,
    crash resets), with the action, reward and bootstrap flag on the ticks acted from, and
    the stored state every `segment` ticks is the network's state before that tick."""
    config = drqn_config(**NEAR, **{"learner.drqn.envs": 2, "learner.drqn.learning_starts": 10**6,
                                    "learner.exploit": 0.8, "seed": 3})
    trainer = DRQNLearner(config)
    episodes = [trainer.run_episode().records for _ in range(2)]  # one per lane, no wrap
    replay, seg = trainer.replay, config.learner.drqn.segment
    hidden = config.learner.drqn.hidden
    matched = set()
    for records in episodes:
        symbols, resets, acted = [START], [True], []
        for r in records:
            acted.append((len(symbols) - 1, r["action"], r["reward"], r["bootstrap"]))
            symbols.append(int(r["action"]))
            resets.append(False)
            if r["completed"]:
                symbols.append(6)
                resets.append(False)
            if r["crashed"]:
                symbols += [START] + [6] * int(r["task"] + r["completed"])
                resets += [True] + [False] * int(r["task"] + r["completed"])
        n = len(symbols)
        lane = next(e for e in range(2) if e not in matched
                    and np.array_equal(replay.symbol[e, :n], symbols))
        matched.add(lane)
        assert trainer.lanes.lane[lane, drqn_lanes.HEAD] == n  # not begun again: not asked yet
        np.testing.assert_array_equal(replay.reset[lane, :n], resets)
        ticks, actions, rewards, boots = map(np.array, zip(*acted))
        np.testing.assert_array_equal(replay.action[lane, ticks], actions)
        np.testing.assert_array_equal(replay.reward[lane, ticks], rewards)
        np.testing.assert_array_equal(replay.bootstrap[lane, ticks], boots)
        assert (np.delete(replay.action[lane, :n], ticks) == -1).all()
        for slot in range(1, n // seg):
            tick = slot * seg
            first = max(i for i in range(tick) if resets[i])  # the state's last reset
            zero = (torch.zeros(1, 1, hidden), torch.zeros(1, 1, hidden))
            with torch.no_grad():
                _, (h, c) = trainer.online.lstm(
                    trainer.online.embed(torch.tensor([symbols[first:tick]])), zero)
            np.testing.assert_allclose(replay.h[lane, slot], h[0, 0], rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(replay.c[lane, slot], c[0, 0], rtol=1e-4, atol=1e-5)
    assert matched == {0, 1}


def test_greedy_episodes_stop_on_the_task_budget():
    """As the tabular learners' do: a greedy episode that spends
    `learner.greedy_task_budget` steps on one task stops there."""
    config = tiny_world_config(0)
    config = config.model_copy(update={"learner": config.learner.model_copy(
        update={"greedy_task_budget": 30})})
    result = DRQNLearner(config).run_episode(greedy=True)  # untrained: never sprays
    assert result.summary.stopped and result.summary.total_steps == 30
    assert len(result.records) == 30 and not result.summary.terminated


def tiny_world_config(seed):
    """One field one move ahead, one spray, a 30-action battery, 100 steps per episode."""
    return build_config(
        "small",
        overrides={
            "learner.algo": "drqn",
            "farm.tasks": 1,
            "farm.layout": "1d",
            "farm.distance_min_m": 120.0,
            "farm.distance_max_m": 120.0,
            "farm.area_min_m2": 300.0,
            "farm.area_max_m2": 450.0,
            "uav.endurance_min": 5.0,
            "env.max_steps": 100,
            "learner.drqn.envs": 1,  # sized for one environment (60 episodes of it)
            "learner.drqn.hidden": 32,
            "learner.drqn.segment": 16,
            "learner.drqn.batch": 16,
            "learner.drqn.learning_starts": 64,
            "learner.drqn.train_every": 4,
            "learner.drqn.target_every": 100,
            "learner.drqn.lr": 5e-4,
            "seed": seed,
        },
    )


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_learning_happens_on_a_tiny_world(seed):
    config = tiny_world_config(seed)
    trainer, untrained = DRQNLearner(config), DRQNLearner(config)
    task = trainer.dataset.tasks[0]
    assert (task.forward, task.right, task.sprays) == (1, 0, 1)
    start = trainer.run_episode(greedy=True).summary
    assert not start.terminated  # the untrained greedy policy never sprays the field
    for _ in range(60):
        trainer.run_episode()
    learned = trainer.run_episode(greedy=True)
    assert learned.summary.terminated and learned.summary.total_steps <= 10
    # the spray that completes the task: its value rose toward its reward (1), above the rest
    last = learned.records[-1]
    assert last["completed"] and last["action"] == 4 and last["reward"] == 1
    hidden = config.learner.drqn.hidden
    zero = (torch.zeros(1, 1, hidden), torch.zeros(1, 1, hidden))
    history = torch.tensor([[START, *learned.records["action"][:-1].tolist()]])
    with torch.no_grad():
        before = untrained.online(history, zero)[0, -1, 4].item()
    others = np.delete(last["q"], 4)
    assert last["q"][4] > before + 0.15 and last["q"][4] > others.max() + 0.15


def test_train_and_make_learner_pick_the_learner():
    config = build_config(
        "small", overrides=FAST | {"episodes": 2, "env.max_steps": 300, "farm.tasks": 3}
    )
    results = list(train(config))
    assert len(results) == 2 and all(isinstance(r, EpisodeResult) for r in results)
    assert [r.episode for r in results] == [0, 1] and len(results[0].records) > 0
    assert isinstance(make_learner(config), DRQNLearner)
    assert type(make_learner(build_config("small"))) is TabularLearner


def test_drqn_config_is_validated():
    with pytest.raises(ConfigError, match="replay_capacity"):
        build_config("small", overrides={"learner.drqn.replay_capacity": 10})
    with pytest.raises(ConfigError, match="device"):
        build_config("small", overrides={"learner.drqn.device": "tpu"})
    with pytest.raises(ConfigError, match="lr"):
        build_config("small", overrides={"learner.drqn.lr": 0})
    for envs in (0, -3):  # at least one environment, said in one line, here and on the CLI
        with pytest.raises(ConfigError, match=r"learner\.drqn\.envs.*greater than or equal to 1"):
            build_config("small", overrides={"learner.algo": "drqn", "learner.drqn.envs": envs})
        proc = cli("train", "--preset", "small", "--algo", "drqn", "--set",
                   f"learner.drqn.envs={envs}", "--episodes", "1")
        assert proc.returncode == 2 and proc.stdout == "", proc.stdout
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "learner.drqn.envs" in lines[0] and f"got {envs}" in lines[0]
    with pytest.raises(ConfigError, match="each of the 64 environments"):
        build_config("small", overrides={"learner.drqn.envs": 64,
                                         "learner.drqn.replay_capacity": 64 * 60})
    if not torch.cuda.is_available():
        config = drqn_config(**{"learner.drqn.device": "cuda"})
        with pytest.raises(ConfigError, match="CUDA"):
            DRQNLearner(config)
        assert DRQNLearner(drqn_config(**{"learner.drqn.device": "auto"})).device.type == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_cuda_asked_for_where_there_is_none_is_one_line_and_exit_2(tmp_path):
    """As bad input, not a fault: `asmq train` and `asmq run` say it in one line and exit 2,
    and `asmq run` does not offer to start the same command again."""
    cuda = ("--preset", "small", "--algo", "drqn", "--episodes", "1",
            "--set", "learner.drqn.device=cuda")
    proc = cli("train", *cuda)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "torch sees no CUDA device" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_asmq("run", *cuda, "--out", tmp_path, "--run", "cu", "--quiet", cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "torch sees no CUDA device" in proc.stdout and "start it again" not in proc.stdout
    assert "Traceback" not in proc.stdout + proc.stderr
