"""Validated configuration: the UAV, the farm, the environment, the learner and the run.

Every number of docs/spec.md §1 is a field here with the paper's value as its default; the derived
numbers (move length, spray area, battery and reserve in actions) are computed from the UAV
figures, never typed in. `PRESETS` holds `paper` (the paper's experiment) and `small` (10
tasks, for tests and demos). Files are YAML or TOML with the same nesting as `RunConfig`.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from asmq.errors import ConfigError

# The similarity index maps (task, vertical, horizontal) through one int32 slot each.
POSITION_SLOTS_LIMIT = 1 << 26


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LearnerSettings(_Model):
    """The base of a learner's own hyperparameters: the model its `LearnerSpec.settings`
    names, validated as the run config's `learner.<name>` section (frozen, unknown keys
    refused, as every section here)."""


class UAVSpec(_Model):
    """The MG-1P figures of the paper's Tables 4-5 and §5.1.3."""

    flight_speed_m_s: float = Field(12.0, gt=0, description="speed when not spraying (Table 5)")
    spray_rate_m2_per_min: float = Field(3000.0, gt=0, description="area sprayed (Table 5)")
    endurance_min: float = Field(30.0, gt=0, description="working time per charge (§5.1.1)")
    return_reserve_s: float = Field(75.0, ge=0, description="flight time kept to fly home")
    action_s: float = Field(10.0, gt=0, description="duration of one action (§5.1.3)")

    @property
    def move_length_m(self) -> float:
        return self.flight_speed_m_s * self.action_s

    @property
    def spray_area_m2(self) -> float:
        return self.spray_rate_m2_per_min / 60.0 * self.action_s

    @property
    def battery_actions(self) -> int:
        return math.floor(self.endurance_min * 60.0 / self.action_s + 1e-9)

    @property
    def reserve_actions(self) -> int:
        return math.ceil(self.return_reserve_s / self.action_s - 1e-9)

    @model_validator(mode="after")
    def _energy_is_usable(self) -> UAVSpec:
        if self.reserve_actions < 1:
            raise ValueError("return_reserve_s must leave a reserve of at least one action")
        if self.reserve_actions >= self.battery_actions:
            raise ValueError(
                f"the reserve ({self.reserve_actions} actions) must be below the battery "
                f"({self.battery_actions} actions)"
            )
        if self.battery_actions > 30000:
            raise ValueError("endurance_min / action_s gives more than 30000 actions per charge")
        return self


class FarmSpec(_Model):
    """The farm of §5.1.2-5.1.3: how many fields, how large, how far from their base point."""

    tasks: int = Field(80, ge=1, le=10000)
    area_min_m2: float = Field(250.0, gt=0)
    area_max_m2: float = Field(750.0, gt=0)
    distance_min_m: float = Field(300.0, gt=0)
    distance_max_m: float = Field(900.0, gt=0)
    layout: Literal["2d", "1d"] = Field("2d", description="1d: every field straight ahead")

    @model_validator(mode="after")
    def _ranges_are_ordered(self) -> FarmSpec:
        if self.area_min_m2 > self.area_max_m2:
            raise ValueError("area_min_m2 must not exceed area_max_m2")
        if self.distance_min_m > self.distance_max_m:
            raise ValueError("distance_min_m must not exceed distance_max_m")
        return self


class EnvConfig(_Model):
    max_steps: int = Field(6000, ge=1, le=1_000_000, description="step cap per episode (§5.3)")


# The readings of Algorithm 4 (docs/spec.md §4) and asm-bootstrap's extensions. A field left unset
# takes its learner's default (`LearnerSpec.defaults` in asmq.learners), else the paper's
# text: `asm` follows the paper, `asm-bootstrap` the combination that learned best
# (docs/core-results.md, "Readings and extensions").
PAPER_READING: dict[str, Any] = {
    "step_two": "not-e",
    "exploration": "per-choice",
    "untried": "zero",
    "gamma": 1.0,
    "step_cost": 0.0,
    "step_one": "t1",
}
EXTENSIONS = ("untried", "gamma", "step_cost", "step_one")  # only learners whose spec has `extensions`


Segment = Literal["linear", "step"]


class ExploitPoint(_Model):
    """A point of `learner.exploit_schedule` (docs/spec.md §4, "exploration over time"): at
    learning episode `episode` the greedy-choice probability is `exploit`; from the point
    before, it got there by `segment`: `linear`, a straight line; `step`, the earlier value
    up to episode - 1, then this one. Written `[episode, exploit]` (linear) or `[episode,
    exploit, "step"]`, or as a table with these three keys."""

    episode: int = Field(ge=0, le=10**9, description="learning episode, from 0")
    exploit: float = Field(ge=0, le=1, description="greedy-choice probability there")
    segment: Segment = Field("linear", description="how the line from the point before is drawn")

    @model_validator(mode="before")
    @classmethod
    def _from_list(cls, data: Any) -> Any:
        if isinstance(data, (list, tuple)):
            if not 2 <= len(data) <= 3:
                raise ValueError('a point is [episode, exploit] or [episode, exploit, "step"]')
            return dict(zip(("episode", "exploit", "segment"), data, strict=False))
        return data


def schedule_value(points: tuple[tuple[int, float, str], ...], episode: int) -> float:
    """The greedy-choice probability of learning episode `episode` on a schedule of
    (episode, exploit, segment) points, the first at episode 0: linear or step between
    points, the last point's exploit after it (and the first's before 0)."""
    e = max(episode, 0)
    start, value = points[0][0], points[0][1]
    for end, target, segment in points[1:]:
        if e < end:
            if segment == "step":
                return value
            return value + (target - value) * ((e - start) / (end - start))
        start, value = end, target
    return value


def describe_schedule(points: tuple[tuple[int, float, str], ...]) -> str:
    """A schedule in a few words: "exploit 0 -> 0.9 over 5,300 episodes" (a ramp from 0),
    "exploit 0.1, 0.9 from 2,750" (a step), "exploit 0.9" (constant)."""
    if len(points) == 2 and points[1][2] == "linear":
        return f"exploit {points[0][1]:g} -> {points[1][1]:g} over {points[1][0]:,} episodes"
    text = f"exploit {points[0][1]:g}"
    for episode, exploit, segment in points[1:]:
        text += (f" -> {exploit:g} by {episode:,}" if segment == "linear"
                 else f", {exploit:g} from {episode:,}")
    return text


class LearnerConfig(_Model):
    algo: str = Field("asm", description="a learner of the registry (asmq.learners)")
    alpha: float = Field(0.1, gt=0, le=1, description="learning rate (the paper gives none)")
    exploit: float = Field(0.9, ge=0, le=1, description="probability of the greedy action")
    exploit_start: float | None = Field(
        None, ge=0, le=1, description="greedy-choice probability at the first learning episode "
        "(default: exploit); with exploit_ramp it rises linearly to exploit"
    )
    exploit_ramp: int = Field(
        0, ge=0, le=10**9, description="learning episodes over which the greedy-choice "
        "probability rises from exploit_start to exploit (0: no ramp)"
    )
    exploit_schedule: tuple[ExploitPoint, ...] | None = Field(
        None, description="the greedy-choice probability over the learning episodes, "
        "point by point: [[0, 0.1], [2750, 0.9, \"step\"]] (linear between points unless "
        "\"step\"; the last value after the last point); in place of exploit_start and "
        "exploit_ramp, and exploit is its last value (docs/spec.md §4)"
    )
    similarity: Literal["exact", "sampled"] = "exact"
    match_limit: int = Field(200, ge=1, description="past states examined in sampled mode")
    step_two: Literal["not-e", "all"] | None = Field(
        None, description="step two's actions: f, b, l, r, p (the text) or all six (line 16)"
    )
    exploration: Literal["per-choice", "per-step"] | None = Field(
        None, description="epsilon-greedy at each of lines 9, 13, 17, or one draw per step"
    )
    untried: Literal["zero", "t2"] | None = Field(
        None, description="asm-bootstrap: an untried action of a guided state is 0 or its T2"
    )
    gamma: float | None = Field(None, gt=0, le=1, description="asm-bootstrap: discount")
    step_cost: float | None = Field(
        None, ge=0, lt=1, description="asm-bootstrap: subtracted from every reward it learns"
    )
    step_one: Literal["t1", "task-cost"] | None = Field(
        None, description="asm-bootstrap: at a task's base point, is e needed by T1 (the "
        "paper, the default) or by the fewest actions the task was seen to take against the "
        "energy left (task-cost: a planning extension, docs/spec.md §4)",
    )
    greedy_task_budget: int = Field(
        500, ge=0, description="a greedy episode stops after this many steps on one task (0: never)"
    )

    # A learner's own hyperparameters are a section named after it (`learner.drqn`), whose
    # model its spec names (`LearnerSpec.settings`): kept as extra fields, each validated here.
    model_config = ConfigDict(extra="allow", frozen=True)

    @model_validator(mode="before")
    @classmethod
    def _learner_defaults(cls, data: Any) -> Any:
        """Unset readings take the learner's defaults (its registry entry), else the paper's;
        the learner's own section is filled in from its settings model."""
        from asmq.learners import learners

        if not isinstance(data, dict):
            return data
        spec = learners().get(data.get("algo", "asm"))
        defaults = PAPER_READING | (spec.defaults if spec else {})
        data = {**data, **{k: v for k, v in defaults.items() if data.get(k) is None}}
        ends = _schedule_ends(data.get("exploit_schedule"))
        if ends is not None:  # a schedule: exploit_start and exploit are its ends
            data = {"exploit": ends[1], **data}
            if data.get("exploit_start") is None:
                data["exploit_start"] = ends[0]
        if data.get("exploit_start") is None:  # no schedule: the constant exploit
            data["exploit_start"] = data.get("exploit", 0.9)
        if spec is not None and spec.settings and data.get(spec.name) is None:
            data[spec.name] = {}
        for name in [key for key in data if key not in cls.model_fields]:
            data[name] = _learner_section(name, data[name])
        return data

    def exploit_points(self) -> tuple[tuple[int, float, str], ...]:
        """The exploration schedule as (episode, exploit, segment) points: exploit_schedule,
        or the one exploit_start and exploit_ramp make (a line from exploit_start at episode 0
        to exploit at exploit_ramp), or the constant exploit."""
        if self.exploit_schedule is not None:
            return tuple((p.episode, p.exploit, p.segment) for p in self.exploit_schedule)
        if self.exploit_ramp <= 0:
            return ((0, self.exploit, "linear"),)
        return ((0, self.exploit_start, "linear"), (self.exploit_ramp, self.exploit, "linear"))

    def exploit_at(self, episode: int) -> float:
        """The greedy-choice probability of learning episode `episode` (0-based) on the
        schedule of `exploit_points` (docs/spec.md §4, "exploration over time"): with a ramp,
        exploit_start rising linearly to exploit over the first exploit_ramp episodes, then
        exploit."""
        return schedule_value(self.exploit_points(), episode)

    @field_validator("exploit_schedule")
    @classmethod
    def _schedule_is_ordered(cls, points: tuple[ExploitPoint, ...] | None):
        if points is None:
            return points
        if not points:
            raise ValueError("a schedule needs at least one point, [0, exploit]")
        if points[0].episode != 0:
            raise ValueError(f"the first point must be at episode 0, not {points[0].episode}")
        for before, after in zip(points, points[1:], strict=False):
            if after.episode <= before.episode:
                raise ValueError(f"the episodes must rise strictly: {after.episode} comes "
                                 f"after {before.episode}")
        return points

    @model_validator(mode="after")
    def _schedule_replaces_the_ramp(self) -> LearnerConfig:
        if self.exploit_schedule is None:
            return self
        first, last = self.exploit_schedule[0].exploit, self.exploit_schedule[-1].exploit
        if self.exploit_ramp:
            raise ValueError("exploit_schedule replaces exploit_ramp: give one of them")
        if self.exploit_start != first:
            raise ValueError(f"exploit_start ({self.exploit_start:g}) is not the schedule's "
                             f"first exploit ({first:g}): give one of them")
        if self.exploit != last:
            raise ValueError(f"exploit ({self.exploit:g}) is not the schedule's last exploit "
                             f"({last:g}): leave it out, the schedule sets it")
        return self

    @field_validator("algo")
    @classmethod
    def _algo_is_registered(cls, algo: str) -> str:
        from asmq.learners import learner_names

        if algo not in learner_names():
            raise ValueError(f"unknown learner; choose from {', '.join(learner_names())}")
        return algo

    @model_validator(mode="after")
    def _extensions_belong_to_their_learner(self) -> LearnerConfig:
        from asmq.learners import get_learner

        if get_learner(self.algo).extensions:
            return self
        for name in EXTENSIONS:
            if getattr(self, name) != PAPER_READING[name]:
                raise ValueError(
                    f"{name} = {getattr(self, name)!r} is an extension of asm-bootstrap; "
                    f"{self.algo} keeps the paper's {PAPER_READING[name]!r}"
                )
        return self


def _schedule_ends(points: Any) -> tuple[Any, Any] | None:
    """The first and last exploit of a schedule as given (a list of points, each a list or a
    table), or None when there is none or it is malformed (its validation says why)."""
    if not isinstance(points, (list, tuple)) or not points:
        return None
    ends = []
    for point in (points[0], points[-1]):
        if isinstance(point, (list, tuple)) and len(point) >= 2:
            ends.append(point[1])
        elif isinstance(point, dict) and "exploit" in point:
            ends.append(point["exploit"])
        elif isinstance(point, ExploitPoint):
            ends.append(point.exploit)
        else:
            return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1
               for v in ends):
        return None
    return ends[0], ends[1]


def _learner_section(name: str, value: Any) -> LearnerSettings:
    """`learner.<name>`: the settings of learner `name`, or the error pydantic gives an
    unknown field (a section of a learner without settings, or of none)."""
    from pydantic_core import InitErrorDetails

    from asmq.learners import learner_settings

    model = learner_settings(name)
    if model is None:
        raise ValidationError.from_exception_data("LearnerConfig", [InitErrorDetails(
            type="extra_forbidden", loc=(name,), input=value)])
    if isinstance(value, model):
        return value
    try:
        return model.model_validate(value)
    except ValidationError as exc:  # the same errors, located under the section
        raise ValidationError.from_exception_data("LearnerConfig", [InitErrorDetails(
            type=err["type"], loc=(name, *err["loc"]), input=err["input"],
            **({"ctx": err["ctx"]} if "ctx" in err else {})) for err in exc.errors()]) from None


class RunConfig(_Model):
    uav: UAVSpec = UAVSpec()
    farm: FarmSpec = FarmSpec()
    env: EnvConfig = EnvConfig()
    # A factory, not an instance: validating a learner config consults the learner registry,
    # which may import plugins that import this module.
    learner: LearnerConfig = Field(default_factory=LearnerConfig)
    episodes: int = Field(10000, ge=1, le=10**9)  # a RunEnd counts them in 32 bits
    seed: int = Field(0, ge=0, description="the learner's random stream")
    dataset_seed: int = Field(0, ge=0, description="the task generator's seed")

    @model_validator(mode="after")
    def _fields_are_reachable(self) -> RunConfig:
        # The farthest field must be reachable and sprayable on one charge, or no plan exists.
        worst = 2 * math.ceil(self.farm.distance_max_m / self.uav.move_length_m - 1e-9) + 1
        usable = self.uav.battery_actions - self.uav.reserve_actions
        if worst > usable:
            raise ValueError(
                f"a field up to {self.farm.distance_max_m:g} m away needs up to {worst} actions "
                f"on one charge, but only {usable} are usable (battery minus reserve)"
            )
        slots = (self.farm.tasks + 1) * (self.uav.battery_actions + 1) ** 2
        if slots > POSITION_SLOTS_LIMIT:
            raise ValueError(
                f"farm.tasks x battery^2 is too large for the position index ({slots:,} slots, "
                f"limit {POSITION_SLOTS_LIMIT:,}): use fewer tasks or a shorter battery"
            )
        return self


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {"farm": {"tasks": 10}, "env": {"max_steps": 2000}, "episodes": 50},
}


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def set_path(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """Return `data` with `a.b.c = value` set, creating the sections on the way."""
    keys = dotted.split(".")
    patch: dict[str, Any] = {keys[-1]: value}
    for key in reversed(keys[:-1]):
        patch = {key: patch}
    return _merge(data, patch)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The raw mapping of a YAML (.yaml/.yml) or TOML (.toml) config file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            data = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text) or {}
        else:
            raise ConfigError(f"config file must end in .yaml, .yml or .toml: {path}")
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"cannot parse {path}: {first}") from None
    except RecursionError:
        raise ConfigError(f"cannot parse {path}: nested too deep for a config") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file must hold a mapping at the top: {path}")
    return data


def describe_validation_error(exc: ValidationError) -> str:
    """The first problem of a pydantic error as one line naming the field."""
    err = exc.errors()[0]
    field = ".".join(str(part) for part in err["loc"])
    message = err["msg"].removeprefix("Value error, ")
    if "input" in err and err["type"] not in ("missing",) and not isinstance(err["input"], dict):
        message += f" (got {err['input']!r})"
    more = len(exc.errors()) - 1
    suffix = f" (+{more} more)" if more else ""
    where = f"{field}: " if field else ""
    return f"invalid config: {where}{message}{suffix}"


def build_config(
    preset: str = "paper",
    file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> RunConfig:
    """Preset, then file, then overrides (dotted keys), validated; raises ConfigError."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    data = dict(PRESETS[preset])
    if file is not None:
        data = _merge(data, read_config_file(file))
    try:
        for dotted, value in (overrides or {}).items():
            data = set_path(data, dotted, value)
    except RecursionError:
        raise ConfigError("invalid config: nested too deep") from None
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(describe_validation_error(exc)) from None
    except RecursionError:
        raise ConfigError("invalid config: nested too deep") from None


def preset(name: str, **overrides: Any) -> RunConfig:
    """A preset with dotted-key overrides: `preset("small", **{"learner.algo": "q"})`."""
    return build_config(name, overrides=overrides)
