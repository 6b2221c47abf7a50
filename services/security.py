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

from asmq.services.cli.common import UsageError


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
    publish only the run topics that `asmq.schemas.topics` says it sends, plus what every
    participant needs (subscribe, query the config, liveliness, its own ack/progress); any
    other client, authenticated or not, may do nothing. Deny is the default."""
    from asmq.schemas.topics import TOPICS

    users = users or {role: role for role in ROLES}
    run = f"{prefix}/run/*"
    rules = [{
        "id": "participate", "permission": "allow", "flows": ["ingress", "egress"],
        "messages": ["declare_subscriber", "query", "liveliness_token",
                     "declare_liveliness_subscriber", "liveliness_query"],
        "key_exprs": [f"{run}/**"],
    }]
    policies = []
    for role in ROLES:
        keys = [f"{run}/{t.key}" for t in TOPICS if t.sender == role]
        if role != "trainer":
            keys += [f"{run}/ack/{role}", f"{run}/progress/{role}"]
        rules.append({"id": f"send-{role}", "permission": "allow",
                      "flows": ["ingress", "egress"], "messages": ["put"], "key_exprs": keys})
        policies.append({"subjects": [role], "rules": ["participate", f"send-{role}"]})
    rules.append({"id": "answer-config", "permission": "allow", "flows": ["ingress", "egress"],
                  "messages": ["declare_queryable", "reply"], "key_exprs": [f"{run}/config"]})
    policies[0]["rules"].append("answer-config")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "usernames": [users[role]]} for role in ROLES],
        "policies": policies,
    }
