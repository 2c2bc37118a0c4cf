"""The Zenoh router of a run: a Python session in router mode (there is no zenohd here)."""

from __future__ import annotations

import logging
import signal
import threading

from flowfl.errors import TransportError
from flowfl.wire.transport import ZenohBus

log = logging.getLogger("flowfl.router")


def main(listen: str, lease_ms: int = 1000, exit_with: int | None = None) -> int:
    """Serve as the router on `listen` until SIGTERM/SIGINT (or until process `exit_with` is gone)."""
    import os

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        with ZenohBus(listen=listen, mode="router", lease_ms=lease_ms):
            log.info("router listening on %s", listen)
            while not stop.wait(1.0):
                if exit_with is not None and os.getppid() != exit_with:
                    log.warning("launcher %d is gone: stopping", exit_with)
                    break
    except TransportError as exc:
        log.error("%s", exc)
        return 2
    log.info("router stopped")
    return 0
