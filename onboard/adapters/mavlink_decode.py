"""MAVLink bytes -> pymavlink messages -> core telemetry events.

Theory of operation
-------------------
Two sans-I/O pieces, shared by the tlog reader and the live MAVLink adapter:

* :class:`MavlinkStreamDecoder` wraps pymavlink's generated codec (``MAVLink(None)``; no file, no
  clock).  ``feed(bytes, recv_us)`` takes a chunk of a byte stream (serial, UDP), returns every message
  it completed, each stamped with the companion time the caller gives.  ``decode_packet`` does the same
  for one already-framed packet (tlog, MCAP).  Malformed input never raises: it is counted in
  ``.stats``.
* :func:`event_from_message` turns one pymavlink message into one core event of
  :mod:`onboard.core.types` (or ``None`` when the message is of no use or its values are invalid).
  The pymavlink object stops here: nothing downstream sees foreign types (STYLE.md habit 5).
  Its keyword ``timesync_replies`` says whether the receiver sent TIMESYNC requests itself (an
  external tlog's recorder did; the live link does not), i.e. whether a TIMESYNC reply can be its own.

Units: MAVLink integers are converted here, once (1e-7 deg, mm, cm/s, cm, ms).  Autopilot times go into
``boot_us`` (autopilot microseconds since boot); the companion time ``recv_us`` is the caller's.  The
mapping between the two is :mod:`onboard.core.timebase`'s job.

The default dialect is ``ardupilotmega`` (a superset of ``common``) so that ArduPilot's own messages
(RANGEFINDER, MEMINFO, …) are decoded rather than counted as unknown; pass
``pymavlink.dialects.v20.common`` to get plain ``common``.  The v20 codec reads MAVLink 1 and 2 alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as _default_dialect

from onboard.core.types import (
    AltitudeSample,
    AttitudeSample,
    ClockSample,
    HomeSample,
    PositionSample,
    RangeSample,
    TelemetryEvent,
)

UINT16_MAX = 0xFFFF
INT32_MAX = 0x7FFFFFFF
MAV_SENSOR_ROTATION_PITCH_270 = 25  # DISTANCE_SENSOR.orientation: looking down
GCS_SYSTEM_ID = 255  # by convention; its TIMESYNC carries the ground station's clock, not the autopilot's

# A time_usec above this is Unix time (1e15 µs ≈ 31.7 years after 1970, i.e. 2001), not time since boot.
UNIX_TIME_THRESHOLD_US = 10**15


# --------------------------------------------------------------------------------------------
# Stream decoder


@dataclass(slots=True)
class DecoderStats:
    """What the decoder saw.  Counters only grow.

    `packets` are well-formed packets (known or not); `unknown` those with a message id the dialect
    does not know (their CRC cannot be checked); `bad_crc` packets whose checksum failed; `bad_data`
    other rejects (bytes before a magic byte, bad length or flags); `bad_bytes` the bytes in the rejects.
    """

    bytes: int = 0
    packets: int = 0
    unknown: int = 0
    bad_crc: int = 0
    bad_data: int = 0
    bad_bytes: int = 0
    last_error: str = ""

    @property
    def errors(self) -> int:
        return self.bad_crc + self.bad_data


class MavlinkStreamDecoder:
    """Sans-I/O MAVLink decoder: bytes in, ``(message, recv_us)`` out; never raises on bad bytes."""

    def __init__(self, dialect: ModuleType | None = None) -> None:
        mod = dialect if dialect is not None else _default_dialect
        self._mav = mod.MAVLink(None)
        # robust_parsing turns every malformed piece into a BAD_DATA message instead of an exception.
        self._mav.robust_parsing = True
        self._error_type = mod.MAVError
        self.stats = DecoderStats()

    @property
    def codec(self) -> Any:
        """The underlying pymavlink ``MAVLink`` object (e.g. to pack replies with the same dialect)."""
        return self._mav

    def feed(self, data: bytes, recv_us: int) -> list[tuple[Any, int]]:
        """Push a chunk of a byte stream; return the messages it completed, stamped `recv_us`.

        A packet split across chunks is completed by a later call and gets that call's `recv_us`
        (the time its last byte arrived).  Unknown-id packets are counted, not returned.
        """
        self.stats.bytes += len(data)
        out: list[tuple[Any, int]] = []
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception as exc:  # robust_parsing should make this unreachable; a codec bug must not kill us
            self._count_error(str(exc), len(data))
            self._reset()
            return out
        for msg in msgs:
            self._classify(msg, out, recv_us)
        return out

    def decode_packet(self, packet: bytes, recv_us: int) -> tuple[Any, int] | None:
        """Decode one framed packet (a tlog record); None for unknown ids and rejects (counted)."""
        self.stats.bytes += len(packet)
        try:
            msg = self._mav.decode(bytearray(packet))
        except self._error_type as exc:
            self._count_error(getattr(exc, "message", str(exc)), len(packet))
            return None
        except Exception as exc:  # struct errors etc. from a malformed packet
            self._count_error(f"{type(exc).__name__}: {exc}", len(packet))
            return None
        out: list[tuple[Any, int]] = []
        self._classify(msg, out, recv_us)
        return out[0] if out else None

    # -- internals ------------------------------------------------------------------------------

    def _classify(self, msg: Any, out: list[tuple[Any, int]], recv_us: int) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._count_error(str(getattr(msg, "reason", "bad data")), len(getattr(msg, "data", b"")))
        elif mtype.startswith("UNKNOWN_"):
            self.stats.packets += 1
            self.stats.unknown += 1
        else:
            self.stats.packets += 1
            out.append((msg, recv_us))

    def _count_error(self, reason: str, n_bytes: int) -> None:
        if "CRC" in reason:
            self.stats.bad_crc += 1
        else:
            self.stats.bad_data += 1
        self.stats.bad_bytes += n_bytes
        self.stats.last_error = reason

    def _reset(self) -> None:
        self._mav.buf = bytearray()
        self._mav.buf_index = 0


# --------------------------------------------------------------------------------------------
# Message -> event


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _get(msg: Any, name: str, default: Any = None) -> Any:
    """Field access tolerant to missing extension fields (MAVLink 1 packets, older dialects)."""
    return getattr(msg, name, default)


def _boot_us_from_ms(msg: Any) -> int | None:
    ms = _get(msg, "time_boot_ms")
    return None if ms is None else int(ms) * 1000


def _latlon_ok(lat_e7: int | None, lon_e7: int | None) -> bool:
    if lat_e7 is None or lon_e7 is None:
        return False
    if lat_e7 == 0 and lon_e7 == 0:  # "no position yet" (EKF origin unset, no fix)
        return False
    if lat_e7 == INT32_MAX or lon_e7 == INT32_MAX:
        return False
    return abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000


def _body_rates(msg: Any) -> tuple[float, float, float] | None:
    """rollspeed, pitchspeed, yawspeed (ATTITUDE and ATTITUDE_QUATERNION alike), None unless all
    three are finite: a NaN rate must not reach the attitude interpolation."""
    rates = _get(msg, "rollspeed"), _get(msg, "pitchspeed"), _get(msg, "yawspeed")
    if not _finite(*rates):
        return None
    return (float(rates[0]), float(rates[1]), float(rates[2]))


def _attitude(msg: Any, recv_us: int) -> AttitudeSample | None:
    roll, pitch, yaw = _get(msg, "roll"), _get(msg, "pitch"), _get(msg, "yaw")
    if not _finite(roll, pitch, yaw):
        return None
    return AttitudeSample(recv_us, _boot_us_from_ms(msg), float(roll), float(pitch), float(yaw),
                          _body_rates(msg))


def _attitude_quaternion(msg: Any, recv_us: int) -> AttitudeSample | None:
    """ATTITUDE_QUATERNION (q1 = w, q2..q4 = x, y, z; body FRD -> NED) to aerospace ZYX Euler."""
    q = [_get(msg, f"q{i}") for i in (1, 2, 3, 4)]
    if not _finite(*q):
        return None
    w, x, y, z = (float(v) for v in q)
    if w * w + x * x + y * y + z * z < 1e-12:
        return None
    # Imported here, not at the top: scipy.spatial takes ~0.5 s to load, and the live service's
    # link comes up (and says hello) before that; the core has it loaded by the first frame anyway.
    from scipy.spatial.transform import Rotation

    # scipy wants scalar-last; 'ZYX' intrinsic gives (yaw, pitch, roll) as MAVLink ATTITUDE defines them.
    yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")
    return AttitudeSample(recv_us, _boot_us_from_ms(msg), float(roll), float(pitch), float(yaw),
                          _body_rates(msg))


def _global_position_int(msg: Any, recv_us: int) -> PositionSample | None:
    lat, lon = _get(msg, "lat"), _get(msg, "lon")
    alt_mm, rel_mm = _get(msg, "alt"), _get(msg, "relative_alt")
    if not _latlon_ok(lat, lon) or alt_mm is None:
        return None
    vx, vy, vz = _get(msg, "vx"), _get(msg, "vy"), _get(msg, "vz")
    return PositionSample(
        recv_us=recv_us,
        boot_us=_boot_us_from_ms(msg),
        lat_deg=lat * 1e-7,
        lon_deg=lon * 1e-7,
        alt_m=alt_mm * 1e-3,
        relative_alt_m=None if rel_mm is None else rel_mm * 1e-3,
        source="fused",
        fix_type=3,
        h_acc_m=None,
        vn_m_s=None if vx is None else vx * 0.01,
        ve_m_s=None if vy is None else vy * 0.01,
        vd_m_s=None if vz is None else vz * 0.01,
    )


def _gps_raw_int(msg: Any, recv_us: int) -> PositionSample | None:
    """GPS_RAW_INT -> PositionSample(source="gps").

    * ``time_usec`` is the autopilot's time since boot on ArduPilot/PX4, but Unix time on some
      autopilots: values above 1e15 µs are taken as Unix and then ``boot_us`` is None (the sample is
      placed by its receive time alone).  0 (unknown) also gives None.
    * ``fix_type`` < 3 (no 3D fix) still gives a sample, with its fix_type, so the sync can report
      "no GPS fix"; its lat/lon are NaN when the receiver sends the 0/0 placeholder.  Consumers must not
      use a position with fix_type < 3.
    * ``h_acc_m`` comes from the MAVLink 2 extension ``h_acc`` (mm) when it is non-zero.  ``eph`` is
      HDOP × 100 (unitless, despite old docs saying cm), so it is *not* turned into metres: without
      h_acc, h_acc_m is None and the filter uses its own default.
    * ``vel``/``cog`` (cm/s, cdeg; UINT16_MAX = unknown) give vn/ve.
    """
    fix = _get(msg, "fix_type", 0) or 0
    lat, lon, alt_mm = _get(msg, "lat"), _get(msg, "lon"), _get(msg, "alt")
    if alt_mm is None or lat is None or lon is None:
        return None
    if _latlon_ok(lat, lon):
        lat_deg, lon_deg = lat * 1e-7, lon * 1e-7
    elif fix < 3:
        lat_deg = lon_deg = math.nan
    else:
        return None  # claims a 3D fix at 0/0 or out of range: invalid
    t_usec = _get(msg, "time_usec")
    boot_us = None if not t_usec or t_usec > UNIX_TIME_THRESHOLD_US else int(t_usec)
    h_acc_mm = _get(msg, "h_acc", 0)
    h_acc_m = h_acc_mm * 1e-3 if h_acc_mm and h_acc_mm != UINT16_MAX else None
    vel, cog = _get(msg, "vel"), _get(msg, "cog")
    vn = ve = None
    if vel is not None and cog is not None and vel != UINT16_MAX and cog != UINT16_MAX:
        speed_m_s, course_rad = vel * 0.01, math.radians(cog * 0.01)
        vn, ve = speed_m_s * math.cos(course_rad), speed_m_s * math.sin(course_rad)
    return PositionSample(
        recv_us=recv_us,
        boot_us=boot_us,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        alt_m=alt_mm * 1e-3,
        relative_alt_m=None,
        source="gps",
        fix_type=int(fix),
        h_acc_m=h_acc_m,
        vn_m_s=vn,
        ve_m_s=ve,
    )


def _distance_sensor(msg: Any, recv_us: int) -> RangeSample | None:
    """Only the downward sensor (orientation PITCH_270); out-of-range / invalid readings -> None."""
    if _get(msg, "orientation") != MAV_SENSOR_ROTATION_PITCH_270:
        return None
    d_cm = _get(msg, "current_distance")
    if d_cm is None or d_cm == UINT16_MAX or d_cm <= 0:
        return None
    lo, hi = _get(msg, "min_distance", 0) or 0, _get(msg, "max_distance", 0) or 0
    if (lo and d_cm < lo) or (hi and d_cm > hi):  # autopilots send the clamp value when out of range
        return None
    if _get(msg, "signal_quality", 0) == 1:  # 1 = invalid signal (0 = unknown)
        return None
    return RangeSample(recv_us, _boot_us_from_ms(msg), d_cm * 0.01)


def _rangefinder(msg: Any, recv_us: int) -> RangeSample | None:
    """ArduPilot's RANGEFINDER (id 173): its first rangefinder, which ArduPilot vehicles mount looking
    down (RNGFND1_ORIENT default 25).  Metres, no autopilot time."""
    d = _get(msg, "distance")
    if not _finite(d) or d <= 0:
        return None
    return RangeSample(recv_us, None, float(d))


def _vfr_hud(msg: Any, recv_us: int) -> AltitudeSample | None:
    alt = _get(msg, "alt")
    if not _finite(alt):
        return None
    return AltitudeSample(recv_us, None, float(alt))


def _home_position(msg: Any, recv_us: int) -> HomeSample | None:
    lat, lon, alt_mm = _get(msg, "latitude"), _get(msg, "longitude"), _get(msg, "altitude")
    if not _latlon_ok(lat, lon) or alt_mm is None:
        return None
    return HomeSample(recv_us, lat * 1e-7, lon * 1e-7, alt_mm * 1e-3)


def _system_time(msg: Any, recv_us: int) -> ClockSample | None:
    """SYSTEM_TIME: the autopilot's boot time seen at receive time (one-way; includes link latency)."""
    ms = _get(msg, "time_boot_ms")
    if not ms:
        return None
    return ClockSample(recv_us, int(ms) * 1000)


# A TIMESYNC reply is only trusted (``timesync_replies=True``) when its echoed request time is this
# close before the receipt.
TIMESYNC_MAX_ROUND_TRIP_US = 5_000_000


def _timesync(msg: Any, recv_us: int, replies: bool = False) -> ClockSample | None:
    """TIMESYNC (tc1, ts1 in nanoseconds).

    * A *request* (tc1 == 0) sent by the autopilot carries its own clock in ts1 (ArduPilot and PX4:
      time since boot).  It is a one-way sample like SYSTEM_TIME: ``ClockSample(recv_us, ts1 / 1000)``.
      Taken on every path.
    * A *reply* (tc1 != 0) from the autopilot carries its clock in tc1 and echoes the requester's ts1.
      It is a sample only with `replies` (see :func:`event_from_message`): then, when ts1 is on the
      receiver's clock (ns) and lies within 5 s before the receipt, it is taken to answer the
      receiver's own request: the autopilot stamped tc1 about half-way through the round trip, so the
      sample is ``ClockSample((ts1/1000 + recv_us) / 2, tc1 / 1000)``.  Without `replies` (the live
      link, which sends no TIMESYNC request, and the replay of its log), every reply answers someone
      else's request (a ground station's, behind a router) and gives None: one echoing a recent ts1
      on a Unix clock like ours used to bias the clock mapping by half the difference of the two
      legs' latencies (50 ms measured), every frame "ok".
    * Anything sent by a ground station (system id 255) carries the ground station's clock: None.
    """
    src = msg.get_srcSystem() if hasattr(msg, "get_srcSystem") else None
    if src == GCS_SYSTEM_ID:
        return None
    tc1, ts1 = _get(msg, "tc1"), _get(msg, "ts1")
    if tc1 is None or ts1 is None:
        return None
    if tc1 == 0:
        return ClockSample(recv_us, int(ts1) // 1000) if ts1 > 0 else None
    if not replies:
        return None
    sent_us = int(ts1) // 1000
    if tc1 > 0 and 0 <= recv_us - sent_us <= TIMESYNC_MAX_ROUND_TRIP_US:
        return ClockSample((sent_us + recv_us) // 2, int(tc1) // 1000)
    return None


_HANDLERS: dict[str, Callable[[Any, int], TelemetryEvent | None]] = {
    "ATTITUDE": _attitude,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "GLOBAL_POSITION_INT": _global_position_int,
    "GPS_RAW_INT": _gps_raw_int,
    "DISTANCE_SENSOR": _distance_sensor,
    "RANGEFINDER": _rangefinder,
    "VFR_HUD": _vfr_hud,
    "HOME_POSITION": _home_position,
    "SYSTEM_TIME": _system_time,
    "TIMESYNC": _timesync,
}

#: Message types :func:`event_from_message` turns into events.
HANDLED_TYPES: frozenset[str] = frozenset(_HANDLERS)
#: The messages only the vehicle sends, whose sender is the vehicle: a tlog's vote on which
#: system is the vehicle counts them (`tlog.read_tlog`), and live, before any autopilot HEARTBEAT,
#: the first sender of one is taken for it (`mavlink.TelemetrySources`).
VEHICLE_TYPES: frozenset[str] = frozenset({"ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT",
                                           "GPS_RAW_INT"})

#: HEARTBEAT types that are never the vehicle's autopilot, whatever their `autopilot` field says
#: (a MAVLink gimbal or ADS-B receiver may fill it in): ground stations and peripherals.
NOT_AUTOPILOT_TYPES = frozenset(
    getattr(_default_dialect, f"MAV_TYPE_{name}") for name in (
        "GCS", "ANTENNA_TRACKER", "ONBOARD_CONTROLLER", "GIMBAL", "ADSB", "CAMERA", "CHARGING_STATION",
        "FLARM", "SERVO", "ODID", "BATTERY", "PARACHUTE", "LOG", "OSD", "IMU", "GPS", "WINCH",
        "ILLUMINATOR", "GRIPPER") if hasattr(_default_dialect, f"MAV_TYPE_{name}"))


def is_autopilot_heartbeat(msg: Any) -> bool:
    """Whether a HEARTBEAT is an autopilot's: not a ground station's or a peripheral's type
    (`NOT_AUTOPILOT_TYPES`), nor MAV_AUTOPILOT_INVALID.  The live link locks onto its sender
    (`mavlink.TelemetrySources`), and a tlog's reader ranks its component first (`tlog._hear`)."""
    return msg.type not in NOT_AUTOPILOT_TYPES and msg.autopilot != _default_dialect.MAV_AUTOPILOT_INVALID


def message_type(msg: Any) -> str:
    """Canonical type name: upper case, without a ``MAVLINK_MSG_ID_`` / ``MAVLink_`` prefix or ``_message``."""
    name = msg.get_type() if hasattr(msg, "get_type") else type(msg).__name__
    name = str(name).upper()
    for prefix in ("MAVLINK_MSG_ID_", "MAVLINK_"):
        if name.startswith(prefix):
            name = name[len(prefix) :]
    if name.endswith("_MESSAGE"):
        name = name[: -len("_MESSAGE")]
    return name


def event_from_message(msg: Any, recv_us: int, *, timesync_replies: bool = False) -> TelemetryEvent | None:
    """One pymavlink message -> one core event, or None (not a telemetry message, or invalid values).

    `timesync_replies`: whether a TIMESYNC *reply* (tc1 != 0) that echoes a ts1 up to 5 s before
    `recv_us` is taken as the answer to the receiver's own request (a round-trip clock sample; see
    :func:`_timesync`).  Only true where the receiver did send requests, on the clock of `recv_us`:
    an external tlog (MAVProxy, QGroundControl send TIMESYNC and stamp the tlog on their own clock,
    ``tlog.read_tlog``).  False (the default) for the live link (``mavlink.LinkTelemetry``), which
    sends no TIMESYNC, and for whatever must decode as live did (the MCAP replay of a live flight,
    the simulated flights of ``onboard.faults``): there every reply is someone else's and gives None.
    The autopilot's TIMESYNC *requests* (tc1 == 0) are samples either way.

    Never raises on odd values: a message whose fields are missing or of the wrong type gives None.
    """
    handler = _HANDLERS.get(message_type(msg))
    if handler is None:
        return None
    try:
        if handler is _timesync:
            return _timesync(msg, int(recv_us), timesync_replies)
        return handler(msg, int(recv_us))
    except (TypeError, ValueError, OverflowError, AttributeError):
        return None
