"""InvalidMessages: the invalid messages one process received, counted and logged rate-limited."""

from __future__ import annotations

import logging
import threading

from wire.codec import WireError

LOG_FIRST = 10  # invalid messages a process logs in full
LOG_EVERY = 1000  # after those, one in LOG_EVERY


class InvalidMessages:
    """The invalid messages one process received: counted (`count`, thread-safe) and logged at WARNING with
    their key, rate-limited so that a flood cannot stall the process on its log: the first `first` in full,
    then one in `every` (each line carries the running count)."""

    def __init__(self, logger: logging.Logger, first: int = LOG_FIRST, every: int = LOG_EVERY) -> None:
        self.log, self.first, self.every = logger, int(first), int(every)
        self.count = 0
        self._lock = threading.Lock()

    def record(self, what: str, key: str, exc: Exception) -> None:
        """Count one invalid `what` (e.g. "observation") received on `key`, rejected with `exc`; an exception
        other than a ValueError (a bug, not a bad message) is logged with its traceback."""
        with self._lock:
            self.count += 1
            n = self.count
        if n > self.first and n % self.every:
            return
        text = (
            str(exc)
            if isinstance(exc, WireError)
            else f"{key}: {exc}"
            if isinstance(exc, ValueError)
            else f"{key}: {type(exc).__name__}: {exc}"
        )
        note = f"invalid message {n}" + (f"; from now on one in {self.every} is logged" if n == self.first else "")
        self.log.warning("%s dropped: %s (%s)", what, text, note, exc_info=None if isinstance(exc, ValueError) else exc)
