"""One lever at a time: recorded runs of several commits, interleaved in one sitting.

    python benchmarks/bench_levers.py 8188cc2 HEAD --rounds 3
    python benchmarks/bench_levers.py HEAD HEAD --set 1=--zstd-level=1   # extra run flags
    python benchmarks/bench_levers.py . . --env '1=ZENOH_RUNTIME=(rx: (worker_threads: 1))'

Each commit is exported (`git archive`) into a temporary folder laid out as the installed
package (`asmq`, `asmq.schemas`, `asmq.services`) and put first on PYTHONPATH for its runs
(run from that folder, so that no checkout in the current directory comes first);
its compiled code is warmed up once. Then, `--rounds` times, `asmq train` once and one
`asmq run` of each commit in turn (the order rotates each round), and the medians: steady
rate, `asmq train` / steady, CPU per recorded step (steady window and whole command, all
processes: `bench_services.recorded_run`; and each process's in the steady window),
context switches and minor page faults per 1,000 steps, bytes per step, the load average
beside them.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_services import ROLES, load, recorded_run, train_rate  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def export(commit: str, folder: Path) -> Path:
    """The commit as an importable `asmq` package under `folder`; returns the path for
    PYTHONPATH. The working tree itself for `.`."""
    if commit == ".":
        src = REPO
    else:
        src = folder / "src"
        src.mkdir(parents=True)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", commit],
                                 check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    pkg = folder / "pkg" / "asmq"
    pkg.mkdir(parents=True)
    for entry in (src / "asmq").iterdir():
        if entry.name != "__pycache__":
            (pkg / entry.name).symlink_to(entry)
    (pkg / "schemas").symlink_to(src / "schemas")
    (pkg / "services").symlink_to(src / "services")
    return folder / "pkg"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("commits", nargs="+", help="commits to compare ('.': the work tree)")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--algo", default="asm")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--set", action="append", default=[], metavar="I=FLAGS",
                        help="extra `asmq run` flags for the I-th commit given (from 0; "
                        "comma-separated)")
    parser.add_argument("--env", action="append", default=[], metavar="I=NAME=VALUE",
                        help="an environment variable for the I-th commit's runs (repeatable)")
    args = parser.parse_args()
    extra: dict[int, tuple[str, ...]] = {}
    for item in args.set:
        index, _, flags = item.partition("=")
        extra[int(index)] = tuple(f for f in flags.split(",") if f)
    extra_env: dict[int, dict[str, str]] = {}
    for item in args.env:
        index, _, assignment = item.partition("=")
        name, _, value = assignment.partition("=")
        extra_env.setdefault(int(index), {})[name] = value
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        envs = {}
        for i, commit in enumerate(args.commits):
            path = export(commit, tmp / f"c{i}")
            env = {"PYTHONPATH": str(path), **extra_env.get(i, {})}
            where = subprocess.run([sys.executable, "-c", "import asmq.services; "
                                    "print(asmq.services.__file__)"], env={**os.environ, **env},
                                   check=True, capture_output=True, text=True, cwd=tmp).stdout
            if not where.startswith(str(path)):
                raise SystemExit(f"{commit}: asmq comes from {where.strip()}, not the export")
            recorded_run(args.algo, 2, tmp, env, extra.get(i, ()), cwd=tmp)  # warm up
            envs[i] = env
        label = {i: " ".join([c, *extra.get(i, ()),
                              *(f"{k}={v}" for k, v in extra_env.get(i, {}).items())])
                 for i, c in enumerate(args.commits)}
        rows: dict[int, list] = {i: [] for i in envs}
        for r in range(args.rounds):
            train, _, _ = train_rate(args.algo, args.episodes, cwd=tmp)
            order = list(envs)[r % len(envs):] + list(envs)[:r % len(envs)]
            for i in order:
                try:
                    run = recorded_run(args.algo, args.episodes, tmp, envs[i], extra.get(i, ()),
                                       cwd=tmp)
                except RuntimeError as exc:  # an old commit's bug: say so, go on
                    print(f"round {r} {label[i]}: FAILED ({str(exc).splitlines()[0]})",
                          flush=True)
                    continue
                rows[i].append((run["steady"], train / run["steady"], run["ns_steady"],
                                run["ns_all"], run["switches"], run["faults"],
                                run["bytes"] / run["steps"], load(),
                                *(run["ns_by_role"][role] for role in ROLES)))
                row = rows[i][-1]
                print(f"round {r} {label[i]:<28} {row[0]:>11,.0f}/s {row[1]:>5.2f}x "
                      f"{row[2]:>6.0f} ns/step ({row[3]:>5.0f} whole) {row[4]:>5.1f} sw/1k "
                      f"{row[5]:>5.1f} pf/1k {row[6]:>6.2f} B/step load {row[7]:.1f}", flush=True)
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"medians of {args.rounds} rounds, {args.algo}, {args.episodes} episodes, "
          f"{os.cpu_count()} CPUs:")
    print(f"  {'commit':<28} {'steady/s':>11} {'xtrain':>6} {'ns/step':>8} {'whole':>6} "
          f"{'sw/1k':>6} {'pf/1k':>6} {'B/step':>7} {'load':>5}   ns/step of "
          + ", ".join(ROLES))
    for i, commit_rows in rows.items():
        if not commit_rows:
            continue
        m = [statistics.median(c) for c in zip(*commit_rows)]
        print(f"  {label[i]:<28} {m[0]:>11,.0f} {m[1]:>5.2f}x {m[2]:>8.0f} {m[3]:>6.0f} "
              f"{m[4]:>6.1f} {m[5]:>6.1f} {m[6]:>7.2f} {m[7]:>5.1f}   "
              + " ".join(f"{v:.0f}" for v in m[8:]))


if __name__ == "__main__":
    main()
