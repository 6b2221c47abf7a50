"""The `asmq` command line: one subcommand per job.

Every command validates its inputs up front and exits with status 2 and one line on
stderr when they are wrong; a traceback means a bug. The commands are the table
`COMMANDS`: each names the function that adds the command's arguments (and its `func`) to
the subparser made here; command modules import only `asmq.services.flags`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import threading
from typing import NamedTuple

from asmq.errors import ConfigError
from asmq.services.errors import EXIT_FAULT, EXIT_USAGE, AsmqError


class Command(NamedTuple):
    target: str  # "module:function", the function adding the command's arguments
    help: str


# Every subcommand, in the order `asmq --help` lists them. Only the module of the command
# being run is imported, so `asmq --help` and a command's parsing stay light.
COMMANDS: dict[str, Command] = {
    "run": Command("asmq.services.processes.run:add_arguments",
                   "trainer, evaluator and recorder on loopback, one command"),
    "train": Command("asmq.services.cli.train:add_train_arguments",
                   "train a learner headless, with a progress bar"),
    "trainer": Command("asmq.services.processes.trainer:add_arguments",
                   "run the learner and publish its steps over Zenoh"),
    "evaluator": Command("asmq.services.processes.evaluator:add_arguments",
                   "score every step and episode with the exact oracle"),
    "recorder": Command("asmq.services.processes.recorder:add_arguments",
                   "record one run to MCAP (one file per segment) and check its sequence numbers"),
    "router": Command("asmq.services.processes.router:add_arguments",
                   "a Zenoh router (a Python session in router mode) for clients to meet at"),
    "watch": Command("asmq.services.tools.watch:add_arguments",
                   "print a live run's episodes (scores, tasks, T*) and its end"),
    "verify": Command("asmq.services.recording.verify:add_arguments",
                   "check that a recording is complete (every block, eval block, episode, end)"),
    "runs": Command("asmq.services.tools.runs:add_arguments",
                   "the runs a folder holds (state, episodes, size, verify verdict); prune, compare"),
    "replay": Command("asmq.services.tools.replay.cli:add_arguments",
                   "turn MCAP recordings into a Rerun recording (.rrd) with a blueprint"),
    "export": Command("asmq.services.tools.export:add_arguments",
                   "a run's episodes and steps as Parquet files, for notebooks and data frames"),
    "figures": Command("asmq.services.tools.figures:add_arguments",
                   "the paper's Figures 2-7 (PNG) and a summary table (figures.md) from recordings"),
    "study": Command("asmq.services.tools.study:add_arguments",
                   "every learner over several seeds, recorded; figures and a results table"),
    "dataset": Command("asmq.services.cli.train:add_dataset_arguments",
                   "generate the task list and save it as JSON"),
    "theory": Command("asmq.services.cli.train:add_theory_arguments",
                   "check the paper's Theorems 2 and 3 by enumeration"),
    "lemmas": Command("asmq.services.cli.train:add_lemmas_arguments",
                      "check the paper's Theorem 1 and Lemmas 1-5 on a learned Q table"),
}


def _add_command(subparsers, name: str) -> None:
    parser = subparsers.add_parser(name, help=COMMANDS[name].help)
    module, _, function = COMMANDS[name].target.partition(":")
    getattr(importlib.import_module(module), function)(parser)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with `command`, only that command's module is imported and registered
    (the others are listed by name and help alone). Without, every command is registered."""
    parser = argparse.ArgumentParser(
        prog="asmq",
        description="Approximate State Matching Q-learning for a plant-protection UAV.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    if command in COMMANDS:
        _add_command(sub, command)
    elif command is not None:  # not a command: list them all, and let argparse say so
        for name, spec in COMMANDS.items():
            sub.add_parser(name, help=spec.help)
    else:
        for name in COMMANDS:
            _add_command(sub, name)
    return parser


def _command_in(argv: list[str]) -> str:
    """The subcommand named in `argv` (its first word that is not an option), or ""."""
    return next((word for word in argv if not word.startswith("-")), "")


def main(argv: list[str] | None = None) -> int:
    """The `asmq` command: its exit status. As the process's own command (no `argv`
    given), one that a signal stopped dies of that signal once it has finished."""
    from asmq.services.signals import end_as_signalled

    code = run_command(argv)
    return end_as_signalled(code) if argv is None else code


def run_command(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if _command_in(argv) == "run" and threading.current_thread() is threading.main_thread():
        from asmq.services.signals import hold_early_signals

        hold_early_signals()  # a stop while it imports is said, not silent
    args = build_parser(_command_in(argv)).parse_args(argv)
    args.argv = argv  # what was typed, for the commands that print a command to run again
    try:
        return args.func(args)
    except AsmqError as exc:  # bad input (2), a fault (1): one line, as the error says
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except ConfigError as exc:
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError as exc:  # the tree outgrew what the system gives this process
        print(f"asmq {args.command}: error: out of memory ({exc or 'no detail'})",
              file=sys.stderr)
        return EXIT_FAULT
