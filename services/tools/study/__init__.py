"""`asmq study`: every learner over several seeds (and worlds, and a grid of config values),
each a full recorded run, then the figures and the results table.

Each run is `asmq run` (trainer, evaluator and recorder as their own processes), so a study
is made of ordinary recordings: everything in its report is computed from them, and
`--report-only` redoes the report from the recordings alone.

- `quick`: the small preset, 300 episodes, 3 seeds: minutes on two cores.
- `paper`: the paper's world, 10,000 episodes, 3 seeds, plus the paper's side questions:
  `asm` with a 5000-step cap, and `asm` with the paper's sampled similarity (200 past
  states; 1,000 episodes, since its random look-ups make it ~30x slower). Every learner,
  `drqn` included, runs the same episodes; a plugin learner registered as slow
  (`study_episodes="slow_episodes"`) runs `--slow-episodes` (default 30 quick, 200 paper).

Runs go as local subprocesses, `--jobs` at a time, or with `--ray ADDRESS` as tasks on a
Ray cluster (`ray_runner`; docs/ray.md). A study started again with the same `--out` skips
the runs whose recordings verify and resumes the others from their checkpoints.

The package: `plan` (which runs), `local` (one attempt at a run, the status file, the local
runner), `ray_runner` (the same attempts as Ray tasks; the only module that imports Ray),
`report` (the tables and figures).
"""

from __future__ import annotations

import importlib.util
import shutil
import signal
import sys
from pathlib import Path

from asmq.learners import get_learner, learner_names
from asmq.services.errors import UsageError, exit_for_signal
from asmq.services.files import replace_atomically

__all__ = ["add_arguments", "cmd_study"]


def cmd_study(args) -> int:
    from asmq.services.tools.study import local, plan, report

    out = Path(args.out or f"studies/{args.kind}")
    learners = tuple(args.learners)
    try:
        specs = [get_learner(name) for name in learners]
    except KeyError as exc:
        raise UsageError(exc.args[0]) from None
    for spec in specs:
        if spec.needs and not args.report_only and importlib.util.find_spec(spec.needs) is None:
            others = " ".join(s.name for s in specs if s is not spec)
            raise UsageError(f"{spec.name} needs {spec.needs}: pip install -e '.[{spec.extra}]' "
                             f"(or leave it out with --learners {others})")
    if args.seeds < 1:
        raise UsageError("--seeds must be at least 1")
    try:
        worlds = plan.parse_worlds(args.worlds)
        grid = plan.parse_grid(args.grid)
        study = plan.plan(args.kind, args.seeds, args.episodes, args.slow_episodes, learners,
                          worlds, grid)
        plan.check_configs(study)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.ray and not args.report_only and importlib.util.find_spec("ray") is None:
        raise UsageError("--ray needs Ray: pip install -e '.[ray]'")
    if args.jobs < 1:
        raise UsageError("--jobs must be at least 1")
    if args.cpus_per_run <= 0:
        raise UsageError("--cpus-per-run must be more than 0")
    outcomes: dict = {}
    if not args.report_only:
        out.mkdir(parents=True, exist_ok=True)
        where = f"on the Ray cluster at {args.ray}" if args.ray else f"{args.jobs} at a time"
        print(f"study {args.kind}: {len(study.runs)} runs, {where}, into {out}", flush=True)
        status = local.Status(out, study, "ray" if args.ray else "local")
        run_args = tuple(args.run_arg or ())
        if args.ray:
            from asmq.services.tools.study import ray_runner

            outcomes = ray_runner.run_ray(study, out, args.ray, status, run_args,
                                          args.cpus_per_run, args.shared_out)
        else:
            outcomes = local.run_local(study, out, args.jobs, status, run_args)
        failed = [name for name, o in outcomes.items() if o.state == "failed"]
        if local.STOP.is_set():
            print(f"study: stopped; `asmq study {args.kind} --out {out}` with the same "
                  "options skips the complete runs and resumes the others", file=sys.stderr)
        if failed:
            print(f"study: {len(failed)} run(s) failed twice: {', '.join(failed)}; see their "
                  f"logs in {out / 'recordings'}", file=sys.stderr)
    timings = local.run_timings(out)
    try:
        text = report.report(out, f"{args.kind} study", timings)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    replace_atomically(out / "report.md", text.encode())
    print(f"study: report in {out / 'report.md'}, figures in {out / 'figures'}")
    if args.doc:
        # The recordings stay in the study folder; the figures travel with the document.
        doc = Path(args.doc)
        figures_dir = doc.parent / "figures" / args.kind
        shutil.rmtree(figures_dir, ignore_errors=True)
        shutil.copytree(out / "figures", figures_dir)
        report.write_into(doc, args.kind, text.replace("](figures/", f"](figures/{args.kind}/"))
        print(f"study: updated the {args.kind} block of {doc}, figures in {figures_dir}")
    if not args.report_only and local.STOP.is_set():
        return exit_for_signal(local.STOPPED_BY[0] if local.STOPPED_BY else signal.SIGINT)
    return 1 if any(o.state != "complete" for o in outcomes.values()) else 0


def add_arguments(p) -> None:
    p.description = ("Run every learner over several seeds (and worlds, and a grid) as "
                     "recorded `asmq run`s, here or on a Ray cluster, then build the figures "
                     "and the results table from the recordings. Started again with the same "
                     "--out, it skips complete runs and resumes the others. Exits 1 if a run "
                     "failed twice (it is listed in the report).")
    p.add_argument("kind", choices=("quick", "paper"),
                   help="quick: the small preset, 300 episodes; paper: the paper's world, "
                   "10,000 episodes and its side questions")
    p.add_argument("--out", help="study folder (default: studies/KIND)")
    p.add_argument("--seeds", type=int, default=3, help="learner seeds 0..N-1 (default 3)")
    p.add_argument("--worlds", default="1", metavar="N|paired",
                   help="worlds (the task generator's dataset_seed) 0..N-1, crossed with the "
                        "seeds; 'paired': seed k runs in world k (default 1: world 0)")
    p.add_argument("--grid", action="append", metavar="KEY=V1,V2,...",
                   help="also cross with these values of a config field, e.g. "
                        "--grid learner.alpha=0.05,0.1,0.2 (repeatable)")
    p.add_argument("--episodes", type=int, help="episodes per run (default: by kind)")
    p.add_argument("--slow-episodes", type=int, dest="slow_episodes",
                   help="episodes per run of a learner registered as slow (a plugin's "
                        "LearnerSpec.study_episodes; default: by kind)")
    p.add_argument("--learners", nargs="+", default=list(learner_names()), metavar="ALGO",
                   help="learners to run (default: every registered one)")
    p.add_argument("--jobs", type=int, default=2, help="local runs at a time (default 2)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run each run as a task on the Ray cluster at ADDRESS (host:port of "
                        "its head, or 'auto'); needs the ray extra")
    p.add_argument("--cpus-per-run", type=float, default=1.0, metavar="N",
                   help="with --ray: CPUs each run asks of Ray (default 1)")
    p.add_argument("--shared-out", action="store_true",
                   help="with --ray: --out is the same shared folder on every host; tasks "
                        "write there instead of sending the recordings back")
    p.add_argument("--run-arg", action="append", metavar="ARG",
                   help="pass ARG on to every `asmq run` (repeatable; e.g. "
                        "--run-arg=--wait=120)")
    p.add_argument("--report-only", action="store_true",
                   help="only redo the report from the recordings already there")
    p.add_argument("--doc", metavar="FILE", help="also write the report into FILE's "
                                                 "generated block (docs/reproduction.md)")
    p.set_defaults(func=cmd_study)
