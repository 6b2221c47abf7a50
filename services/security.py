"""The Zenoh config file every asmq process can be given: TLS, user/password, access control.

`--zenoh-config FILE` (or `ZENOH_CONFIG=FILE`) reaches every service command and `asmq run`
passes it on to its children. The file is Zenoh's own JSON5 config; asmq lays its defaults
over it (`transport.make_config`) and keeps whatever the file sets. docs/security.md has the
recipes (mutual TLS, user/password, an ACL that lets only the run's roles publish on its
keys) and says what they protect and what they do not.
"""

from __future__ import annotations

from pathlib import Path

import zenoh

from asmq.services.errors import UsageError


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


ROLES = ("trainer", "evaluator", "recorder")


def run_acl(prefix: str = "asmq", users: dict[str, str] | None = None) -> dict:
    """An access-control list for a router: each role (matched by its user name) may
    publish (ingress `put`) only the run topics that `asmq.schemas.topics` says it sends,
    and its own ack/progress; only the trainer may answer queries for the config; every role
    may subscribe, query, hold a liveliness token and be sent (egress) what the run
    publishes. Any other client, authenticated or not, may do nothing: deny is the default."""
    from asmq.schemas.topics import TOPICS

    users = users or {role: role for role in ROLES}
    run = f"{prefix}/run/*"
    both, ingress, egress = ["ingress", "egress"], ["ingress"], ["egress"]
    rules = [
        {"id": "participate", "permission": "allow", "flows": both,
         "messages": ["declare_subscriber", "query", "liveliness_token",
                      "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{run}/**"]},
        {"id": "receive", "permission": "allow", "flows": egress,
         "messages": ["put", "reply", "declare_queryable"], "key_exprs": [f"{run}/**"]},
        {"id": "answer-config", "permission": "allow", "flows": ingress,
         "messages": ["declare_queryable", "reply"], "key_exprs": [f"{run}/config"]},
    ]
    policies = []
    for role in ROLES:
        keys = [f"{run}/{t.key}" for t in TOPICS if t.sender == role]
        if role != "trainer":
            keys += [f"{run}/ack/{role}", f"{run}/progress/{role}"]
        rules.append({"id": f"send-{role}", "permission": "allow", "flows": ingress,
                      "messages": ["put"], "key_exprs": keys})
        extra = ["answer-config"] if role == "trainer" else []
        policies.append({"subjects": [role],
                         "rules": ["participate", "receive", f"send-{role}", *extra]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "usernames": [users[role]]} for role in ROLES],
        "policies": policies,
    }
