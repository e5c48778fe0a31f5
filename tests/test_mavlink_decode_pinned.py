"""Behaviours a mutation review found untested: range limits, TIMESYNC round trips, autopilot HEARTBEATs."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from onboard.adapters.mavlink_decode import event_from_message, is_autopilot_heartbeat
from onboard.adapters.tlog import read_tlog, write_tlog
from onboard.core.types import AttitudeSample, ClockSample, RangeSample

RECV = 1_700_000_000_000_000


def _decoded(msg, sysid: int = 1, compid: int = 1):
    mav = apm.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return apm.MAVLink(None).decode(bytearray(msg.pack(mav)))


def test_distance_sensor_below_its_minimum_is_out_of_range():
    # an autopilot sends the clamp value when the reading is out of range, low as well as high
    mk = lambda d: _decoded(apm.MAVLink_distance_sensor_message(900, 20, 4000, d, 0, 0, 25, 0))  # noqa: E731
    assert isinstance(event_from_message(mk(20), RECV), RangeSample)  # at the minimum: kept
    assert event_from_message(mk(19), RECV) is None
    assert event_from_message(mk(5), RECV) is None


def test_a_timesync_reply_echoing_a_time_after_its_receipt_is_not_a_round_trip():
    # a reply can only answer a request sent before it arrived; one whose ts1 lies after the
    # receipt (someone else's clock, a little ahead of ours) is no sample, even in a tlog
    for ahead_us in (1, 20_000, 4_000_000):
        msg = _decoded(apm.MAVLink_timesync_message(55_000_000_000, (RECV + ahead_us) * 1000))
        assert event_from_message(msg, RECV, timesync_replies=True) is None
    ok = _decoded(apm.MAVLink_timesync_message(55_000_000_000, RECV * 1000))  # sent at the receipt
    assert event_from_message(ok, RECV, timesync_replies=True) == ClockSample(RECV, 55_000_000)


def test_a_heartbeat_of_an_invalid_autopilot_is_not_an_autopilots():
    # MAV_AUTOPILOT_INVALID: "not a flight controller" (a companion app, a camera of a generic type)
    hb = lambda t, a: _decoded(apm.MAVLink_heartbeat_message(t, a, 0, 0, 0, 3))  # noqa: E731
    assert is_autopilot_heartbeat(hb(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_ARDUPILOTMEGA))
    assert not is_autopilot_heartbeat(hb(apm.MAV_TYPE_GENERIC, apm.MAV_AUTOPILOT_INVALID))
    assert not is_autopilot_heartbeat(hb(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_INVALID))


def test_a_louder_component_with_an_invalid_autopilot_heartbeat_is_not_locked_in_a_tlog(tmp_path):
    ap = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    app = apm.MAVLink(None, srcSystem=1, srcComponent=191)
    recs = [(RECV, bytes(app.heartbeat_encode(apm.MAV_TYPE_GENERIC, apm.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(app)))]
    for i in range(10):
        t = RECV + 100_000 * (i + 1)
        recs.append((t, bytes(ap.attitude_encode(1000 + 100 * i, 0, 0, 0.1, 0, 0, 0).pack(ap))))
        for j in range(3):  # three times the autopilot's rate
            recs.append((t + 10 + j, bytes(app.attitude_encode(1000 + 100 * i, 0, 0, 0.3, 0, 0, 0).pack(app))))
    write_tlog(tmp_path / "c.tlog", recs)
    t = read_tlog(tmp_path / "c.tlog")
    assert (t.component_id, t.autopilot) == (1, False)
    assert [e.yaw_rad for e in t.events_of(AttitudeSample)] == pytest.approx([0.1] * 10)
