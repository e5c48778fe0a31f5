"""Elapsed companion time that a clock stepped back does not freeze.

The service has one time base, the companion's wall clock (DESIGN.md), and NTP, chrony or a GPS
time source may step it mid-flight.  "How long since the newest result / the last ATTITUDE" as a
plain difference `now_us - since_us` went negative after a step back of X, so a camera whose
frames stopped then read as healthy for X more seconds (the HEARTBEAT stayed ACTIVE; the journal
did not warn of the telemetry going quiet).  :class:`Elapsed` adds up only the forward moves it
is shown, so a step back costs nothing and the count goes on from there.  A step forward still
counts, since without a monotonic clock it cannot be told from a stall; the next result or
message restarts the count anyway.
"""
from __future__ import annotations


class Elapsed:
    """Microseconds since :meth:`restart`, counted over the times it is shown, never backwards."""

    __slots__ = ("_ref_us", "_elapsed_us")

    def __init__(self, now_us: int) -> None:
        self._ref_us = int(now_us)
        self._elapsed_us = 0

    def restart(self, now_us: int) -> None:
        self._ref_us = int(now_us)
        self._elapsed_us = 0

    def at(self, now_us: int) -> int:
        """The elapsed time at `now_us`: the previous count plus how far the clock moved forward
        since it was last shown (a step back adds nothing and becomes the new reference)."""
        now_us = int(now_us)
        if now_us > self._ref_us:
            self._elapsed_us += now_us - self._ref_us
        self._ref_us = now_us
        return self._elapsed_us
