"""Background work a worker repeats on a fixed interval (storing bridge counts, retention sweeps)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger("assetbridge.server")


class Periodic:
    """Calls work() every `every` seconds in a daemon thread, the first time one interval after start.
    A call that raises is logged, `failure` % the exception's class name, and the next one tries again."""

    def __init__(self, name: str, every: float, work: Callable[[], None], failure: str) -> None:
        self.name = name
        self.every = every
        self.work = work
        self.failure = failure
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        def loop() -> None:
            while not self._stop.wait(self.every):
                try:
                    self.work()
                except Exception as exc:  # logged, tried again at the next interval
                    log.warning(self.failure, exc.__class__.__name__)

        self._thread = threading.Thread(target=loop, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5) -> None:
        """Ends the loop, waiting up to timeout seconds for a call in progress."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout)
