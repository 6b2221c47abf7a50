"""What a service process does once its start-up is over.

Everything made while starting (the modules, numba's compiled code, the pydantic models,
the Zenoh session) lives as long as the process, yet Python's cycle collector walks all of
it again at each full collection, and a service handling messages triggers those steadily.
`gc.freeze()` takes what exists now out of the collector's sight. Measured on `asmq run
--preset paper --episodes 600` here (three runs each, one sitting): 7.0-7.3 s of user CPU
with it against 7.4-7.9 s without, and 0.1-0.4 s less wall time.
"""

from __future__ import annotations

import gc


def freeze_startup_objects() -> None:
    """Call once, when start-up is over: the objects that exist now are never collected."""
    gc.freeze()
