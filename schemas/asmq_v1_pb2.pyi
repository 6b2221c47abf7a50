from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Action(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ACTION_FORWARD: _ClassVar[Action]
    ACTION_BACK: _ClassVar[Action]
    ACTION_LEFT: _ClassVar[Action]
    ACTION_RIGHT: _ClassVar[Action]
    ACTION_SPRAY: _ClassVar[Action]
    ACTION_RECHARGE: _ClassVar[Action]

class ActionBit(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ACTION_BIT_NONE: _ClassVar[ActionBit]
    ACTION_BIT_FORWARD: _ClassVar[ActionBit]
    ACTION_BIT_BACK: _ClassVar[ActionBit]
    ACTION_BIT_LEFT: _ClassVar[ActionBit]
    ACTION_BIT_RIGHT: _ClassVar[ActionBit]
    ACTION_BIT_SPRAY: _ClassVar[ActionBit]
    ACTION_BIT_RECHARGE: _ClassVar[ActionBit]
ACTION_FORWARD: Action
ACTION_BACK: Action
ACTION_LEFT: Action
ACTION_RIGHT: Action
ACTION_SPRAY: Action
ACTION_RECHARGE: Action
ACTION_BIT_NONE: ActionBit
ACTION_BIT_FORWARD: ActionBit
ACTION_BIT_BACK: ActionBit
ACTION_BIT_LEFT: ActionBit
ACTION_BIT_RIGHT: ActionBit
ACTION_BIT_SPRAY: ActionBit
ACTION_BIT_RECHARGE: ActionBit

class RunConfig(_message.Message):
    __slots__ = ("run_id", "config_json", "dataset_json", "asmq_version", "created_unix_ns", "segment", "start_episode", "start_seq", "greedy_every")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    DATASET_JSON_FIELD_NUMBER: _ClassVar[int]
    ASMQ_VERSION_FIELD_NUMBER: _ClassVar[int]
    CREATED_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_FIELD_NUMBER: _ClassVar[int]
    START_EPISODE_FIELD_NUMBER: _ClassVar[int]
    START_SEQ_FIELD_NUMBER: _ClassVar[int]
    GREEDY_EVERY_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    config_json: str
    dataset_json: str
    asmq_version: str
    created_unix_ns: int
    segment: int
    start_episode: int
    start_seq: int
    greedy_every: int
    def __init__(self, run_id: _Optional[str] = ..., config_json: _Optional[str] = ..., dataset_json: _Optional[str] = ..., asmq_version: _Optional[str] = ..., created_unix_ns: _Optional[int] = ..., segment: _Optional[int] = ..., start_episode: _Optional[int] = ..., start_seq: _Optional[int] = ..., greedy_every: _Optional[int] = ...) -> None: ...

class StepBlock(_message.Message):
    __slots__ = ("seq", "episode", "greedy", "first_step", "episode_done", "steps", "first_unix_ns", "last_unix_ns", "node", "history_length", "action", "random", "guided", "energy_key", "vertical_key", "horizontal_key", "task_key", "task", "y", "x", "sprays", "used", "reward", "bootstrap", "completed", "crashed", "q", "tabled", "t1", "t2", "ene_size", "pos_size", "t2_zero")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_DONE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    FIRST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    LAST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    NODE_FIELD_NUMBER: _ClassVar[int]
    HISTORY_LENGTH_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    RANDOM_FIELD_NUMBER: _ClassVar[int]
    GUIDED_FIELD_NUMBER: _ClassVar[int]
    ENERGY_KEY_FIELD_NUMBER: _ClassVar[int]
    VERTICAL_KEY_FIELD_NUMBER: _ClassVar[int]
    HORIZONTAL_KEY_FIELD_NUMBER: _ClassVar[int]
    TASK_KEY_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    SPRAYS_FIELD_NUMBER: _ClassVar[int]
    USED_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    BOOTSTRAP_FIELD_NUMBER: _ClassVar[int]
    COMPLETED_FIELD_NUMBER: _ClassVar[int]
    CRASHED_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    TABLED_FIELD_NUMBER: _ClassVar[int]
    T1_FIELD_NUMBER: _ClassVar[int]
    T2_FIELD_NUMBER: _ClassVar[int]
    ENE_SIZE_FIELD_NUMBER: _ClassVar[int]
    POS_SIZE_FIELD_NUMBER: _ClassVar[int]
    T2_ZERO_FIELD_NUMBER: _ClassVar[int]
    seq: int
    episode: int
    greedy: bool
    first_step: int
    episode_done: bool
    steps: int
    first_unix_ns: int
    last_unix_ns: int
    node: _containers.RepeatedScalarFieldContainer[int]
    history_length: _containers.RepeatedScalarFieldContainer[int]
    action: _containers.RepeatedScalarFieldContainer[Action]
    random: _containers.RepeatedScalarFieldContainer[bool]
    guided: _containers.RepeatedScalarFieldContainer[bool]
    energy_key: _containers.RepeatedScalarFieldContainer[int]
    vertical_key: _containers.RepeatedScalarFieldContainer[int]
    horizontal_key: _containers.RepeatedScalarFieldContainer[int]
    task_key: _containers.RepeatedScalarFieldContainer[int]
    task: _containers.RepeatedScalarFieldContainer[int]
    y: _containers.RepeatedScalarFieldContainer[int]
    x: _containers.RepeatedScalarFieldContainer[int]
    sprays: _containers.RepeatedScalarFieldContainer[int]
    used: _containers.RepeatedScalarFieldContainer[int]
    reward: _containers.RepeatedScalarFieldContainer[int]
    bootstrap: _containers.RepeatedScalarFieldContainer[bool]
    completed: _containers.RepeatedScalarFieldContainer[bool]
    crashed: _containers.RepeatedScalarFieldContainer[bool]
    q: _containers.RepeatedScalarFieldContainer[float]
    tabled: _containers.RepeatedScalarFieldContainer[bool]
    t1: _containers.RepeatedScalarFieldContainer[float]
    t2: _containers.RepeatedScalarFieldContainer[float]
    ene_size: _containers.RepeatedScalarFieldContainer[int]
    pos_size: _containers.RepeatedScalarFieldContainer[int]
    t2_zero: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, seq: _Optional[int] = ..., episode: _Optional[int] = ..., greedy: _Optional[bool] = ..., first_step: _Optional[int] = ..., episode_done: _Optional[bool] = ..., steps: _Optional[int] = ..., first_unix_ns: _Optional[int] = ..., last_unix_ns: _Optional[int] = ..., node: _Optional[_Iterable[int]] = ..., history_length: _Optional[_Iterable[int]] = ..., action: _Optional[_Iterable[_Union[Action, str]]] = ..., random: _Optional[_Iterable[bool]] = ..., guided: _Optional[_Iterable[bool]] = ..., energy_key: _Optional[_Iterable[int]] = ..., vertical_key: _Optional[_Iterable[int]] = ..., horizontal_key: _Optional[_Iterable[int]] = ..., task_key: _Optional[_Iterable[int]] = ..., task: _Optional[_Iterable[int]] = ..., y: _Optional[_Iterable[int]] = ..., x: _Optional[_Iterable[int]] = ..., sprays: _Optional[_Iterable[int]] = ..., used: _Optional[_Iterable[int]] = ..., reward: _Optional[_Iterable[int]] = ..., bootstrap: _Optional[_Iterable[bool]] = ..., completed: _Optional[_Iterable[bool]] = ..., crashed: _Optional[_Iterable[bool]] = ..., q: _Optional[_Iterable[float]] = ..., tabled: _Optional[_Iterable[bool]] = ..., t1: _Optional[_Iterable[float]] = ..., t2: _Optional[_Iterable[float]] = ..., ene_size: _Optional[_Iterable[int]] = ..., pos_size: _Optional[_Iterable[int]] = ..., t2_zero: _Optional[_Iterable[bool]] = ...) -> None: ...

class EvalStepBlock(_message.Message):
    __slots__ = ("seq", "episode", "greedy", "first_step", "steps", "first_unix_ns", "last_unix_ns", "score", "optimal_mask", "remaining")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    FIRST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    LAST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    OPTIMAL_MASK_FIELD_NUMBER: _ClassVar[int]
    REMAINING_FIELD_NUMBER: _ClassVar[int]
    seq: int
    episode: int
    greedy: bool
    first_step: int
    steps: int
    first_unix_ns: int
    last_unix_ns: int
    score: _containers.RepeatedScalarFieldContainer[int]
    optimal_mask: _containers.RepeatedScalarFieldContainer[int]
    remaining: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, seq: _Optional[int] = ..., episode: _Optional[int] = ..., greedy: _Optional[bool] = ..., first_step: _Optional[int] = ..., steps: _Optional[int] = ..., first_unix_ns: _Optional[int] = ..., last_unix_ns: _Optional[int] = ..., score: _Optional[_Iterable[int]] = ..., optimal_mask: _Optional[_Iterable[int]] = ..., remaining: _Optional[_Iterable[int]] = ...) -> None: ...

class StepBlockHeader(_message.Message):
    __slots__ = ("seq", "episode", "greedy", "first_step", "episode_done", "steps", "first_unix_ns", "last_unix_ns")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_DONE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    FIRST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    LAST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    seq: int
    episode: int
    greedy: bool
    first_step: int
    episode_done: bool
    steps: int
    first_unix_ns: int
    last_unix_ns: int
    def __init__(self, seq: _Optional[int] = ..., episode: _Optional[int] = ..., greedy: _Optional[bool] = ..., first_step: _Optional[int] = ..., episode_done: _Optional[bool] = ..., steps: _Optional[int] = ..., first_unix_ns: _Optional[int] = ..., last_unix_ns: _Optional[int] = ...) -> None: ...

class StepBlockForScoring(_message.Message):
    __slots__ = ("seq", "episode", "greedy", "first_step", "episode_done", "steps", "first_unix_ns", "last_unix_ns", "action", "task", "y", "x", "sprays", "used", "completed", "crashed")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_DONE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    FIRST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    LAST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    SPRAYS_FIELD_NUMBER: _ClassVar[int]
    USED_FIELD_NUMBER: _ClassVar[int]
    COMPLETED_FIELD_NUMBER: _ClassVar[int]
    CRASHED_FIELD_NUMBER: _ClassVar[int]
    seq: int
    episode: int
    greedy: bool
    first_step: int
    episode_done: bool
    steps: int
    first_unix_ns: int
    last_unix_ns: int
    action: _containers.RepeatedScalarFieldContainer[Action]
    task: _containers.RepeatedScalarFieldContainer[int]
    y: _containers.RepeatedScalarFieldContainer[int]
    x: _containers.RepeatedScalarFieldContainer[int]
    sprays: _containers.RepeatedScalarFieldContainer[int]
    used: _containers.RepeatedScalarFieldContainer[int]
    completed: _containers.RepeatedScalarFieldContainer[bool]
    crashed: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, seq: _Optional[int] = ..., episode: _Optional[int] = ..., greedy: _Optional[bool] = ..., first_step: _Optional[int] = ..., episode_done: _Optional[bool] = ..., steps: _Optional[int] = ..., first_unix_ns: _Optional[int] = ..., last_unix_ns: _Optional[int] = ..., action: _Optional[_Iterable[_Union[Action, str]]] = ..., task: _Optional[_Iterable[int]] = ..., y: _Optional[_Iterable[int]] = ..., x: _Optional[_Iterable[int]] = ..., sprays: _Optional[_Iterable[int]] = ..., used: _Optional[_Iterable[int]] = ..., completed: _Optional[_Iterable[bool]] = ..., crashed: _Optional[_Iterable[bool]] = ...) -> None: ...

class EvalStepBlockHeader(_message.Message):
    __slots__ = ("seq", "episode", "greedy", "first_step", "steps", "first_unix_ns", "last_unix_ns")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    FIRST_STEP_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    FIRST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    LAST_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    seq: int
    episode: int
    greedy: bool
    first_step: int
    steps: int
    first_unix_ns: int
    last_unix_ns: int
    def __init__(self, seq: _Optional[int] = ..., episode: _Optional[int] = ..., greedy: _Optional[bool] = ..., first_step: _Optional[int] = ..., steps: _Optional[int] = ..., first_unix_ns: _Optional[int] = ..., last_unix_ns: _Optional[int] = ...) -> None: ...

class LearnerEpisode(_message.Message):
    __slots__ = ("episode", "greedy", "total_steps", "total_reward", "tasks_completed", "crashes", "guided_steps", "random_steps", "history_nodes", "wall_seconds", "first_seq", "last_seq", "start_unix_ns", "end_unix_ns")
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    TOTAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_REWARD_FIELD_NUMBER: _ClassVar[int]
    TASKS_COMPLETED_FIELD_NUMBER: _ClassVar[int]
    CRASHES_FIELD_NUMBER: _ClassVar[int]
    GUIDED_STEPS_FIELD_NUMBER: _ClassVar[int]
    RANDOM_STEPS_FIELD_NUMBER: _ClassVar[int]
    HISTORY_NODES_FIELD_NUMBER: _ClassVar[int]
    WALL_SECONDS_FIELD_NUMBER: _ClassVar[int]
    FIRST_SEQ_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    START_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    END_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    episode: int
    greedy: bool
    total_steps: int
    total_reward: int
    tasks_completed: int
    crashes: int
    guided_steps: int
    random_steps: int
    history_nodes: int
    wall_seconds: float
    first_seq: int
    last_seq: int
    start_unix_ns: int
    end_unix_ns: int
    def __init__(self, episode: _Optional[int] = ..., greedy: _Optional[bool] = ..., total_steps: _Optional[int] = ..., total_reward: _Optional[int] = ..., tasks_completed: _Optional[int] = ..., crashes: _Optional[int] = ..., guided_steps: _Optional[int] = ..., random_steps: _Optional[int] = ..., history_nodes: _Optional[int] = ..., wall_seconds: _Optional[float] = ..., first_seq: _Optional[int] = ..., last_seq: _Optional[int] = ..., start_unix_ns: _Optional[int] = ..., end_unix_ns: _Optional[int] = ...) -> None: ...

class EpisodeScore(_message.Message):
    __slots__ = ("episode", "greedy", "total_score", "total_steps", "average_score", "tasks_completed", "crashes", "optimal_steps", "end_unix_ns", "tasks_total", "task_steps", "task_optimal_steps", "frontier_task")
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    TOTAL_SCORE_FIELD_NUMBER: _ClassVar[int]
    TOTAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    AVERAGE_SCORE_FIELD_NUMBER: _ClassVar[int]
    TASKS_COMPLETED_FIELD_NUMBER: _ClassVar[int]
    CRASHES_FIELD_NUMBER: _ClassVar[int]
    OPTIMAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    END_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    TASKS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    TASK_STEPS_FIELD_NUMBER: _ClassVar[int]
    TASK_OPTIMAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    FRONTIER_TASK_FIELD_NUMBER: _ClassVar[int]
    episode: int
    greedy: bool
    total_score: int
    total_steps: int
    average_score: float
    tasks_completed: int
    crashes: int
    optimal_steps: int
    end_unix_ns: int
    tasks_total: int
    task_steps: _containers.RepeatedScalarFieldContainer[int]
    task_optimal_steps: _containers.RepeatedScalarFieldContainer[int]
    frontier_task: int
    def __init__(self, episode: _Optional[int] = ..., greedy: _Optional[bool] = ..., total_score: _Optional[int] = ..., total_steps: _Optional[int] = ..., average_score: _Optional[float] = ..., tasks_completed: _Optional[int] = ..., crashes: _Optional[int] = ..., optimal_steps: _Optional[int] = ..., end_unix_ns: _Optional[int] = ..., tasks_total: _Optional[int] = ..., task_steps: _Optional[_Iterable[int]] = ..., task_optimal_steps: _Optional[_Iterable[int]] = ..., frontier_task: _Optional[int] = ...) -> None: ...

class RunEnd(_message.Message):
    __slots__ = ("run_id", "episodes", "greedy_episodes", "steps", "blocks", "interrupted", "segment")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    GREEDY_EPISODES_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    BLOCKS_FIELD_NUMBER: _ClassVar[int]
    INTERRUPTED_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    episodes: int
    greedy_episodes: int
    steps: int
    blocks: int
    interrupted: bool
    segment: int
    def __init__(self, run_id: _Optional[str] = ..., episodes: _Optional[int] = ..., greedy_episodes: _Optional[int] = ..., steps: _Optional[int] = ..., blocks: _Optional[int] = ..., interrupted: _Optional[bool] = ..., segment: _Optional[int] = ...) -> None: ...

class EvalEnd(_message.Message):
    __slots__ = ("blocks", "steps", "episodes", "run_id", "segment")
    BLOCKS_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_FIELD_NUMBER: _ClassVar[int]
    blocks: int
    steps: int
    episodes: int
    run_id: str
    segment: int
    def __init__(self, blocks: _Optional[int] = ..., steps: _Optional[int] = ..., episodes: _Optional[int] = ..., run_id: _Optional[str] = ..., segment: _Optional[int] = ...) -> None: ...

class Ack(_message.Message):
    __slots__ = ("role", "blocks", "steps", "path", "run_id", "segment")
    ROLE_FIELD_NUMBER: _ClassVar[int]
    BLOCKS_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_FIELD_NUMBER: _ClassVar[int]
    role: str
    blocks: int
    steps: int
    path: str
    run_id: str
    segment: int
    def __init__(self, role: _Optional[str] = ..., blocks: _Optional[int] = ..., steps: _Optional[int] = ..., path: _Optional[str] = ..., run_id: _Optional[str] = ..., segment: _Optional[int] = ...) -> None: ...

class ActionValues(_message.Message):
    __slots__ = ("forward", "back", "left", "right", "spray", "recharge")
    FORWARD_FIELD_NUMBER: _ClassVar[int]
    BACK_FIELD_NUMBER: _ClassVar[int]
    LEFT_FIELD_NUMBER: _ClassVar[int]
    RIGHT_FIELD_NUMBER: _ClassVar[int]
    SPRAY_FIELD_NUMBER: _ClassVar[int]
    RECHARGE_FIELD_NUMBER: _ClassVar[int]
    forward: float
    back: float
    left: float
    right: float
    spray: float
    recharge: float
    def __init__(self, forward: _Optional[float] = ..., back: _Optional[float] = ..., left: _Optional[float] = ..., right: _Optional[float] = ..., spray: _Optional[float] = ..., recharge: _Optional[float] = ...) -> None: ...

class ActionFlags(_message.Message):
    __slots__ = ("forward", "back", "left", "right", "spray", "recharge")
    FORWARD_FIELD_NUMBER: _ClassVar[int]
    BACK_FIELD_NUMBER: _ClassVar[int]
    LEFT_FIELD_NUMBER: _ClassVar[int]
    RIGHT_FIELD_NUMBER: _ClassVar[int]
    SPRAY_FIELD_NUMBER: _ClassVar[int]
    RECHARGE_FIELD_NUMBER: _ClassVar[int]
    forward: bool
    back: bool
    left: bool
    right: bool
    spray: bool
    recharge: bool
    def __init__(self, forward: _Optional[bool] = ..., back: _Optional[bool] = ..., left: _Optional[bool] = ..., right: _Optional[bool] = ..., spray: _Optional[bool] = ..., recharge: _Optional[bool] = ...) -> None: ...

class Step(_message.Message):
    __slots__ = ("episode", "step", "greedy", "seq", "node", "history_length", "action", "random", "guided", "energy_key", "vertical_key", "horizontal_key", "task_key", "task", "y", "x", "sprays", "used", "reward", "bootstrap", "completed", "crashed", "q", "tabled", "t1", "t2", "ene_size", "pos_size")
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    NODE_FIELD_NUMBER: _ClassVar[int]
    HISTORY_LENGTH_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    RANDOM_FIELD_NUMBER: _ClassVar[int]
    GUIDED_FIELD_NUMBER: _ClassVar[int]
    ENERGY_KEY_FIELD_NUMBER: _ClassVar[int]
    VERTICAL_KEY_FIELD_NUMBER: _ClassVar[int]
    HORIZONTAL_KEY_FIELD_NUMBER: _ClassVar[int]
    TASK_KEY_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    SPRAYS_FIELD_NUMBER: _ClassVar[int]
    USED_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    BOOTSTRAP_FIELD_NUMBER: _ClassVar[int]
    COMPLETED_FIELD_NUMBER: _ClassVar[int]
    CRASHED_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    TABLED_FIELD_NUMBER: _ClassVar[int]
    T1_FIELD_NUMBER: _ClassVar[int]
    T2_FIELD_NUMBER: _ClassVar[int]
    ENE_SIZE_FIELD_NUMBER: _ClassVar[int]
    POS_SIZE_FIELD_NUMBER: _ClassVar[int]
    episode: int
    step: int
    greedy: bool
    seq: int
    node: int
    history_length: int
    action: Action
    random: bool
    guided: bool
    energy_key: int
    vertical_key: int
    horizontal_key: int
    task_key: int
    task: int
    y: int
    x: int
    sprays: int
    used: int
    reward: int
    bootstrap: bool
    completed: bool
    crashed: bool
    q: ActionValues
    tabled: bool
    t1: ActionValues
    t2: ActionValues
    ene_size: int
    pos_size: int
    def __init__(self, episode: _Optional[int] = ..., step: _Optional[int] = ..., greedy: _Optional[bool] = ..., seq: _Optional[int] = ..., node: _Optional[int] = ..., history_length: _Optional[int] = ..., action: _Optional[_Union[Action, str]] = ..., random: _Optional[bool] = ..., guided: _Optional[bool] = ..., energy_key: _Optional[int] = ..., vertical_key: _Optional[int] = ..., horizontal_key: _Optional[int] = ..., task_key: _Optional[int] = ..., task: _Optional[int] = ..., y: _Optional[int] = ..., x: _Optional[int] = ..., sprays: _Optional[int] = ..., used: _Optional[int] = ..., reward: _Optional[int] = ..., bootstrap: _Optional[bool] = ..., completed: _Optional[bool] = ..., crashed: _Optional[bool] = ..., q: _Optional[_Union[ActionValues, _Mapping]] = ..., tabled: _Optional[bool] = ..., t1: _Optional[_Union[ActionValues, _Mapping]] = ..., t2: _Optional[_Union[ActionValues, _Mapping]] = ..., ene_size: _Optional[int] = ..., pos_size: _Optional[int] = ...) -> None: ...

class EvalStep(_message.Message):
    __slots__ = ("episode", "step", "greedy", "seq", "score", "optimal", "remaining")
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    GREEDY_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    OPTIMAL_FIELD_NUMBER: _ClassVar[int]
    REMAINING_FIELD_NUMBER: _ClassVar[int]
    episode: int
    step: int
    greedy: bool
    seq: int
    score: int
    optimal: ActionFlags
    remaining: int
    def __init__(self, episode: _Optional[int] = ..., step: _Optional[int] = ..., greedy: _Optional[bool] = ..., seq: _Optional[int] = ..., score: _Optional[int] = ..., optimal: _Optional[_Union[ActionFlags, _Mapping]] = ..., remaining: _Optional[int] = ...) -> None: ...
