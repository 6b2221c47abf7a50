"""What every command shares, and nothing more: the usage error, config and dataset flags.

Command modules (the processes, the tools, `asmq.services.cli.train`) import this module
only, never the CLI's entry point (`asmq.services.cli`), so the import graph has no cycle.
"""

from __future__ import annotations

import argparse
from pathlib import Path

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


def parse_set(pairs: list[str]) -> dict[str, object]:
    import yaml

    out: dict[str, object] = {}
    for pair in pairs:
        if "=" not in pair:
            raise UsageError(f"--set expects KEY=VALUE (e.g. farm.tasks=20), got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def run_config(args):
    from asmq.config import ConfigError, build_config

    overrides = parse_set(args.set or [])
    for flag, dotted in (("algo", "learner.algo"), ("episodes", "episodes"), ("seed", "seed")):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[dotted] = value
    try:
        return build_config(args.preset, args.config, overrides)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None


def load_dataset(args, config):
    from asmq.dataset import Dataset, DatasetError, generate_dataset

    if not getattr(args, "dataset", None):
        return generate_dataset(config)
    try:
        return Dataset.load(args.dataset)
    except DatasetError as exc:
        raise UsageError(str(exc)) from None


def check_writable(path: str | None) -> Path | None:
    if path is None:
        return None
    out = Path(path)
    if not out.parent.exists():
        raise UsageError(f"cannot write {out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise UsageError(f"cannot write {out}: it is a folder")
    return out


def add_config_flags(parser: argparse.ArgumentParser, with_learner: bool = True) -> None:
    from asmq.config import PRESETS
    from asmq.learners import learner_names

    parser.add_argument(
        "--preset",
        default="paper",
        choices=sorted(PRESETS),
        help="starting point for the config (default: paper)",
    )
    parser.add_argument("--config", metavar="FILE", help="YAML or TOML file over the preset")
    parser.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override one field, e.g. --set learner.alpha=0.2 (repeatable)",
    )
    if with_learner:
        parser.add_argument("--algo", choices=learner_names(), help="learner (default: asm)")
        parser.add_argument("--episodes", type=int, help="number of episodes")
        parser.add_argument("--seed", type=int, help="the learner's random seed")
