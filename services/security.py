"""Who may do what on a run: the access rules made from the topic table, the per-run
credentials that close a run by default, and the Zenoh config files every process can be given.

Closed by default, as a local Jupyter kernel is: a trainer that listens (`asmq run`, or
`asmq trainer` without `--zenoh-config`) makes fresh credentials for its run, one user per
consumer role (evaluator, recorder) and a read-only `watcher`, in a folder only its user can
read (`<out>/<run_id>.access/`, 0700, each file 0600). Its listener admits only those users
(Zenoh's user/password authentication) and gives each one exactly its keys (Zenoh's access
control, `run_acl`): the evaluator its `eval/*`, `progress/evaluator` and `alive/evaluator`,
the recorder its `ack/recorder`, `progress/recorder` and `alive/recorder`, the watcher
subscriptions and queries only. A sender is known by the user it authenticated as, which the
listener checks on every message; a client without credentials is refused at the handshake
and hears nothing. The run file names the watcher's config (`client_config`), a complete
Zenoh client config that `zenoh.Config.from_file` loads as it is.

Across hosts: one Zenoh config file per process (mutual TLS, user/password and the same
rules at a router; docs/security.md). `--zenoh-config FILE` (or `ZENOH_CONFIG=FILE`) reaches
every service command and `asmq run` passes it on; asmq lays its defaults over it
(`transport.make_config`) and keeps whatever the file sets.
"""

from __future__ import annotations

import json
import secrets
from dataclasses import dataclass
from pathlib import Path

import zenoh

from asmq.schemas.topics import (
    CONFIG,
    CONSUMERS,
    ROLES,
    TOPICS,
    TRAINER,
    WATCHER,
    alive_key,
    sent_by,
)
from asmq.services.errors import UsageError, disk_write
from asmq.services.files import make_private_folder, write_private

# zenoh.ext's AdvancedPublisher (the topics with history) keeps its cache and its liveliness
# token below the topic's key, in chunks that start with "@" (verbatim: no wildcard matches
# them, so the rules name them).
ADVANCED = "/@adv/**"


def load_config(path: str | Path) -> zenoh.Config:
    """The Zenoh config in `path`, or one line saying why it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"Zenoh config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except (zenoh.ZError, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unreadable"
        raise UsageError(f"Zenoh config {path} does not load: {first[:200]}") from None


def config_authenticates(config: zenoh.Config) -> bool:
    """Whether a Zenoh config asks for user/password or mutual TLS (else it is open)."""
    usrpwd = json.loads(config.get_json("transport/auth/usrpwd"))
    tls = json.loads(config.get_json("transport/link/tls"))
    return bool(usrpwd.get("dictionary_file") or usrpwd.get("user")
                or tls.get("enable_mtls"))


def run_acl(prefix: str = "asmq", run_id: str = "*", users: dict[str, str] | None = None,
            local_trainer: bool = False) -> dict:
    """Zenoh access control for one run (`run_id`), or every run (`*`, for a router): deny by
    default; each role (matched by its user name in `users`) may publish only the topics
    the table says it sends and hold only its own liveliness token; only the trainer may
    answer config queries, and only a topic's sender answers queries for what it keeps; the
    watcher may subscribe and query, nothing more. Everyone
    admitted may be sent what the run publishes. With `local_trainer` the trainer is the
    listening session itself (the rules are its own; it needs no user)."""
    users = users or {role: role for role in (*ROLES, WATCHER)}
    run = f"{prefix}/run/{run_id}"
    everything = [f"{run}/**", *(f"{run}/{t.key}{ADVANCED}" for t in TOPICS if t.history)]
    rules = [
        {"id": "follow", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": everything},
        {"id": "be-told", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "reply", "declare_subscriber", "declare_queryable", "query",
                      "liveliness_token", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": everything},
    ]
    policies = []
    subjects = []
    for role in ROLES:
        if role not in users or (role == TRAINER and local_trainer):
            continue
        topics = sent_by(role)
        puts = [f"{run}/{t.key}" for t in topics]
        caches = [f"{run}/{t.key}{ADVANCED}" for t in topics if t.history]
        if role == TRAINER:
            caches.append(f"{run}/{CONFIG.key}")  # the config queryable
        rules.append({"id": f"send-{role}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"], "key_exprs": puts})
        rules.append({"id": f"alive-{role}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [f"{run}/{alive_key(role)}", *caches]})
        extra = []
        if caches:  # a cache replies with its samples' own keys, and so does a retention
            answers = caches + [f"{run}/{t.key}" for t in topics if t.history or t.recovered]
            rules.append({"id": f"answer-{role}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"], "key_exprs": answers})
            extra = [f"answer-{role}"]
        subjects.append({"id": role, "usernames": [users[role]]})
        policies.append({"subjects": [role], "rules": ["follow", "be-told", f"send-{role}",
                                                        f"alive-{role}", *extra]})
    if WATCHER in users:
        subjects.append({"id": WATCHER, "usernames": [users[WATCHER]]})
        policies.append({"subjects": [WATCHER], "rules": ["follow", "be-told"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


ACCESS_SUFFIX = ".access"


def access_folder(out_dir: str | Path, run_id: str) -> Path:
    """`<out>/<run_id>.access/`: the run's credentials."""
    return Path(out_dir) / f"{run_id}{ACCESS_SUFFIX}"


@dataclass(frozen=True)
class RunAccess:
    """The fresh credentials of one trainer start: a user and password per client role."""

    folder: Path
    passwords: dict[str, str]  # role -> password; the user name is the role

    @property
    def dictionary(self) -> Path:
        return self.folder / "users.txt"

    def client_config(self, role: str) -> Path:
        return self.folder / f"{role}.json5"

    def listener_settings(self, prefix: str, run_id: str) -> dict[str, str]:
        """Zenoh config keys (JSON values) for the trainer's listening session."""
        users = {role: role for role in self.passwords}
        return {
            "transport/auth/usrpwd/dictionary_file": json.dumps(str(self.dictionary)),
            "access_control": json.dumps(run_acl(prefix, run_id, users, local_trainer=True)),
        }

    def write_client_configs(self, connect: list[str]) -> None:
        """One complete Zenoh client config per role, for the endpoints the trainer really
        listens on: what `zenoh.Config.from_file` needs to follow or serve the run."""
        for role, password in self.passwords.items():
            config = {
                "mode": "client",
                "connect": {"endpoints": list(connect)},
                "scouting": {"multicast": {"enabled": False}},
                "transport": {"auth": {"usrpwd": {"user": role, "password": password}}},
            }
            path = self.client_config(role)
            with disk_write(path):  # a full disk, ...: one line, not a traceback
                write_private(path, json.dumps(config, indent=2) + "\n")


def new_run_access(out_dir: str | Path, run_id: str) -> RunAccess:
    """Fresh passwords for the consumers and the watcher of a run, and the listener's
    user file, all readable by this user only (a trainer start replaces the last ones)."""
    folder = access_folder(out_dir, run_id)
    passwords = {role: secrets.token_urlsafe(24) for role in (*CONSUMERS, WATCHER)}
    access = RunAccess(folder, passwords)
    with disk_write(folder):  # a full disk, ...: one line, not a traceback
        make_private_folder(folder)
    with disk_write(access.dictionary):
        write_private(access.dictionary,
                      "".join(f"{role}:{password}\n" for role, password in passwords.items()))
    return access


def client_config_of(out_dir: str | Path, run_id: str, role: str) -> Path | None:
    """The role's client config of a closed run in `out_dir`, if the run has one."""
    path = access_folder(out_dir, run_id) / f"{role}.json5"
    return path if path.is_file() else None
