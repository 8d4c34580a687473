"""Throttled logging for the cyclic loops: at most one message per period and kind.

rclpy's ``throttle_duration_sec`` inspects its caller on every call, even when it suppresses the
message, which a loop that may warn on every cycle cannot afford; here a suppressed message costs
a dict lookup. Imports no rclpy: any logger with ``info``, ``warning`` and ``error`` methods will
do. Each severity is emitted from a line of its own: rclpy keeps state per call site and refuses a
second severity from one.
"""

from __future__ import annotations

import time
from typing import Any, Callable

__all__ = ["THROTTLE_PERIOD_S", "ThrottledLog"]

#: Default period of :class:`ThrottledLog` [s].
THROTTLE_PERIOD_S = 1.0


class ThrottledLog:
    """A loop's messages: one per ``period_s`` and kind, saying how many it suppressed.

    Parameters
    ----------
    logger : object
        Has ``info(text)``, ``warning(text)`` and ``error(text)`` (an rclpy logger).
    period_s : float
        Shortest time between two messages of one kind [s].
    clock : callable
        Monotonic time [ns]; ``time.monotonic_ns`` by default.

    Notes
    -----
    A message that follows suppressed ones of its kind ends with
    ``(and <n> more in the last <t> s)``. Not thread-safe: use it from one thread (the loop's).
    """

    def __init__(
        self,
        logger: Any,
        period_s: float = THROTTLE_PERIOD_S,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._logger = logger
        self._period_ns = int(period_s * 1e9)
        self._clock = clock
        # kind -> [clock of its last message (ns), messages suppressed since]
        self._last: dict[str, list[int]] = {}

    def info(self, kind: str, text: str) -> None:
        """Log ``text`` as information unless a message of ``kind`` went out within the period."""
        message = self._due(kind, text)
        if message is not None:
            self._logger.info(message)

    def warning(self, kind: str, text: str) -> None:
        """Log ``text`` as a warning unless a message of ``kind`` went out within the period."""
        message = self._due(kind, text)
        if message is not None:
            self._logger.warning(message)

    def error(self, kind: str, text: str) -> None:
        """Log ``text`` as an error unless a message of ``kind`` went out within the period."""
        message = self._due(kind, text)
        if message is not None:
            self._logger.error(message)

    def _due(self, kind: str, text: str) -> str | None:
        """Return ``text`` (plus the count suppressed since) if ``kind`` is due, else None."""
        now_ns = self._clock()
        entry = self._last.get(kind)
        if entry is not None and now_ns - entry[0] < self._period_ns:
            entry[1] += 1
            return None
        if entry is not None and entry[1]:
            text += f" (and {entry[1]} more in the last {(now_ns - entry[0]) * 1e-9:.1f} s)"
        self._last[kind] = [now_ns, 0]
        return text
