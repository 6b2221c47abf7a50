"""The run file `<out>/<run_id>.json`: how a watcher or a viewer finds a live run.

A stand-in for the run file of ARCHITECTURE.md's trust boundaries (issue 12 owns its full
form: endpoints, key prefix, recording, pids, and its checks). `asmq run` writes it beside
the recording once the trainer's endpoint is chosen and removes it when the run is over;
`asmq watch --run ID` without `--connect` waits for it and connects to its endpoints.
Only what the live view needs is here; the reader ignores keys it does not know.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path


def run_file_path(out: str | Path, run_id: str) -> Path:
    return Path(out) / f"{run_id}.json"


def write_run_file(out: str | Path, run_id: str, endpoints: list[str], prefix: str,
                   recording: str | Path) -> Path:
    path = run_file_path(out, run_id)
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps({"run_id": run_id, "endpoints": list(endpoints),
                               "prefix": prefix, "recording": str(recording),
                               "pids": {"run": os.getpid()}}, indent=1) + "\n")
    os.replace(tmp, path)
    return path


def read_run_file(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("endpoints"), list):
        return None
    return data


def wait_for_run_file(out: str | Path, run_id: str, timeout: float,
                      stop=lambda: False) -> dict | None:
    """The run file's content once it exists (None after `timeout` seconds)."""
    path = run_file_path(out, run_id)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not stop():
        data = read_run_file(path)
        if data is not None:
            return data
        time.sleep(0.1)
    return None


def remove_run_file(out: str | Path, run_id: str) -> None:
    run_file_path(out, run_id).unlink(missing_ok=True)
