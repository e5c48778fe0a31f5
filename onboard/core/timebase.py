"""Autopilot clock -> companion clock, estimated online.

Theory of operation
-------------------
Every telemetry message that carries the autopilot's own time (``time_boot_ms`` / ``time_usec``) gives
one pair (recv_us, boot_us): companion receive time and autopilot send time.  The transport only ever
adds delay, so ``recv_us - boot_us = offset + drift·boot_us + latency`` with latency >= 0, and the
*lower envelope* of those differences is the clock offset.  We keep the minimum per bucket of
``bucket_us`` autopilot time and fit a line (offset and drift) through the last ``max_buckets``
minima.  SYSTEM_TIME / TIMESYNC pairs enter the same way (they are just more pairs).

A reboot of the autopilot (boot time running backwards by more than ``reboot_jump_us``) or a jump of
the companion clock (the offset moving by more than ``step_us`` at once) restarts the estimate and
is counted, so frames across it are reported rather than mis-stamped.

Pure and deterministic: no clock is read, the same pairs in the same order give the same mapping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class TimebaseConfig:
    bucket_us: int = 1_000_000
    max_buckets: int = 30
    reboot_jump_us: int = 1_000_000
    step_us: int = 500_000
    # Two crystals drift apart by tens of ppm and NTP slews a clock by at most 500 ppm; a steeper
    # line through the minima is the link's latency changing (a backlog building up), which the
    # unbounded fit stamped into every sample (112 ms late after a 20 s ramp to 0.4 s).
    max_drift_ppm: float = 1000.0


class ClockMapper:
    """Maps autopilot boot time to companion time via the lower envelope of (recv - boot)."""

    def __init__(self, config: TimebaseConfig = TimebaseConfig()) -> None:
        self._config = config
        self._bucket_ids: list[int] = []
        self._bucket_boot: list[int] = []
        self._bucket_diff: list[int] = []
        self._last_boot_us: int | None = None
        self._fit: tuple[float, float, float] | None = None  # (boot_ref, offset_at_ref, drift)
        self.resets = 0
        self.pairs = 0
        # Sum of the companion-clock steps detected so far (µs): whoever holds times already
        # mapped shifts them by the change, so old and new samples stay on one time line.
        self.companion_steps_us = 0

    @property
    def ready(self) -> bool:
        return bool(self._bucket_diff)

    def observe(self, recv_us: int, boot_us: int) -> None:
        cfg = self._config
        if self._reboots(boot_us):
            self._restart()  # autopilot rebooted
        diff = recv_us - boot_us
        if self._steps_back(diff, boot_us):
            # the companion clock stepped backwards: no latency is negative
            self.companion_steps_us += int(round(diff - self._predict_diff(boot_us)))
            self._restart()
        self.pairs += 1
        self._last_boot_us = boot_us
        bucket = boot_us // cfg.bucket_us
        if self._bucket_ids and self._bucket_ids[-1] == bucket:
            if diff < self._bucket_diff[-1]:
                self._bucket_diff[-1] = diff
                self._bucket_boot[-1] = boot_us
                self._fit = None
            return
        if self._stepped_forward():
            # A forward step of the companion clock: a whole bucket whose *minimum* rose by more
            # than any plausible latency (one late packet cannot raise a minimum).  Keep only it.
            self.companion_steps_us += self._bucket_diff[-1] - self._bucket_diff[-2]
            del self._bucket_ids[:-1], self._bucket_boot[:-1], self._bucket_diff[:-1]
            self.resets += 1
            self._fit = None
        self._bucket_ids.append(bucket)
        self._bucket_boot.append(boot_us)
        self._bucket_diff.append(diff)
        if len(self._bucket_ids) > cfg.max_buckets:
            del self._bucket_ids[0], self._bucket_boot[0], self._bucket_diff[0]
        self._fit = None

    def step_from(self, recv_us: int, boot_us: int) -> int | None:
        """If observing this pair would detect a companion-clock step (and so move every time
        already mapped), the autopilot time from which the pairs came on the stepped clock: this
        pair's for a step back, the start of the bucket whose minimum rose for a step forward.
        None otherwise; the mapper is not changed.  Post-flight, the frames captured before it
        are processed before this pair, on the time line they were stamped on."""
        if self._reboots(boot_us):
            return None
        if self._steps_back(recv_us - boot_us, boot_us):
            return boot_us
        bucket_us = self._config.bucket_us
        if self._bucket_ids and self._bucket_ids[-1] != boot_us // bucket_us and self._stepped_forward():
            return self._bucket_ids[-1] * bucket_us
        return None

    def _reboots(self, boot_us: int) -> bool:
        return self._last_boot_us is not None and boot_us < self._last_boot_us - self._config.reboot_jump_us

    def _steps_back(self, diff_us: int, boot_us: int) -> bool:
        return bool(self._bucket_diff) and diff_us < self._predict_diff(boot_us) - self._config.step_us

    def _stepped_forward(self) -> bool:
        return (len(self._bucket_diff) >= 2
                and self._bucket_diff[-1] - self._bucket_diff[-2] > self._config.step_us)

    def _restart(self) -> None:
        self._bucket_ids.clear()
        self._bucket_boot.clear()
        self._bucket_diff.clear()
        self._fit = None
        self.resets += 1

    def _ensure_fit(self) -> tuple[float, float, float]:
        if self._fit is None:
            n = len(self._bucket_diff)
            if self._stepped_forward():
                # The bucket being filled has its minimum that far above the last: a forward step
                # (confirmed when the bucket is whole) or a late first packet.  Either way it stays
                # out of the line until then, so what arrives meanwhile is stamped on the time line
                # the buffers hold, and moved with them if the step is confirmed (with it in, the
                # line bent between the two, and that second's samples were 0.1-0.2 s off).
                n -= 1
            boots = np.asarray(self._bucket_boot[:n], dtype=float)
            diffs = np.asarray(self._bucket_diff[:n], dtype=float)
            ref = boots[-1]
            if len(boots) >= 3 and boots[-1] - boots[0] > 0:
                # The envelope minima are near-exact; a least-squares line over them gives the drift.
                x = boots - ref
                drift, offset = np.polyfit(x, diffs, 1)
                limit = self._config.max_drift_ppm * 1e-6
                drift = min(max(drift, -limit), limit)
                # keep the line under every minimum (an envelope, not an average)
                offset += float(np.min(diffs - (offset + drift * x)))
            else:
                drift, offset = 0.0, float(np.min(diffs))
            self._fit = (float(ref), float(offset), float(drift))
        return self._fit

    def _predict_diff(self, boot_us: int) -> float:
        ref, offset, drift = self._ensure_fit()
        return offset + drift * (boot_us - ref)

    def to_companion(self, boot_us: int) -> int:
        """Companion time of an autopilot time; raises if no pair has been observed yet."""
        if not self._bucket_diff:
            raise LookupError("no autopilot/companion clock pair observed yet")
        return int(round(boot_us + self._predict_diff(boot_us)))
