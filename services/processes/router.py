"""`asmq router`: a Zenoh router, for when the processes run apart (containers, hosts).

No zenohd binary is packaged for this machine, so the router is a Zenoh session opened in
mode "router" (the same transport defaults as every other session: multicast scouting off,
`wait_before_close` raised). Clients (`--mode client --connect tcp/HOST:7447`) reach each
other through it; it keeps no data and has nothing to do with the run itself.

It prints one line with the locators it listens on and runs until SIGINT or SIGTERM (exit
128 + the signal's number); a port in use is one line on stderr and exit status 1.
"""

from __future__ import annotations

from asmq.services.logs import process_logger
from asmq.services.signals import capture_signals
from asmq.services.transport import (
    Endpoints,
    add_config_flag,
    check_locators,
    config_file_from,
    open_session,
)

log = process_logger("router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def cmd_router(args) -> int:
    check_locators(args.listen, "--listen")
    config_file = config_file_from(args)
    listen = tuple(args.listen or (() if config_file else (DEFAULT_LISTEN,)))
    with capture_signals("asmq router") as stop:
        return _serve(listen, config_file, stop)


def _serve(listen, config_file, stop) -> int:
    session = open_session(Endpoints(listen=listen, mode="router", config_file=config_file))
    try:
        if not listen:  # from the config file
            import json

            from asmq.services.transport import make_config

            listen = tuple(json.loads(make_config(Endpoints(
                mode="router", config_file=config_file)).get_json("listen/endpoints")))
            if isinstance(listen, dict):
                listen = tuple(listen.get("router", ()))
        print(f"asmq router: listening on {', '.join(map(str, listen))} (zid {session.zid()}); "
              "Ctrl-C to stop", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    log.info(f"router: stopped by {stop.name}")
    return stop.exit_code


def add_arguments(p) -> None:
    p.description = (
        "Open a Zenoh session in router mode and relay between clients until "
        "SIGINT/SIGTERM. Exits 128+N when stopped by signal N, 1 when it cannot listen (port "
        "in use)."
    )
    p.add_argument("--listen", action="append", metavar="LOCATOR",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN}, or "
                   "the config file's)")
    add_config_flag(p)
    p.set_defaults(func=cmd_router)
