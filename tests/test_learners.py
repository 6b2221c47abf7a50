"""The compiled loop against the plain-Python learners, and the tree's invariants."""

import os
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from asmq.config import build_config
from asmq.dataset import generate_dataset
from asmq.reference import ReferenceLearner
from asmq.training import make_learner, train
from asmq.tree import child_keys, history_keys
from tests.conftest import short_battery_config

READINGS = [
    {"learner.step_two": two, "learner.exploration": how}
    for two in ("not-e", "all")
    for how in ("per-choice", "per-step")
]
EXTENSIONS = [
    {"learner.step_one": "task-cost"},  # the planning extension (t1 is the default)
    {"learner.untried": "t2"},
    {"learner.gamma": 0.9},
    {"learner.step_cost": 0.01},
    {"learner.untried": "t2", "learner.gamma": 0.95, "learner.step_cost": 0.002,
     "learner.step_two": "all", "learner.exploration": "per-step"},
]
LEARNERS = (
    [{"learner.algo": "q"}]
    + [{"learner.algo": "asm", **reading} for reading in READINGS]
    + [{"learner.algo": "asm-bootstrap", **reading} for reading in READINGS]
    + [{"learner.algo": "asm-bootstrap", **extension} for extension in EXTENSIONS]
)
CASES = [(learner, sim) for learner in LEARNERS for sim in ("exact", "sampled")]


def case_id(case) -> str:
    return ",".join(f"{k.split('.')[-1]}={v}" for k, v in case.items())


def assert_same_records(fast, plain):
    assert fast.dtype == plain.dtype and len(fast) == len(plain)
    for name in fast.dtype.names:
        np.testing.assert_array_equal(fast[name], plain[name], err_msg=name)


@pytest.mark.parametrize("learner, similarity", CASES, ids=[
    f"{case_id(learner)}-{sim}" for learner, sim in CASES
])
def test_fast_loop_matches_reference_step_for_step(learner, similarity):
    overrides = {
        **learner,
        "learner.similarity": similarity,
        "learner.match_limit": 50,
        "seed": 11,
        # a 12-action battery: crashes happen even where step two picks e often (`all`)
        "uav.endurance_min": 2.0,
        "uav.return_reserve_s": 20.0,
    }
    config = short_battery_config(**overrides)
    dataset = generate_dataset(config)
    fast, plain = make_learner(config, dataset), ReferenceLearner(config, dataset)
    completed = crashed = 0
    for episode in range(12):  # at least 4 episodes, on until both completions and crashes
        a = fast.run_episode().records
        b = plain.run_episode(episode)
        assert_same_records(a, b)
        completed += a["completed"].sum()
        crashed += a["crashed"].sum()
        if episode >= 3 and completed and crashed:
            break
    # the comparison covered every branch of the step rule
    assert completed > 0 and crashed > 0
    np.testing.assert_array_equal(fast.state.q[: fast.state.n_nodes], np.array(plain.q, np.float32))


def test_same_seed_same_run_other_seed_other_run():
    config = build_config("small", overrides={"episodes": 2, "learner.algo": "asm"})
    first = [r.records for r in train(config)]
    again = [r.records for r in train(config)]
    other = [r.records for r in train(config.model_copy(update={"seed": 1}))]
    for a, b in zip(first, again):
        assert_same_records(a, b)
    assert not np.array_equal(first[0]["action"], other[0]["action"])


@given(st.lists(st.integers(0, 6), max_size=60))
def test_incremental_keys_equal_keys_read_off_the_history(history):
    keys = (0, 0, 0, 0)
    for symbol in history:
        keys = child_keys(keys, symbol)
    assert keys == history_keys(history)


def test_tree_nodes_hold_their_histories_keys_and_the_index_sums_are_exact():
    config = short_battery_config(**{"learner.algo": "asm"})
    trainer = make_learner(config)
    records = np.concatenate([trainer.run_episode().records for _ in range(3)])
    st_ = trainer.state
    for r in records[:: max(1, len(records) // 300)]:
        history = st_.history(int(r["node"]))
        assert len(history) == r["history_length"]
        assert history_keys(history) == tuple(
            int(r[k]) for k in ("energy_key", "vertical_key", "horizontal_key", "task_key")
        )
        assert history_keys(history) == tuple(int(v) for v in st_.keys[r["node"]])
    visited = st_.order[: st_.n_visited]
    q = st_.q[visited].astype(np.float64)
    keys = st_.keys[visited]
    for energy in np.unique(keys[:, 0]):
        members = keys[:, 0] == energy
        assert st_.ene_count[energy] == members.sum()
        np.testing.assert_allclose(st_.ene_sum[energy], q[members].sum(axis=0), atol=1e-9)
    # T1 in the records is the mean of Q over S_ene at that moment: at least its size is right
    unguided = records[~records["guided"]]
    assert (unguided["ene_size"] >= 1).all() and (unguided["pos_size"] >= 1).all()
    assert np.isnan(records[records["guided"]]["t1"]).all()


def test_memory_per_node_is_at_most_64_bytes():
    trainer = make_learner(build_config("small"))
    trainer.run_episode()
    assert trainer.state.bytes_per_node() <= 64


def test_q_learning_never_builds_temporary_tables():
    trainer = make_learner(build_config("small", overrides={"learner.algo": "q"}))
    records = trainer.run_episode().records
    assert np.isnan(records["t1"]).all() and (records["ene_size"] == 0).all()


@pytest.mark.parametrize(
    "algo, similarity", [("q", "exact"), ("asm", "exact"), ("asm-bootstrap", "sampled")]
)
def test_greedy_episodes_are_frozen_and_match_reference(algo, similarity):
    from asmq.rng import SplitMix64
    from asmq.training import greedy_seed

    config = short_battery_config(**{"learner.algo": algo, "learner.similarity": similarity})
    dataset = generate_dataset(config)
    fast, plain, alone = (
        make_learner(config, dataset),
        ReferenceLearner(config, dataset),
        make_learner(config, dataset),
    )
    for episode in range(3):
        assert_same_records(fast.run_episode().records, plain.run_episode(episode))
        alone.run_episode()
        nodes, q = fast.state.n_nodes, fast.state.q.copy()
        greedy = fast.run_episode(greedy=True)
        assert greedy.summary.greedy and not greedy.records["random"].any()
        assert fast.state.n_nodes == nodes and np.array_equal(fast.state.q, q)
        expected = plain.run_episode(episode + 1, SplitMix64(greedy_seed(config.seed, episode + 1)))
        assert_same_records(greedy.records, expected)
    # the learning run is exactly what it would have been without the greedy episodes
    assert_same_records(fast.run_episode().records, alone.run_episode().records)


@pytest.mark.parametrize("reading", READINGS, ids=case_id)
def test_step_one_by_task_cost_matches_reference_learning_and_greedy(reading):
    """asm-bootstrap's `step_one = task-cost` once it knows enough to answer both ways."""
    from asmq.rng import SplitMix64
    from asmq.training import greedy_seed

    config = short_battery_config(**{"learner.algo": "asm-bootstrap", "learner.exploit": 0.9,
                                     "learner.step_one": "task-cost", "seed": 3, **reading})
    dataset = generate_dataset(config)
    fast, plain = make_learner(config, dataset), ReferenceLearner(config, dataset)
    for episode in range(30):
        assert_same_records(fast.run_episode().records, plain.run_episode(episode))
        greedy = fast.run_episode(greedy=True).records
        seed = SplitMix64(greedy_seed(config.seed, episode + 1))
        assert_same_records(greedy, plain.run_episode(episode + 1, seed))
        if all(plain.decided_by_cost.values()):
            break
    assert all(plain.decided_by_cost.values()), plain.decided_by_cost  # e and not e, by cost
    learned = [-1 if c is None else c for c in plain.task_cost] + [plain.insufficient_from]
    np.testing.assert_array_equal(fast.state.task_cost, learned)


def test_blocks_join_up_to_the_whole_episode():
    config = short_battery_config(**{"learner.algo": "asm-bootstrap"})
    whole, blocks = make_learner(config), make_learner(config)
    expected = whole.run_episode().records
    blocks.start_episode()
    parts = []
    while not blocks.episode_done:
        parts.append(blocks.run_block(97).copy())
    blocks.finish_episode()
    assert max(len(p) for p in parts) == 97
    assert_same_records(np.concatenate(parts), expected)


def test_the_tree_grows_in_place_and_keeps_what_others_hold():
    """Growth keeps every value, fills new rows as a fresh tree has them (-1 for the node
    links, 0 elsewhere), copies nothing within the reservation, and never frees memory
    that a live view still reads."""
    from asmq.tree import NODE_ARRAYS, LearnerState

    state = LearnerState(n_tasks=3, battery_actions=20, capacity=8)
    state.parent[:4] = [-1, 0, 1, 2]
    state.q[:4] = np.arange(24, dtype=np.float32).reshape(4, 6)
    state.counters[0] = 4
    before = {name: getattr(state, name)[:4].copy() for name in NODE_ARRAYS}
    view = state.q[:4]  # held across a growth: must stay valid
    address = state.q.ctypes.data
    state.ensure_room(100, 0)
    fresh = LearnerState(n_tasks=3, battery_actions=20, capacity=200)
    for name in NODE_ARRAYS:
        grown = getattr(state, name)
        assert len(grown) >= 104, name
        np.testing.assert_array_equal(grown[:4], before[name], err_msg=name)
        np.testing.assert_array_equal(grown[4:], getattr(fresh, name)[4 : len(grown)],
                                      err_msg=name)
    np.testing.assert_array_equal(view, before["q"])
    assert state.q.ctypes.data == address  # widened where it was: nothing copied
    state.q[:4] = 7  # and the view reads the same memory
    np.testing.assert_array_equal(view, 7)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise(MADV_POPULATE_WRITE)")
def test_growth_makes_the_new_rows_memory_in_one_go():
    """The rows a growth adds are memory when it returns, those left zeroed included (one
    madvise, not a page fault per page later in the compiled loop)."""
    from asmq.tree import NODE_ARRAYS, LearnerState

    def resident_bytes() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    state = LearnerState(n_tasks=3, battery_actions=20, capacity=8)
    before = resident_bytes()
    state.ensure_room(1_000_000, 0)
    added = sum(getattr(state, name)[8:].nbytes for name in NODE_ARRAYS)
    assert resident_bytes() - before >= 0.9 * added
    assert (state.q[8:] == 0).all() and (state.parent[8:] == -1).all()


def test_growth_past_the_reservation_copies_into_a_larger_one(monkeypatch):
    import asmq.tree as tree

    monkeypatch.setattr(tree, "RESERVE_ROWS", 64)
    state = tree.LearnerState(n_tasks=3, battery_actions=20, capacity=8)
    state.parent[:4] = [-1, 0, 1, 2]
    state.counters[0] = 4
    state.write_ahead(30, 0)
    state.ensure_room(200, 0)
    assert len(state.parent) >= 204 and len(state.q) == len(state.parent)
    np.testing.assert_array_equal(state.parent[:4], [-1, 0, 1, 2])
    assert (state.parent[4:] == -1).all() and (state.q[4:] == 0).all()


def test_rows_written_ahead_hold_fresh_values_and_growth_keeps_them():
    """write_ahead writes beyond the rows in use only: what growth then takes is as fresh
    as growth would have made it, and no row in use changes."""
    from asmq.tree import LINK_ARRAYS, NODE_ARRAYS, LearnerState

    state = LearnerState(n_tasks=3, battery_actions=20, capacity=64)
    for name in NODE_ARRAYS:  # rows in use, marked so that a write into them shows
        getattr(state, name)[:] = 5
    state.write_ahead(100, 10)
    for name in NODE_ARRAYS:
        assert (getattr(state, name) == 5).all(), name
    state.counters[0] = 64
    state.ensure_room(100, 0)
    for name in NODE_ARRAYS:
        grown = getattr(state, name)
        assert len(grown) >= 164, name
        assert (grown[:64] == 5).all() and (grown[64:] == (-1 if name in LINK_ARRAYS else 0)).all()


def test_writing_ahead_on_another_thread_changes_no_step():
    """`asmq train` writes the tree's next rows on a second thread while the loop runs:
    the run is step for step the one without it."""
    import threading

    config = short_battery_config(**{"learner.algo": "asm-bootstrap", "episodes": 6})
    plain, beside = make_learner(config), make_learner(config)
    for _ in range(config.episodes):
        expected = plain.run_episode().records
        writer = threading.Thread(target=beside.write_ahead)
        beside.start_episode()
        writer.start()
        records = beside.run_block(config.env.max_steps).copy()
        writer.join()
        beside.finish_episode()
        assert_same_records(records, expected)
    for name in ("q", "parent", "keys"):
        n = plain.state.n_nodes
        np.testing.assert_array_equal(getattr(beside.state, name)[:n],
                                      getattr(plain.state, name)[:n])


def test_a_checkpoint_from_before_step_one_resumes_as_it_ran(tmp_path):
    """Written before `learner.step_one` existed: no task_cost array, no step_one in its
    config. It ran with T1, so it resumes with T1 (the default again since the exploration study, after
    a time when it was task-cost) and its state."""
    import json

    from asmq.services.processes import checkpoint

    config = short_battery_config(**{"learner.algo": "asm-bootstrap", "learner.step_one": "t1"})
    trainer = make_learner(config)
    for _ in range(2):
        trainer.run_episode()
    new = checkpoint.save(tmp_path / "new.ckpt.npz", trainer, checkpoint.RunProgress("r"))
    arrays = {checkpoint.LEARNER_PREFIX + name: value
              for name, value in checkpoint._arrays(new).items() if name != "task_cost"}
    meta = checkpoint.read_meta(new)
    del meta["config"]["learner"]["step_one"]
    meta["format"] = "asmq-checkpoint-2"  # a plain .npz then: it still loads
    old = tmp_path / "old.ckpt.npz"
    np.savez(old, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)

    resumed, _ = checkpoint.load(old)
    assert resumed.config.learner.step_one == "t1"
    assert_same_records(resumed.run_episode().records, trainer.run_episode().records)


def test_the_summary_counts_the_guided_and_random_steps_of_the_records():
    """The loop counts them as it goes (no pass over the records afterwards)."""
    config = short_battery_config(**{"learner.algo": "asm-bootstrap", "learner.exploit": 0.7})
    learner = make_learner(config)
    guided = 0
    for _ in range(8):
        result = learner.run_episode()
        assert result.summary.guided_steps == int(result.records["guided"].sum())
        assert result.summary.random_steps == int(result.records["random"].sum())
        guided += result.summary.guided_steps
    assert guided > 0  # the count was put to the test


def test_a_process_with_limited_address_space_reserves_less_and_still_trains():
    """Under `ulimit -v` (some clusters set one) the tree's reservation shrinks to a
    quarter of the limit instead of taking the address space the process needs."""
    import resource
    import subprocess
    import sys

    limit = 5 * 2**30

    def limited():
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    child = subprocess.run(
        [sys.executable, "-c",
         "from asmq.tree import reserve_rows, RESERVE_ROWS\n"
         "from asmq.config import build_config\n"
         "from asmq.training import make_learner\n"
         "t = make_learner(build_config('small', overrides={'episodes': 3}))\n"
         "for _ in range(3): t.run_episode(copy_records=False)\n"
         "print(reserve_rows(), RESERVE_ROWS, len(t.state._reserved['q']))"],
        preexec_fn=limited, capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr
    rows, default, reserved = map(int, child.stdout.split())
    assert rows == reserved < default
    assert rows * 50 <= limit // 4
