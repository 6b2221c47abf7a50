"""`asmq train`, `asmq dataset`, `asmq theory`: the science in this process, no services."""

from __future__ import annotations

import json
import sys
import time

from asmq.services.cli.common import (
    UsageError,
    add_config_flags,
    check_writable,
    load_dataset,
    run_config,
)


def cmd_train(args) -> int:
    from tqdm import tqdm

    from asmq.config import ConfigError
    from asmq.metrics import Scorer
    from asmq.training import make_learner

    config = run_config(args)
    summary_path = check_writable(args.summary)
    dataset = load_dataset(args, config)
    try:
        trainer = make_learner(config, dataset)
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
    try:
        for _ in range(config.episodes):
            result = trainer.run_episode(copy_records=False)
            scored = scorer.score_episode(result.records)
            row = scored.as_dict() | {"history_nodes": result.summary.history_nodes}
            episodes.append(row)
            total_steps += result.summary.total_steps
            elapsed = time.perf_counter() - started
            bar.update(1)
            bar.set_postfix(
                steps_s=f"{total_steps / max(elapsed, 1e-9):,.0f}",
                tasks=f"{row['tasks_completed']}/{len(dataset.tasks)}",
                avg=f"{row['average_score']:.3f}",
            )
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


def _print_train_report(config, dataset, episodes, total_steps, elapsed, summary, interrupted):
    n_tasks = len(dataset.tasks)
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
            f"steps (optimal {last['optimal_steps']}), total score {last['total_score']}, "
            f"average score {last['average_score']:.3f}, {last['crashes']} crashes"
        )
        print(
            "first episode with every task done: "
            + (str(first_all) if first_all is not None else "none yet")
        )
    if summary is not None:
        print(f"summary written to {summary}")


def cmd_dataset(args) -> int:
    from asmq.dataset import generate_dataset

    config = run_config(args)
    out = check_writable(args.output)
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


def add_train_arguments(p) -> None:
    add_config_flags(p)
    p.add_argument("--dataset", metavar="FILE", help="a dataset file from `asmq dataset`")
    p.add_argument("--summary", metavar="FILE", help="write per-episode metrics as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)


def add_dataset_arguments(p) -> None:
    add_config_flags(p, with_learner=False)
    p.add_argument("-o", "--output", required=True, metavar="FILE",
                   help="where the dataset's JSON goes")
    p.set_defaults(func=cmd_dataset)


def add_theory_arguments(p) -> None:
    p.add_argument("--max-length", type=int, default=8, help="longest history enumerated")
    p.set_defaults(func=cmd_theory)
