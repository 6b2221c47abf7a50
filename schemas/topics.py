"""The one table of run topics: the Zenoh key below `{prefix}/run/{run_id}/`, the protobuf
message it carries, who sends it, whether it is recorded and whether late joiners get its
history; and the roles and their liveliness tokens.

Everything that names a key derives from here: the publishers and subscribers of every
process, each sample's encoding, the recorder's channels, the reader's dispatch, the access
rules of a run (`asmq.services.security.run_acl`), `asmq watch` and docs/services.md
(tests/test_schemas.py holds that nothing else spells a key). A new topic is one row here
and its message in `asmq_v1.proto`.
"""

from __future__ import annotations

from dataclasses import dataclass

from asmq.schemas import asmq_v1_pb2 as pb

TRAINER, EVALUATOR, RECORDER = "trainer", "evaluator", "recorder"
ROLES = (TRAINER, EVALUATOR, RECORDER)
CONSUMERS = (EVALUATOR, RECORDER)
WATCHER = "watcher"  # a read-only follower of a run: `asmq watch`, a viewer, any Zenoh client


@dataclass(frozen=True)
class Topic:
    key: str  # below the run: `steps`, `eval/episodes`, ...
    message: type  # the protobuf class of its payload
    sender: str  # the role that publishes it
    about: str
    recorded: bool = True  # written to the recording (an MCAP channel)
    history: bool = False  # kept by its publisher for late joiners (zenoh.ext)
    # kept by its sender until the recorder holds it, and sent again to a consumer that
    # asks (`?from=SEQ` on the key itself: `asmq.services.processes.retention`)
    recovered: bool = False

    @property
    def mcap_topic(self) -> str:
        """The MCAP channel topic: the key with a leading slash."""
        return "/" + self.key

    @property
    def encoding(self) -> str:
        """Each sample's Zenoh encoding: the protobuf message it carries."""
        return f"application/protobuf;{self.message.DESCRIPTOR.full_name}"


CONFIG = Topic("config", pb.RunConfig, TRAINER,
               "run config and dataset (once; a queryable answers late joiners)")
STEPS = Topic("steps", pb.StepBlock, TRAINER, "consecutive steps of one episode, columnar",
              recovered=True)
EPISODES = Topic("episodes", pb.LearnerEpisode, TRAINER, "the learner's own episode summary",
                 history=True)
EVAL_STEPS = Topic("eval/steps", pb.EvalStepBlock, EVALUATOR,
                   "per-step scores, same seq as the block", recovered=True)
EVAL_EPISODES = Topic("eval/episodes", pb.EpisodeScore, EVALUATOR,
                      "per-episode scores against the oracle", history=True)
END = Topic("end", pb.RunEnd, TRAINER, "end of run: the trainer's totals", history=True)
EVAL_END = Topic("eval/end", pb.EvalEnd, EVALUATOR, "the evaluator has scored everything",
                 history=True)
ACK = Topic("ack/recorder", pb.Ack, RECORDER, "the file is complete and closed",
            recorded=False)
RECORDER_PROGRESS = Topic("progress/recorder", pb.Ack, RECORDER,
                          "every 0.5 s: blocks on disk with their scores", recorded=False)
EVALUATOR_PROGRESS = Topic("progress/evaluator", pb.Ack, EVALUATOR,
                           "every 0.5 s: blocks scored", recorded=False)

TOPICS: tuple[Topic, ...] = (CONFIG, STEPS, EPISODES, EVAL_STEPS, EVAL_EPISODES, END, EVAL_END,
                             ACK, RECORDER_PROGRESS, EVALUATOR_PROGRESS)
RECORDED: tuple[Topic, ...] = tuple(t for t in TOPICS if t.recorded)
BY_KEY: dict[str, Topic] = {t.key: t for t in TOPICS}
BY_MCAP_TOPIC: dict[str, Topic] = {t.mcap_topic: t for t in RECORDED}
PROGRESS: dict[str, Topic] = {t.sender: t for t in (RECORDER_PROGRESS, EVALUATOR_PROGRESS)}


def sent_by(role: str) -> tuple[Topic, ...]:
    return tuple(t for t in TOPICS if t.sender == role)


def alive_key(role: str) -> str:
    """The liveliness token a role holds while it is up (below the run)."""
    return f"alive/{role}"


ALIVE_ANY = alive_key("*")
