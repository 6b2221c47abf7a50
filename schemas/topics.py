"""The one table of run topics: the Zenoh key below `{prefix}/run/{run_id}/`, the protobuf
message it carries, and who sends it.

Transport, recorder, reader, watch and docs/services.md all derive from `TOPICS`; a new
topic is one row here (and its message in `asmq_v1.proto`).
"""

from __future__ import annotations

from dataclasses import dataclass

from asmq.schemas import asmq_v1_pb2 as pb


@dataclass(frozen=True)
class Topic:
    key: str  # below the run: `steps`, `eval/episodes`, ...
    message: type  # the protobuf class of its payload
    sender: str  # the role that publishes it
    about: str

    @property
    def mcap_topic(self) -> str:
        """The MCAP channel topic: the key with a leading slash."""
        return "/" + self.key


TOPICS: tuple[Topic, ...] = (
    Topic("config", pb.RunConfig, "trainer", "run config and dataset (also from a queryable)"),
    Topic("steps", pb.StepBlock, "trainer", "consecutive steps of one episode, columnar"),
    Topic("episodes", pb.LearnerEpisode, "trainer", "the learner's own episode summary"),
    Topic("eval/steps", pb.EvalStepBlock, "evaluator", "per-step scores, same seq as the block"),
    Topic("eval/episodes", pb.EpisodeScore, "evaluator", "per-episode scores against the oracle"),
    Topic("end", pb.RunEnd, "trainer", "end of run: the trainer's totals"),
    Topic("eval/end", pb.EvalEnd, "evaluator", "the evaluator has scored everything"),
)
BY_KEY: dict[str, Topic] = {t.key: t for t in TOPICS}
BY_MCAP_TOPIC: dict[str, Topic] = {t.mcap_topic: t for t in TOPICS}
# Not recorded: consumers acknowledge the end on `ack/{role}` with this message.
ACK_MESSAGE = pb.Ack
