"""The `asmq` command line: one subcommand per job.

Every command validates its inputs up front and exits with status 2 and one line on
stderr when they are wrong; a traceback means a bug. Each module of `COMMAND_MODULES` has
`register(subparsers)`, adding its subcommand(s) with a `func`; it imports only
`asmq.services.cli.common` from here, and its heavy imports happen inside `func`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from asmq.services.cli.common import EXIT_USAGE, UsageError

COMMAND_MODULES = (
    "asmq.services.cli.train",
    "asmq.services.processes.trainer",
    "asmq.services.processes.evaluator",
    "asmq.services.processes.recorder",
    "asmq.services.processes.run",
    "asmq.services.processes.router",
    "asmq.services.recording.verify",
    "asmq.services.tools.watch",
    "asmq.services.tools.figures",
    "asmq.services.tools.replay",
    "asmq.services.tools.study",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="asmq",
        description="Approximate State Matching Q-learning for a plant-protection UAV.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from asmq.services.transport import TransportError

    try:
        return args.func(args)
    except UsageError as exc:
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except TransportError as exc:
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return 1
