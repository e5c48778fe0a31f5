"""Synthetic autopilot telemetry: MAVLink 2 at realistic rates, errors and clocks, as a tlog.

Theory of operation
-------------------
Two clocks.  The companion clock is the truth (Unix µs, ``t_us = t0_unix_us + t_s·1e6``).  The
autopilot's boot clock runs from its own power-on, drifts (``drift_ppm``) and is what the messages
carry::

    boot_us(t_s) = boot_us_at_t0 + t_s·1e6·(1 + drift_ppm·1e-6)

Each stream is scheduled on the *autopilot* clock (ATTITUDE every 10 ms of boot time, …); the
message's time field is the boot time of the true sample instant, its content the truth at that
instant plus the stream's error.  A message leaves the autopilot a little after its sample (GPS
fixes ~40 ms later, the rest ~1 ms) and is received after a latency of 3 ms + an exponential jitter
(mean 1.5 ms) on a serial link that keeps order (a packet cannot arrive before the previous one has
been transferred at 921600 baud).  The tlog stores each packet after its 8-byte big-endian receive
time in companion Unix µs, as MAVProxy/QGroundControl write them.

Errors: ATTITUDE white noise (``attitude_noise_deg``); GPS_RAW_INT a first-order Gauss–Markov
wander (horizontal RMS ``gps_error_m``, τ 20 s) plus 0.15 m white per axis; GLOBAL_POSITION_INT the
autopilot's fused estimate, a smaller wander (horizontal RMS ``fused_error_m``, τ 5 s) with relative_alt from the
baro (σ 0.1 m) and velocities in cm/s; VFR_HUD baro altitude AMSL (σ 0.3 m wander + 0.1 m white).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink2

from .trajectory import Trajectory

BAUD = 921600


@dataclass(frozen=True, slots=True)
class Clock:
    """Companion (truth) and autopilot clocks of one flight."""

    t0_unix_us: int
    boot_us_at_t0: int
    drift_ppm: float

    def companion_us(self, t_s: float) -> int:
        return self.t0_unix_us + int(round(t_s * 1e6))

    def boot_us(self, t_s: float) -> int:
        return self.boot_us_at_t0 + int(round(t_s * 1e6 * (1.0 + self.drift_ppm * 1e-6)))

    def t_s_of_boot_us(self, boot_us: int) -> float:
        return (boot_us - self.boot_us_at_t0) / (1.0 + self.drift_ppm * 1e-6) / 1e6

    @property
    def offset_us_at_t0(self) -> int:
        """companion_us − boot_us at the first frame's nominal time."""
        return self.t0_unix_us - self.boot_us_at_t0


@dataclass(frozen=True, slots=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, slots=True)
class TelemetryErrors:
    attitude_noise_deg: float = 0.25
    gps_error_m: float = 1.5
    fused_error_m: float = 0.3


def _gauss_markov(rng: np.random.Generator, n: int, dt_s: float, sigma: float, tau_s: float) -> np.ndarray:
    phi = math.exp(-dt_s / tau_s)
    out = np.empty(n)
    x = sigma * rng.standard_normal()
    q = sigma * math.sqrt(1.0 - phi * phi)
    for i in range(n):
        out[i] = x
        x = phi * x + q * rng.standard_normal()
    return out


def _schedule(clock: Clock, t_lo_s: float, t_hi_s: float, period_ms: int, rng: np.random.Generator,
              jitter_ms: float = 0.0) -> np.ndarray:
    """True sample instants of a stream that ticks every period_ms of *boot* time."""
    b_lo, b_hi = clock.boot_us(t_lo_s) // 1000, clock.boot_us(t_hi_s) // 1000
    first = (b_lo // period_ms + 1) * period_ms + int(rng.integers(period_ms))
    boot_ms = np.arange(first, b_hi, period_ms, dtype=np.int64)
    if jitter_ms > 0:
        boot_ms = boot_ms + np.round(rng.uniform(-jitter_ms, jitter_ms, boot_ms.size)).astype(np.int64)
    return np.array([clock.t_s_of_boot_us(int(b) * 1000) for b in boot_ms]), boot_ms


def _geodetic(home: Home, north_m, east_m, up_m):
    lat, lon, alt = pymap3d.ned2geodetic(north_m, east_m, -np.asarray(up_m), home.lat_deg, home.lon_deg, home.alt_m)
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def build_packets(
    traj: Trajectory, clock: Clock, home: Home, t_lo_s: float, t_hi_s: float,
    rng: np.random.Generator, errors: TelemetryErrors, gps_only: bool,
) -> list[tuple[int, bytes]]:
    """All packets as (receive time companion µs, MAVLink 2 bytes), in receive order."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out: list[tuple[float, int, object]] = []  # (send t_s, order, message)

    def add(send_s: float, msg) -> None:
        out.append((send_s, len(out), msg))

    # HEARTBEAT and SYSTEM_TIME, 1 Hz.
    ts, boot_ms = _schedule(clock, t_lo_s, t_hi_s, 1000, rng)
    utc_err_us = rng.normal(800.0, 300.0)
    for t, b in zip(ts, boot_ms):
        add(t + 0.001, mav.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            5, mavlink2.MAV_STATE_ACTIVE))
        unix = clock.companion_us(t) + int(round(utc_err_us + rng.normal(0.0, 100.0)))
        add(t + 0.001, mav.system_time_encode(unix, int(b)))

    # HOME_POSITION once, early.
    t_home = t_lo_s + 0.05
    add(t_home, mav.home_position_encode(
        int(round(home.lat_deg * 1e7)), int(round(home.lon_deg * 1e7)), int(round(home.alt_m * 1000)),
        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, clock.boot_us(t_home)))

    # ATTITUDE, 100 Hz.
    ts, boot_ms = _schedule(clock, t_lo_s, t_hi_s, 10, rng, jitter_ms=1.0)
    s = traj.at(ts)
    sd = math.radians(errors.attitude_noise_deg)
    noise = rng.normal(0.0, sd, (3, ts.size))
    rate_noise = rng.normal(0.0, math.radians(0.5), (3, ts.size))
    yaw = (s["yaw_rad"] + noise[2] + math.pi) % (2 * math.pi) - math.pi
    for i, (t, b) in enumerate(zip(ts, boot_ms)):
        add(t + 0.001, mav.attitude_encode(
            int(b), float(s["roll_rad"][i] + noise[0, i]), float(s["pitch_rad"][i] + noise[1, i]),
            float(yaw[i]), float(s["roll_rate_rad_s"][i] + rate_noise[0, i]),
            float(s["pitch_rate_rad_s"][i] + rate_noise[1, i]), float(s["yaw_rate_rad_s"][i] + rate_noise[2, i])))

    # GPS_RAW_INT, 5 Hz: wandering metre-level error.
    ts, boot_ms = _schedule(clock, t_lo_s, t_hi_s, 200, rng)
    s = traj.at(ts)
    n = ts.size
    sd = errors.gps_error_m / math.sqrt(2.0)  # per axis, so gps_error_m is the horizontal RMS
    en = _gauss_markov(rng, n, 0.2, sd, 20.0) + rng.normal(0, 0.15, n)
    ee = _gauss_markov(rng, n, 0.2, sd, 20.0) + rng.normal(0, 0.15, n)
    eu = _gauss_markov(rng, n, 0.2, 1.5 * errors.gps_error_m, 20.0) + rng.normal(0, 0.3, n)
    lat, lon, alt = _geodetic(home, s["north_m"] + en, s["east_m"] + ee, s["height_m"] + eu)
    for i, (t, b) in enumerate(zip(ts, boot_ms)):
        vn, ve = float(s["vn_m_s"][i]), float(s["ve_m_s"][i])
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000
        add(t + 0.040, mav.gps_raw_int_encode(
            int(b) * 1000, 3, int(round(lat[i] * 1e7)), int(round(lon[i] * 1e7)), int(round(alt[i] * 1000)),
            80, 120, int(round(math.hypot(vn, ve) * 100)), cog, 14,
            int(round(alt[i] * 1000)), int(round(errors.gps_error_m * 1000)),
            int(round(2 * errors.gps_error_m * 1000)), 150, 0, 0))

    # GLOBAL_POSITION_INT, 10 Hz: the fused estimate with relative_alt.
    if not gps_only:
        ts, boot_ms = _schedule(clock, t_lo_s, t_hi_s, 100, rng)
        s = traj.at(ts)
        n = ts.size
        sd = errors.fused_error_m / math.sqrt(2.0)
        en = _gauss_markov(rng, n, 0.1, sd, 5.0) + rng.normal(0, 0.03, n)
        ee = _gauss_markov(rng, n, 0.1, sd, 5.0) + rng.normal(0, 0.03, n)
        eh = _gauss_markov(rng, n, 0.1, 0.1, 10.0) + rng.normal(0, 0.03, n)
        rel = s["height_m"] + eh
        lat, lon, alt = _geodetic(home, s["north_m"] + en, s["east_m"] + ee, rel)
        for i, (t, b) in enumerate(zip(ts, boot_ms)):
            hdg = int(round(math.degrees(s["yaw_rad"][i]) * 100)) % 36000
            add(t + 0.002, mav.global_position_int_encode(
                int(b), int(round(lat[i] * 1e7)), int(round(lon[i] * 1e7)), int(round(alt[i] * 1000)),
                int(round(rel[i] * 1000)), int(round(s["vn_m_s"][i] * 100 + rng.normal(0, 5))),
                int(round(s["ve_m_s"][i] * 100 + rng.normal(0, 5))),
                int(round(-s["vup_m_s"][i] * 100 + rng.normal(0, 5))), hdg))

    # VFR_HUD, 5 Hz: baro altitude AMSL.
    ts, _ = _schedule(clock, t_lo_s, t_hi_s, 200, rng)
    s = traj.at(ts)
    n = ts.size
    baro = home.alt_m + s["height_m"] + _gauss_markov(rng, n, 0.2, 0.3, 30.0) + rng.normal(0, 0.1, n)
    for i, t in enumerate(ts):
        gs = float(math.hypot(s["vn_m_s"][i], s["ve_m_s"][i]))
        heading = int(round(math.degrees(s["yaw_rad"][i]))) % 360
        add(t + 0.002, mav.vfr_hud_encode(gs, gs, heading, 45, float(baro[i]), float(s["vup_m_s"][i])))

    out.sort(key=lambda r: (r[0], r[1]))
    packets: list[tuple[int, bytes]] = []
    prev_recv_s = -math.inf
    for send_s, _, msg in out:
        data = msg.pack(mav)
        transfer_s = len(data) * 10.0 / BAUD
        recv_s = max(send_s + 0.003 + rng.exponential(0.0015), prev_recv_s + transfer_s)
        prev_recv_s = recv_s
        packets.append((clock.companion_us(recv_s), data))
    return packets


def write_tlog(path, packets: list[tuple[int, bytes]]) -> None:
    with open(path, "wb") as f:
        for recv_us, data in packets:
            f.write(struct.pack(">Q", recv_us))
            f.write(data)
