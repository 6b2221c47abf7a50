"""The learner registry: every learner by name, imported only when it is used.

A learner is a class that follows `asmq.learners.base.Learner` and is registered here with
`register_learner(LearnerSpec(...))`. The config's choices (`learner.algo`), the CLI's
`--algo`, the study's list and the compiled loop's codes all come from this registry, so a
new learner is one module and one registration. This module only names the learners;
`asmq.training.make_learner` imports and builds them. Out-of-tree learners come from
installed packages, as Gymnasium's environments do: a package names its `LearnerSpec` (or a
function that returns one) under the entry point group `asmq.learners`,

    [project.entry-points."asmq.learners"]
    mine = "my_package.my_module:SPEC"

and every process finds it on the registry's first use (child processes and Ray workers
too, with nothing to set). A module that is not packaged can be named in the environment
variable `ASMQ_PLUGINS` instead (comma-separated module names, imported the same way).
"""

from __future__ import annotations

import importlib
import os
import sys
from dataclasses import dataclass, field

PLUGINS_ENV = "ASMQ_PLUGINS"
ENTRY_POINTS = "asmq.learners"


@dataclass(frozen=True)
class LearnerSpec:
    name: str
    factory: str  # "module:attribute", a class taking (config, dataset, **options)
    about: str
    options: dict = field(default_factory=dict)  # e.g. the compiled loop's code (asmq.fast)
    defaults: dict = field(default_factory=dict)  # learner config fields over the paper's
    extensions: bool = False  # may set asm-bootstrap's extensions (untried, gamma, step_cost)
    extra: str | None = None  # the pip extra its dependencies come with
    needs: str | None = None  # the module that extra provides (checked before import)
    study_episodes: str = "episodes"  # the study's budget: "episodes", or "slow_episodes"
    # "module:Model": its hyperparameters, a `asmq.config.LearnerSettings` validated as the
    # run config's `learner.<name>` section (a module that imports no heavy dependency)
    settings: str | None = None


_REGISTRY: dict[str, LearnerSpec] = {}
_plugins_loaded = False


def register_learner(spec: LearnerSpec) -> LearnerSpec:
    """Add a learner; registering the same name twice with another spec is an error."""
    known = _REGISTRY.get(spec.name)
    if known is not None and known != spec:
        raise ValueError(f"learner {spec.name!r} is already registered ({known.factory})")
    _REGISTRY[spec.name] = spec
    return spec


def _load_plugins() -> None:
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    from importlib.metadata import entry_points

    for point in entry_points(group=ENTRY_POINTS):
        try:
            target = point.load()
            spec = target if isinstance(target, LearnerSpec) else target()
            if not isinstance(spec, LearnerSpec):
                raise TypeError(f"it gives a {type(spec).__name__}, not a LearnerSpec")
            register_learner(spec)
        except Exception as exc:  # a broken plugin must not break every command
            print(f"asmq: learner plugin {point.name} ({point.value}) is left out: "
                  f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
                  file=sys.stderr)
    for name in filter(None, (m.strip() for m in os.environ.get(PLUGINS_ENV, "").split(","))):
        importlib.import_module(name)


def learners() -> dict[str, LearnerSpec]:
    """Every registered learner, built-ins first, by name."""
    _load_plugins()
    return dict(_REGISTRY)


def learner_names() -> tuple[str, ...]:
    return tuple(learners())


def learner_settings(name: str):
    """The settings model of learner `name` (a `LearnerSettings` class), or None when it has
    none or no learner has that name."""
    spec = learners().get(name)
    if spec is None or not spec.settings:
        return None
    module, _, attribute = spec.settings.partition(":")
    return getattr(importlib.import_module(module), attribute)


def get_learner(name: str) -> LearnerSpec:
    found = learners().get(name)
    if found is None:
        raise KeyError(f"unknown learner {name!r}; choose from {', '.join(learner_names())}")
    return found


register_learner(LearnerSpec("q", "asmq.learners.tabular:TabularLearner",
                             "classic tabular Q-learning over history states (Algorithm 1)",
                             options={"loop_code": 0}))
register_learner(LearnerSpec("asm", "asmq.learners.tabular:TabularLearner",
                             "approximate state matching, the paper's Algorithm 4",
                             options={"loop_code": 1}))
# Measured on five tuning pairs (docs/core-results.md): T2 for untried actions took the last
# greedy episode from 1.05-1.31 to 1.02-1.04 x T*; gamma 0.5-0.99 changed nothing measurable
# and any step cost stopped learning, so both stay as the paper has them. Step one stays the
# paper's T1: `step_one = task-cost` learns better, but it is a planning rule, not state
# matching (docs/spec.md §4), so it is a flag reported beside this learner, never its default.
register_learner(LearnerSpec("asm-bootstrap", "asmq.learners.tabular:TabularLearner",
                             "asm that bootstraps from T2 at unguided next states (ours)",
                             options={"loop_code": 2},
                             defaults={"untried": "t2"},
                             extensions=True))
# drqn gets the tabular learners' episodes in a study (the paper compares them over the same
# 10,000): with its environments stepped together it is fast enough (docs/core-results.md).
register_learner(LearnerSpec("drqn", "asmq.learners.drqn:DRQNLearner",
                             "the deep-RL baseline: an LSTM over the history, trained like DQN",
                             extra="drqn", needs="torch",
                             settings="asmq.learners.drqn_settings:DRQNConfig"))
