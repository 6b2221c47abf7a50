"""A study's plan: which runs, named how, with which settings.

A run is one `asmq run` of one learner, one learner seed (`seed`), one world (the task
generator's `dataset_seed`) and one point of the grid (`--grid KEY=V1,V2,...`, crossed with
the others). Its name is its identity: a study started again with the same `--out` finds its
runs by name, so names only ever grow a part for what is not the default (world 0 and no
grid give the names studies have always had, `quick-q-s0`).
"""

from __future__ import annotations

import hashlib
import itertools
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from asmq.learners import get_learner

# asmq run's rule for run ids (letters, digits, '-', '_', '.', at most 64).
RUN_ID_MAX = 64
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")
# Fields the study sets itself: the grid may not set them (use the flag named).
OWN_FIELDS = {"seed": "--seeds", "dataset_seed": "--worlds", "episodes": "--episodes",
              "learner.algo": "--learners"}


# The paper study's one-seed variants (learner, name part, settings, what it is): the other
# readings of Algorithm 4 for asm, asm-bootstrap without its default extension, the
# planning extension beside it (docs/spec.md §4: reported as such, never as the ASM result), the
# exploration schedule (the exploration study: the ramp whose first all-task episode lands nearest the
# paper's drop, docs/reproduction.md) and the step-cap question (claim 3) for the learner
# that converges.
SCHEDULE = ("learner.exploit_start=0", "learner.exploit_ramp=5300")
VARIANTS = (
    ("asm", "all", ("learner.step_two=all",), "step two over all six actions (line 16)"),
    ("asm", "perstep", ("learner.exploration=per-step",), "one exploration draw per step"),
    ("asm", "ramp", SCHEDULE, "exploit 0 -> 0.9 over 5,300 episodes"),
    ("asm-bootstrap", "untried0", ("learner.untried=zero",), "untried actions valued 0"),
    ("asm-bootstrap", "taskcost", ("learner.step_one=task-cost",),
     "planning extension: step one by the task's learned cost, not T1"),
    ("asm-bootstrap", "ramp", SCHEDULE, "exploit 0 -> 0.9 over 5,300 episodes"),
    ("asm-bootstrap", "cap5000", ("env.max_steps=5000",), "5000-step cap"),
)


@dataclass(frozen=True)
class RunSpec:
    name: str
    algo: str
    seed: int
    episodes: int
    preset: str
    extra: tuple[str, ...] = ()  # more `asmq run` flags (--set KEY=VALUE ...)
    note: str = ""
    world: int = 0
    grid: tuple[tuple[str, str], ...] = ()

    def command(self, out: Path, greedy_every: int, run_args: tuple[str, ...] = ()) -> list[str]:
        # A checkpoint costs O(tree), gigabytes on a paper run: every 10 minutes is plenty.
        world = ("--set", f"dataset_seed={self.world}") if self.world else ()
        grid = tuple(a for key, value in self.grid for a in ("--set", f"{key}={value}"))
        return [sys.executable, "-m", "asmq", "run", "--preset", self.preset,
                "--algo", self.algo, "--seed", str(self.seed), "--episodes", str(self.episodes),
                "--greedy-every", str(greedy_every), "--run", self.name, "--out", str(out),
                "--checkpoint-seconds", "600", "--quiet", *world, *grid, *self.extra,
                *run_args]

    def resume_command(self, out: Path, run_args: tuple[str, ...] = ()) -> list[str]:
        return [sys.executable, "-m", "asmq", "run", "--resume", "--run", self.name,
                "--out", str(out), "--checkpoint-seconds", "600", "--quiet", *run_args]

    def describe(self) -> dict:
        return {"algo": self.algo, "seed": self.seed, "world": self.world,
                "episodes": self.episodes, "grid": dict(self.grid), "note": self.note}


@dataclass
class StudyPlan:
    kind: str
    preset: str
    runs: list[RunSpec] = field(default_factory=list)
    greedy_every: int = 10


def parse_grid(items: list[str] | None) -> list[tuple[str, list[str]]]:
    """`["learner.alpha=0.05,0.1"]` -> `[("learner.alpha", ["0.05", "0.1"])]`; ValueError
    with a one-line reason on bad input (the values are checked against the config later)."""
    grid: list[tuple[str, list[str]]] = []
    for item in items or []:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--grid {item!r}: expected KEY=V1,V2,... e.g. learner.alpha=0.05,0.1")
        if key in OWN_FIELDS:
            raise ValueError(f"--grid {key}: the study sets it; use {OWN_FIELDS[key]}")
        if any(k == key for k, _ in grid):
            raise ValueError(f"--grid {key} given twice")
        parts = [v.strip() for v in values.split(",")]
        if not all(parts):
            raise ValueError(f"--grid {item!r}: an empty value")
        if len(set(parts)) != len(parts):
            raise ValueError(f"--grid {item!r}: a value given twice")
        grid.append((key, parts))
    return grid


def parse_worlds(text: str) -> int | str:
    """`--worlds N` (worlds 0..N-1, crossed with the seeds) or `--worlds paired` (the world
    follows the seed: run seed k in world k)."""
    if text == "paired":
        return text
    try:
        n = int(text)
    except ValueError:
        raise ValueError(f"--worlds {text!r}: a number of worlds or 'paired'") from None
    if n < 1:
        raise ValueError("--worlds must be at least 1")
    return n


def grid_points(grid: list[tuple[str, list[str]]]) -> list[tuple[tuple[str, str], ...]]:
    keys = [key for key, _ in grid]
    return [tuple(zip(keys, values)) for values in itertools.product(*(v for _, v in grid))]


def _tag(point: tuple[tuple[str, str], ...]) -> str:
    """The name part of one grid point: `alpha0.05`, or the whole key where two grid keys
    end the same way."""
    lasts = [key.rsplit(".", 1)[-1] for key, _ in point]
    parts = []
    for (key, value), last in zip(point, lasts):
        short = last if lasts.count(last) == 1 else key
        parts.append(_UNSAFE.sub("_", f"{short}{value}"))
    return "-".join(parts)


def run_name(kind: str, algo: str, seed: int, world: int = 0,
             point: tuple[tuple[str, str], ...] = (), variant: str = "") -> str:
    parts = [kind, algo] + ([variant] if variant else []) + ([_tag(point)] if point else [])
    parts += [f"w{world}"] if world else []
    name = "-".join(parts + [f"s{seed}"])
    if len(name) > RUN_ID_MAX:  # keep what it is and a digest of the rest
        digest = hashlib.sha1(name.encode()).hexdigest()[:10]
        tail = (f"-w{world}" if world else "") + f"-s{seed}"
        name = f"{name[:RUN_ID_MAX - len(digest) - len(tail) - 1]}-{digest}{tail}"
    return name


def plan(kind: str, seeds: int, episodes: int | None, slow_episodes: int | None,
         learners: tuple[str, ...], worlds: int | str = 1,
         grid: list[tuple[str, list[str]]] | None = None) -> StudyPlan:
    # Every built-in learner, drqn included, runs `episodes`; a learner registered as slow
    # (`LearnerSpec.study_episodes = "slow_episodes"`, a plugin) runs `slow_episodes`.
    if kind == "quick":
        preset, default_episodes, default_slow = "small", 300, 30
    else:
        preset, default_episodes, default_slow = "paper", 10_000, 200
    episodes = episodes or default_episodes
    slow_episodes = slow_episodes or default_slow
    study = StudyPlan(kind, preset, greedy_every=10 if kind == "quick" else 100)
    points = grid_points(grid or [])

    def pairs():
        for seed in range(seeds):
            if worlds == "paired":
                yield seed, seed
            else:
                for world in range(int(worlds)):
                    yield world, seed

    for algo in learners:
        slow = get_learner(algo).study_episodes == "slow_episodes"
        n = slow_episodes if slow else episodes
        for point in points:
            for world, seed in pairs():
                study.runs.append(RunSpec(run_name(kind, algo, seed, world, point), algo, seed,
                                          n, preset, world=world, grid=point))
    if kind == "paper":  # the readings and extensions of docs/spec.md §4, one run each
        for algo, variant, settings, note in VARIANTS:
            if algo in learners:
                flags = tuple(a for setting in settings for a in ("--set", setting))
                study.runs.append(RunSpec(run_name(kind, algo, 0, variant=variant), algo, 0,
                                          episodes, preset, flags, note))
    if kind == "paper" and "asm" in learners:
        study.runs.append(RunSpec(run_name(kind, "asm", 0, variant="cap5000"), "asm", 0,
                                  episodes, preset, ("--set", "env.max_steps=5000"),
                                  "5000-step cap"))
        # Sampled mode draws 200 random past states per unguided step: random memory
        # access over a tree of tens of millions of nodes, about 30x slower per step.
        study.runs.append(RunSpec(run_name(kind, "asm", 0, variant="sampled"), "asm", 0,
                                  min(episodes, 1000), preset,
                                  ("--set", "learner.similarity=sampled"),
                                  "sampled similarity (200 past states)"))
    names = [spec.name for spec in study.runs]
    if len(set(names)) != len(names):  # a digest collision, or a grid value spelt twice
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"two runs of the study would both be named {dup}")
    return study


def check_configs(study: StudyPlan) -> None:
    """Every run's config builds (the grid's keys and values are real): ValueError with
    the config's own one-line reason otherwise, before anything runs."""
    from asmq.config import ConfigError, build_config

    seen = set()
    for spec in study.runs:
        key = (spec.algo, spec.world, spec.grid, spec.extra)
        if key in seen:
            continue
        seen.add(key)
        overrides = {"learner.algo": spec.algo, "dataset_seed": spec.world}
        overrides |= {k: _value(v) for k, v in spec.grid}
        try:
            build_config(study.preset, overrides=overrides)
        except ConfigError as exc:
            where = ", ".join(f"{k}={v}" for k, v in spec.grid) or spec.algo
            raise ValueError(f"{where}: {exc}") from None


def _value(text: str):
    import yaml

    return yaml.safe_load(text)  # as `asmq run --set` reads it
