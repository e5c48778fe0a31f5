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
is counted, so frames across it are reported rather than mis-stamped.  A pair that would read as a
reboot or a step back is held until the next pair confirms it (on the same new line, later in
autopilot time); one that the next pair does not confirm is an outlier, dropped and counted
(`ClockMapper.outliers`).  Why: one sample with a corrupt autopilot time (a bit flip, a bridge's
stray ``time_boot_ms``) read as the companion clock stepping back moved every buffered sample by
the jump, and the frames after it said "ok" 5–100 px off for seconds.  A real step or reboot
costs the one pair (and its sample) that announced it, as a forward jump of the receive times does.

Post-flight the whole log is known, and :func:`fit_offline` maps it with hindsight
(:class:`OfflineClockMap`): one bounded-drift line per stretch between reboots and companion-clock
steps, under every pair, which bounds the online estimate.  The online estimate alone fails where
a ground station's receive times lag the autopilot by a backlog that drains (a radio link or a
log download flushing seconds to minutes of telemetry at once, cuav-2016-11-12): the lower
envelope then falls by up to a second per second, which no clock drifts; online the mapper stamps
the backlog as late as it arrived and reads its drain as companion-clock steps.

Pure and deterministic: no clock is read, the same pairs in the same order give the same mapping.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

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
    # Post-flight (fit_offline): a bucket whose minimum is within this of the envelope came
    # through promptly and sets the drift; a step the online mapper reports is kept unless this
    # many buckets on either side of it do not lie along a line.
    prompt_us: int = 50_000
    plateau_buckets: int = 10
    # Post-flight the online mapping stands within this of the whole log's line: it follows the
    # link's slow wander (on cuav-2018-08-05 it strays up to 26 ms from the line, and the images
    # score it higher: 0.354 against 0.340 mean MSSIM), and beyond it is a backlog or a false step.
    offline_tolerance_us: int = 50_000

    def is_reboot(self, last_boot_us: int | None, boot_us: int) -> bool:
        """Whether autopilot time `boot_us` after `last_boot_us` (None: the first) is a reboot:
        the autopilot's clock ran back by more than `reboot_jump_us`."""
        return last_boot_us is not None and boot_us < last_boot_us - self.reboot_jump_us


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
        self.outliers = 0  # pairs that read as a reboot or a step back and that the next did not confirm
        self._held: tuple[int, int] | None = None  # such a pair, awaiting the next
        # Sum of the companion-clock steps detected so far (µs): whoever holds times already
        # mapped shifts them by the change, so old and new samples stay on one time line.
        self.companion_steps_us = 0

    @property
    def ready(self) -> bool:
        return bool(self._bucket_diff)

    def observe(self, recv_us: int, boot_us: int) -> bool:
        """Take one (companion receive time, autopilot time) pair; False when it is held: a
        reboot or a step back that the next pair must confirm (module docstring), so that the
        sample it came with has no time yet."""
        if self._jumps(recv_us, boot_us):
            held = self._held
            if held is not None and self._confirms(held, recv_us, boot_us):
                self._held = None
                self._take(*held)
                self._take(recv_us, boot_us)
                return True
            if held is None or boot_us != held[1]:
                # another jump that does not confirm the held one replaces it (a duplicate
                # proves nothing either way): a corrupt far-ahead time followed by a real reboot
                # or step back, with only a later pair allowed to replace it, held every pair
                # after it for good
                if held is not None:
                    self.outliers += 1
                self._held = (recv_us, boot_us)
            return False
        if self._held is not None:
            self._held = None
            self.outliers += 1
        self._take(recv_us, boot_us)
        return True

    def _jumps(self, recv_us: int, boot_us: int) -> bool:
        """Whether this pair reads as a reboot or a companion-clock step back."""
        return self._reboots(boot_us) or self._steps_back(recv_us - boot_us, boot_us)

    def _confirms(self, held: tuple[int, int], recv_us: int, boot_us: int) -> bool:
        """Whether a pair that jumps as `held` did is on held's line: later in autopilot time
        (a duplicate, or a message of the same millisecond, proves nothing) and within `step_us`
        of its receive-minus-autopilot difference."""
        held_recv, held_boot = held
        return (boot_us > held_boot and not self._config.is_reboot(held_boot, boot_us)
                and abs((recv_us - boot_us) - (held_recv - held_boot)) <= self._config.step_us)

    def _take(self, recv_us: int, boot_us: int) -> None:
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
        are processed before this pair, on the time line they were stamped on.  A step back is
        detected by the pair that confirms a held one (`observe`): from the held pair's time."""
        if self._reboots(boot_us):
            return None
        if self._steps_back(recv_us - boot_us, boot_us):
            held = self._held
            if held is not None and self._confirms(held, recv_us, boot_us) and not self._reboots(held[1]):
                return held[1]
            return None
        bucket_us = self._config.bucket_us
        if self._bucket_ids and self._bucket_ids[-1] != boot_us // bucket_us and self._stepped_forward():
            return self._bucket_ids[-1] * bucket_us
        return None

    def _reboots(self, boot_us: int) -> bool:
        return self._config.is_reboot(self._last_boot_us, boot_us)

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


# ------------------------------------------------------------------------------------ post-flight


@dataclass(frozen=True, slots=True)
class ClockLine:
    """companion - autopilot time over one stretch of a log: ``offset_us + drift·(boot - ref)``."""

    ref_boot_us: int
    offset_us: float
    drift: float  # dimensionless (1e-6 = 1 ppm)

    def diff_us(self, boot_us):
        """At one autopilot time (int) or an array of them."""
        return self.offset_us + self.drift * (boot_us - self.ref_boot_us)


def envelope_line(boot_us: np.ndarray, diff_us: np.ndarray, max_drift: float) -> ClockLine:
    """The line under every (boot, diff) point, with |drift| <= `max_drift`, highest on average.

    The linear programme of Moon, Skelly and Towsley (1999, "Estimation and removal of clock skew
    from network delay measurements"): maximise the sum of a + b·x_j subject to a + b·x_j <= y_j,
    solved by scipy's HiGHS.  Fed one point per bucket (its minimum), so every second of the log
    weighs the same however many packets it holds.
    """
    # here, not at the top: the service loads this module (its config) before the link is up,
    # and scipy.optimize brings scipy.spatial with it (tests/test_service_process.py)
    from scipy.optimize import linprog

    x = np.asarray(boot_us, dtype=float)
    y = np.asarray(diff_us, dtype=float)
    ref = float(np.median(x))
    xs = (x - ref) * 1e-6  # seconds from the reference: b in µs per s (ppm) is well scaled
    if len(x) < 2 or np.ptp(xs) == 0.0:
        return ClockLine(int(ref), float(np.min(y)), 0.0)
    limit = max_drift * 1e6
    y0 = float(np.min(y))  # the programme in µs above the lowest point (offsets reach 1e15 µs)
    res = linprog(c=[-len(xs), -float(xs.sum())], A_ub=np.column_stack([np.ones_like(xs), xs]),
                  b_ub=y - y0, bounds=[(None, None), (-limit, limit)], method="highs")
    if not res.success:  # cannot happen for a finite y (a = 0, b = 0 is feasible), but be safe
        return ClockLine(int(ref), y0, 0.0)
    a, b = (float(v) for v in res.x)
    # HiGHS meets the constraints to its tolerance: put the line exactly under every point
    a += min(0.0, float(np.min(y - y0 - (a + b * xs))))
    return ClockLine(int(ref), y0 + a, b * 1e-6)


def _bucket_minima(boot_us: np.ndarray, diff_us: np.ndarray, bucket_us: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(boot, diff) of the lowest diff in each `bucket_us` of autopilot time, in time order."""
    order = np.lexsort((diff_us, boot_us // bucket_us))
    b, d = boot_us[order], diff_us[order]
    first = np.flatnonzero(np.r_[True, np.diff(b // bucket_us) != 0])
    return b[first], d[first]


def _stretch_line(boot_us: np.ndarray, diff_us: np.ndarray, config: TimebaseConfig) -> ClockLine:
    """The envelope of one stretch, its drift taken from the buckets that touch it.

    Over the whole stretch the programme is pushed to the drift bound wherever one side of the
    log lies far above the envelope (a backlog draining: nothing there holds the line down), so
    the drift is refitted on the buckets within `prompt_us` of that first line, the packets that
    came through promptly, and the line then lowered under every bucket.
    """
    max_drift = config.max_drift_ppm * 1e-6
    first = envelope_line(boot_us, diff_us, max_drift)
    gap = diff_us - first.diff_us(boot_us)
    prompt = gap <= config.prompt_us
    if prompt.sum() == len(boot_us):
        return first
    line = envelope_line(boot_us[prompt], diff_us[prompt], max_drift)
    low = float(np.min(diff_us - line.diff_us(boot_us)))
    return ClockLine(line.ref_boot_us, line.offset_us + min(low, 0.0), line.drift)


def _along_one_line(line: ClockLine, boot_us: np.ndarray, diff_us: np.ndarray,
                    config: TimebaseConfig) -> bool | None:
    """Whether these bucket minima lie along `line`, their envelope (within half a step of it);
    None when there are fewer than 3 to tell."""
    if len(boot_us) < 3:
        return None
    return bool(np.max(diff_us - line.diff_us(boot_us)) < config.step_us / 2)


def _steps(pairs: np.ndarray, config: TimebaseConfig) -> list[int]:
    """Indices into `pairs` ((recv, boot) rows of one stretch between reboots, in receive order)
    where the companion clock stepped: each pair from there on is on the stepped clock.

    The candidates are the steps the online mapper reports, fed the same pairs (it tells a step
    from a late packet pair by pair, and knows from which pair on it holds).  One is kept unless
    the `plateau_buckets` of bucket minima on either side of it do not lie along a line: a
    backlog that drains lowers the minima by more than a step from one second to the next, but
    steadily, and a stall's burst raises them for a few seconds; a clock step moves a line.  A
    side with fewer than 3 buckets cannot say (a step soon after a reboot), and the envelopes on
    the two sides must still differ by half a step where they meet.
    """
    online = ClockMapper(config)
    candidates: list[int] = []
    for i, (recv_us, boot_us) in enumerate(pairs.tolist()):
        at = online.step_from(recv_us, boot_us)
        before = online.companion_steps_us
        online.observe(recv_us, boot_us)
        if online.companion_steps_us != before:
            candidates.append(boot_us if at is None else at)
    boot = pairs[:, 1]
    diff = pairs[:, 0] - pairs[:, 1]
    w = config.plateau_buckets
    max_drift = config.max_drift_ppm * 1e-6
    out: list[int] = []
    start = 0
    for at in candidates:
        later = np.flatnonzero(boot[start:] >= at)
        if not len(later):
            continue
        i = start + int(later[0])
        if i == start:
            continue
        lb, ld = _bucket_minima(boot[start:i], diff[start:i], config.bucket_us)
        rb, rd = _bucket_minima(boot[i:], diff[i:], config.bucket_us)
        lb, ld, rb, rd = lb[-w:], ld[-w:].astype(float), rb[:w], rd[:w].astype(float)
        left, right = envelope_line(lb, ld, max_drift), envelope_line(rb, rd, max_drift)
        if (_along_one_line(left, lb, ld, config) is False
                or _along_one_line(right, rb, rd, config) is False):
            continue
        if abs(right.diff_us(at) - left.diff_us(at)) < config.step_us / 2:
            continue
        out.append(i)
        start = i
    return out


class OfflineClockMap:
    """A whole log's clock mapping, used as a :class:`ClockMapper` is (observe, then map).

    `segments`: per stretch between autopilot reboots, the clock lines between companion-clock
    steps, in order.  Fed the log's pairs in the order they were fitted on (any subset of them),
    it follows them: a reboot starts the next segment; within a segment the next line takes over
    at the first pair closer to it than to the current one, which counts a step
    (`companion_steps_us`, `resets`) as the online mapper reports one, so the sync moves what it
    holds onto the new time line.

    A sample is stamped as the online mapper, fed the same pairs, stamps it live, wherever that
    is within `offline_tolerance_us` of the stretch's line, and by the line elsewhere.  The online
    fit over the last 30 s follows a link's slow wander, which a line over the whole flight does
    not (on cuav-2018-08-05 it strays up to 26 ms from it, and the images score it higher); what
    strays further is a backlog or a false step.  So a healthy log keeps its live stamps exactly.
    """

    def __init__(self, segments: tuple[tuple[ClockLine, ...], ...],
                 config: TimebaseConfig = TimebaseConfig(), *,
                 outliers: frozenset[tuple[int, int]] = frozenset()) -> None:
        if not segments or not all(segments):
            raise ValueError("an offline clock map needs at least one line per segment")
        self.segments = segments
        self._config = config
        self._online = ClockMapper(config)
        self._outlier_pairs = outliers  # the log's pairs the online mapper left out (`without_outliers`)
        self.outliers = 0
        self._outlier_pending = False
        self._segment = 0
        self._line = 0
        self._last_boot_us: int | None = None
        self.resets = 0
        self.pairs = 0
        self.companion_steps_us = 0

    @property
    def ready(self) -> bool:
        return True

    @property
    def line(self) -> ClockLine:
        """The line the next sample is mapped by."""
        return self.segments[self._segment][self._line]

    def _reboots(self, boot_us: int) -> bool:
        return self._config.is_reboot(self._last_boot_us, boot_us)

    def _next_line(self, recv_us: int, boot_us: int) -> ClockLine | None:
        lines = self.segments[self._segment]
        if self._line + 1 >= len(lines):
            return None
        diff = recv_us - boot_us
        cur, nxt = lines[self._line], lines[self._line + 1]
        return nxt if abs(diff - nxt.diff_us(boot_us)) < abs(diff - cur.diff_us(boot_us)) else None

    def observe(self, recv_us: int, boot_us: int) -> bool:
        """As :meth:`ClockMapper.observe`, with hindsight: False for one of the log's outliers
        (counted at the next pair, as the online mapper counts it), which moves nothing (one
        taken for a reboot would have moved the map onto the next stretch); a real step or
        reboot is taken from its first pair, where the online mapper holds that pair."""
        self._online.observe(recv_us, boot_us)  # for `online_gap_us`
        if self._outlier_pending:
            self._outlier_pending = False
            self.outliers += 1
        if (recv_us, boot_us) in self._outlier_pairs:
            self._outlier_pending = True
            return False
        if self._reboots(boot_us):
            self._segment = min(self._segment + 1, len(self.segments) - 1)
            self._line = 0
            self.resets += 1
        else:
            nxt = self._next_line(recv_us, boot_us)
            if nxt is not None:
                self.companion_steps_us += int(round(nxt.diff_us(boot_us) - self.line.diff_us(boot_us)))
                self._line += 1
                self.resets += 1
        self.pairs += 1
        self._last_boot_us = boot_us
        return True

    def step_from(self, recv_us: int, boot_us: int) -> int | None:
        """As :meth:`ClockMapper.step_from`: this pair's autopilot time if it takes the next line
        (never an outlier's, which `observe` does not take)."""
        if self._reboots(boot_us) or (recv_us, boot_us) in self._outlier_pairs:
            return None
        return boot_us if self._next_line(recv_us, boot_us) is not None else None

    def online_gap_us(self, boot_us: int) -> int | None:
        """How far the online mapper, fed the same pairs, stamps `boot_us` from this stretch's
        line, or from the one before when that is nearer (None before its first pair).  The line
        before: online a forward step is confirmed a second late, and the samples meanwhile,
        stamped on the old time line, move with the buffers when it is; not an error."""
        if not self._online.ready:
            return None
        live = self._online.to_companion(boot_us)
        lines = self.segments[self._segment][max(self._line - 1, 0): self._line + 1]
        return min((live - int(round(boot_us + line.diff_us(boot_us))) for line in lines), key=abs)

    def to_companion(self, boot_us: int) -> int:
        """The online mapper's time (as live) where it is within `offline_tolerance_us` of this
        stretch's line, else the line's."""
        hindsight = int(round(boot_us + self.line.diff_us(boot_us)))
        if not self._online.ready:
            return hindsight
        live = self._online.to_companion(boot_us)
        return live if abs(live - hindsight) <= self._config.offline_tolerance_us else hindsight


def without_outliers(pairs: Iterable[tuple[int, int]], config: TimebaseConfig = TimebaseConfig()
                     ) -> tuple[list[tuple[int, int]], frozenset[tuple[int, int]]]:
    """The pairs, in receive order, less those the online mapper drops as outliers (a reboot or
    step back that the next pair did not confirm) and a last one it still holds: post-flight one
    pair 0.6 s off pulled its bucket's minimum, and the whole flight's line under it, 0.6 s early
    (and one far ahead split the log as a reboot).  -> (the pairs kept, the pairs left out)."""
    mapper = ClockMapper(config)
    out: list[tuple[int, int] | None] = []
    left_out: set[tuple[int, int]] = set()
    held_at: int | None = None  # index in `out` of the pair the mapper holds
    for recv_us, boot_us in pairs:
        pair = (int(recv_us), int(boot_us))
        outliers = mapper.outliers
        taken = mapper.observe(*pair)
        if mapper.outliers > outliers and held_at is not None:
            left_out.add(out[held_at])  # type: ignore[arg-type]
            out[held_at] = None
            held_at = None
        if taken:
            held_at = None  # the held pair, if any, was confirmed: it stays
            out.append(pair)
        elif held_at is None and mapper._held == pair:
            held_at = len(out)
            out.append(pair)
        # else: a duplicate of the held pair, or another the mapper did not take: not fitted
        # (nor left out of the mapping: it is the held pair's twin)
    if held_at is not None:
        left_out.add(out[held_at])  # type: ignore[arg-type]
        out[held_at] = None
    return [p for p in out if p is not None], frozenset(left_out)


def fit_offline(pairs: Iterable[tuple[int, int]], config: TimebaseConfig = TimebaseConfig()
                ) -> OfflineClockMap | None:
    """The whole log's clock mapping from its (recv_us, boot_us) pairs in receive order.

    Split at the autopilot's reboots (as :class:`ClockMapper` detects them) and at the companion
    clock's steps (`_steps`), each stretch gets its bucket minima's envelope (`_stretch_line`).
    None when there is no pair.
    """
    segments: list[list[tuple[int, int]]] = []
    last: int | None = None
    kept, left_out = without_outliers(pairs, config)
    for recv_us, boot_us in kept:
        if last is None or config.is_reboot(last, boot_us):
            segments.append([])
        segments[-1].append((int(recv_us), int(boot_us)))
        last = boot_us
    if not segments:
        return None
    fitted: list[tuple[ClockLine, ...]] = []
    for seg in segments:
        a = np.array(seg, dtype=np.int64)
        bounds = [0, *_steps(a, config), len(a)]
        lines = []
        for i, j in zip(bounds, bounds[1:]):
            boot, diff = _bucket_minima(a[i:j, 1], a[i:j, 0] - a[i:j, 1], config.bucket_us)
            lines.append(_stretch_line(boot, diff.astype(float), config))
        fitted.append(tuple(lines))
    return OfflineClockMap(tuple(fitted), config, outliers=left_out)


def live_clock_strays(pairs: Iterable[tuple[int, int]], config: TimebaseConfig = TimebaseConfig()
                      ) -> tuple[int, int, int]:
    """(pairs, of them stamped by the online mapper more than `offline_tolerance_us` from the
    whole log's mapping, the largest such gap in µs) of a log's (recv_us, boot_us) pairs in
    receive order: what a replay with the online mapping (as live) got wrong by a backlog or a
    false step, which post-flight (:func:`fit_offline`) mends."""
    pairs = list(pairs)
    whole = fit_offline(pairs, config)
    if whole is None:
        return 0, 0, 0
    strays, worst = 0, 0
    for recv_us, boot_us in pairs:
        whole.observe(recv_us, boot_us)
        gap = abs(whole.online_gap_us(boot_us) or 0)
        if gap > config.offline_tolerance_us:
            strays += 1
            worst = max(worst, gap)
    return len(pairs), strays, worst
