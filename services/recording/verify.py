"""`asmq verify FILE...`: is a recording complete and consistent?

Reads every segment of the run (given `RUN.mcap`, also `RUN.part1.mcap`, ...) as one run.
A resumed segment starts at its RunConfig.start_seq; blocks of an earlier segment from that
seq on were replayed by the resume and are superseded by the later segment's.

Checks: every step seq from 0 to RunEnd.blocks - 1 present exactly once and in order; an
eval block with the same seq and the same number of steps for each; the step total equals
RunEnd.steps; the learning (and greedy) episodes counted equal RunEnd's; each episode's
blocks continue one another (first_step) and end with its last block; each finished
episode has its learner summary and its score; no file truncated; the end messages present.
Before any of that, reading each file checks every CRC its writer wrote and the file against
its own index (`stream.py`): a file whose bytes changed is damaged, "not ok".

Exit status: 0 complete (`ok: ...`); 3 a run stopped cleanly (`incomplete, resumable: ...`:
nothing missing up to the stop, and a resume continues it); 1 something missing or a file
damaged (one line per problem, then `not ok: ...`); 2 bad input. Of several runs, the worst.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

from asmq.services.errors import (
    EXIT_FAULT,
    EXIT_INCOMPLETE,
    EXIT_OK,
    DamagedRecording,
    RecordingError,
    UsageError,
)
from asmq.services.lock import holder
from asmq.services.recording.reader import BlockInfo, Recording, read_recording
from asmq.services.recording.segments import (
    effective_blocks,
    recording_groups,
)
from asmq.services.trust import is_run_id
from asmq.services.wording import MAX_LISTED, plural, ranges


def add_arguments(p) -> None:
    p.description = (
        "Check a run's recording (all its segments), and every CRC its files hold. "
        "Exits 0 when complete (ok), 3 when a stopped run's recording is whole up to the "
        "stop (incomplete, resumable), 1 when something is missing or a file is damaged "
        "(each problem on its own line, then not ok), 2 on bad input."
    )
    p.add_argument(
        "files",
        nargs="+",
        metavar="FILE",
        help="a run's .mcap file; its other segments are found next to it",
    )
    p.set_defaults(func=cmd_verify)


def _listed(values, word: str) -> str:
    return f"{ranges(values)} ({plural(len(set(values)), word)})"


@dataclass
class Report:
    run_id: str
    segments: int
    steps: int = 0
    blocks: int = 0
    episodes: int = 0
    greedy_episodes: int = 0
    superseded: int = 0  # blocks replayed by a later segment
    interrupted: bool = False
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # said, but not problems

    @property
    def ok(self) -> bool:
        """Complete: nothing missing, and the run finished."""
        return not self.problems and not self.interrupted

    @property
    def resumable(self) -> bool:
        """Nothing missing up to where the run was stopped (cleanly): a resume continues it."""
        return not self.problems and self.interrupted

    @property
    def state(self) -> str:
        """'complete', 'incomplete, resumable', or the problems."""
        if self.ok:
            return "complete"
        return "incomplete, resumable" if self.resumable else "; ".join(self.problems)

    def summary(self) -> str:
        text = (
            f"{self.run_id}, {plural(self.steps, 'step')} in {plural(self.blocks, 'block')}, "
            f"{plural(self.episodes, 'episode')} (+{self.greedy_episodes} greedy), "
            f"{plural(self.segments, 'segment')}"
        )
        return text


def check(rec: Recording) -> Report:
    """Everything a complete recording holds, checked: its segments, its end messages, its
    step and eval blocks, its episodes and their summaries and scores; the problems are
    in the report, in that order."""
    report = Report(run_id=rec.run_id, segments=len(rec.files))
    starts = _check_segments(rec, report)
    end = _check_ends(rec, report)
    steps, counts = _check_step_blocks(rec, starts, end, report)
    _check_eval_blocks(rec, starts, steps, counts, report)
    finished = _check_episodes(steps, end, report)
    _check_summaries(rec, finished, report)
    return report


def _check_segments(rec: Recording, report: Report) -> list[int]:
    """Files cut short or still written, segments out of order; each segment's start_seq."""
    files, problems = rec.files, report.problems
    configs = [f.config for f in files]
    for i, f in enumerate(files):
        writer = None
        if f.truncated and is_run_id(rec.run_id):
            writer = holder(f.path.parent, rec.run_id, "recorder")
        if writer is not None and i == len(files) - 1:
            problems.append(f"file still being written: {f.path} (recorder pid {writer})")
        elif f.truncated and i == len(files) - 1:
            problems.append(f"file cut short: {f.path} ends before its summary (its recorder "
                            "was killed, or its disk was full)")
        # An earlier segment cut short by a killed recorder is fine when the later
        # segments hold what it lost: the block checks below say whether they do.
    # Segment numbers need not be consecutive: a trainer start that never got a recorder
    # (killed as it listened, a recorder that never joined) burns its number and leaves no
    # file; what counts is that the blocks are all there, which the checks below say.
    numbers = [c.segment for c in configs]
    for path, why in rec.skipped:
        report.notes.append(f"{path.name} skipped: {why.split(': ', 1)[-1]}")
    starts = [c.start_seq for c in configs]
    if starts[0] != 0 and numbers[0] == 0:
        problems.append(f"segment 0 starts at seq {starts[0]}, not 0")
    for k in range(1, len(starts)):
        if starts[k] < starts[k - 1]:
            problems.append(
                f"segment {numbers[k]} starts at seq {starts[k]}, before segment "
                f"{numbers[k - 1]} (seq {starts[k - 1]})"
            )

    return starts


def _check_ends(rec: Recording, report: Report):
    """The trainer's and the evaluator's end messages of the last segment; the run's end."""
    files, problems = rec.files, report.problems
    configs = [f.config for f in files]
    last = files[-1]
    end = last.run_end
    if end is None:
        if rec.run_end is not None:
            problems.append(
                f"no end message in the last segment ({last.path}): the run did not finish"
            )
        else:
            problems.append("no end message: the run did not finish")
    elif end.segment != configs[-1].segment:
        problems.append(
            f"the end message of {last.path} names segment {end.segment}, "
            f"the file holds segment {configs[-1].segment}"
        )
    if last.eval_end is None:
        problems.append("no eval end message: the evaluator did not finish")
    report.interrupted = bool(end is not None and end.interrupted)
    return end


def _check_step_blocks(rec: Recording, starts: list[int], end, report: Report):
    """Every block up to the end's count once and in order, with the end's steps; the
    blocks that count (a later segment's replace an earlier one's) and how often each
    seq came."""
    problems = report.problems
    steps, stray, report.superseded = effective_blocks(rec.steps, starts)
    if stray:
        problems.append(
            f"step blocks before their segment's start_seq: "
            f"{_listed([b.seq for b in stray], 'block')}"
        )
    seqs = [b.seq for b in steps]
    total_blocks = end.blocks if end is not None else (max(seqs) + 1 if seqs else 0)
    counts: dict[int, int] = defaultdict(int)
    for s in seqs:
        counts[s] += 1
    missing = [s for s in range(total_blocks) if s not in counts]
    duplicated = [s for s, n in counts.items() if n > 1]
    beyond = [s for s in counts if s >= total_blocks]
    if missing:
        problems.append(f"missing step blocks {_listed(missing, 'block')}")
    if duplicated:
        problems.append(f"duplicate step blocks {_listed(duplicated, 'block')}")
    if beyond:
        problems.append(
            f"step blocks beyond the end message's {total_blocks} blocks: "
            f"{_listed(beyond, 'block')}"
        )
    disorder = next((b for a, b in zip(seqs, seqs[1:]) if b <= a), None)
    if disorder is not None and not duplicated:
        problems.append(f"step blocks out of order (seq {disorder} after a later one)")
    report.blocks = len(counts)
    report.steps = sum(b.steps for b in steps)
    if end is not None and report.steps != end.steps:
        problems.append(f"{report.steps:,} steps recorded, the end message says {end.steps:,}")
    return steps, counts


def _check_eval_blocks(rec: Recording, starts: list[int], steps, counts, report: Report):
    """One eval block per step block, matching it, and none without one."""
    problems = report.problems
    evals, stray_evals, _ = effective_blocks(rec.eval_steps, starts)
    if stray_evals:
        problems.append(
            f"eval blocks before their segment's start_seq: "
            f"{_listed([b.seq for b in stray_evals], 'block')}"
        )
    by_seq: dict[int, BlockInfo] = {}
    eval_dups = []
    for b in evals:
        if b.seq in by_seq:
            eval_dups.append(b.seq)
        by_seq[b.seq] = b
    if eval_dups:
        problems.append(f"duplicate eval blocks {_listed(eval_dups, 'block')}")
    unscored, mismatched = [], []
    for b in steps:
        e = by_seq.get(b.seq)
        if e is None:
            unscored.append(b.seq)
        elif (e.steps, e.episode, e.greedy, e.first_step) != (
            b.steps,
            b.episode,
            b.greedy,
            b.first_step,
        ):
            mismatched.append(b.seq)
    if unscored:
        problems.append(f"step blocks without an eval block: {_listed(unscored, 'block')}")
    if mismatched:
        b = next(x for x in steps if x.seq == mismatched[0])
        e = by_seq[mismatched[0]]
        problems.append(
            f"eval blocks that do not match their step block: "
            f"{_listed(mismatched, 'block')} (first: seq {b.seq} has {b.steps} "
            f"steps of episode {b.episode}, its eval block {e.steps} of "
            f"episode {e.episode})"
        )
    orphans = sorted(set(by_seq) - set(counts))
    if orphans:
        problems.append(f"eval blocks without a step block: {_listed(orphans, 'block')}")


def _check_episodes(steps, end, report: Report) -> dict[tuple[int, bool], int]:
    """Each episode's blocks follow on, and end with its last (a stopped run's last episode
    may be cut); the episode counts against the end's. The finished episodes' steps."""
    problems = report.problems
    episodes: dict[tuple[int, bool], list[BlockInfo]] = defaultdict(list)
    for b in sorted(steps, key=lambda x: x.seq):
        episodes[(b.episode, b.greedy)].append(b)
    finished: dict[tuple[int, bool], int] = {}
    jumps, unfinished = [], []
    last_key = max(episodes, key=lambda k: episodes[k][-1].seq) if episodes else None
    for key, blocks in episodes.items():
        expected = 0
        for b in blocks:
            if b.first_step != expected:
                jumps.append((key, b, expected))
                break
            expected += b.steps
        if blocks[-1].episode_done:
            finished[key] = expected
        elif not (key == last_key and (end is None or end.interrupted)):
            unfinished.append(key)
    for (episode, greedy), b, expected in jumps[:MAX_LISTED]:
        kind = "greedy episode" if greedy else "episode"
        problems.append(
            f"{kind} {episode}: block {b.seq} starts at step {b.first_step}, expected {expected}"
        )
    if len(jumps) > MAX_LISTED:
        problems.append(f"... and {len(jumps) - MAX_LISTED} more episodes whose steps jump")
    if unfinished:
        problems.append(f"episodes without their last block: {_episodes(unfinished)}")
    learning = sum(1 for (_, g) in finished if not g)
    greedy = sum(1 for (_, g) in finished if g)
    report.episodes, report.greedy_episodes = learning, greedy
    if end is not None:
        if learning != end.episodes:
            problems.append(
                f"{learning} learning episodes recorded, the end message says {end.episodes}"
            )
        if greedy != end.greedy_episodes:
            problems.append(
                f"{greedy} greedy episodes recorded, the end message says {end.greedy_episodes}"
            )
    return finished


def _check_summaries(rec: Recording, finished, report: Report) -> None:
    """Summaries and scores: a later segment's replaces an earlier one's (a replayed
    episode); each finished episode has both, counting its blocks' steps."""
    problems = report.problems
    summaries = {(m.episode, m.greedy): m for m in rec.episodes}
    scores = {(m.episode, m.greedy): m for m in rec.scores}
    no_summary = [k for k in finished if k not in summaries]
    no_score = [k for k in finished if k not in scores]
    if no_summary:
        problems.append(f"episodes without a learner summary: {_episodes(no_summary)}")
    if no_score:
        problems.append(f"episodes without a score: {_episodes(no_score)}")
    wrong = [
        k
        for k, n in finished.items()
        if (k in summaries and summaries[k].total_steps != n)
        or (k in scores and scores[k].total_steps != n)
    ]
    if wrong:
        problems.append(
            f"episodes whose summary or score counts other steps than their "
            f"blocks: {_episodes(wrong)}"
        )


def _episodes(keys) -> str:
    learning = [e for e, g in keys if not g]
    greedy = [e for e, g in keys if g]
    parts = []
    if learning:
        parts.append(ranges(learning))
    if greedy:
        parts.append(f"greedy {ranges(greedy)}")
    return "; ".join(parts) + f" ({plural(len(keys), 'episode')})"


def cmd_verify(args) -> int:
    recordings: list[Recording | tuple[list, DamagedRecording]] = []
    try:
        for paths in recording_groups(args.files):
            try:
                recordings.append(read_recording(paths))
            except DamagedRecording as exc:
                recordings.append((paths, exc))
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    statuses = []
    for rec in recordings:
        if isinstance(rec, tuple):
            paths, exc = rec
            print(exc)
            print(f"not ok: {paths[0]}: damaged")
            statuses.append(EXIT_FAULT)
            continue
        report = check(rec)
        if report.ok or report.resumable:
            if report.ok:
                print(f"ok: {report.summary()}")
            else:
                print(f"incomplete, resumable: {report.summary()} (interrupted: resume it "
                      f"with --resume --run {report.run_id})")
            for line in report.notes:
                print(f"note: {line}")
            statuses.append(EXIT_OK if report.ok else EXIT_INCOMPLETE)
        else:
            for line in report.problems:
                print(line)
            print(f"not ok: {report.summary()}: {plural(len(report.problems), 'problem')}")
            statuses.append(EXIT_FAULT)
    if EXIT_FAULT in statuses:
        return EXIT_FAULT
    return EXIT_INCOMPLETE if EXIT_INCOMPLETE in statuses else EXIT_OK
