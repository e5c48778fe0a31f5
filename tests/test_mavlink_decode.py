"""MAVLink bytes -> messages -> core events: units, sentinels, clocks, and a decoder that never raises."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common
from scipy.spatial.transform import Rotation

from onboard.adapters.mavlink_decode import (
    MavlinkStreamDecoder,
    event_from_message,
    message_type,
)
from onboard.core.geometry import rotation_ned_from_body
from onboard.core.types import (
    AltitudeSample,
    AttitudeSample,
    ClockSample,
    HomeSample,
    PositionSample,
    RangeSample,
)

RECV = 1_700_000_000_000_000


def _codec(sysid: int = 1) -> apm.MAVLink:
    return apm.MAVLink(None, srcSystem=sysid, srcComponent=1)


def roundtrip(msg, *, sysid: int = 1, v1: bool = False):
    """Pack with the real codec and decode again, as the adapters see messages."""
    data = msg.pack(_codec(sysid), force_mavlink1=v1)
    got = MavlinkStreamDecoder().feed(bytes(data), RECV)
    assert len(got) == 1
    return got[0][0]


def ev(msg, **kw):
    return event_from_message(roundtrip(msg, **kw), RECV)


M = _codec()


def test_attitude_radians_and_boot_time():
    e = ev(M.attitude_encode(123_456, 0.1, -0.2, 3.0, 0, 0, 0))
    assert isinstance(e, AttitudeSample)
    assert e.recv_us == RECV and e.boot_us == 123_456_000
    assert (e.roll_rad, e.pitch_rad, e.yaw_rad) == pytest.approx((0.1, -0.2, 3.0), abs=1e-6)


def test_attitude_nan_is_dropped():
    assert ev(M.attitude_encode(1, math.nan, 0, 0, 0, 0, 0)) is None


def test_attitude_body_rates_come_with_the_angles_and_a_nan_rate_drops_only_the_rates():
    e = ev(M.attitude_encode(1, 0.1, -0.2, 3.0, 0.05, -0.5, 1.25))
    assert e.body_rates_rad_s == pytest.approx((0.05, -0.5, 1.25), abs=1e-6)
    x, y, z, w = Rotation.from_euler("ZYX", [0.3, 0.0, 0.0]).as_quat()
    e = ev(M.attitude_quaternion_encode(1, w, x, y, z, 0.0, 0.0, -0.75))
    assert e.body_rates_rad_s == pytest.approx((0.0, 0.0, -0.75), abs=1e-6)
    e = ev(M.attitude_encode(1, 0.1, -0.2, 3.0, 0.0, math.nan, 0.0))
    assert e.yaw_rad == pytest.approx(3.0) and e.body_rates_rad_s is None


def test_attitude_quaternion_matches_zyx_euler_of_geometry():
    roll, pitch, yaw = 0.15, -0.3, 2.6
    x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    e = ev(M.attitude_quaternion_encode(5000, w, x, y, z, 0, 0, 0))
    assert isinstance(e, AttitudeSample) and e.boot_us == 5_000_000
    assert (e.roll_rad, e.pitch_rad, e.yaw_rad) == pytest.approx((roll, pitch, yaw), abs=1e-6)
    # The same rotation as the core's body->NED matrix (independent check of the quaternion order).
    r = Rotation.from_quat([x, y, z, w]).as_matrix()
    np.testing.assert_allclose(r, rotation_ned_from_body(e.roll_rad, e.pitch_rad, e.yaw_rad), atol=1e-6)


def test_attitude_quaternion_zero_is_dropped():
    assert ev(M.attitude_quaternion_encode(1, 0, 0, 0, 0, 0, 0, 0)) is None


def test_global_position_int_units():
    e = ev(M.global_position_int_encode(70_600, -353_624_264, 1_491_653_047, 594_460, 12_345, 250, -120, -80, 0))
    assert isinstance(e, PositionSample) and e.source == "fused"
    assert e.boot_us == 70_600_000
    assert e.lat_deg == pytest.approx(-35.3624264, abs=1e-9)
    assert e.lon_deg == pytest.approx(149.1653047, abs=1e-9)
    assert e.alt_m == pytest.approx(594.46) and e.relative_alt_m == pytest.approx(12.345)
    assert (e.vn_m_s, e.ve_m_s) == pytest.approx((2.5, -1.2))
    assert e.vd_m_s == pytest.approx(-0.8)  # NED: climbing at 0.8 m/s


def test_global_position_int_without_origin_is_none():
    assert ev(M.global_position_int_encode(1, 0, 0, 0, 0, 0, 0, 0, 0)) is None


def test_gps_raw_int_fix_accuracy_velocity():
    e = ev(M.gps_raw_int_encode(70_518_000, 3, -353_624_462, 1_491_653_012, 589_780, 89, 138, 500, 9000, 10, h_acc=1500))
    assert isinstance(e, PositionSample) and e.source == "gps" and e.fix_type == 3
    assert e.boot_us == 70_518_000
    assert e.h_acc_m == pytest.approx(1.5)
    assert e.alt_m == pytest.approx(589.78) and e.relative_alt_m is None
    assert e.vn_m_s == pytest.approx(0.0, abs=1e-9) and e.ve_m_s == pytest.approx(5.0)


def test_gps_raw_int_without_h_acc_does_not_turn_hdop_into_metres():
    # A MAVLink 1 packet from an autopilot carries no extensions: they decode as 0 (seen in the 2016
    # cuav tlog).  eph (HDOP x 100 = 89) must not become a 0.89 m accuracy.
    e = ev(M.gps_raw_int_encode(1_000_000, 3, 10_000_000, 20_000_000, 1000, 89, 138, 0, 0, 8), v1=True)
    assert isinstance(e, PositionSample) and e.fix_type == 3 and e.h_acc_m is None


def test_gps_raw_int_without_fix_is_flagged_not_dropped():
    e = ev(M.gps_raw_int_encode(2_000_000, 1, 0, 0, 0, 0xFFFF, 0xFFFF, 0xFFFF, 0xFFFF, 0))
    assert isinstance(e, PositionSample) and e.fix_type == 1
    assert math.isnan(e.lat_deg) and math.isnan(e.lon_deg)
    assert e.vn_m_s is None and e.ve_m_s is None and e.h_acc_m is None


def test_gps_raw_int_3d_fix_at_zero_zero_is_invalid():
    assert ev(M.gps_raw_int_encode(2_000_000, 3, 0, 0, 0, 100, 100, 0, 0, 9)) is None


def test_gps_raw_int_unix_time_usec_gives_no_boot_time():
    e = ev(M.gps_raw_int_encode(1_533_430_795_000_000, 3, 10_000_000, 20_000_000, 1000, 89, 138, 0, 0, 8))
    assert isinstance(e, PositionSample) and e.boot_us is None


def test_distance_sensor_only_downward_and_in_range():
    down = ev(M.distance_sensor_encode(900, 20, 4000, 1234, 0, 0, 25, 0))
    assert isinstance(down, RangeSample) and down.distance_m == pytest.approx(12.34) and down.boot_us == 900_000
    assert ev(M.distance_sensor_encode(900, 20, 4000, 1234, 0, 0, 0, 0)) is None  # forward
    assert ev(M.distance_sensor_encode(900, 20, 4000, 4001, 0, 0, 25, 0)) is None  # beyond max
    assert ev(M.distance_sensor_encode(900, 20, 4000, 0xFFFF, 0, 0, 25, 0)) is None
    assert ev(M.distance_sensor_encode(900, 20, 4000, 1234, 0, 0, 25, 0, signal_quality=1)) is None


def test_rangefinder_metres():
    e = ev(M.rangefinder_encode(7.5, 0.0))
    assert isinstance(e, RangeSample) and e.distance_m == pytest.approx(7.5) and e.boot_us is None
    assert ev(M.rangefinder_encode(-1.0, 0.0)) is None


def test_vfr_hud_home_system_time():
    a = ev(M.vfr_hud_encode(0, 0, 0, 0, 594.5, 0))
    assert isinstance(a, AltitudeSample) and a.alt_m == pytest.approx(594.5)
    h = ev(M.home_position_encode(-353_624_263, 1_491_653_043, 594_030, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
    assert isinstance(h, HomeSample)
    assert (h.lat_deg, h.lon_deg, h.alt_m) == pytest.approx((-35.3624263, 149.1653043, 594.03))
    c = ev(M.system_time_encode(1_473_207_248_759_000, 70_960))
    assert c == ClockSample(RECV, 70_960_000)


@pytest.mark.parametrize("replies", [False, True])
def test_timesync_request_from_autopilot_is_its_clock(replies):
    msg = roundtrip(M.timesync_encode(0, 1_192_134_244_001))
    assert event_from_message(msg, RECV, timesync_replies=replies) == ClockSample(RECV, 1_192_134_244)
    assert ev(M.timesync_encode(0, 1_192_134_244_001)) == ClockSample(RECV, 1_192_134_244)  # the default


def test_timesync_reply_to_the_recorders_request_uses_round_trip_midpoint():
    """Where the receiver sent the request itself (an external tlog: MAVProxy, QGroundControl send
    TIMESYNC and stamp the tlog on their clock), a reply echoing a recent ts1 is its round trip."""
    sent_us = RECV - 20_000  # the recorder's request left 20 ms before the reply arrived
    msg = roundtrip(M.timesync_encode(55_000_000_000, sent_us * 1000))
    e = event_from_message(msg, RECV, timesync_replies=True)
    assert e == ClockSample(RECV - 10_000, 55_000_000)


def test_timesync_reply_on_the_live_path_is_never_ours():
    """The live link sends no TIMESYNC request, so a reply is an answer to someone else's (a
    ground station's behind a router, on a Unix clock like ours): the old rule took one echoing a
    ts1 within 5 s as ours and biased the clock mapping by tens of ms.  The default (live, and the
    MCAP replay of a live log) gives None for every reply."""
    for sent_us in (RECV - 100_000, RECV - 20_000, RECV, RECV - 4_000_000):
        msg = roundtrip(M.timesync_encode(55_000_000_000, sent_us * 1000))
        assert event_from_message(msg, RECV) is None
        assert event_from_message(msg, RECV, timesync_replies=False) is None


@pytest.mark.parametrize("replies", [False, True])
def test_timesync_from_ground_station_or_foreign_reply_is_ignored(replies):
    gcs = _codec(255)
    msg = roundtrip(gcs.timesync_encode(0, 1_000_000_000), sysid=255)
    assert event_from_message(msg, RECV, timesync_replies=replies) is None
    far = roundtrip(M.timesync_encode(55_000_000_000, 123_000))  # echoes someone else's clock
    assert event_from_message(far, RECV, timesync_replies=replies) is None
    late = roundtrip(M.timesync_encode(55_000_000_000, (RECV - 6_000_000) * 1000))  # > 5 s round trip
    assert event_from_message(late, RECV, timesync_replies=replies) is None


def test_unhandled_and_malformed_messages_give_none():
    assert ev(M.heartbeat_encode(2, 3, 0, 0, 4)) is None
    msg = roundtrip(M.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0))
    msg.roll = "not a number"
    assert event_from_message(msg, RECV) is None
    msg.roll = None
    assert event_from_message(msg, RECV) is None


def test_message_type_variants():
    msg = roundtrip(M.attitude_encode(1, 0, 0, 0, 0, 0, 0))
    assert message_type(msg) == "ATTITUDE"

    class Fake:
        def get_type(self):
            return "mavlink_msg_id_vfr_hud"

        alt = 12.0

    assert message_type(Fake()) == "VFR_HUD"
    assert event_from_message(Fake(), RECV) == AltitudeSample(RECV, None, 12.0)


# --------------------------------------------------------------------------------------------
# stream decoder


def _stream(n: int = 20) -> bytes:
    mav = _codec()
    out = bytearray()
    for i in range(n):
        msg = mav.attitude_encode(i * 10, 0.01 * i, 0, 0, 0, 0, 0)
        out += msg.pack(mav, force_mavlink1=(i % 3 == 0))  # MAVLink 1 and 2 mixed
        mav.seq = (mav.seq + 1) % 256
    return bytes(out)


def test_stream_split_anywhere_gives_every_message_with_its_completion_time():
    data = _stream(20)
    dec = MavlinkStreamDecoder()
    got = []
    for i in range(0, len(data), 7):
        got += dec.feed(data[i : i + 7], recv_us=i)
    assert [m.time_boot_ms for m, _ in got] == [i * 10 for i in range(20)]
    # each message is stamped with the chunk that completed it, never earlier
    assert all(t >= 0 for _, t in got) and [t for _, t in got] == sorted(t for _, t in got)
    assert dec.stats.packets == 20 and dec.stats.errors == 0 and dec.stats.bytes == len(data)


def test_stream_garbage_bad_crc_and_truncation_are_counted():
    data = bytearray(_stream(10))
    one = len(_stream(1))  # first packet (MAVLink 1)
    bad = bytearray(data)
    bad[one - 1] ^= 0xFF  # break the first packet's CRC
    dec = MavlinkStreamDecoder()
    got = dec.feed(b"\x00\x01garbage" + bytes(bad), RECV)
    assert dec.stats.bad_crc == 1
    assert dec.stats.bad_data >= 1  # the garbage prefix
    assert len(got) == 9
    # a truncated packet swallows bytes of the next one; the stream recovers afterwards
    dec2 = MavlinkStreamDecoder()
    got2 = dec2.feed(bytes(data[: one - 3]) + bytes(data), RECV)
    assert dec2.stats.errors >= 1 and len(got2) >= 8


def test_common_dialect_counts_ardupilot_messages_as_unknown():
    pkt = M.rangefinder_encode(3.0, 0.0).pack(M)
    dec = MavlinkStreamDecoder(common)
    assert dec.feed(bytes(pkt), RECV) == []
    assert dec.stats.unknown == 1 and dec.stats.errors == 0


def test_decode_packet_rejects_without_raising():
    dec = MavlinkStreamDecoder()
    assert dec.decode_packet(b"\xfd\x05", RECV) is None
    assert dec.decode_packet(b"", RECV) is None
    assert dec.stats.errors == 2


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=400), st.integers(min_value=1, max_value=64))
def test_stream_never_raises_on_random_bytes(blob, chunk):
    data = blob + _stream(2) + blob
    dec = MavlinkStreamDecoder()
    for i in range(0, len(data), chunk):
        for msg, _ in dec.feed(data[i : i + chunk], RECV):
            event_from_message(msg, RECV)
        dec.decode_packet(data[i : i + chunk], RECV)
