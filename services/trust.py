"""What a process may believe of what arrives over Zenoh, and the one rule for run ids.

Everything received is untrusted until it is decoded and checked here: the key is one of the
run's topics, the payload decodes as that topic's message and its fields are in range (seq
inside a window past what arrived, episode inside the run's budget, column lengths matching
the step count, every value fitting its field, and each step one the run's world can have:
`StepLimits`, which the evaluator's table lookups rely on), and its sender is the run's
trainer or evaluator. A sender is the Zenoh id
in the sample's `source_info` (every asmq publisher sets it, see `transport.Publisher`); the
trainer's id is pinned by the first run config accepted (the queryable's `replier_id`, or the
put's source), the evaluator's by its first accepted message. Without authentication these
ids are claims any local process can copy: they keep runs and stray processes apart, and with
TLS/user-password/ACL (docs/security.md) only the run's own roles can send at all.

A message that fails is `Rejected`: the caller logs it with key and sender, counts it
(`Rejections`, written into the recording as MCAP metadata) and drops it. It never ends a
run and never reaches a file.
"""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from asmq.metrics import SCORED_COLUMNS, describe_step
from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.codec import BlockHeader, decode_step_columns
from asmq.schemas.eval_codec import check_eval_columns
from asmq.services.errors import UsageError

RUN_ID_RULE = ("letters, digits, '-', '_' and '.', 1 to 64 characters, starting with a "
               "letter or a digit, not ending in .part<N> (the name of a resumed segment)")
_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_SEGMENT_SUFFIX = re.compile(r".*\.part\d+")  # RUN.part1 would be RUN's segment 1
# A step block further ahead than this of the last one is not a gap, it is a forgery: the
# trainer numbers blocks one by one and each sender's samples arrive in order.
SEQ_WINDOW = 4096
# A block holds at most this many steps: one episode of the paper preset (6,000) and more,
# one block per episode being what costs least per recorded step (docs/core-results.md).
MAX_BLOCK_STEPS = 16_384
MAX_SEGMENTS = 100_000
LOGGED_PER_REASON = 5  # the first few rejections of each kind are logged, then every 1000th


class BadRunId(UsageError):
    """A run id that is not a safe name."""


def check_run_id(run_id: str, what: str = "--run") -> str:
    """`run_id` if it is a safe name (a file name and a Zenoh key chunk with no wildcard or
    separator), else one line saying the rule."""
    if not is_run_id(run_id):
        shown = run_id if len(str(run_id)) <= 70 else str(run_id)[:67] + "..."
        raise BadRunId(f"{what} {shown!r} is not a valid run id: use {RUN_ID_RULE}")
    return run_id


def is_run_id(text: str) -> bool:
    return (isinstance(text, str) and _RUN_ID.fullmatch(text) is not None
            and _SEGMENT_SUFFIX.fullmatch(text) is None)


class Rejected(Exception):
    """A received message that must not be written or acted on; `str()` says why."""


class Duplicate(Rejected):
    """A message already taken, come again: a recovery answer, a history that a link coming
    back asked for, a consumer started again. Dropped, and not counted as a rejection."""


def sender_of(sample) -> str | None:
    """The Zenoh id the sample claims to come from (its source_info), or None."""
    info = sample.source_info
    if info is None or info.source_id is None:
        return None
    return str(info.source_id.zid)


def decode(message_type, payload: bytes):
    """The message, or Rejected. An empty payload is no message of the run's: protobuf reads
    it as every field at its default, which is how a forgery of nothing looks."""
    _refuse_empty(payload, message_type)
    try:
        return message_type.FromString(payload)
    except Exception:  # google.protobuf.message.DecodeError and friends
        raise Rejected(f"does not decode as {message_type.DESCRIPTOR.name}") from None


def _refuse_empty(payload: bytes, message_type) -> None:
    if not payload:
        raise Rejected(f"an empty payload, not a {message_type.DESCRIPTOR.name}")


def check_ack(payload: bytes, role: str, run_id: str, segment: int | None,
              sent_blocks: int) -> pb.Ack:
    """An acknowledgement or progress report of `role` (the role of the key it came on) for
    this run and segment, counting no more blocks than were sent."""
    ack = decode(pb.Ack, payload)
    if ack.role != role:
        raise Rejected(f"an ack for role {ack.role[:40]!r} on a key of the {role}")
    if ack.run_id != run_id or (segment is not None and ack.segment != segment):
        raise Rejected(f"an ack for run {ack.run_id[:80]!r} segment {ack.segment}")
    if ack.blocks > sent_blocks:
        raise Rejected(f"{ack.blocks} blocks acknowledged, {sent_blocks} sent")
    return ack


# The columns a checked block keeps: the state before each step and its action (what
# `StepLimits` checks and the evaluator scores), and what ends a task or a charge.
CHECKED_COLUMNS = (*SCORED_COLUMNS, "completed", "crashed")


class CheckedBlock(NamedTuple):
    """A StepBlock that passed `check_step_block`: its header and its steps as records of
    `CHECKED_COLUMNS` (every column was checked)."""

    header: BlockHeader
    records: np.ndarray


@dataclass(frozen=True)
class StepLimits:
    """What the state before a step and its action can be in one run's world."""

    need: np.ndarray  # sprays per task
    battery: int
    max_steps: int

    @classmethod
    def of(cls, config: pb.RunConfig) -> StepLimits:
        """From an accepted run config (see `check_config`)."""
        from asmq.config import RunConfig
        from asmq.dataset import Dataset

        dataset = Dataset.from_dict(json.loads(config.dataset_json))
        return cls(np.array([t.sprays for t in dataset.tasks], dtype=np.int64),
                   dataset.battery_actions,
                   RunConfig.model_validate_json(config.config_json).env.max_steps)

    def check(self, records: np.ndarray) -> None:
        """Rejected unless every step is one the run's world allows (`oracle.impossible`:
        one of its tasks, none starting with every task done; sprays short of its need;
        energy used short of the battery; a position within the step cap; one of the six
        actions). The evaluator's table lookups rely on it."""
        from asmq.oracle import first_impossible

        bad = first_impossible(self.need, self.battery, self.max_steps, len(self.need) - 1,
                               *(records[name] for name in SCORED_COLUMNS))
        if bad >= 0:
            raise Rejected(f"step {bad} cannot happen in this run's world "
                           f"({describe_step(records, bad)})")


def check_step_block(payload: bytes, limits: StepLimits | None = None) -> CheckedBlock:
    """A StepBlock whose columns agree with its step count and fit their fields (the one
    wire decoder, `asmq.schemas.codec`), and whose steps the run's world allows."""
    try:
        header, records = decode_step_columns(payload, CHECKED_COLUMNS)
    except ValueError as exc:
        raise Rejected(f"does not decode as StepBlock ({exc})") from None
    n = header.steps
    if not 0 < n <= MAX_BLOCK_STEPS:
        raise Rejected(f"a block of {n} steps (1 to {MAX_BLOCK_STEPS})")
    if header.first_step > 10**9:
        raise Rejected(f"first_step {header.first_step} out of range")
    if limits is not None:
        limits.check(records)
    return CheckedBlock(header, records)


def check_eval_block(payload: bytes) -> BlockHeader:
    """The header of an EvalStepBlock whose columns each hold its steps' values (read off
    the wire by `asmq.schemas.eval_codec`)."""
    _refuse_empty(payload, pb.EvalStepBlock)
    try:
        header = check_eval_columns(payload)
    except ValueError as exc:
        raise Rejected(f"does not decode as EvalStepBlock ({exc})") from None
    n = header.steps
    if not 0 < n <= MAX_BLOCK_STEPS:
        raise Rejected(f"an eval block of {n} steps (1 to {MAX_BLOCK_STEPS})")
    return header


def check_config(payload: bytes, run_id: str) -> tuple[pb.RunConfig, int]:
    """The run config and its episode budget, if it is this run's and its config and
    dataset pass the same validation as a local one (size limits included)."""
    from asmq.config import RunConfig
    from asmq.dataset import Dataset

    msg = decode(pb.RunConfig, payload)
    if msg.run_id != run_id:
        raise Rejected(f"a config for run {msg.run_id[:80]!r}, not {run_id!r}")
    if msg.segment > MAX_SEGMENTS or msg.start_seq >= 2**53:
        raise Rejected(f"segment {msg.segment} / start_seq {msg.start_seq} out of range")
    try:
        config = RunConfig.model_validate_json(msg.config_json)
    except Exception as exc:
        raise Rejected(f"its config does not validate ({str(exc).splitlines()[0]})") from None
    if msg.start_episode > config.episodes + 10**6:
        raise Rejected(f"start_episode {msg.start_episode} out of range")
    try:
        data = json.loads(msg.dataset_json)
        tasks = data.get("tasks") if isinstance(data, dict) else None
        if not isinstance(tasks, list) or len(tasks) != config.farm.tasks:
            raise ValueError(f"{len(tasks) if isinstance(tasks, list) else 'no'} tasks for "
                             f"farm.tasks={config.farm.tasks}")
        Dataset.from_dict(data)
    except Exception as exc:
        raise Rejected(f"its dataset does not validate ({str(exc).splitlines()[0]})") from None
    return msg, config.episodes


class Rejections:
    """Counts of dropped messages by topic and reason, logged with key and sender."""

    def __init__(self, who: str, stream=None):
        self.who = who
        self.stream = stream or sys.stderr
        self.counts: Counter[str] = Counter()

    def add(self, key: str, sender: str | None, reason: str) -> None:
        kind = f"{key.rsplit('/run/', 1)[-1].split('/', 1)[-1]}: {reason.split(' (')[0]}"
        self.counts[kind] += 1
        n = self.counts[kind]
        if n <= LOGGED_PER_REASON or n % 1000 == 0:
            more = f" (#{n} of its kind)" if n > LOGGED_PER_REASON else ""
            print(f"{self.who}: rejected a message on {key} from {sender or 'an unnamed sender'}:"
                  f" {reason}{more}", file=self.stream, flush=True)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_metadata(self) -> dict[str, str]:
        """The MCAP metadata record `asmq.rejected`: the total and one entry per kind."""
        return {"total": str(self.total), **{k: str(v) for k, v in sorted(self.counts.items())}}


class SenderPins:
    """Which Zenoh id speaks for each role of the run: the first one accepted. A role in
    `handover` (the consumers, which `asmq run` starts again when they die) passes to a
    new id once its liveliness token has gone and come back since the pin (`generation`:
    how many times the role's token has come up, `transport.Presence.generation`); the
    trainer's never does (a new trainer is a new segment)."""

    def __init__(self, handover: tuple[str, ...] = (), generation=None):
        self.ids: dict[str, str] = {}
        self.handover = handover
        self.generation = generation or (lambda role: 0)
        self.pinned_at: dict[str, int] = {}  # the role's token generation at its pin

    def check(self, role: str, sender: str | None) -> None:
        if sender is None:
            raise Rejected("no sender id (source_info) on the sample")
        pinned = self.ids.get(role)
        if pinned is None and role == "trainer":
            raise Rejected("a trainer message before a run config named the trainer")
        if pinned is not None and sender != pinned:
            generation = self.generation(role)
            if role in self.handover and generation != self.pinned_at.get(role):
                self.ids[role] = sender  # the old one's token went: a restart took over
                self.pinned_at[role] = generation
                return
            raise Rejected(f"sent by {sender}, but the run's {role} is {pinned}")

    def pin(self, role: str, sender: str) -> None:
        if role not in self.ids:
            self.ids[role] = sender
            self.pinned_at[role] = self.generation(role)
