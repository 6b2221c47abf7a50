"""`asmq figures`: the runs as the figures group them, and what is said of them.

A learner's seeds under one step cap and in one world are one setting, drawn as one band
(`seed_groups`, `group_label`); a run with another run's config and seed is the same run,
drawn once (`drop_duplicates`); runs from different worlds (farm, UAV or dataset seed:
another preset) are said to be (`warn_mixed_worlds`). The warnings go to stderr. The runs
are `figures.Run`s (not imported here: figures imports this module).
"""

from __future__ import annotations

import json
import sys

import numpy as np


def learner_rank(algo: str) -> int:
    """The learner's place in the registry (unknown names after the known ones)."""
    from asmq.learners import learner_names

    order = learner_names()
    return order.index(algo) if algo in order else len(order)


def colour_groups(algos: list[str], runs: list) -> None:
    """One distinct colour per setting: a learner's first setting gets the learner's own
    (`C{rank}`, the same in every figure), each further one (another step cap, world or
    reading) the next colour of the palette that no learner here owns; beyond the palette,
    lighter shades. The seeds of one setting share theirs (one band)."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex, to_rgb

    own = {algo: to_hex(f"C{learner_rank(algo) % 10}") for algo in algos}
    spare = [to_hex(c) for c in colormaps["tab10"].colors + colormaps["tab20"].colors[1::2]]
    spare = [c for c in dict.fromkeys(spare) if c not in own.values()]
    for algo in algos:
        for rank, group in enumerate(seed_groups([r for r in runs if r.algo == algo])):
            if rank == 0:
                colour = own[algo]
            elif spare:
                colour = spare.pop(0)
            else:  # more settings than colours: lighter shades of the learner's own
                base = np.array(to_rgb(own[algo]))
                colour = to_hex(base + (1 - base) * min(0.8, 0.15 * rank))
            for r in group:
                r.color = colour


def setting_of(run) -> str:
    """A run's config without its seed: what its seeds have in common."""
    config = json.loads(run.config) if run.config else {}
    return json.dumps({k: v for k, v in config.items() if k != "seed"}, sort_keys=True)


def seed_groups(runs: list) -> list[list]:
    """The seeds of one setting (learner, step cap, world and every other field but the
    seed), drawn as one band; runs of other readings or schedules are settings of their own."""
    groups: dict[tuple, list] = {}
    for r in runs:
        key = (learner_rank(r.algo), r.algo, r.cap, r.world, setting_of(r))
        groups.setdefault(key, []).append(r)
    return [groups[k] for k in sorted(groups)]


def group_label(group: list, with_cap: bool) -> str:
    r = group[0]
    cap = f", cap {r.cap}" if with_cap else ""
    if len(group) == 1:
        return r.label
    seeds = ", ".join(str(g.seed) for g in sorted(group, key=lambda g: g.seed))
    return f"{r.algo}{cap}: mean of {len(group)} seeds ({seeds}), band min-max"


def drop_duplicates(runs: list) -> list:
    """Runs with the same config (seed included) give the same results: each is drawn once,
    and a warning names the others."""
    first: dict = {}
    kept = []
    for r in runs:
        if r.config in first:
            print(f"asmq figures: warning: {r.run_id} has the config and seed of "
                  f"{first[r.config].run_id} (the same results): drawn once, as "
                  f"{first[r.config].run_id}", file=sys.stderr)
            continue
        first[r.config] = r
        kept.append(r)
    return kept


def warn_mixed_worlds(runs: list) -> None:
    """Runs of different worlds (farm, UAV or dataset seed: another preset) in one panel
    compare nothing: say which are which."""
    worlds: dict = {}
    for r in runs:
        worlds.setdefault(r.world, []).append(r)
    if len(worlds) > 1:
        parts = "; ".join(f"{', '.join(r.run_id for r in group)} ({group[0].tasks} tasks)"
                          for group in worlds.values())
        print(f"asmq figures: warning: these runs come from {len(worlds)} different worlds "
              f"(farm, UAV or dataset seed differ: another preset?), drawn in the same "
              f"panels: {parts}", file=sys.stderr)
