"""One burst-limited logger for the whole stack: a flood of one kind of event stays visible
without drowning the log.

:class:`BurstLog` logs the first event of a kind at once, then at most one line per
``interval_s`` per *key*, and the line after a quiet spell says how many were not logged. Keys
keep unrelated floods apart (a receive error does not hide a send error). Time comes from a clock
(``time.monotonic`` by default) or is passed in with ``now=`` — a pure core (the VCU's) passes its
own step time, so its log is as deterministic as its frames.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

__all__ = ["DEFAULT_INTERVAL_S", "BurstLog"]

#: s: the stack's default spacing of repeated warnings of one kind.
DEFAULT_INTERVAL_S = 5.0


class BurstLog:
    """Log at most once per ``interval_s`` per key, with the count suppressed since.

    :param logger: where the records go.
    :param interval_s: s, the least spacing of two records of one key.
    :param clock: the time base when ``now`` is not given (s, monotonic).

    Thread-safe: the shells call it from zenoh's callback threads and their own loops.
    """

    def __init__(
        self,
        logger: logging.Logger,
        interval_s: float = DEFAULT_INTERVAL_S,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(interval_s) and interval_s >= 0.0):
            raise ValueError(f"BurstLog interval must be a finite number >= 0 s, got {interval_s!r}")
        self._logger = logger
        self._interval = interval_s
        self._clock = clock
        self._state: dict[str, tuple[float, int]] = {}  # key -> (time of the last record, suppressed since)
        self._lock = threading.Lock()

    def log(self, level: int, key: str, fmt: str, *args: object, now: float | None = None) -> bool:
        """Log ``fmt % args`` at ``level`` unless ``key`` was logged less than ``interval_s`` ago.

        :returns: whether a record was written (False: counted as suppressed).
        """
        t = self._clock() if now is None else now
        with self._lock:
            last, suppressed = self._state.get(key, (-math.inf, 0))
            if t - last < self._interval:
                self._state[key] = (last, suppressed + 1)
                return False
            self._state[key] = (t, 0)
        if suppressed:
            fmt += " (%d similar not logged)"
            args = (*args, suppressed)
        self._logger.log(level, fmt, *args)
        return True

    def warning(self, key: str, fmt: str, *args: object, now: float | None = None) -> bool:
        """:meth:`log` at WARNING."""
        return self.log(logging.WARNING, key, fmt, *args, now=now)

    def suppressed(self, key: str) -> int:
        """How many records of ``key`` were suppressed since its last one."""
        with self._lock:
            return self._state.get(key, (0.0, 0))[1]
