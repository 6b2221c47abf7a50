"""The `asmq` command line: one subcommand per job.

Every command validates its inputs up front and exits with status 2 and one line on
stderr when they are wrong; a traceback means a bug.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

EXIT_USAGE = 2
# Each service module has `register(subparsers)`, adding its subcommand(s) with a `func`.
SERVICE_MODULES = ("services.trainer", "services.evaluator", "services.recorder", "services.verify",
                   "services.run", "services.router", "services.watch", "services.figures",
                   "services.replay", "services.study")


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


def _parse_set(pairs: list[str]) -> dict[str, object]:
    import yaml

    out: dict[str, object] = {}
    for pair in pairs:
        if "=" not in pair:
            raise UsageError(f"--set expects KEY=VALUE (e.g. farm.tasks=20), got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def _run_config(args):
    from asmq.config import ConfigError, build_config

    overrides = _parse_set(args.set or [])
    for flag, dotted in (("algo", "learner.algo"), ("episodes", "episodes"), ("seed", "seed")):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[dotted] = value
    try:
        return build_config(args.preset, args.config, overrides)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None


def _load_dataset(args, config):
    from asmq.dataset import Dataset, DatasetError, generate_dataset

    if not getattr(args, "dataset", None):
        return generate_dataset(config)
    try:
        return Dataset.load(args.dataset)
    except DatasetError as exc:
        raise UsageError(str(exc)) from None


def _check_writable(path: str | None) -> Path | None:
    if path is None:
        return None
    out = Path(path)
    if not out.parent.exists():
        raise UsageError(f"cannot write {out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise UsageError(f"cannot write {out}: it is a folder")
    return out


def cmd_train(args) -> int:
    from tqdm import tqdm

    from asmq.config import ConfigError
    from asmq.metrics import Scorer
    from asmq.train import make_trainer

    config = _run_config(args)
    if args.greedy_every < 0:
        raise UsageError(f"--greedy-every must be 0 or more, got {args.greedy_every}")
    summary_path = _check_writable(args.summary)
    dataset = _load_dataset(args, config)
    try:
        trainer = make_trainer(config, dataset)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    scorer = Scorer.for_dataset(trainer.dataset)
    episodes = []
    total_steps = 0
    started = time.perf_counter()
    bar = tqdm(
        total=config.episodes,
        unit="ep",
        desc=f"train {config.learner.algo}",
        file=sys.stderr,
        disable=args.quiet,
        dynamic_ncols=True,
    )
    interrupted = False
    greedy_note = "-"
    try:
        for _ in range(config.episodes):
            result = trainer.run_episode(copy_records=False)
            scored = scorer.score_episode(result.records)
            row = scored.as_dict() | {"greedy": False,
                                      "history_nodes": result.summary.history_nodes}
            episodes.append(row)
            total_steps += result.summary.total_steps
            if args.greedy_every and trainer.episode % args.greedy_every == 0:
                greedy = _greedy_row(trainer, scorer)
                episodes.append(greedy)
                greedy_note = _greedy_note(greedy, len(dataset.tasks))
            elapsed = time.perf_counter() - started
            bar.update(1)
            postfix = {
                "steps_s": f"{total_steps / max(elapsed, 1e-9):,.0f}",
                "tasks": f"{row['tasks_completed']}/{len(dataset.tasks)}",
                "avg": f"{row['average_score']:.3f}",
            }
            if args.greedy_every:
                postfix["greedy"] = greedy_note
            bar.set_postfix(postfix)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    elapsed = time.perf_counter() - started
    if summary_path is not None:
        payload = {"config": config.model_dump(mode="json"), "episodes": episodes}
        tmp = summary_path.with_name(summary_path.name + ".tmp")
        tmp.write_text(json.dumps(payload, indent=1))
        tmp.replace(summary_path)
    _print_train_report(config, dataset, episodes, total_steps, elapsed, summary_path, interrupted)
    return 130 if interrupted else 0


def _greedy_row(trainer, scorer) -> dict:
    """A frozen greedy episode after the learning episodes so far, judged as SPEC §3 says."""
    result = trainer.run_episode(greedy=True)
    scored = scorer.score_episode(result.records)
    return scored.as_dict(per_task=True) | {"greedy": True, "stopped": result.summary.stopped,
                                            "history_nodes": result.summary.history_nodes}


def _greedy_note(row: dict, n_tasks: int) -> str:
    """Greedy tasks and steps / T*, or where the greedy policy lost its way."""
    if row["steps_ratio"] is not None:
        return f"{n_tasks}/{n_tasks} {row['steps_ratio']:.3f}xT*"
    return f"{row['tasks_completed']}/{n_tasks} frontier {row['frontier_task']}"


def _print_train_report(config, dataset, episodes, total_steps, elapsed, summary, interrupted):
    n_tasks = len(dataset.tasks)
    greedy = [e for e in episodes if e["greedy"]]
    episodes = [e for e in episodes if not e["greedy"]]
    first_all = next((e["episode"] for e in episodes if e["tasks_completed"] == n_tasks), None)
    verb = "stopped after" if interrupted else "trained"
    print(
        f"{verb} {config.learner.algo} for {len(episodes)} episodes "
        f"({total_steps:,} steps, {total_steps / max(elapsed, 1e-9):,.0f} steps/s, "
        f"seed {config.seed}, dataset seed {dataset.seed}, {n_tasks} tasks)"
    )
    if episodes:
        last = episodes[-1]
        print(
            f"last episode: {last['tasks_completed']}/{n_tasks} tasks in {last['total_steps']} "
            f"steps (T* = {last['optimal_steps']}), average score "
            f"{last['average_score']:.3f}, {last['crashes']} crashes"
        )
        print(
            "first episode with every task done: "
            + (str(first_all) if first_all is not None else "none yet")
        )
    if greedy:
        g = greedy[-1]
        if g["steps_ratio"] is not None:
            verdict = (f"every task in {g['total_steps']} steps = {g['steps_ratio']:.3f} x T* "
                       f"({g['steps_over_optimal']:+d} steps)")
        else:
            how = "stopped" if g["stopped"] else "ended"
            verdict = (f"{g['tasks_completed']}/{n_tasks} tasks; {how} after "
                       f"{g['total_steps']} steps, frontier task {g['frontier_task']}")
        print(f"last greedy episode (after {g['episode']} learning episodes): {verdict}")
    if summary is not None:
        print(f"summary written to {summary}")


def cmd_dataset(args) -> int:
    from asmq.dataset import generate_dataset

    config = _run_config(args)
    out = _check_writable(args.output)
    dataset = generate_dataset(config)
    dataset.save(out)
    moves = [t.moves for t in dataset.tasks]
    print(
        f"wrote {len(dataset.tasks)} tasks (seed {dataset.seed}, {min(moves)}-{max(moves)} moves "
        f"from base, {sum(t.sprays for t in dataset.tasks)} sprays) to {out}"
    )
    return 0


def cmd_theory(args) -> int:
    from asmq import theory

    try:
        print(theory.main(args.max_length))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return 0


def _add_config_flags(parser: argparse.ArgumentParser, with_learner: bool = True) -> None:
    from asmq.config import ALGOS, PRESETS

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
        parser.add_argument("--algo", choices=ALGOS, help="learner (default: asm)")
        parser.add_argument("--episodes", type=int, help="number of episodes")
        parser.add_argument("--seed", type=int, help="the learner's random seed")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="asmq",
        description="Approximate State Matching Q-learning for a plant-protection UAV.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("train", help="train a learner headless, with a progress bar")
    _add_config_flags(p)
    p.add_argument("--dataset", metavar="FILE", help="a dataset file from `asmq dataset`")
    p.add_argument("--summary", metavar="FILE", help="write per-episode metrics as JSON")
    p.add_argument("--greedy-every", type=int, default=0, metavar="N",
                   help="a frozen greedy episode after every N learning episodes (0: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("dataset", help="generate the task list and save it as JSON")
    _add_config_flags(p, with_learner=False)
    p.add_argument("-o", "--output", required=True, metavar="FILE")
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser("theory", help="check the paper's Theorems 2 and 3 by enumeration")
    p.add_argument("--max-length", type=int, default=8, help="longest history enumerated")
    p.set_defaults(func=cmd_theory)

    import importlib

    for name in SERVICE_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from services.transport import TransportError

    try:
        return args.func(args)
    except UsageError as exc:
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except TransportError as exc:
        print(f"asmq {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    # Run as `python -m services.cli`, this file is `__main__`; the commands raise
    # `services.cli.UsageError`, so hand over to that module's `main`.
    from services.cli import main as _main

    sys.exit(_main())
