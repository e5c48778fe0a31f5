"""Warnings of a reconnect loop, without a line a second while a device stays away.

The MAVLink link and the camera retry every `reconnect_s` (1 s by default) for as long as the
service runs.  A camera unplugged before a flight wrote two journal lines a second for the whole
of it, on a companion computer's SD card; the first failure and one line a minute say the same.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable


class RetryWarnings:
    """Logs the first failure of a run of failures, then at most one line per `every_s` with
    the count of those it held back; a failure with another message is logged at once, and
    `recovered()` says how long the run lasted."""

    def __init__(self, logger: logging.Logger, what: str, *, every_s: float = 60.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._log = logger
        self._what = what
        self._every_s = every_s
        self._clock = clock
        self._since: float | None = None  # the run's first failure
        self._logged_at = 0.0
        self._held = 0  # failures not logged since the last line
        self._failures = 0  # in the run
        self._last = ""

    def failed(self, message: str) -> None:
        now = self._clock()
        self._failures += 1
        if self._since is None or message != self._last:
            if self._since is None:
                self._since = now
            self._log.warning("%s", message)
            self._last, self._logged_at, self._held = message, now, 0
        elif now - self._logged_at >= self._every_s:
            self._log.warning("%s (%d times in the last %.0f s)", message, self._held + 1,
                              now - self._logged_at)
            self._logged_at, self._held = now, 0
        else:
            self._held += 1

    def recovered(self) -> None:
        if self._since is not None:
            self._log.info("%s: back after %d failed attempt%s over %.0f s", self._what,
                           self._failures, "" if self._failures == 1 else "s",
                           self._clock() - self._since)
        self._since, self._held, self._failures, self._last = None, 0, 0, ""
