"""MCAP times and per-step channels, for generic tools (Foxglove, `mcap cat`, ...).

log_time is when the message's data happened on the run's clock (the trainer's wall clock,
which the evaluator copies), not when the recorder got it:
- a step block: when the trainer finished it (`last_unix_ns`), and so its eval block;
- an episode summary or score: when its episode ended (`end_unix_ns`);
- the config: when the run was set up (`created_unix_ns`);
- anything else, or a message without the times (older senders): the receive time.
publish_time is the sender's send time, the Zenoh timestamp of the sample, else the receive
time.

Per-step channels (`/step`: `Step`, `/eval/step`: `EvalStep`) turn each block into one
message per step, its log_time spread evenly over the block's first and last times, so
that a plot panel can draw per-step values. They cost ~10 us a step in Python: for small
runs (the recorder's `--per-step`).
"""

from __future__ import annotations

import numpy as np

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import decode_step_block
from asmq.schemas.topics import CONFIG, EPISODES, EVAL_EPISODES, EVAL_STEPS, STEPS

ACTION_FIELDS = ("forward", "back", "left", "right", "spray", "recharge")
# The MCAP-only channels of --per-step, one per step of a block channel.
STEP, EVAL_STEP = "/step", "/eval/step"
PER_STEP_TOPICS = {STEP: pb.Step, EVAL_STEP: pb.EvalStep}
PER_STEP_OF = {STEPS.mcap_topic: STEP, EVAL_STEPS.mcap_topic: EVAL_STEP}
_TIME_OF = {
    STEPS.mcap_topic: (pb.StepBlockHeader, "last_unix_ns"),
    EVAL_STEPS.mcap_topic: (pb.EvalStepBlockHeader, "last_unix_ns"),
    EPISODES.mcap_topic: (pb.LearnerEpisode, "end_unix_ns"),
    EVAL_EPISODES.mcap_topic: (pb.EpisodeScore, "end_unix_ns"),
    CONFIG.mcap_topic: (pb.RunConfig, "created_unix_ns"),
}


def log_time(topic: str, payload: bytes, receive_ns: int) -> int:
    """The message's time on the run's clock, or `receive_ns` when it carries none."""
    view = _TIME_OF.get(topic)
    if view is None:
        return receive_ns
    try:
        t = getattr(view[0].FromString(payload), view[1])
    except Exception:  # not ours to judge here: the reader reports bad messages
        return receive_ns
    return t if t > 0 else receive_ns


def _spread(first: int, last: int, n: int) -> np.ndarray:
    if first <= 0 or last < first:
        first = last = max(first, last, 0)
    return first + ((last - first) * np.arange(n, dtype=np.int64)) // max(n - 1, 1)


def _values(row) -> pb.ActionValues:
    return pb.ActionValues(**dict(zip(ACTION_FIELDS, map(float, row))))


def step_messages(payload: bytes) -> list[tuple[int, bytes]]:
    """(log_time, Step bytes) for each step of a StepBlock."""
    msg, records = decode_step_block(payload)
    times = _spread(msg.first_unix_ns, msg.last_unix_ns, len(records))
    out = []
    for i, r in enumerate(records):
        tabled = not np.isnan(r["t1"][0])
        step = pb.Step(
            episode=msg.episode, step=int(r["step"]), greedy=msg.greedy, seq=msg.seq,
            node=int(r["node"]), history_length=int(r["history_length"]),
            action=int(r["action"]), random=bool(r["random"]), guided=bool(r["guided"]),
            energy_key=int(r["energy_key"]), vertical_key=int(r["vertical_key"]),
            horizontal_key=int(r["horizontal_key"]), task_key=int(r["task_key"]),
            task=int(r["task"]), y=int(r["y"]), x=int(r["x"]), sprays=int(r["sprays"]),
            used=int(r["used"]), reward=int(r["reward"]), bootstrap=bool(r["bootstrap"]),
            completed=bool(r["completed"]), crashed=bool(r["crashed"]), q=_values(r["q"]),
            tabled=tabled, ene_size=int(r["ene_size"]), pos_size=int(r["pos_size"]))
        if tabled:
            step.t1.CopyFrom(_values(r["t1"]))
            step.t2.CopyFrom(_values(r["t2"]))
        out.append((int(times[i]), step.SerializeToString()))
    return out


def eval_step_messages(payload: bytes) -> list[tuple[int, bytes]]:
    """(log_time, EvalStep bytes) for each step of an EvalStepBlock."""
    msg = pb.EvalStepBlock.FromString(payload)
    times = _spread(msg.first_unix_ns, msg.last_unix_ns, msg.steps)
    out = []
    for i, (score, mask, remaining) in enumerate(zip(msg.score, msg.optimal_mask,
                                                     msg.remaining)):
        flags = pb.ActionFlags(**{name: bool(mask >> a & 1)
                                  for a, name in enumerate(ACTION_FIELDS)})
        out.append((int(times[i]), pb.EvalStep(
            episode=msg.episode, step=msg.first_step + i, greedy=msg.greedy, seq=msg.seq,
            score=score, optimal=flags, remaining=remaining).SerializeToString()))
    return out
