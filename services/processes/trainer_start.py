"""Where a run's trainer starts from: a new learner with its first checkpoint saved before
anything is published, or a resume from the last checkpoint as a new segment; and what it
was asked to do (`TrainerOptions`)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from asmq.config import ConfigError
from asmq.services.errors import AsmqError, UsageError
from asmq.services.flags import DEFAULT_GREEDY_EVERY, check_trainer_flags
from asmq.services.logs import process_logger
from asmq.services.processes import checkpoint
from asmq.services.processes.retention import DEFAULT_WINDOW_BYTES
from asmq.services.transport import Endpoints, endpoints_from

log = process_logger("trainer")

# A consumer whose progress reports (every 0.5 s) stop for this long ends the run: long
# enough for a first compile on a loaded machine, a debugger's pause or a swap storm.
CONSUMER_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class TrainerOptions:
    """What `asmq trainer` was asked to do (its command builds this from the flags)."""

    run_id: str | None
    prefix: str
    out: Path
    checkpoint_dir: Path
    endpoints: Endpoints
    greedy_every: int | None
    checkpoint_every: int
    checkpoint_seconds: float
    wait: float
    ack_timeout: float
    consumer_timeout: float
    window_bytes: int
    resume: bool
    episodes: int | None  # a resume's new budget
    insecure: bool

    @classmethod
    def from_args(cls, args) -> TrainerOptions:
        check_trainer_flags(args)
        if args.ack_timeout < 0:
            raise UsageError(f"--ack-timeout must be 0 or more, got {args.ack_timeout}")
        if args.resume and not args.run:
            raise UsageError("--resume needs --run RUN_ID (the run to continue)")
        timeout = CONSUMER_TIMEOUT_S if args.consumer_timeout is None else args.consumer_timeout
        window = DEFAULT_WINDOW_BYTES if args.window_mb is None else int(args.window_mb * 2**20)
        return cls(args.run, args.prefix, Path(args.out), Path(args.checkpoint_dir),
                   endpoints_from(args), args.greedy_every, args.checkpoint_every,
                   args.checkpoint_seconds, args.wait, args.ack_timeout, timeout, window,
                   args.resume, args.episodes, args.insecure)


def default_run_id(config) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{config.learner.algo}-s{config.seed}-{stamp}"


class FirstCheckpointFailed(AsmqError):
    """A fresh run could not save its first checkpoint (an I/O fault: exit 1)."""


def greedy_every(flag: int | None, progress) -> int:
    """The flag if given, else the run's own (kept in its checkpoints), else the default."""
    if flag is not None:
        return flag
    return DEFAULT_GREEDY_EVERY if progress.greedy_every is None else progress.greedy_every


def resumed_trainer(options):
    """(Trainer, RunProgress) continuing a run from its checkpoint, as a new segment."""
    path = checkpoint.checkpoint_path(options.checkpoint_dir, options.run_id)
    try:
        trainer, progress, note = checkpoint.load_intact(path, options.episodes)
        if note:
            log.info(f"trainer: {note}")
        if trainer.episode >= trainer.config.episodes:
            raise UsageError(f"run {options.run_id} is finished ({trainer.episode:,} of "
                             f"{trainer.config.episodes:,} episodes) and its recording was "
                             "acknowledged complete; give --episodes N (more) to extend it")
        progress.segment = checkpoint.next_segment(path, progress)
    except checkpoint.CheckpointError as exc:
        raise UsageError(str(exc)) from None
    except (ConfigError, ValueError, KeyError) as exc:
        raise UsageError(f"checkpoint {path} cannot be used: {exc}") from None
    return trainer, progress


def fresh_trainer(options, config, dataset):
    """(Trainer, RunProgress) of a new run, its first checkpoint saved (see the module doc)."""
    from asmq.training import make_learner

    run_id = options.run_id or default_run_id(config)
    path = checkpoint.checkpoint_path(options.checkpoint_dir, run_id)
    if path.exists() or checkpoint.previous_path(path).exists():
        raise UsageError(f"run {run_id} already has a checkpoint in {options.checkpoint_dir}; "
                         "use --resume to continue it or another --run")
    try:
        trainer = make_learner(config, dataset)
    except (ConfigError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    progress = checkpoint.RunProgress(run_id=run_id)
    try:
        checkpoint.save_first(path, trainer, progress)
    except checkpoint.CheckpointError as exc:
        raise FirstCheckpointFailed(f"{exc}; nothing was published or recorded: free space "
                                    "and start the run again") from None
    return trainer, progress
