"""`asmq.training.ScoringThread`: episodes scored on a second thread, in order, each from
records that nothing overwrote before it was scored."""

import time

import numpy as np

from asmq.metrics import Scorer
from asmq.training import ScoringThread, make_learner
from tests.conftest import short_battery_config


class SlowScorer(Scorer):
    """Scores as the real one does, slowly, and keeps a fingerprint of the records it read:
    a buffer reused too early would show as records that changed under it."""

    def __init__(self, dataset):
        super().__init__(dataset.tasks, dataset.battery_actions, dataset.reserve_actions)
        self.seen = []

    def score_episode(self, records, masks=True):
        time.sleep(0.004)
        self.seen.append(records.tobytes())
        return super().score_episode(records, masks=masks)


def test_episodes_come_back_in_order_scored_from_the_records_they_ran():
    config = short_battery_config(**{"learner.algo": "asm", "episodes": 30})
    learner = make_learner(config)
    scorer = SlowScorer(learner.dataset)
    expected, handed, back = [], [], []
    with ScoringThread(learner, scorer, batch=3, lag=2) as scoring:
        for _ in range(config.episodes):
            result = learner.run_episode(copy_records=False, out=scoring.buffer())
            handed.append(result.records.tobytes())
            expected.append(Scorer.score_episode(scorer, result.records.copy(), masks=False))
            back += scoring.add(result)
            assert len(handed) - len(back) <= 3 * 3  # at most lag batches + one partial
        back += scoring.drain()
    assert [r.episode for r, _ in back] == list(range(config.episodes))
    assert scorer.seen == handed  # nothing overwrote an episode's records before its score
    for (_, score), want in zip(back, expected):
        assert score.total_score == want.total_score
        assert score.tasks_completed == want.tasks_completed
        np.testing.assert_array_equal(score.step_scores, want.step_scores)


def test_the_thread_writes_the_tree_ahead_so_episodes_grow_into_written_rows():
    """With the scoring thread beside it, growth finds its rows written already."""
    config = short_battery_config(**{"learner.algo": "asm", "episodes": 40})
    learner = make_learner(config)
    with ScoringThread(learner, Scorer.for_dataset(learner.dataset)) as scoring:
        for _ in range(config.episodes):
            scoring.add(learner.run_episode(copy_records=False, out=scoring.buffer()))
        scoring.drain()
        state = learner.state
        assert state._written["parent"] > len(state.parent)  # rows beyond those in use
        assert (state._reserved["parent"][len(state.parent):state._written["parent"]] == -1).all()
