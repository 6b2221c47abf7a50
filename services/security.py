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
