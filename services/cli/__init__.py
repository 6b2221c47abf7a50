"""The `asmq` command line: one subcommand per job.

Every command validates its inputs up front and exits with status 2 and one line on
stderr when they are wrong; a traceback means a bug. The commands are the table
`asmq.services.cli.common.COMMANDS`; each one's module has `register(subparsers)`, adding
its subcommand(s) with a `func`, and imports only `asmq.services.cli.common` from here.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from asmq.services.cli.common import COMMANDS, EXIT_USAGE, UsageError


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with `command`, only that command's module is imported and registered
    (the others are listed by name and help alone). Without, every command is registered."""
    parser = argparse.ArgumentParser(
        prog="asmq",
        description="Approximate State Matching Q-learning for a plant-protection UAV.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    if command in COMMANDS:
        importlib.import_module(COMMANDS[command].module).register(sub)
        return parser
    if command is not None:  # not a command: list them all, and let argparse say so
        for name, spec in COMMANDS.items():
            sub.add_parser(name, help=spec.help)
        return parser
    for module in dict.fromkeys(spec.module for spec in COMMANDS.values()):
        importlib.import_module(module).register(sub)
    return parser


def _command_in(argv: list[str]) -> str:
    """The subcommand named in `argv` (its first word that is not an option), or ""."""
    return next((word for word in argv if not word.startswith("-")), "")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_in(argv)).parse_args(argv)
    from asmq.services.transport import TransportError

    try:
        return args.func(args)
    except UsageError as exc:
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except TransportError as exc:
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return 1
