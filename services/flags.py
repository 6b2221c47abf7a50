"""What the commands share: their common flags and the checks of what those flags name.

The processes, the tools and `asmq.services.cli.train` build their parsers from these; none
of them imports the CLI itself (`asmq.services.cli`, the command table), which imports them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from asmq.services.errors import UsageError

SEED_LIMIT = 2**63  # seeds travel as int64 (numpy, the recording)
# Which episodes a Rerun view gives per-step rows (`--steps` of replay and watch, `asmq run
# --viewer-steps`); every episode's curves are always there.
STEP_MODES = ("auto", "all", "greedy", "none")
DEFAULT_WEB_PORT = 9090
STEPS_HELP = ("which episodes get per-step rows (the action values, flags, E, position): "
              "auto (default): the greedy episodes and learning episodes spread over the run, "
              "with the first that does every task; all; greedy (every greedy one); none. "
              "Every episode's curves are always there")
VIEWER_HELP = ("show it in Rerun: spawn the native viewer (default), serve the web viewer on "
               "127.0.0.1 (web; until Ctrl-C), or send to a running viewer's rerun+http://... "
               "URL")


def check_counts(args, *flags: str) -> None:
    """Counts given on the command line (`--greedy-every`, ...) are 0 or more (a negative
    one reached the trainer's config message as a traceback)."""
    for flag in flags:
        value = getattr(args, flag.lstrip("-").replace("-", "_"), None)
        if value is not None and value < 0:
            raise UsageError(f"{flag} must be 0 or more, got {value}")


def parse_set(pairs: list[str]) -> dict[str, object]:
    import yaml

    out: dict[str, object] = {}
    for pair in pairs:
        if "=" not in pair:
            raise UsageError(f"--set expects KEY=VALUE (e.g. farm.tasks=20), got {pair!r}")
        key, value = pair.split("=", 1)
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            first = str(exc).strip().splitlines()[0]
            raise UsageError(f"--set {pair!r}: the value does not parse ({first})") from None
    return out


def run_config(args):
    from asmq.config import ConfigError, build_config

    overrides = parse_set(args.set or [])
    for flag, dotted in (("algo", "learner.algo"), ("episodes", "episodes"), ("seed", "seed")):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[dotted] = value
    try:
        config = build_config(args.preset, args.config, overrides)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    except (OverflowError, ValueError, ArithmeticError) as exc:
        raise UsageError(f"the config does not work out: {exc}") from None
    for name in ("seed", "dataset_seed"):
        if getattr(config, name) >= SEED_LIMIT:
            raise UsageError(f"{name} {getattr(config, name)} is too large (at most "
                             f"{SEED_LIMIT - 1})")
    return config


def load_dataset(args, config):
    from asmq.dataset import Dataset, DatasetError, generate_dataset

    if not getattr(args, "dataset", None):
        return generate_dataset(config)
    try:
        dataset = Dataset.load(args.dataset)
    except DatasetError as exc:
        raise UsageError(str(exc)) from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"dataset {args.dataset} cannot be read: {exc}") from None
    check_dataset(dataset, config, args.dataset)
    return dataset


def check_dataset(dataset, config, name) -> None:
    """A loaded dataset obeys the limits its config would: some tasks, no more than the
    config allows (the size limit on the indexes), each one reachable on one battery."""
    from asmq.config import ConfigError, RunConfig

    tasks = dataset.tasks
    if not tasks:
        raise UsageError(f"dataset {name} has no tasks")
    data = config.model_dump(mode="json")
    data["farm"]["tasks"] = len(tasks)
    try:
        RunConfig.model_validate(data)
    except (ConfigError, ValueError) as exc:
        errors = getattr(exc, "errors", None)
        why = errors()[0]["msg"] if callable(errors) else str(exc).strip().splitlines()[0]
        raise UsageError(f"dataset {name} has {len(tasks):,} tasks: {why}") from None
    usable = dataset.battery_actions - dataset.reserve_actions
    for i, task in enumerate(tasks):
        if 2 * task.moves + 1 > usable:  # there and back and one spray, as the config rule
            raise UsageError(f"dataset {name}: task {i} is {task.moves} moves from its base, "
                             f"out of reach with {usable} usable actions per charge")


def check_folder_writable(folder: str | Path, flag: str) -> Path:
    """`folder` (made if need be), or one line when it cannot take a file: a real probe, so
    a read-only mount or a full disk is found before any work is done."""
    import os
    import tempfile

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"{flag} {folder} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".asmq-probe-", dir=folder)
        try:
            os.write(fd, b"x")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise UsageError(f"{flag} {folder} is not writable: {exc.strerror or exc}") from None
    return folder


def check_writable(path: str | None) -> Path | None:
    if path is None:
        return None
    out = Path(path)
    if not out.parent.exists():
        raise UsageError(f"cannot write {out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise UsageError(f"cannot write {out}: it is a folder")
    check_folder_writable(out.parent, f"cannot write {out}: folder")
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


DEFAULT_GREEDY_EVERY = 10


def add_trainer_flags(parser: argparse.ArgumentParser) -> None:
    """What `asmq trainer` and `asmq run` (which passes them on) share: the learner's
    schedule of greedy episodes and checkpoints, resuming, waiting for the consumers, and
    whether the run is closed."""
    parser.add_argument("--greedy-every", type=int, metavar="N",
                        help="a frozen greedy episode after every N learning episodes (0: "
                        f"none; default {DEFAULT_GREEDY_EVERY}; --resume keeps the run's)")
    parser.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                        help="also checkpoint every N episodes (default: by time only)")
    parser.add_argument("--checkpoint-seconds", type=float, default=60.0, metavar="S",
                        help="checkpoint at the first episode end after S seconds (default 60)")
    parser.add_argument("--resume", action="store_true",
                        help="continue --run from its last checkpoint")
    parser.add_argument("--wait", type=float, default=60.0, metavar="S",
                        help="how long the trainer waits for an evaluator and a recorder "
                        "(default 60 s)")
    parser.add_argument("--consumer-timeout", type=float, default=None, metavar="S",
                        help="an evaluator or recorder silent this long (no progress report) "
                        "ends the run, resumable; a shorter pause, a restart or a closed link "
                        "costs only time (default 60 s)")
    parser.add_argument("--window-mb", type=float, default=None, metavar="MB",
                        help="step blocks the trainer keeps until both consumers hold them, "
                        "in MiB; when full it waits (default 256)")
    parser.add_argument("--insecure", action="store_true",
                        help="an open run: no credentials, any local process can read it and "
                        "publish on its keys (the default run admits only its own processes "
                        "and the watchers given its credentials)")


def check_trainer_flags(args) -> None:
    """One line for a bad value of `add_trainer_flags`' flags."""
    check_counts(args, "--greedy-every", "--checkpoint-every")
    for flag in ("checkpoint_seconds", "wait"):
        value = getattr(args, flag, None)
        if value is not None and not value >= 0:
            raise UsageError(f"--{flag.replace('_', '-')} must be 0 or more, got {value}")
    for flag in ("consumer_timeout", "window_mb"):
        value = getattr(args, flag, None)
        if value is not None and not value > 0:
            raise UsageError(f"--{flag.replace('_', '-')} must be more than 0, got {value}")


def add_viewer_flags(parser: argparse.ArgumentParser, live: bool) -> None:
    """A Rerun view's flags, the same on every command that makes one (as Rerun's
    `script_add_args`): which episodes get per-step rows, and where the view goes: the web
    viewer on 127.0.0.1 (--serve-web, --port); the native viewer (--spawn for a written
    file; for a live view --viewer, which also sends to a running viewer)."""
    group = parser.add_argument_group("Rerun view")
    group.add_argument("--steps", choices=STEP_MODES, default="auto", help=STEPS_HELP)
    where = group.add_mutually_exclusive_group()
    if live:
        where.add_argument("--viewer", nargs="?", const="spawn", metavar="spawn|web|URL",
                           help=VIEWER_HELP)
    else:
        where.add_argument("--spawn", action="store_true",
                           help="open the native viewer on the written file")
    where.add_argument("--serve-web", action="store_true",
                       help="serve the web viewer on 127.0.0.1 until Ctrl-C or SIGTERM"
                       + (" (the same as --viewer web)" if live else ""))
    group.add_argument("--port", type=int, metavar="N",
                       help=f"the web viewer's port (default {DEFAULT_WEB_PORT}; gRPC on N+1)")
