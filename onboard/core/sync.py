"""Telemetry buffers and the vehicle pose at a frame's capture time.

Theory of operation
-------------------
Samples arrive as core events (types.py), each stamped with its companion receive time and, where
the autopilot gives it, its own boot time.  Boot times are mapped onto the companion clock by the
:class:`~onboard.core.timebase.ClockMapper` *when the sample is added* (causal, so live and replay
agree), falling back to the receive time where a message has no autopilot time.  Post-flight a
caller that has the whole log may pass its :func:`~onboard.core.timebase.fit_offline` mapping
instead (:func:`post_flight_clock`).

``pose_at(t_us)`` then answers, for one capture time:

* attitude — by default (``attitude="fit"``) a local fit over the samples around t: with ATTITUDE's
  body rates, each sample carried to t along the gyro's turn and averaged (`_gyro_fit`), or, where
  the samples are too sparse for a fit (a ground station's tlog at 2-4 Hz), the cubic between
  the two around t that keeps each one's rate (`_rate_hermite`); without rates a least-squares
  polynomial (the slerp where too sparse).  ``attitude="slerp"``: spherical linear interpolation
  between the two samples around t; ``attitude="latest"``: as the thesis does in Sec. 4.4.1, the
  latest sample at or before t;
* horizontal position — a constant-velocity Kalman filter over the fixes (filterpy's textbook
  ``predict``/``update``), one filter per source; the state at the last fix before t is predicted to t,
  or, once the fix after t is in, t is the cubic Hermite interpolant of the two states around it
  (the earlier one RTS-smoothed by the later).  With ``smooth=True`` (post-flight) the whole
  history is first passed through the Rauch–Tung–Striebel smoother, and t is interpolated between
  the smoothed states around it.  Neither interpolates across a filter restart (a step).
  The fused estimate (GLOBAL_POSITION_INT) is preferred; raw GPS (GPS_RAW_INT) is the fallback;
* height above take-off — GLOBAL_POSITION_INT.relative_alt, else a downward rangefinder, else an
  altitude (VFR_HUD, GPS) minus the home or take-off altitude (DESIGN.md order): each source's
  constant-velocity Kalman filter (relative altitude's with GLOBAL_POSITION_INT.vz) predicted to t,
  RTS-smoothed with ``smooth``; ``height="latest"`` interpolates, holding the latest sample.

Every reason a pose is not fresh is listed in ``PoseEstimate.issues`` (never silently replaced):
stale samples (past the last one the state is extrapolated for the stale limit, then held), gaps
(samples around t farther apart than the stale limit), glitches rejected shortly before t.

What ``add`` refuses (counted in ``counts``, never raised): values that are not finite or beyond
physics (angles beyond a full turn, heights beyond ``max_height_m``, velocities beyond
`MAX_SPEED_M_S`; an accuracy that is not finite, not positive or absurd is taken as unknown);
altitude jumps faster than ``max_climb_m_s`` that the next sample does not confirm; and a sample
stamped more than ``max_ahead_us`` ahead of the telemetry before it, unless the next sample
confirms the jump (said in the issues for a second, and leaving the time line and the trim
horizon where they were).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
import pymap3d
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import predict, rts_smoother, update
from scipy.spatial.transform import Rotation

from .settings import POSITION_SOURCES, SyncConfig
from .timebase import ClockMapper, OfflineClockMap, fit_offline
from .types import (
    AltitudeSample,
    AttitudeSample,
    ClockSample,
    HomeSample,
    Pose,
    PositionSample,
    RangeSample,
    TelemetryEvent,
)


def clock_pairs(events) -> list[tuple[int, int]]:
    """The (receive, autopilot) time pairs the events carry, in their order."""
    return [(e.recv_us, e.boot_us) for e in events if getattr(e, "boot_us", None) is not None]


def post_flight_clock(events, config: SyncConfig = SyncConfig()) -> OfflineClockMap | None:
    """The whole log's clock mapping (`timebase.fit_offline`) from its events in receive order:
    every (receive, autopilot) time pair they carry; None when none does."""
    return fit_offline(clock_pairs(events), config.timebase)


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    pose: Pose | None
    issues: tuple[str, ...]


#: A fix's reported accuracy beyond this (or not finite, or not positive) is no accuracy: the
#: filter's own sigma is used.  Squared as given, a NaN poisoned the state for good and 1e200
#: raised OverflowError out of `TelemetrySync.add`.
MAX_SIGMA_M = 1000.0

#: Across a gap in the fixes longer than this the filter restarts on the next fix instead of
#: predicting across it: a constant velocity says nothing over a day, and over ~1e12 s the
#: prediction's covariance no longer inverts (the smoother raised LinAlgError on every look-up).
MAX_PREDICT_S = 86_400.0


class _KinematicFilter:
    """Constant-velocity Kalman filter over `dims`-axis fixes (north/east, or height), keeping its
    history for look-ups.

    With `max_speed_m_s` (the altitudes) a jump beyond the chi-square gate is also held against
    physics: one faster than max_speed_m_s over the time since the last accepted fix, plus
    `jump_margin_m`, is rejected as a glitch unless the next fix confirms it (lies within the same
    bound of it), and then the filter restarts on the held fix, a real step.  A jump within the
    bound restarts at once, as without it (`gate_reset_fixes`, `gate_reset_us`).
    """

    def __init__(self, sigma_m: float, velocity_sigma_m_s: float, accel_sigma_m_s2: float,
                 gate_sigma: float = 5.0, gate_reset_fixes: int = 5,
                 gate_reset_us: int = 3_000_000, dims: int = 2, *,
                 max_speed_m_s: float | None = None, jump_margin_m: float = 0.0) -> None:
        self._dims = dims
        self._max_speed_m_s = max_speed_m_s
        self._jump_margin_m = jump_margin_m
        # the fix last rejected as a physically impossible jump: (t_us, position, velocity)
        self.held: tuple[int, np.ndarray, tuple[float, ...] | None] | None = None
        self._gate_reset_us = gate_reset_us
        self._rejected_since_us: int | None = None
        self._gate2 = gate_sigma**2
        self._gate_reset = gate_reset_fixes
        self.rejected_glitches = 0
        self._rejected_run = 0
        self.rejections: list[tuple[int, float]] = []  # (t_us, jump in metres) of each glitch
        self._r_pos = sigma_m**2
        self._r_vel = velocity_sigma_m_s**2
        self._q_var = accel_sigma_m_s2**2
        self.t_us: list[int] = []
        self.xs: list[np.ndarray] = []
        self.ps: list[np.ndarray] = []
        self.fs: list[np.ndarray] = []
        self.qs: list[np.ndarray] = []
        self.restarts: list[bool] = []  # the state was restarted on this fix, not updated
        self.rejected_out_of_order = 0
        self._smoothed: tuple[int, np.ndarray] | None = None  # (first fix, smoothed states from it)

    def _transition(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        n = self._dims
        f = np.eye(2 * n)
        f[:n, n:] = dt_s * np.eye(n)
        q = Q_discrete_white_noise(dim=2, dt=max(dt_s, 1e-6), var=self._q_var, block_size=n,
                                   order_by_dim=False)
        return f, q

    def _initial(self, pos: np.ndarray, vel: tuple[float, ...] | None,
                 r_pos: float) -> tuple[np.ndarray, np.ndarray]:
        n = self._dims
        x = np.concatenate([pos, vel if vel is not None else np.zeros(n)])
        return x, np.diag([r_pos] * n + [25.0] * n)

    def add(self, t_us: int, pos: tuple[float, ...], vel: tuple[float, ...] | None,
            sigma_m: float | None) -> list[tuple[int, tuple[float, ...]]]:
        """Filter one fix; the fixes a raw series of the same samples should hold: none for a
        glitch, the held fix and this one where this one confirms a step, else this one (an
        out-of-order fix too: the filter drops it, the raw series may place it)."""
        taken = [(t_us, tuple(pos))]
        if self.t_us and t_us <= self.t_us[-1]:
            self.rejected_out_of_order += 1
            return taken
        n = self._dims
        z_pos = np.asarray(pos, dtype=float)
        if sigma_m is not None and not 0.0 < sigma_m <= MAX_SIGMA_M:  # NaN fails too
            sigma_m = None
        r_pos = self._r_pos if sigma_m is None else max(sigma_m, 0.05) ** 2
        if not self.t_us:
            x, p = self._initial(z_pos, None, r_pos)
            f, q = self._transition(0.0)
        elif (t_us - self.t_us[-1]) * 1e-6 > MAX_PREDICT_S:
            f, q = self._transition(0.0)
            x, p = self._initial(z_pos, vel, r_pos)
            self.held = None
            self._append(t_us, x, p, f, q, restart=True)
            return taken
        else:
            f, q = self._transition((t_us - self.t_us[-1]) * 1e-6)
            x, p = predict(self.xs[-1], self.ps[-1], f, q)
            innov = z_pos - x[:n]
            s_pos = p[:n, :n] + r_pos * np.eye(n)
            d2 = float(innov @ np.linalg.solve(s_pos, innov))
            if d2 > self._gate2 and self._max_speed_m_s is not None:
                return self._physical_gate(t_us, z_pos, vel, r_pos, f, q)
            if d2 > self._gate2:
                self._rejected_run += 1
                if self._rejected_since_us is None:
                    self._rejected_since_us = t_us
                if (self._rejected_run < self._gate_reset
                        or t_us - self._rejected_since_us < self._gate_reset_us):
                    self.rejected_glitches += 1
                    self.rejections.append((t_us, float(np.linalg.norm(innov))))
                    return []
                # persistent: the position really moved (e.g. a GPS reset).  Restart the state on
                # this fix, keeping the history before it for look-ups of earlier times.
                self._rejected_run = 0
                self._rejected_since_us = None
                x, p = self._initial(z_pos, vel, r_pos)
                self._append(t_us, x, p, f, q, restart=True)
                return taken
            self._rejected_run = 0
            self._rejected_since_us = None
        self.held = None
        self._update(t_us, x, p, z_pos, vel, r_pos, f, q)
        return taken

    def _update(self, t_us: int, x: np.ndarray, p: np.ndarray, z_pos: np.ndarray,
                vel: tuple[float, ...] | None, r_pos: float, f: np.ndarray, q: np.ndarray) -> None:
        n = self._dims
        if vel is None:
            h = np.eye(n, 2 * n)
            x, p = update(x, p, z_pos, r_pos * np.eye(n), h)
        else:
            z = np.concatenate([z_pos, vel])
            x, p = update(x, p, z, np.diag([r_pos] * n + [self._r_vel] * n), np.eye(2 * n))
        self._append(t_us, x, p, f, q)

    def _reachable(self, t0_us: int, z0: np.ndarray, t1_us: int, z1: np.ndarray) -> bool:
        """Whether z1 at t1 lies within max_speed_m_s (plus the margin) of z0 at t0."""
        bound_m = self._max_speed_m_s * abs(t1_us - t0_us) * 1e-6 + self._jump_margin_m
        return float(np.max(np.abs(z1 - z0))) <= bound_m

    def _physical_gate(self, t_us: int, z_pos: np.ndarray, vel: tuple[float, ...] | None,
                       r_pos: float, f: np.ndarray, q: np.ndarray) -> list[tuple[int, tuple[float, ...]]]:
        """A fix beyond the chi-square gate, with a speed bound.  Where it confirms the fix held
        before it (lies within the bound of it), the step happened there: restart on that one, at
        its own time, and update with this one.  Else restart on it where the jump from the last
        fix taken is physically possible (a step the constant-velocity model would overshoot),
        else reject it and hold it."""
        taken = [(t_us, tuple(float(v) for v in z_pos))]
        jump_m = float(np.linalg.norm(z_pos - self.xs[-1][:self._dims]))
        held = self.held
        if held is not None and self._reachable(held[0], held[1], t_us, z_pos):
            t0_us, z0, vel0 = held
            self.held = None
            k = bisect.bisect_left(self.rejections, (t0_us,))
            if k < len(self.rejections) and self.rejections[k][0] == t0_us:
                del self.rejections[k]  # a step, not a glitch
                self.rejected_glitches -= 1
            f0, q0 = self._transition((t0_us - self.t_us[-1]) * 1e-6)
            x0, p0 = self._initial(z0, vel0, r_pos)
            self._append(t0_us, x0, p0, f0, q0, restart=True)
            f1, q1 = self._transition((t_us - t0_us) * 1e-6)
            x1, p1 = predict(x0, p0, f1, q1)
            self._update(t_us, x1, p1, z_pos, vel, r_pos, f1, q1)
            return [(t0_us, tuple(float(v) for v in z0))] + taken
        if self._reachable(self.t_us[-1], self.xs[-1][:self._dims], t_us, z_pos):
            self.held = None
            x, p = self._initial(z_pos, vel, r_pos)
            self._append(t_us, x, p, f, q, restart=True)
            return taken
        self.held = (t_us, z_pos, vel)
        self.refuse(t_us, jump_m)
        return []

    def refuse(self, t_us: int, jump_m: float) -> None:
        """Count a fix rejected as a glitch (here, or by the caller: an impossible value) and keep
        it for the issues of the look-ups after it (`rejection_before`)."""
        self.rejected_glitches += 1
        bisect.insort(self.rejections, (t_us, jump_m))

    def span_at(self, t_us: int) -> int:
        """The time between the fixes that `at` interpolates t between (µs); 0 where it does not
        interpolate (t after the last fix, before the first, or across a restart)."""
        k = bisect.bisect_right(self.t_us, t_us) - 1
        if k < 0 or k + 1 >= len(self.t_us) or self.restarts[k + 1]:
            return 0
        return self.t_us[k + 1] - self.t_us[k]

    def _append(self, t_us: int, x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray,
                restart: bool = False) -> None:
        self.restarts.append(restart)
        self.t_us.append(t_us)
        self.xs.append(x)
        self.ps.append(p)
        self.fs.append(f)
        self.qs.append(q)
        self._smoothed = None

    def trim_before(self, t_us: int) -> None:
        k = bisect.bisect_left(self.t_us, t_us)
        if k > 1:
            k -= 1  # keep one state before the horizon to predict from
            del self.t_us[:k], self.xs[:k], self.ps[:k], self.fs[:k], self.qs[:k], self.restarts[:k]
            self._smoothed = None
        j = bisect.bisect_left(self.rejections, (t_us,))
        del self.rejections[:j]

    def rejection_before(self, t_us: int, within_us: int) -> tuple[int, float] | None:
        """The latest glitch rejected at or before t and no more than `within_us` before it.

        Why not simply the latest: post-flight (and for a frame processed late) the fixes after t
        are already in, and a later glitch would take the status from the frame it concerns.
        """
        k = bisect.bisect_right(self.rejections, (t_us, math.inf)) - 1
        if k >= 0 and t_us - self.rejections[k][0] <= within_us:
            return self.rejections[k]
        return None

    def at(self, t_us: int, smooth: bool,
           max_extrapolate_us: int | None = None) -> tuple[np.ndarray, int] | None:
        """(position, age_us) at t, or None before the first fix.

        After the last fix (or a restart) the state is carried at its velocity for at most
        `max_extrapolate_us`, then held: unbounded, a frame stamped far beyond the telemetry put
        the vehicle 1.4e13 m north (the age still says how stale it is).

        Live (``smooth=False``) t is usually after the last fix and the state there is predicted
        to t.  Where the fix after t has already arrived (a fast stream, a frame processed late)
        one Rauch–Tung–Striebel step carries that fix's evidence back to the state before t and
        t is interpolated between the two (cubic Hermite), as post-flight over the smoothed
        history: predicting from the earlier state alone would ignore a measurement the
        companion already holds.
        """
        if not self.t_us:
            return None
        k = bisect.bisect_right(self.t_us, t_us) - 1
        if k < 0:
            return None
        n = self._dims
        dt0 = (t_us - self.t_us[k]) * 1e-6
        ahead_s = dt0 if max_extrapolate_us is None else min(dt0, max_extrapolate_us * 1e-6)
        bracketed = k + 1 < len(self.t_us) and not self.restarts[k + 1]
        if smooth and len(self.xs) > 1:
            # RTS runs backwards: the smoothed states from k on need only the filtered ones from k
            # on.  A replay adds fixes between frames, so each look-up smooths just the fixes after
            # its frame (the whole history each time made a 2 min flight 3x slower to replay, and
            # grew with the square of the length); the states are kept until the next fix, for
            # look-ups at or after k (realcheck feeds everything first, then asks many times).
            if self._smoothed is None or self._smoothed[0] > k:
                self._smoothed = (k, self._rts(k, len(self.xs))[0])
            first, states = self._smoothed
            xs = states[k - first:k - first + 2]
            if bracketed:
                return self._blend(xs[0], xs[1], k, dt0), 0
            return xs[0][:n] + xs[0][n:] * ahead_s, int(t_us - self.t_us[k])
        if bracketed:
            xs, _ = self._rts(k, k + 2)
            return self._blend(xs[0], xs[1], k, dt0), 0
        x = self.xs[k]
        return x[:n] + x[n:] * ahead_s, int(t_us - self.t_us[k])

    def _rts(self, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Rauch–Tung–Striebel smoothed states and covariances of fixes lo..hi-1.

        filterpy's ``rts_smoother`` wants ``Fs[k]``, ``Qs[k]`` to carry state k to k + 1, while
        the history keeps, at each fix, the transition that led *into* it; so they are handed
        over shifted by one (the last is never read).  Unshifted, each step used the previous
        interval's length, which only uniform sample rates hide.  A restart (a GPS reset, a
        rangefinder stepping onto a roof) is a step with no in-between: the runs on either side
        are smoothed apart, and a time between the two keeps the state before the step.
        """
        xs, ps = np.array(self.xs[lo:hi]), np.array(self.ps[lo:hi])
        cuts = [lo] + [i for i in range(lo + 1, hi) if self.restarts[i]] + [hi]
        for a, b in zip(cuts, cuts[1:]):
            if b - a < 2:
                continue
            fs = self.fs[a + 1:b] + [self.fs[b - 1]]
            qs = self.qs[a + 1:b] + [self.qs[b - 1]]
            xs[a - lo:b - lo], ps[a - lo:b - lo], _, _ = rts_smoother(
                xs[a - lo:b - lo], ps[a - lo:b - lo], np.array(fs), np.array(qs))
        return xs, ps

    def _blend(self, x0: np.ndarray, x1: np.ndarray, k: int, dt0_s: float) -> np.ndarray:
        """Position dt0 after fix k: the cubic Hermite interpolant of the states (position and
        velocity) at fixes k and k + 1, exact for a constant acceleration, where blending the two
        states' straight-line extrapolations is a·T²·s(1 − s)/2 off (6 cm mid-way between 2 Hz
        fixes at 2 m/s²) and weighs their velocity errors twice as much.  The four basis
        polynomials are written out: scipy's CubicHermiteSpline gives the same for 0.3 ms a call.
        """
        n = self._dims
        span = (self.t_us[k + 1] - self.t_us[k]) * 1e-6
        s = dt0_s / span
        s2, s3 = s * s, s * s * s
        return ((2 * s3 - 3 * s2 + 1) * x0[:n] + (s3 - 2 * s2 + s) * span * x0[n:]
                + (3 * s2 - 2 * s3) * x1[:n] + (s3 - s2) * span * x1[n:])


class _Series:
    """A scalar time series with linear interpolation (heights)."""

    def __init__(self) -> None:
        self.t_us: list[int] = []
        self.v: list[float] = []

    def add(self, t_us: int, value: float) -> None:
        k = bisect.bisect_right(self.t_us, t_us)
        if k > 0 and self.t_us[k - 1] == t_us:
            return  # duplicate
        self.t_us.insert(k, t_us)
        self.v.insert(k, value)

    def trim_before(self, t_us: int) -> None:
        k = bisect.bisect_left(self.t_us, t_us)
        if k > 1:
            del self.t_us[: k - 1], self.v[: k - 1]

    def at(self, t_us: int) -> tuple[float, int] | None:
        """(value, distance to the nearest sample in µs), None when empty."""
        if not self.t_us:
            return None
        k = bisect.bisect_right(self.t_us, t_us)
        if k == 0:
            return self.v[0], self.t_us[0] - t_us
        if k == len(self.t_us):
            return self.v[-1], t_us - self.t_us[-1]
        t0, t1 = self.t_us[k - 1], self.t_us[k]
        a = (t_us - t0) / (t1 - t0)
        return (1 - a) * self.v[k - 1] + a * self.v[k], 0

    def span_at(self, t_us: int) -> int:
        """The time between the samples `at` interpolates t between (µs), 0 outside them."""
        k = bisect.bisect_right(self.t_us, t_us)
        if k == 0 or k == len(self.t_us):
            return 0
        return self.t_us[k] - self.t_us[k - 1]


#: Body rates beyond this (2000°/s, the full scale of the gyros autopilots carry) are a corrupt
#: packet's: the sample's angles are used without them.
MAX_BODY_RATE_RAD_S = 35.0

#: A velocity (vn, ve, vd) beyond this (540 km/h) is a corrupt field's: the fix is used without
#: it.  Raw GPS velocities are not checked against the fixes, and one of 1e308 m/s overflowed
#: the filter's state into NaN for good.
MAX_SPEED_M_S = 150.0

#: Attitude angles beyond this are a corrupt packet's (ATTITUDE's are within ±π, a yaw in
#: [0, 2π) is allowed): a yaw of 1e10 rad was taken as a valid heading, a roll of 1e300 as a
#: 125° tilt.
MAX_ANGLE_RAD = 2.0 * math.pi


def _qmul(a: tuple, b: tuple) -> tuple[float, float, float, float]:
    """Hamilton product of (x, y, z, w) quaternions, a·b (scipy's order: `a * b`), in plain floats:
    the gyro fit composes 50-100 small turns per frame, where Rotation objects cost ~10 µs each."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def _qmul_arrays(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`_qmul` over (n, 4) arrays (or one side a single (4,) quaternion)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _qexp(v: tuple[float, float, float]) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of rotation vector v (rad)."""
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        return (0.5 * v[0], 0.5 * v[1], 0.5 * v[2], 1.0)
    f = math.sin(0.5 * angle) / angle
    return (f * v[0], f * v[1], f * v[2], math.cos(0.5 * angle))


def _qlog(q: tuple) -> tuple[float, float, float]:
    """The rotation vector of unit quaternion q (x, y, z, w), the short way round."""
    x, y, z, w = q
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    f = 2.0 * math.atan2(n, w) / n
    return (f * x, f * y, f * z)


def _slerp(q0, q1, s: float) -> np.ndarray:
    """Spherical linear interpolation from q0 (s = 0) to q1 (s = 1), the short way round: what
    scipy's Slerp gives, without its ~0.1 ms of set-up per call."""
    a = tuple(float(v) for v in q0)
    rel = _qmul((-a[0], -a[1], -a[2], a[3]), tuple(float(v) for v in q1))
    v = _qlog(rel)
    return np.array(_qmul(a, _qexp((s * v[0], s * v[1], s * v[2]))))


def _kind(event: TelemetryEvent) -> str:
    """What a sample is, for the issues: its stream's name."""
    if isinstance(event, PositionSample):
        return event.source
    return {AttitudeSample: "attitude", RangeSample: "range", AltitudeSample: "altitude",
            HomeSample: "home", ClockSample: "clock"}.get(type(event), type(event).__name__)


class TelemetrySync:
    """Owns the telemetry buffers; ``add`` events, ask ``pose_at`` capture times."""

    def __init__(self, config: SyncConfig = SyncConfig(), *,
                 clock: ClockMapper | OfflineClockMap | None = None) -> None:
        """`clock`: the autopilot -> companion mapping to stamp samples with (default: a fresh
        online :class:`ClockMapper`; post-flight, :func:`post_flight_clock` of the whole log)."""
        self.config = config
        self.clock = clock if clock is not None else ClockMapper(config.timebase)
        self._att_t: list[int] = []
        self._att_q: list[np.ndarray] = []
        self._att_w: list[tuple[float, float, float] | None] = []  # body rates, where sent
        self._filters = {
            "fused": _KinematicFilter(config.fused_sigma_m, config.velocity_sigma_m_s,
                                     config.accel_sigma_m_s2, config.gate_sigma,
                                     config.gate_reset_fixes, config.gate_reset_us),
            "gps": _KinematicFilter(config.gps_sigma_m, 1e3, config.accel_sigma_m_s2,
                                   config.gate_sigma, config.gate_reset_fixes, config.gate_reset_us),
        }
        self._heights = {"relative": _Series(), "range": _Series(), "altitude": _Series(),
                         "gps_altitude": _Series()}
        # A height step (a rangefinder over a roof, an EKF altitude reset) is the height the
        # camera has: beyond the gate the filter restarts on the new value at once, where a
        # constant-velocity filter would overshoot (12 -> 6 m: down to 4.8 m, a second to settle).
        # An altitude (not the rangefinder's range, which steps over a roof) that jumps faster than
        # a multirotor climbs is held as a glitch until the next sample confirms it: restarted on
        # at once, one corrupt sample (3 m or 120 m amid 12 m) lost the track with no reason given.
        self._height_filters = {
            name: _KinematicFilter(sigma, config.vertical_velocity_sigma_m_s,
                                   config.accel_sigma_m_s2, gate_sigma=config.height_gate_sigma,
                                   gate_reset_fixes=1, gate_reset_us=0, dims=1,
                                   max_speed_m_s=None if name == "range" else config.max_climb_m_s,
                                   jump_margin_m=config.height_jump_margin_m)
            for name, sigma in (("relative", config.height_sigma_m), ("range", config.height_sigma_m),
                                ("altitude", config.height_sigma_m), ("gps_altitude", config.gps_sigma_m))
        }
        self._origin: tuple[float, float, float] | None = None
        self._home_alt_m: float | None = None
        self._takeoff_alt_m: float | None = None
        self._takeoff_gps_alt_m: float | None = None
        self._climbs: list[tuple[int, float]] = []  # (t_us, climb m/s) of the last ~2 s, checked
        # (t_us, north_m, east_m, reported (vn, ve) or None) of the fused fixes the filter took, last ~2 s
        self._fused_track: list[tuple[int, float, float, tuple[float, float] | None]] = []
        self.counts = {"attitude": 0, "fused": 0, "gps": 0, "range": 0, "altitude": 0,
                       "home": 0, "clock": 0, "rejected": 0, "climb_rejected": 0,
                       "velocity_rejected": 0, "rates_rejected": 0, "future_rejected": 0,
                       "height_rejected": 0, "clock_held": 0}
        # the latest receive time of the telemetry taken: the reference of the far-ahead gate and
        # of the trim horizon, which a sample refused as far ahead does not move
        self._latest_t_us = 0
        self._ahead_held_us: int | None = None  # receive time of the last sample refused as far ahead
        # (reference time, how far ahead in µs, what) of each sample refused as far ahead
        self._future_rejections: list[tuple[int, int, str]] = []
        self._trimmed_to_us = 0  # the horizon of the last trim
        # receive-time references of the samples whose autopilot time the clock mapper held and
        # the next pair did not confirm (an outlier, dropped), unless said as far ahead already
        self._clock_outliers: list[int] = []
        self._held_said = False  # the sample held now was said as stamped far ahead

    # -------------------------------------------------------------------------------- input

    def _stamp(self, recv_us: int, boot_us: int | None, kind: str) -> int | None:
        """The sample's companion time; None when its autopilot time is held by the clock
        mapper (a reboot or a companion-clock step back the next pair must confirm): the sample
        is refused, and said when on the mapping it would have had it lies far ahead (a corrupt
        autopilot time, which the next pair then does not confirm)."""
        if boot_us is None:
            return recv_us
        if not self._observe(recv_us, boot_us):
            self.counts["clock_held"] += 1
            self._held_said = self.clock.ready and self._stamped_far_ahead(
                self.clock.to_companion(boot_us), recv_us, kind)
            return None
        return self.clock.to_companion(boot_us)

    def _observe(self, recv_us: int, boot_us: int) -> bool:
        """Feed the clock mapper one pair (False: it holds it) and carry a companion-clock step
        it detects into the buffers."""
        before, outliers = self.clock.companion_steps_us, getattr(self.clock, "outliers", 0)
        taken = self.clock.observe(recv_us, boot_us)
        step = self.clock.companion_steps_us - before
        if step:
            self._shift_times(step)
        if getattr(self.clock, "outliers", 0) > outliers and not self._held_said:
            self._clock_outliers.append(max(recv_us, self._latest_t_us))  # in order: receive times
        return taken

    def _shift_times(self, step_us: int) -> None:
        """The companion clock jumped by `step_us`: move what is buffered onto the new time line
        (frames are stamped on the same, stepped clock)."""
        self._att_t = [t + step_us for t in self._att_t]
        for series in self._heights.values():
            series.t_us = [t + step_us for t in series.t_us]
        for f in (*self._filters.values(), *self._height_filters.values()):
            f.t_us = [t + step_us for t in f.t_us]
            f.rejections = [(t + step_us, jump) for t, jump in f.rejections]
            if f.held is not None:
                f.held = (f.held[0] + step_us, *f.held[1:])
            if f._rejected_since_us is not None:
                f._rejected_since_us += step_us
        self._climbs = [(t + step_us, c) for t, c in self._climbs]
        self._fused_track = [(t + step_us, n, e, v) for t, n, e, v in self._fused_track]
        self._future_rejections = [(t + step_us, ahead, kind) for t, ahead, kind in self._future_rejections]
        self._clock_outliers = [t + step_us for t in self._clock_outliers]
        if step_us < 0:
            # Receive times too: after a step back the latest one was on the old line, and the
            # trim's horizon (latest − history) stayed there until the clock caught up — nothing
            # was trimmed meanwhile (a 10 min step: the attitude buffer 221 s long after 210 s).
            # After a step forward the samples that revealed it have already moved them.
            self._latest_t_us += step_us
            self._trimmed_to_us += step_us
            if self._ahead_held_us is not None:
                self._ahead_held_us += step_us

    def clock_step_from(self, event: TelemetryEvent) -> int | None:
        """If adding `event` would detect a companion-clock step, the autopilot time from which
        the telemetry is on the stepped clock (``ClockMapper.step_from``); else None."""
        boot_us = getattr(event, "boot_us", None)
        return None if boot_us is None else self.clock.step_from(event.recv_us, boot_us)

    @property
    def origin(self) -> tuple[float, float, float] | None:
        """(lat_deg, lon_deg, alt_m) of the local NED origin once known."""
        return self._origin

    def add(self, event: TelemetryEvent) -> None:
        """Take one sample.  Never raises for a well-typed sample, whatever its values: what is
        not finite, beyond physics, or stamped far ahead of the rest is refused and counted
        (``counts``), and said in the issues of the poses after it where it matters."""
        recv_us = getattr(event, "recv_us", 0)
        if self._received_far_ahead(recv_us, _kind(event)):
            return
        taken = True  # False: refused as stamped far ahead, which must not move the time line
        if isinstance(event, AttitudeSample):
            taken = self._add_attitude(event)
        elif isinstance(event, PositionSample):
            taken = self._add_position(event)
        elif isinstance(event, RangeSample):
            if math.isfinite(event.distance_m) and event.distance_m > 0:
                t = self._stamp(event.recv_us, event.boot_us, "range")
                taken = t is not None and not self._stamped_far_ahead(t, event.recv_us, "range")
                if taken:
                    self._add_height("range", t, event.distance_m)
                    self.counts["range"] += 1
            else:
                self.counts["rejected"] += 1
        elif isinstance(event, AltitudeSample):
            if not math.isfinite(event.alt_m):
                self.counts["rejected"] += 1
                return
            t = self._stamp(event.recv_us, event.boot_us, "altitude")
            taken = t is not None and not self._stamped_far_ahead(t, event.recv_us, "altitude")
            if taken:
                if self._takeoff_alt_m is None and abs(event.alt_m) <= self.config.max_height_m:
                    self._takeoff_alt_m = event.alt_m
                self._add_height("altitude", t, event.alt_m)
                self.counts["altitude"] += 1
        elif isinstance(event, HomeSample):
            if not (abs(event.lat_deg) <= 90.0 and abs(event.lon_deg) <= 180.0
                    and abs(event.alt_m) <= self.config.max_height_m):  # NaN fails too
                self.counts["rejected"] += 1
                return
            self.counts["home"] += 1
            self._home_alt_m = event.alt_m
            if self._origin is None:
                self._origin = (event.lat_deg, event.lon_deg, event.alt_m)
        elif isinstance(event, ClockSample):
            self.counts["clock"] += 1
            if not self._observe(event.recv_us, event.boot_us):
                self._held_said = True  # a clock pair carries no sample: none dropped to say
        if taken:
            self._latest_t_us = max(self._latest_t_us, recv_us)
        self._trim()

    def _received_far_ahead(self, recv_us: int, kind: str) -> bool:
        """Whether a sample received more than ``max_ahead_us`` after all the telemetry before it
        is refused: a corrupt receive time (a tlog's stamp, an adapter's) froze the position
        (every fix after it out of order).  A jump that the next sample confirms (received within
        the same bound of it) is taken: a link back after a gap, the companion clock stepped
        forward; one sample is lost there."""
        limit = self.config.max_ahead_us
        if self._latest_t_us == 0 or recv_us <= self._latest_t_us + limit:
            self._ahead_held_us = None
            return False
        held, self._ahead_held_us = self._ahead_held_us, recv_us
        if held is not None and abs(recv_us - held) <= limit:
            self._ahead_held_us = None
            return False
        self._refuse_future(self._latest_t_us, recv_us - self._latest_t_us, kind)
        return True

    def _stamped_far_ahead(self, t_us: int, recv_us: int, kind: str) -> bool:
        """Whether a sample whose autopilot time maps more than ``max_ahead_us`` after its own
        receipt (and after all the telemetry before it) is refused: a capture cannot follow its
        receipt, so the boot time is corrupt; no confirmation (the clock mapper has seen the pair
        and resets on a real jump of the autopilot's clock)."""
        ref_us = max(recv_us, self._latest_t_us)
        if t_us <= ref_us + self.config.max_ahead_us:
            return False
        self._refuse_future(ref_us, t_us - ref_us, kind)
        return True

    def _refuse_future(self, ref_us: int, ahead_us: int, kind: str) -> None:
        self.counts["future_rejected"] += 1
        bisect.insort(self._future_rejections, (ref_us, ahead_us, kind))

    def _add_attitude(self, s: AttitudeSample) -> bool:
        if not all(abs(v) <= MAX_ANGLE_RAD for v in (s.roll_rad, s.pitch_rad, s.yaw_rad)):  # NaN fails
            self.counts["rejected"] += 1
            return True
        t = self._stamp(s.recv_us, s.boot_us, "attitude")
        if t is None or self._stamped_far_ahead(t, s.recv_us, "attitude"):
            return False
        q = Rotation.from_euler("ZYX", [s.yaw_rad, s.pitch_rad, s.roll_rad]).as_quat()
        k = bisect.bisect_right(self._att_t, t)
        if k > 0 and self._att_t[k - 1] == t:
            return True  # duplicate packet
        self._att_t.insert(k, t)
        self._att_q.insert(k, q)
        w = s.body_rates_rad_s
        if w is not None and not all(abs(v) <= MAX_BODY_RATE_RAD_S for v in w):  # NaN fails too
            w = None
            self.counts["rates_rejected"] += 1
        self._att_w.insert(k, w)
        self.counts["attitude"] += 1
        return True

    def _add_position(self, s: PositionSample) -> bool:
        # an altitude beyond physics is refused as a height (`_add_height`, named), but the
        # first fix's sets the origin's, from which the north/east offsets are taken
        sane_alt = abs(s.alt_m) <= self.config.max_height_m  # NaN fails too
        if not s.is_fix(self.config.min_fix_type) or not (
                math.isfinite(s.alt_m) and (sane_alt or self._origin is not None)):
            self.counts["rejected"] += 1
            return True
        t = self._stamp(s.recv_us, s.boot_us, s.source)
        if t is None or self._stamped_far_ahead(t, s.recv_us, s.source):
            return False
        if self._origin is None:
            self._origin = (s.lat_deg, s.lon_deg, s.alt_m)
        lat0, lon0, alt0 = self._origin
        north_m, east_m, _ = pymap3d.geodetic2ned(s.lat_deg, s.lon_deg, alt0, lat0, lon0, alt0)
        vel = None
        if s.vn_m_s is not None and s.ve_m_s is not None:
            if abs(s.vn_m_s) <= MAX_SPEED_M_S and abs(s.ve_m_s) <= MAX_SPEED_M_S:  # NaN fails too
                vel = (s.vn_m_s, s.ve_m_s)
            elif math.isfinite(s.vn_m_s) and math.isfinite(s.ve_m_s):
                self.counts["velocity_rejected"] += 1
        north_m, east_m = float(north_m), float(east_m)
        reported = vel
        if s.source == "fused" and vel is not None and not self._velocity_agrees(t, north_m, east_m, vel):
            self.counts["velocity_rejected"] += 1
            vel = None
        position_filter = self._filters[s.source]
        position_filter.add(t, (north_m, east_m), vel, s.h_acc_m)
        if s.source == "fused" and position_filter.t_us and position_filter.t_us[-1] == t:
            if position_filter.restarts[-1]:
                self._fused_track.clear()  # a real jump: what came before no longer compares
            self._fused_track.append((t, north_m, east_m, reported))
        self.counts[s.source] += 1
        if s.source == "fused" and s.relative_alt_m is not None and math.isfinite(s.relative_alt_m):
            climb = None if s.vd_m_s is None or not math.isfinite(s.vd_m_s) else -s.vd_m_s
            if climb is not None and abs(climb) > MAX_SPEED_M_S:
                self.counts["climb_rejected"] += 1
                climb = None
            if abs(s.relative_alt_m) > self.config.max_height_m:
                climb = None  # refused with the height (`_add_height`): nothing to check it by
            if climb is not None and not self._climb_agrees(t, s.relative_alt_m, climb):
                self.counts["climb_rejected"] += 1
                climb = None
            self._add_height("relative", t, s.relative_alt_m, climb)
        if s.source == "gps":
            if self._takeoff_gps_alt_m is None and sane_alt:
                self._takeoff_gps_alt_m = s.alt_m
            self._add_height("gps_altitude", t, s.alt_m)
        return True

    def _velocity_agrees(self, t_us: int, north_m: float, east_m: float,
                         vel: tuple[float, float]) -> bool:
        """Whether the horizontal velocities reported over the last 1-2 s (``velocity_check_us``)
        match what the fused positions did over the same time, as `_climb_agrees` checks vz.

        Why: the filter trusts a velocity to 0.3 m/s, so a wrong one drags the positions after
        it: an autopilot or a bridge that sends zeros in GLOBAL_POSITION_INT's vx/vy put a 5 m/s
        transit 2 m (median) and up to 4.2 m behind its own fixes, where the fixes alone are
        exact.  Over the window the velocities' time average (trapezoids) and the positions'
        difference quotient agree whatever the acceleration.  Over less than half the window
        (the first second, or after a restart) the fixes' own noise is allowed for on top (√2·σ
        over the span: a velocity set aside costs little), and the first fix's velocity, with
        nothing to check it against, is set aside: a reversed one believed there pulled the
        filter so far that the gate then refused every fix for 2 s (12 m off).  Only fixes the
        filter took count (a glitch it rejected, or a restart's jump, would make the positions
        disagree).
        """
        window = self.config.velocity_check_us
        track = self._fused_track
        while track and track[0][0] < t_us - window:
            track.pop(0)
        if not track:
            # nothing to compare with: the filter starts from the fix alone (a wrong velocity
            # believed here sets the state's at once, and the gate then refuses the fixes after)
            return False
        if t_us == track[0][0]:
            return True
        t0, n0, e0, _ = track[0]
        span_s = (t_us - t0) * 1e-6
        implied = ((north_m - n0) / span_s, (east_m - e0) / span_s)
        points = [(t, v) for t, _, _, v in track] + [(t_us, vel)]
        if all(v is not None for _, v in points):
            mean = [0.0, 0.0]
            for (ta, va), (tb, vb) in zip(points, points[1:]):
                w = (tb - ta) * 1e-6 / span_s / 2
                mean[0] += w * (va[0] + vb[0])
                mean[1] += w * (va[1] + vb[1])
        else:  # some fixes came without one: the plain mean of those that have it
            given = [v for _, v in points[1:] if v is not None]
            mean = [sum(v[0] for v in given) / len(given), sum(v[1] for v in given) / len(given)]
        off = math.hypot(mean[0] - implied[0], mean[1] - implied[1])
        allowed = 0.5 + 0.2 * math.hypot(*implied)
        if t_us - t0 < window // 2:
            allowed += math.sqrt(2.0) * self.config.fused_sigma_m / span_s
        return off <= allowed

    def _climb_agrees(self, t_us: int, height_m: float, climb_m_s: float) -> bool:
        """Whether the climb rates reported over the last 1-2 s (``climb_check_us``) match what
        the heights did over the same time.

        Why: the filter trusts a vertical velocity to 0.1 m/s, so a wrong one (a zero or a flipped
        sign from an autopilot that fills vz differently) would make it worse than the heights
        alone (0.3-0.4 m off in a 2 m/s climb, against 0.12 m for the latest sample held).  Over a
        window the mean climb rate and the heights' difference quotient agree whatever the
        acceleration; until half the window of both is in, the heights go alone.
        """
        climbs = self._climbs
        climbs.append((t_us, climb_m_s))
        while climbs and climbs[0][0] < t_us - self.config.climb_check_us:
            climbs.pop(0)
        heights = self._heights["relative"]
        k = bisect.bisect_left(heights.t_us, climbs[0][0])
        if k >= len(heights.t_us) or t_us - heights.t_us[k] < self.config.climb_check_us // 2:
            return False
        span_s = (t_us - heights.t_us[k]) * 1e-6
        implied = (height_m - heights.v[k]) / span_s
        used = [c for tc, c in climbs if tc > heights.t_us[k]]
        measured = sum(used) / len(used)
        return abs(measured - implied) <= 0.3 + 0.2 * abs(implied)

    def _add_height(self, source: str, t_us: int, value_m: float,
                    climb_m_s: float | None = None) -> None:
        """One height sample into its source's filter and, where the filter takes it (not a
        glitch; a held one once confirmed), its raw series.  Beyond ±``max_height_m`` it is
        refused outright and named as a glitch (1e9 m amid 12 m was taken as the height)."""
        height_filter = self._height_filters[source]
        if not abs(value_m) <= self.config.max_height_m:
            self.counts["height_rejected"] += 1
            last_m = float(height_filter.xs[-1][0]) if height_filter.xs else 0.0
            height_filter.refuse(t_us, abs(value_m - last_m))
            return
        for t_i, (v_i,) in height_filter.add(t_us, (value_m,),
                                             None if climb_m_s is None else (climb_m_s,), None):
            self._heights[source].add(t_i, v_i)

    def _trim(self) -> None:
        """Drop what is older than ``history_s`` before the latest telemetry, each buffer by its
        own times: the attitude buffer's length used to decide for all, so with no attitude
        stream the fixes and heights grew without bound.  Once per second of telemetry, so that
        an add does not shift every list."""
        if self.config.smooth:
            return  # post-flight: keep the whole flight for the smoother
        horizon = self._latest_t_us - int(self.config.history_s * 1e6)
        if horizon <= 0 or horizon - self._trimmed_to_us < 1_000_000:
            return
        self._trimmed_to_us = horizon
        k = bisect.bisect_left(self._att_t, horizon)
        if k > 1:
            del self._att_t[: k - 1], self._att_q[: k - 1], self._att_w[: k - 1]
        for f in self._filters.values():
            f.trim_before(horizon)
        for series in (*self._heights.values(), *self._height_filters.values()):
            series.trim_before(horizon)
        del self._future_rejections[: bisect.bisect_left(self._future_rejections, (horizon,))]
        del self._clock_outliers[: bisect.bisect_left(self._clock_outliers, horizon)]

    # ------------------------------------------------------------------------------- queries

    def attitude_at(self, t_us: int) -> tuple[tuple[float, float, float] | None, list[str]]:
        """(roll, pitch, yaw) at t and the issues found."""
        issues: list[str] = []
        if not self._att_t:
            return None, ["no attitude"]
        k = bisect.bisect_right(self._att_t, t_us)
        if k == 0:
            gap = self._att_t[0] - t_us
            if gap > self.config.stale_attitude_us:
                return None, [f"no attitude before frame ({gap / 1000:.0f} ms)"]
            q = self._att_q[0]
        elif self.config.attitude == "latest" or k == len(self._att_t):
            q = self._att_q[k - 1]
            age = t_us - self._att_t[k - 1]
            if age > self.config.stale_attitude_us:
                issues.append(f"stale attitude ({age / 1000:.0f} ms)")
            elif self.config.attitude == "fit":
                # the sample after t has not arrived yet: the line through the recent samples
                # extrapolates a few ms far better than one noisy sample held
                q = self._local_fit(t_us, q, k)
        else:
            t0, t1 = self._att_t[k - 1], self._att_t[k]
            if t1 - t0 > 2 * self.config.stale_attitude_us:
                issues.append(f"attitude gap ({(t1 - t0) / 1000:.0f} ms)")
            q = _slerp(self._att_q[k - 1], self._att_q[k], (t_us - t0) / (t1 - t0))
            if self.config.attitude == "fit":
                q = self._local_fit(t_us, q, k)
        yaw, pitch, roll = Rotation.from_quat(q).as_euler("ZYX")
        return (float(roll), float(pitch), float(yaw)), issues

    def _local_fit(self, t_us: int, q_ref: np.ndarray, k: int) -> np.ndarray:
        """Least-squares polynomial through the attitude samples within ±attitude_fit_us of t.

        Attitude samples carry independent sensor noise (~0.25° at 100 Hz); a frame-to-frame
        ego-motion from two single samples inherits √2 of it (several pixels at 10 m).  Fitting a
        line on the rotation vectors relative to the slerped estimate averages the noise down while
        following a steady turn exactly.  Live the window ends a few ms after t and the line
        extrapolates; where it spans both sides of t (post-flight) a quadratic
        (``attitude_fit_order_two_sided``) also follows a turn that speeds up or reverses, which
        the line, centred on t, misses by a third of the turn's quadratic term at the window's edge.

        With the samples' body rates (``attitude_rates``, ATTITUDE's rollspeed/pitchspeed/yawspeed)
        the turn between the samples is the rates' instead of a polynomial's: where the window holds
        enough samples for the polynomial, `_gyro_fit`; where it does not (a ground station's tlog
        carries ATTITUDE at 2-4 Hz), `_rate_hermite` between the samples around t (`k` is the
        index of the first sample after t).
        """
        cfg = self.config
        w = cfg.attitude_fit_us
        lo = bisect.bisect_left(self._att_t, t_us - w)
        hi = bisect.bisect_right(self._att_t, t_us + w)
        order = cfg.attitude_fit_order
        if (hi - lo >= 2 * (cfg.attitude_fit_order_two_sided + 1)
                and self._att_t[hi - 1] - t_us >= w // 2 and t_us - self._att_t[lo] >= w // 2):
            order = cfg.attitude_fit_order_two_sided
        if cfg.attitude_rates:
            if hi - lo < 2 * (cfg.attitude_fit_order + 1):
                return self._rate_hermite(t_us, k, q_ref)
            g_lo, g_hi = self._gyro_window(t_us)
            if g_hi - g_lo >= hi - lo and all(r is not None for r in self._att_w[g_lo:g_hi]):
                return self._gyro_fit(t_us, g_lo, g_hi)
        if hi - lo < 2 * (order + 1):
            return q_ref
        ref = Rotation.from_quat(q_ref)
        rel = (ref.inv() * Rotation.from_quat(np.array(self._att_q[lo:hi]))).as_rotvec()
        dt = (np.array(self._att_t[lo:hi], dtype=float) - t_us) * 1e-6
        design = np.vander(dt, order + 1, increasing=True)
        coef, *_ = np.linalg.lstsq(design, rel, rcond=None)
        return (ref * Rotation.from_rotvec(coef[0])).as_quat()

    def _gyro_window(self, t_us: int) -> tuple[int, int]:
        """The samples within ±attitude_gyro_fit_us of t that the rates join to the one nearest t
        without a gap over half the stale limit: a trapezoid across a dropped stretch of
        telemetry would carry the samples beyond it off."""
        cfg = self.config
        t_att, max_gap = self._att_t, cfg.stale_attitude_us // 2
        start, end = t_us - cfg.attitude_gyro_fit_us, t_us + cfg.attitude_gyro_fit_us
        lo = max(0, bisect.bisect_right(t_att, t_us) - 1)
        if lo + 1 < len(t_att) and t_att[lo + 1] - t_us < t_us - t_att[lo]:
            lo += 1
        hi = lo + 1
        while lo > 0 and t_att[lo - 1] >= start and t_att[lo] - t_att[lo - 1] <= max_gap:
            lo -= 1
        while hi < len(t_att) and t_att[hi] <= end and t_att[hi] - t_att[hi - 1] <= max_gap:
            hi += 1
        return lo, hi

    def _gyro_fit(self, t_us: int, lo: int, hi: int) -> np.ndarray:
        """The attitude at t from samples lo..hi-1 and their body rates: each sample, carried to t
        along the rates' turn, is one estimate of the attitude at t; their mean in the tangent
        space is the answer.

        Why: a frame's ego-motion is the turn between two capture times, and the difference of two
        polynomial fits carries both fits' noise (ATTITUDE's angles hold independent noise per
        sample; live the line's value at its end is the noisiest), where the gyro's turn over an
        eighth of a second is ten times finer (in the simulator 0.5°/s of rate noise at 100 Hz
        against 0.25° of angle noise).  The mean needs no order: the rates follow a turn that
        speeds up or reverses, on either side of t.  Assumes the rates are bias-corrected, as
        ArduPilot's and PX4's ATTITUDE rates are (the EKF's gyro bias removed).
        """
        ts = self._att_t[lo:hi]
        rates = self._att_w[lo:hi]
        # G[i]: the body at sample i relative to the body at the window's first sample, by the
        # trapezoid of the rates (x, y, z, w quaternions, composed on the body side)
        g = [(0.0, 0.0, 0.0, 1.0)]
        for i in range(1, len(ts)):
            dt_s = (ts[i] - ts[i - 1]) * 1e-6
            w0, w1 = rates[i - 1], rates[i]
            g.append(_qmul(g[-1], _qexp((0.5 * (w0[0] + w1[0]) * dt_s, 0.5 * (w0[1] + w1[1]) * dt_s,
                                         0.5 * (w0[2] + w1[2]) * dt_s))))
        # the body at t relative to the first sample's, the same way from the sample before t
        j = max(0, min(bisect.bisect_right(ts, t_us) - 1, len(ts) - 1))
        dt_s = (t_us - ts[j]) * 1e-6
        w_j = rates[j]
        if j + 1 < len(ts) and dt_s > 0.0:
            f = (t_us - ts[j]) / (ts[j + 1] - ts[j])
            w_t = tuple(a + f * (b - a) for a, b in zip(w_j, rates[j + 1]))
            w_j = tuple(0.5 * (a + b) for a, b in zip(w_j, w_t))
        g_t = _qmul(g[j], _qexp((w_j[0] * dt_s, w_j[1] * dt_s, w_j[2] * dt_s)))
        # each sample's estimate of the attitude at t: q_i · G_i⁻¹ · G(t), as numpy quaternion
        # arithmetic (scipy's Rotation costs ~25 µs an operation, more than the whole fit)
        conj = np.array([-1.0, -1.0, -1.0, 1.0])
        est = _qmul_arrays(_qmul_arrays(np.array(self._att_q[lo:hi]), np.array(g) * conj),
                           np.array(g_t))
        ref = est[len(ts) // 2]
        rel = _qmul_arrays(ref * conj, est)
        rel *= np.where(rel[:, 3:] < 0.0, -1.0, 1.0)  # the short way round
        half = np.arctan2(np.linalg.norm(rel[:, :3], axis=1), rel[:, 3])
        scale = np.where(half > 1e-12, 2.0 * half / np.maximum(np.sin(half), 1e-300), 2.0)
        vec = rel[:, :3] * scale[:, None]
        # A sample stamped tens of ms off (a ground station's backlog draining, post-flight) is
        # carried along the rates from the wrong time: its estimate is off by the turn rate times
        # that error (80 mrad at 2 rad/s and 40 ms, against 4 mrad of angle noise), so estimates
        # beyond 4 robust standard deviations of the median are left out of the mean.
        dev = np.abs(vec - np.median(vec, axis=0)).max(axis=1)
        keep = dev <= max(4.0 * 1.4826 * float(np.median(dev)), 1e-6)
        mean = vec[keep].mean(axis=0)
        return np.array(_qmul(tuple(ref), _qexp((mean[0], mean[1], mean[2]))))

    def _rate_hermite(self, t_us: int, k: int, q_ref: np.ndarray) -> np.ndarray:
        """Between two sparse samples the cubic on the rotation group that leaves each at its
        body rate (Kim, Kim & Shin 1995, the Bézier form: control rotations q0·exp(ω0·h/3) and
        q1·exp(−ω1·h/3), evaluated by De Casteljau's slerps); after the last sample (live, within
        the stale limit) that sample turned at its rates.  `q_ref` (the slerp or the sample held)
        where a sample lacks its rates.

        Why: a ground station's tlog has ATTITUDE at 2-4 Hz, and a slerp across 300-500 ms cuts
        every turn short.  Measured on the real logs, each interior sample predicted from the
        two around it (600 ms apart) on cuav-2018-08-05: RMS error roll / pitch / yaw 34 / 10 /
        11 mrad by slerp, 27 / 7 / 4 mrad by this cubic (602 samples).
        """
        n = len(self._att_t)
        if k == n:
            w = self._att_w[n - 1]
            if w is None:
                return q_ref
            dt_s = (t_us - self._att_t[n - 1]) * 1e-6
            return np.array(_qmul(tuple(self._att_q[n - 1]),
                                  _qexp((w[0] * dt_s, w[1] * dt_s, w[2] * dt_s))))
        if k == 0 or self._att_w[k - 1] is None or self._att_w[k] is None:
            return q_ref
        w0, w1 = self._att_w[k - 1], self._att_w[k]
        t0, t1 = self._att_t[k - 1], self._att_t[k]
        third_s, s = (t1 - t0) * 1e-6 / 3.0, (t_us - t0) / (t1 - t0)
        q0, q1 = tuple(self._att_q[k - 1]), tuple(self._att_q[k])
        points = [q0, _qmul(q0, _qexp((w0[0] * third_s, w0[1] * third_s, w0[2] * third_s))),
                  _qmul(q1, _qexp((-w1[0] * third_s, -w1[1] * third_s, -w1[2] * third_s))), q1]
        while len(points) > 1:
            points = [tuple(_slerp(a, b, s)) for a, b in zip(points[:-1], points[1:])]
        return np.array(points[0])

    def position_at(self, t_us: int) -> tuple[tuple[float, float] | None, list[str]]:
        """(north, east) at t and the issues found.  A source is fresh where its last fix before
        t is within ``stale_position_us`` and, where t lies between two fixes, those are no
        farther apart: across a longer gap the interpolant is a guess (a cubic between fixes 8 s
        apart overshot to 9 m where the vehicle had stopped at 3 m), said as "position gap".
        Past the last fix the state is extrapolated for at most the stale limit, then held."""
        cfg = self.config
        order = POSITION_SOURCES[cfg.position_source]
        fallback_issue: list[str] = []
        best = None
        for source in order:
            position_filter = self._filters[source]
            found = position_filter.at(t_us, cfg.smooth, cfg.stale_position_us)
            if found is None:
                continue
            pos, age = found
            north, east = float(pos[0]), float(pos[1])
            rej = position_filter.rejection_before(t_us, cfg.stale_position_us)
            if rej is not None:
                fallback_issue.append(f"GPS glitch rejected ({rej[1]:.0f} m jump, {source})")
            span = position_filter.span_at(t_us)
            if age <= cfg.stale_position_us and span <= cfg.stale_position_us:
                if source != order[0] and self._filters[order[0]].t_us:
                    fallback_issue.append(f"position from {source} ({order[0]} stale)")
                return (north, east), fallback_issue
            if best is None:
                why = (f"stale position ({age / 1000:.0f} ms, {source})" if age > cfg.stale_position_us
                       else f"position gap ({span / 1000:.0f} ms, {source})")
                best = (north, east, why)
        if best is None:
            return None, ["no position"]
        return (best[0], best[1]), [best[2]]

    def height_at(self, t_us: int) -> tuple[float | None, list[str]]:
        """Height above take-off at t and the issues found: the first source in DESIGN.md's order
        that is fresh (its sample before t within ``stale_height_us``, and not interpolated across
        a longer gap: "height gap"); a glitch its filter rejected shortly before t is named."""
        height, issues, _ = self._height(t_us)
        return height, issues

    def _height(self, t_us: int) -> tuple[float | None, list[str], str | None]:
        """`height_at` and the name of the source the height came from (None: none)."""
        cfg = self.config
        candidates: list[tuple[str, str, float]] = [("relative", "relative", 0.0), ("range", "range", 0.0)]
        ref = self._home_alt_m if self._home_alt_m is not None else self._takeoff_alt_m
        if ref is not None:
            candidates.append(("altitude", "altitude", ref))
        gps_ref = self._home_alt_m if self._home_alt_m is not None else self._takeoff_gps_alt_m
        if gps_ref is not None:
            candidates.append(("gps altitude", "gps_altitude", gps_ref))
        stale: tuple[float, str, str] | None = None  # (height, why, source) of the first stale one
        glitches: list[str] = []
        for name, key, base in candidates:
            found = self._heights[key].at(t_us)
            if found is None:
                continue
            value, age = found
            span = self._heights[key].span_at(t_us)
            height_filter = self._height_filters[key]
            if cfg.height == "kalman":
                filtered = height_filter.at(t_us, cfg.smooth, cfg.stale_height_us)
                if filtered is not None:  # None: t is before the first sample
                    value, age = float(filtered[0][0]), filtered[1]
                    span = height_filter.span_at(t_us)
            rej = height_filter.rejection_before(t_us, cfg.stale_height_us)
            if rej is not None:
                glitches.append(f"height glitch rejected ({rej[1]:.3g} m jump, {name})")
            if age <= cfg.stale_height_us and span <= cfg.stale_height_us:
                if stale is not None:
                    # another source's datum: a few per cent of scale that must not pass unsaid
                    glitches.append(f"height from {name} ({stale[2]} stale)")
                return value - base, glitches, name
            if stale is None:
                why = (f"stale height ({age / 1000:.0f} ms, {name})" if age > cfg.stale_height_us
                       else f"height gap ({span / 1000:.0f} ms, {name})")
                stale = (value - base, why, name)
        if stale is None:
            return None, glitches + ["no height"], None
        return stale[0], glitches + [stale[1]], stale[2]

    def _future_issues(self, t_us: int) -> list[str]:
        """The samples refused as stamped far ahead within ``stale_position_us`` of t (by the
        time of the telemetry they arrived after), one line per stream."""
        within = self.config.stale_position_us
        lo = bisect.bisect_left(self._future_rejections, (t_us - within,))
        hi = bisect.bisect_right(self._future_rejections, (t_us + within, math.inf))
        latest: dict[str, int] = {}
        for _, ahead_us, kind in self._future_rejections[lo:hi]:
            latest[kind] = ahead_us
        lines = [f"future-stamped {kind} sample rejected ({ahead_us * 1e-6:.3g} s ahead)"
                 for kind, ahead_us in latest.items()]
        off = (bisect.bisect_right(self._clock_outliers, t_us + within)
               - bisect.bisect_left(self._clock_outliers, t_us - within))
        if off:
            lines.append(f"{off} telemetry sample{'s' if off > 1 else ''} with an autopilot time off "
                         "its clock dropped")
        return lines

    def _first_altitude_note(self, source: str | None) -> str:
        """Why a height is low when it is the altitude above the telemetry's first one (`source`,
        what `height_at` took it from): a tlog a ground station began in flight, with no
        HOME_POSITION and no (fresh) relative altitude, has its first altitude taken for the
        take-off's, and every frame said only "too low"."""
        if self._home_alt_m is not None:
            return ""
        ref = {"altitude": self._takeoff_alt_m, "gps altitude": self._takeoff_gps_alt_m}.get(source or "")
        if ref is None:
            return ""
        relative = "stale" if self._heights["relative"].t_us else "none"
        return (f" (above the first {source} in the telemetry, {ref:.0f} m, taken for the "
                f"take-off's: no HOME_POSITION, relative altitude {relative})")

    def pose_at(self, t_us: int) -> PoseEstimate:
        att, issues = self.attitude_at(t_us)
        pos, pos_issues = self.position_at(t_us)
        height, h_issues, height_source = self._height(t_us)
        issues = list(dict.fromkeys(issues + pos_issues + h_issues + self._future_issues(t_us)))
        if height is not None and not height > 0.5:
            issues.append(f"height {height:.1f} m too low for ground geometry"
                          + self._first_altitude_note(height_source))
            height = None
        if att is None or pos is None or height is None:
            return PoseEstimate(None, tuple(issues))
        roll, pitch, yaw = att
        pose = Pose(t_us, pos[0], pos[1], height, roll, pitch, yaw, tuple(issues))
        return PoseEstimate(pose, tuple(issues))
