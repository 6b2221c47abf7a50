"""How a process finds a run and joins it in its role: from its flags, or from the run file.

`--connect` or `--zenoh-config` say it outright. Otherwise, given `--run ID`, a process reads
`<out>/ID.json` (waiting for it to say the run is live) and connects where it says, with the
run's credentials for its role when the run is closed: the evaluator and the recorder with
theirs, a watcher (`asmq watch`, a viewer, `asmq run`'s own progress bar) with the read-only
`client_config` the run file names. Each of those is a complete Zenoh client config.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from asmq.schemas.topics import WATCHER
from asmq.services import runfile
from asmq.services.errors import TransportError
from asmq.services.transport import Endpoints


def role_config(info: runfile.RunInfo, role: str) -> Path | None:
    """The run's client config for `role` (beside the watcher's), if the run is closed."""
    if not info.client_config:
        return None
    path = Path(info.client_config)
    if role != WATCHER:
        path = path.with_name(f"{role}.json5")
    return path if path.is_file() else None


def endpoints_for(info: runfile.RunInfo, role: str, base: Endpoints) -> Endpoints:
    """Where and how `role` joins the run the file describes: its credentials when the run
    is closed (one line when this user cannot read them), else the run's locators."""
    config = role_config(info, role)
    if info.client_config and config is None:
        raise TransportError(f"run {info.run_id} is closed and its credentials for a {role} "
                             f"({info.client_config} and beside it) cannot be read here")
    if config is not None:
        try:
            config.open("rb").close()
        except OSError as exc:
            raise TransportError(f"run {info.run_id} is closed and {config} cannot be read "
                                 f"({exc.strerror}): only its user may join it") from None
        return replace(base, connect=(), mode=None, config_file=str(config))
    return replace(base, connect=tuple(info.connect))


def find_run(base: Endpoints, out: str | Path, run_id: str | None, role: str,
             timeout: float, stop=None) -> tuple[Endpoints, runfile.RunInfo | None]:
    """The endpoints to join `run_id` with: the flags' when they name where (`--connect`,
    `--zenoh-config`) or no run is given, else the run file's (waiting for the run to be
    live up to `timeout`, or until `stop()`)."""
    if not run_id or base.connect or base.config_file:
        return base, None
    info = runfile.wait_for_run(out, run_id, timeout, stop=stop)
    return endpoints_for(info, role, base), info
