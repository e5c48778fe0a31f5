"""True vehicle trajectories of the synthetic flights.

Theory of operation
-------------------
A scenario is a smooth path (north, east, height, yaw) in flight time ``t_s`` (seconds, 0 = first
frame), sampled densely (400 Hz) over a margin either side of the flight so telemetry can start
before the first frame.  Roll and pitch follow from the path the way a multirotor flies it: the
thrust must supply the acceleration plus the aerodynamic drag (``a + k·v``) against gravity, so the
body-down axis points along ``(g·e_down − a − k·v)``; a small wobble (sum of 0.5–3 Hz sines) rides on
top.  The dense samples *are* the truth: frames and telemetry both read them through
:meth:`Trajectory.at`, linear interpolation at 400 Hz.

Scenarios (DESIGN.md / issue 2): ``hover`` (station keeping, slow wander), ``hover-yaw`` (±90° yaw
swings within a few seconds, the case where the window correction matters), ``transit`` (forward
flight at 2–4 m/s), ``climb`` (+15 % height), ``log`` (a segment of a real ArduCopter log, see
:func:`from_dataflash`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard.core.types import Pose

GRAVITY_M_S2 = 9.80665
DRAG_PER_S = 0.3  # linear drag of a small multirotor: ~5° of pitch at 3 m/s
RATE_HZ = 400.0


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory:
    """Dense true samples; yaw is unwrapped (continuous) radians, heights above the ground."""

    t_s: np.ndarray
    north_m: np.ndarray
    east_m: np.ndarray
    height_m: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray

    def at(self, t_s: float | np.ndarray) -> dict[str, np.ndarray]:
        """All channels plus NED velocity and body rates, interpolated at ``t_s``."""
        out = {
            name: np.interp(t_s, self.t_s, getattr(self, name))
            for name in ("north_m", "east_m", "height_m", "roll_rad", "pitch_rad", "yaw_rad")
        }
        dt = 1.0 / RATE_HZ
        d = {}
        for name, src in (("vn_m_s", "north_m"), ("ve_m_s", "east_m"), ("vup_m_s", "height_m"),
                          ("roll", "roll_rad"), ("pitch", "pitch_rad"), ("yaw", "yaw_rad")):
            arr = getattr(self, src)
            d[name] = (np.interp(np.asarray(t_s) + dt, self.t_s, arr)
                       - np.interp(np.asarray(t_s) - dt, self.t_s, arr)) / (2 * dt)
        out.update(vn_m_s=d["vn_m_s"], ve_m_s=d["ve_m_s"], vup_m_s=d["vup_m_s"])
        # MAVLink ATTITUDE's rollspeed/pitchspeed/yawspeed are the gyro's body rates (p, q, r
        # about forward, right, down), not the Euler angles' derivatives: the ZYX kinematics
        # p = φ' − ψ'·sinθ, q = θ'·cosφ + ψ'·sinφ·cosθ, r = −θ'·sinφ + ψ'·cosφ·cosθ.  They differ
        # by ψ'·sinφ: 0.04 rad/s while yawing at 2.4 rad/s with 1° of roll.
        phi, theta = out["roll_rad"], out["pitch_rad"]
        out["roll_rate_rad_s"] = d["roll"] - d["yaw"] * np.sin(theta)
        out["pitch_rate_rad_s"] = d["pitch"] * np.cos(phi) + d["yaw"] * np.sin(phi) * np.cos(theta)
        out["yaw_rate_rad_s"] = -d["pitch"] * np.sin(phi) + d["yaw"] * np.cos(phi) * np.cos(theta)
        return out

    def pose(self, t_s: float, t_us: int) -> Pose:
        s = self.at(t_s)
        return Pose(
            t_us=int(t_us),
            north_m=float(s["north_m"]),
            east_m=float(s["east_m"]),
            height_m=float(s["height_m"]),
            roll_rad=float(s["roll_rad"]),
            pitch_rad=float(s["pitch_rad"]),
            yaw_rad=float(s["yaw_rad"]),
        )


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _wobble(t: np.ndarray, rng: np.random.Generator, amp_rad: float) -> np.ndarray:
    freqs = rng.uniform(0.5, 3.0, size=4)
    phases = rng.uniform(0.0, 2 * math.pi, size=4)
    amps = amp_rad * rng.uniform(0.3, 1.0, size=4) / 2.0
    return sum(a * np.sin(2 * math.pi * f * t + p) for a, f, p in zip(amps, freqs, phases))


def _wander(t: np.ndarray, rng: np.random.Generator, amp_m: float) -> np.ndarray:
    freqs = rng.uniform(0.05, 0.3, size=3)
    phases = rng.uniform(0.0, 2 * math.pi, size=3)
    return sum(amp_m / 3 * np.sin(2 * math.pi * f * t + p) for f, p in zip(freqs, phases))


def tilt_from_motion(
    t_s: np.ndarray, north_m: np.ndarray, east_m: np.ndarray, yaw_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch a multirotor needs to fly this path (thrust = acceleration + drag − gravity)."""
    vn, ve = np.gradient(north_m, t_s), np.gradient(east_m, t_s)
    an, ae = np.gradient(vn, t_s), np.gradient(ve, t_s)
    fn, fe = an + DRAG_PER_S * vn, ae + DRAG_PER_S * ve  # horizontal force per mass from thrust
    fwd = fn * np.cos(yaw_rad) + fe * np.sin(yaw_rad)
    right = -fn * np.sin(yaw_rad) + fe * np.cos(yaw_rad)
    pitch = -np.arctan2(fwd, GRAVITY_M_S2)  # nose down to accelerate forward
    roll = np.arctan2(right, np.hypot(GRAVITY_M_S2, fwd))  # right wing down to go right
    return roll, pitch


def scripted(scenario: str, seconds: float, height_m: float, rng: np.random.Generator,
             margin_s: float = 2.0) -> Trajectory:
    """The four scripted scenarios (see the module docstring)."""
    t = np.arange(-margin_s, seconds + margin_s, 1.0 / RATE_HZ)
    yaw0 = rng.uniform(-math.pi, math.pi)
    north = _wander(t, rng, 0.3)
    east = _wander(t, rng, 0.3)
    height = height_m + _wander(t, rng, 0.15)
    yaw = yaw0 + _wander(t, rng, math.radians(3.0))
    if scenario == "hover-yaw":
        # ±90° swings: peak rate 90°·2π/period ≈ 140°/s for a 4 s period.
        period_s = 4.0
        yaw = yaw + math.radians(90.0) * np.sin(2 * math.pi * t / period_s)
    elif scenario == "transit":
        speed = rng.uniform(2.5, 3.5) + 0.4 * np.sin(2 * math.pi * t / 5.0)
        dist = np.cumsum(speed) / RATE_HZ
        dist -= np.interp(0.0, t, dist)
        course = yaw0 + _wander(t, rng, math.radians(5.0))
        north = north + dist * np.cos(course)
        east = east + dist * np.sin(course)
    elif scenario == "climb":
        gain = rng.uniform(0.10, 0.20)
        height = height * (1.0 + gain * _smoothstep(t / seconds))
    elif scenario != "hover":
        raise ValueError(f"not a scripted scenario: {scenario!r}")
    roll, pitch = tilt_from_motion(t, north, east, yaw)
    roll = roll + _wobble(t, rng, math.radians(0.6))
    pitch = pitch + _wobble(t, rng, math.radians(0.6))
    return Trajectory(t, north, east, height, roll, pitch, yaw)


@dataclass(frozen=True, slots=True)
class LogSegment:
    """Where a log trajectory came from (goes into gt/meta.json)."""

    path: str
    start_unix_s: float
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    height_offset_m: float


def from_dataflash(path: Path, start_s: float, seconds: float, height_m: float,
                   margin_s: float = 2.0) -> tuple[Trajectory, LogSegment]:
    """A segment of a real ArduCopter dataflash log as the true trajectory.

    Keeps to GPS Status >= 3 and the airborne window (after the NOT_LANDED event, before any switch
    to ACRO — log171 ends in a flip).  ``start_s`` counts from take-off.  GPS positions (5 Hz) and
    ATT attitude (10 Hz) are interpolated with cubic splines; the height is shifted so the segment's
    mean height is ``height_m`` (the log flies at 2–9 m, below pedestrian-surveillance height).
    """
    import pymap3d
    from pymavlink import DFReader
    from scipy.interpolate import CubicSpline

    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    gps: list[tuple[float, float, float, float]] = []
    att: list[tuple[float, float, float, float]] = []
    takeoff_s: float | None = None
    end_s = math.inf
    try:
        records = _read_records(log)
    finally:
        log.close()
    for m in records:
        ty, ts = m.get_type(), float(m._timestamp)
        if ty == "EV" and m.Id == 28 and takeoff_s is None:  # NOT_LANDED
            takeoff_s = ts
        elif ty == "MODE" and takeoff_s is not None and m.ModeNum == 1:  # ACRO
            end_s = min(end_s, ts)
        elif ty == "GPS" and m.Status >= 3:
            gps.append((ts, m.Lat, m.Lng, m.Alt))
        elif ty == "ATT":
            att.append((ts, m.Roll, m.Pitch, m.Yaw))
    if takeoff_s is None or not gps or not att:
        raise ValueError(f"{path}: no airborne GPS-fixed segment found")
    # The usable span: from take-off (or the first GPS fix and attitude, if later) to ACRO (or
    # the last fix and attitude), less the margin the telemetry needs either side of the frames.
    # Outside it the splines below had nothing to fit ("too many indices" from an empty array)
    # or extrapolated a trajectory nobody flew; before take-off the vehicle stood on the ground.
    span_from_s = max(gps[0][0], att[0][0]) - takeoff_s  # negative: fixed before take-off
    span_to_s = min(end_s, gps[-1][0], att[-1][0]) - takeoff_s
    first_s = max(0.0, span_from_s + margin_s)
    last_s = span_to_s - margin_s - seconds
    if not first_s <= start_s <= last_s:  # also NaN
        span = (f"{path} is airborne with a GPS fix and attitude from {max(span_from_s, 0.0):.1f} "
                f"to {span_to_s:.1f} s after take-off, and the telemetry needs {margin_s:g} s of "
                f"that either side of the frames")
        if last_s < first_s:
            raise ValueError(f"seconds {seconds:g} is too long a flight for the log: {span}")
        # the bounds rounded inwards, so that the numbers shown are accepted
        raise ValueError(f"log_start_s must be in [{math.ceil(first_s * 10) / 10:.1f}, "
                         f"{math.floor(last_s * 10) / 10:.1f}] for a {seconds:g} s flight: {span}; "
                         f"got {start_s}")
    t0 = takeoff_s + start_s
    lo, hi = t0 - margin_s, t0 + seconds + margin_s
    g = np.array([r for r in gps if lo - 1 <= r[0] <= hi + 1])
    a = np.array([r for r in att if lo - 1 <= r[0] <= hi + 1])
    if len(g) < 4 or len(a) < 4:  # a gap in the fix (or the log) inside the usable span
        around = f"{start_s - margin_s - 1:.1f}..{start_s + seconds + margin_s + 1:.1f} s after take-off"
        raise ValueError(f"log_start_s {start_s}: {path} has {len(g)} GPS-fixed positions and "
                         f"{len(a)} attitudes {around}, too few to follow (a cubic spline needs 4 "
                         f"of each): a gap in its GPS fix or attitude")
    home = gps[next(i for i, r in enumerate(gps) if r[0] >= takeoff_s)]
    n, e, d = pymap3d.geodetic2ned(g[:, 1], g[:, 2], g[:, 3], home[1], home[2], home[3])
    t = np.arange(-margin_s, seconds + margin_s, 1.0 / RATE_HZ)
    tg, ta = g[:, 0] - t0, a[:, 0] - t0
    north = CubicSpline(tg, n)(t)
    east = CubicSpline(tg, e)(t)
    up = CubicSpline(tg, -np.asarray(d))(t)
    inside = (t >= 0) & (t <= seconds)
    offset = height_m - float(np.mean(up[inside]))
    height = np.maximum(up + offset, 3.0)
    roll = np.radians(CubicSpline(ta, a[:, 1])(t))
    pitch = np.radians(CubicSpline(ta, a[:, 2])(t))
    yaw = CubicSpline(ta, np.unwrap(np.radians(a[:, 3])))(t)
    seg = LogSegment(str(path), t0, float(home[1]), float(home[2]), float(home[3]), offset)
    return Trajectory(t, north, east, height, roll, pitch, yaw), seg


def _read_records(log) -> list:
    out = []
    while True:
        m = log.recv_match(type=["GPS", "ATT", "EV", "MODE"])
        if m is None:
            return out
        out.append(m)
