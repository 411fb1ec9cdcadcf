"""``flowswarm router``: a Zenoh router for client-mode processes (the Python binding's
session in router mode), for fleets whose hosts cannot all reach each other."""

from __future__ import annotations

import json
import logging
import signal
import threading

from agent.errors import ConfigError
from agent.transport import Endpoints, listening_on, open_session

log = logging.getLogger("flowswarm.router")


def run_router(endpoints: Endpoints, stop: threading.Event | None = None) -> int:
    """Route for everyone connected until SIGINT/SIGTERM (or ``stop``); returns 0.

    Raises
    ------
    ConfigError
        No ``--listen`` endpoint: nobody could reach the router.
    """
    if not endpoints.listen and endpoints.config_file is None:
        raise ConfigError("flowswarm router needs --listen ENDPOINT (e.g. tcp/0.0.0.0:7447)")
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())
    with open_session(Endpoints(endpoints.listen, endpoints.connect, endpoints.config_file,
                                endpoints.multicast, endpoints.credentials, "router")) as session:
        where = listening_on(session, "router")
        log.info("router listening on %s", ", ".join(where) or json.dumps(endpoints.listen))
        print(f"flowswarm router: listening on {', '.join(where) or ', '.join(endpoints.listen)}",
              flush=True)
        stop.wait()
    return 0
