"""`asmq train`, `asmq dataset`, `asmq theory`: the science in this process, no services."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from asmq.services.errors import UsageError
from asmq.services.files import replace_atomically
from asmq.services.flags import (
    add_config_flags,
    check_counts,
    check_writable,
    load_dataset,
    run_config,
)
from asmq.services.signals import capture_signals
from asmq.services.wording import verdict


def cmd_train(args) -> int:
    from tqdm import tqdm

    from asmq.config import ConfigError
    from asmq.metrics import Scorer
    from asmq.records import empty_records
    from asmq.training import ScoringThread, make_learner

    config = run_config(args)
    check_counts(args, "--greedy-every")
    summary_path = check_writable(args.summary)
    dataset = load_dataset(args, config)
    try:
        trainer = make_learner(config, dataset)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    scorer = Scorer.for_dataset(trainer.dataset)
    trainer.prepare()  # the compiled code loaded (or compiled) before the clock starts
    scorer.score_episode(empty_records(0), masks=False)  # and the scorer's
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
    greedy_note = "-"

    def report(result, scored) -> None:
        """An episode's row, once its score is in; the progress bar moved on."""
        nonlocal total_steps
        row = scored.as_dict() | {"greedy": False, "history_nodes": result.summary.history_nodes}
        episodes.append(row)
        total_steps += result.summary.total_steps
        elapsed = time.perf_counter() - started
        bar.update(1)
        postfix = {
            "steps_s": f"{total_steps / max(elapsed, 1e-9):,.0f}",
            "tasks": f"{row['tasks_completed']}/{len(dataset.tasks)}",
            "avg": f"{row['average_score']:.3f}",
            # this episode's greedy-choice probability (docs/spec.md §4's schedule)
            "exploit": f"{config.learner.exploit_at(result.summary.episode):.3f}",
        }
        if args.greedy_every:
            postfix["greedy"] = greedy_note
        bar.set_postfix(postfix, refresh=False)

    # Ctrl-C or SIGTERM (a batch scheduler's time limit) stops after the episode in hand: the
    # episodes learnt so far are reported and the summary written (exit 128 + the signal).
    # Scores are made on a second core while the loop runs on.
    with capture_signals("asmq train") as stop, ScoringThread(trainer, scorer) as scoring:
        for _ in range(config.episodes):
            if stop:
                break
            result = trainer.run_episode(copy_records=False, out=scoring.buffer())
            for done in scoring.add(result):
                report(*done)
            if args.greedy_every and trainer.episode % args.greedy_every == 0:
                for done in scoring.drain():
                    report(*done)
                greedy = _greedy_row(trainer, scorer)
                episodes.append(greedy)
                greedy_note = _greedy_note(greedy, len(dataset.tasks))
        interrupted = bool(stop)
        for done in scoring.drain():  # the last episodes learnt from
            report(*done)
        bar.close()
    elapsed = time.perf_counter() - started
    if summary_path is not None:
        payload = {"config": config.model_dump(mode="json"), "episodes": episodes}
        replace_atomically(summary_path, json.dumps(payload, indent=1).encode())
    _print_train_report(config, dataset, episodes, total_steps, elapsed, summary_path, interrupted)
    return stop.exit_code if interrupted else 0


def _greedy_row(trainer, scorer) -> dict:
    """A frozen greedy episode after the learning episodes so far, judged as docs/spec.md §3 says."""
    result = trainer.run_episode(greedy=True)
    scored = scorer.score_episode(result.records, masks=False)
    return scored.as_dict(per_task=True) | {"greedy": True, "stopped": result.summary.stopped,
                                            "history_nodes": result.summary.history_nodes}


def _greedy_note(row: dict, n_tasks: int) -> str:
    """Greedy tasks and steps / T*, or where the greedy policy lost its way."""
    return verdict(row["tasks_completed"], n_tasks, row["total_steps"], row["optimal_steps"],
                   row["frontier_task"])


def _print_train_report(config, dataset, episodes, total_steps, elapsed, summary, interrupted):
    n_tasks = len(dataset.tasks)
    greedy = [e for e in episodes if e["greedy"]]
    episodes = [e for e in episodes if not e["greedy"]]
    first_all = next((e["episode"] for e in episodes if e["tasks_completed"] == n_tasks), None)
    what = "stopped {} after" if interrupted else "trained {} for"
    print(
        f"{what.format(config.learner.algo)} {len(episodes)} episodes "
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


def cmd_lemmas(args) -> int:
    from asmq.config import ConfigError
    from asmq.lemmas import check_lemmas, report
    from asmq.training import make_learner

    if args.checkpoint:
        from asmq.services.processes.checkpoint import CheckpointError, load

        try:
            learner, _ = load(Path(args.checkpoint))
        except CheckpointError as exc:
            raise UsageError(str(exc)) from None
    else:
        config = run_config(args)
        try:
            learner = make_learner(config, load_dataset(args, config))
        except ConfigError as exc:
            raise UsageError(str(exc)) from None
        for _ in range(config.episodes):
            learner.run_episode(copy_records=False)
    if not hasattr(learner, "state"):
        raise UsageError(f"{learner.config.learner.algo} keeps no Q table to check")
    print(f"{learner.config.learner.algo} after {learner.episode} learning episodes "
          f"(seed {learner.config.seed}, dataset seed {learner.dataset.seed})")
    print(report(check_lemmas(learner)))
    return 0


def add_lemmas_arguments(p) -> None:
    p.description = ("Check the paper's Theorem 1 and Lemmas 1-5 on a learned Q table: a "
                     "trainer checkpoint, or a learner trained here for --episodes. Prints "
                     "each one's premise count and counterexamples.")
    add_config_flags(p)
    p.add_argument("--dataset", metavar="FILE", help="a dataset file from `asmq dataset`")
    p.add_argument("--checkpoint", metavar="FILE",
                   help="a checkpoint from `asmq run` (recordings/checkpoints/RUN.ckpt.npz)")
    p.set_defaults(func=cmd_lemmas)


def add_train_arguments(p) -> None:
    add_config_flags(p)
    p.add_argument("--dataset", metavar="FILE", help="a dataset file from `asmq dataset`")
    p.add_argument("--summary", metavar="FILE", help="write per-episode metrics as JSON")
    p.add_argument("--greedy-every", type=int, default=0, metavar="N",
                   help="a frozen greedy episode after every N learning episodes (0: none)")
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
