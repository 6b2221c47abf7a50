"""`asmq study --ray ADDRESS`: each run of the study as a Ray task.

A task is one attempt at one run (`local.attempt`): `asmq run`'s three processes on the
worker's node, over that node's loopback, in a folder of the node's temp dir; the task then
returns the run's files (its MCAP segments and logs) as bytes, and this process writes them
into `--out`. Ray carries them, so the hosts need no shared filesystem; measured on one host,
100 MB came back through Ray in about half a second, far less than any run that records that
much. With `--shared-out` the tasks write into `--out` itself instead (it must be the same path
on every host, e.g. NFS), and a run resumed on another host finds its checkpoint there.

Retries are this process's, not Ray's (`max_retries=0`): a task whose worker dies, or whose
run exits non-zero, is submitted once more, so `study.json` can say how each run went and a
run that failed twice is reported as failed. The second attempt resumes from the first's
checkpoint when it lands on the same node (or with `--shared-out`); the first attempt's
`asmq run`, if its worker was killed under it, is told to stop (SIGTERM: it ends its episode
and checkpoints) and the second waits for it (a lock on the run's folder).

Only this module imports Ray, and only `--ray` imports this module.
"""

from __future__ import annotations

import hashlib
import ipaddress
import os
import socket
import tempfile
import time
from pathlib import Path

from asmq.services.files import replace_atomically
from asmq.services.tools.study.local import (
    ATTEMPTS,
    CHILD_STOP_S,
    Outcome,
    Status,
    _files_of,
    attempt,
    finish,
    recording_state,
    stopping_on_signals,
)
from asmq.services.tools.study.plan import RunSpec, StudyPlan

SCRATCH = "asmq-study"


def _run_files(rec_dir: Path, name: str) -> list[Path]:
    """The run's recordings, logs and run file (`RUN.json`): what comes back to the head."""
    extra = [rec_dir / f"{name}{suffix}" for suffix in (".log", ".study.log", ".json")]
    return [*_files_of(rec_dir, name), *(p for p in extra if p.is_file())]


def _leftovers(rec_dir: Path, name: str) -> list[Path]:
    """Per-run files that stay on the worker and go once the run is delivered: the locks
    and the credentials of the run's last trainer start (useless once it has ended)."""
    from asmq.services.security import access_folder

    locks = [rec_dir / f"{name}.{role}.lock" for role in ("recorder", "run")]
    access = access_folder(rec_dir, name)
    secrets = sorted(access.iterdir()) + [access] if access.is_dir() else []
    return [p for p in locks if p.is_file()] + secrets


def run_task(spec: RunSpec, greedy_every: int, run_args: tuple[str, ...], study_key: str,
             shared: str | None) -> dict:
    """On a worker: one attempt at `spec`. With `shared`, in that folder; otherwise in the
    node's scratch folder for this study, and the run's files come back in the result."""
    if shared:
        rec_dir = Path(shared)
    else:
        rec_dir = Path(tempfile.gettempdir()) / SCRATCH / study_key / "recordings"
    code, how, seconds = attempt(spec, rec_dir, greedy_every, run_args)
    result = {"code": code, "how": how, "seconds": seconds, "node": socket.gethostname(),
              "pid": os.getpid(), "files": None}
    if not shared:
        result["files"] = {p.name: p.read_bytes() for p in _run_files(rec_dir, spec.name)}
        if code == 0:  # delivered; a failed run's files stay for the next attempt to resume
            for path in [*_run_files(rec_dir, spec.name), *_leftovers(rec_dir, spec.name)]:
                path.rmdir() if path.is_dir() else path.unlink()
    return result


def is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def connect(address: str):
    """`ray.init` on the cluster at `address` ('auto': the one `ray start` left here)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if is_loopback(address):
        # Ray resolves 127.0.0.1 to the host's outward address unless told this is a
        # single-host cluster (the variable's name is Ray's); the head must be started so too.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    # A plugin learner (ASMQ_PLUGINS) must be registered in the workers' runs too.
    env = {k: os.environ[k] for k in ("ASMQ_PLUGINS", "PYTHONPATH") if k in os.environ}
    ray.init(address=address, log_to_driver=False, configure_logging=False,
             runtime_env={"env_vars": env} if env else None)
    return ray


def run_ray(study: StudyPlan, out: Path, address: str, status: Status,
            run_args: tuple[str, ...] = (), cpus: float = 1.0,
            shared: bool = False) -> dict[str, Outcome]:
    rec_dir = (out / "recordings").resolve()
    rec_dir.mkdir(parents=True, exist_ok=True)
    ray = connect(address)
    study_key = hashlib.sha1(f"{socket.gethostname()}:{rec_dir}".encode()).hexdigest()[:16]
    task = ray.remote(run_task).options(num_cpus=cpus, max_retries=0, name="asmq-run")
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    total = sum(n.get("Resources", {}).get("CPU", 0) for n in nodes)
    print(f"study: Ray cluster at {address}: {len(nodes)} node(s), {total:g} CPUs, "
          f"{cpus:g} per run; recordings {'written in place' if shared else 'sent back'} "
          f"to {rec_dir}", flush=True)

    pending: dict = {}
    outcomes: dict[str, Outcome] = {}

    def submit(spec: RunSpec, outcome: Outcome) -> None:
        ref = task.remote(spec, study.greedy_every, tuple(run_args), study_key,
                          str(rec_dir) if shared else None)
        pending[ref] = (spec, outcome, time.perf_counter())

    for spec in study.runs:
        outcome = Outcome(spec.name)
        if recording_state(rec_dir, spec)[0] == "complete":
            outcome.how, outcome.codes, outcome.node = ["complete"], [0], "here"
            outcomes[spec.name] = finish(outcome, spec, rec_dir, status)
        else:
            submit(spec, outcome)
    with stopping_on_signals(interrupt_main=True):
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                spec, outcome, started = pending.pop(ready[0])
                _settle(ray, ready[0], spec, outcome, started, rec_dir)
                if outcome.codes[-1] != 0 and outcome.attempts < ATTEMPTS:
                    submit(spec, outcome)
                else:
                    outcomes[spec.name] = finish(outcome, spec, rec_dir, status)
        except KeyboardInterrupt:
            # Cancel without force: the task's `asmq run` gets Ctrl-C and checkpoints; what
            # the tasks leave on their nodes, the next start resumes.
            for ref in pending:
                ray.cancel(ref)
            ray.wait(list(pending), num_returns=len(pending), timeout=CHILD_STOP_S)
            for ref, (spec, outcome, started) in pending.items():
                _settle(ray, ref, spec, outcome, started, rec_dir)
                outcomes[spec.name] = finish(outcome, spec, rec_dir, status)
            pending.clear()
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            ray.shutdown()
    return outcomes


def _settle(ray, ref, spec: RunSpec, outcome: Outcome, started: float, rec_dir: Path) -> None:
    """Add one finished (or lost) task to the run's outcome, its files to --out."""
    outcome.attempts += 1
    try:
        result = ray.get(ref, timeout=5)
    except (ray.exceptions.RayError, TimeoutError) as exc:  # the worker or node died, ...
        reason = (str(exc).strip().splitlines() or [""])[0][:200]
        print(f"study: {spec.name}: attempt {outcome.attempts} lost: "
              f"{type(exc).__name__}: {reason}", flush=True)
        outcome.codes.append(-1)
        outcome.how.append(f"lost ({type(exc).__name__})")
        outcome.seconds += time.perf_counter() - started
        return
    outcome.codes.append(result["code"])
    outcome.how.append(result["how"])
    outcome.seconds += result["seconds"]
    outcome.node = result["node"]
    if result["files"]:
        _deliver(rec_dir, spec.name, result["files"])


def _deliver(rec_dir: Path, name: str, files: dict[str, bytes]) -> None:
    """A task's files replace whatever the study held for that run."""
    for path in _files_of(rec_dir, name):
        path.unlink()
    for file_name, data in files.items():
        target = rec_dir / Path(file_name).name  # names only: nothing lands outside --out
        replace_atomically(target, data)
