"""Behaviours a mutation review found untested: tlog receive-time span and the ranking of a vehicle's components."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from onboard.adapters.tlog import read_tlog, write_tlog
from onboard.core.types import AttitudeSample, PositionSample

T0 = 1_700_000_000_000_000


def test_the_span_of_a_tlog_runs_from_its_earliest_to_its_latest_receive_time(tmp_path):
    # ground stations interleave what they sent with what they received: the first record need
    # not be the earliest, and the span (duration, rates) is that of the receive times
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    recs = [(T0 + 100_000 * i, bytes(mav.attitude_encode(1000 + 100 * i, 0, 0, 0, 0, 0, 0).pack(mav)))
            for i in range(1, 11)]
    recs.insert(1, (T0, bytes(mav.attitude_encode(1000, 0, 0, 0, 0, 0, 0).pack(mav))))  # 2nd, earliest
    write_tlog(tmp_path / "a.tlog", recs)
    t = read_tlog(tmp_path / "a.tlog")
    assert (t.first_recv_us, t.last_recv_us) == (T0, T0 + 1_000_000)
    assert t.duration_s == pytest.approx(1.0)
    assert t.rate_hz("ATTITUDE") == pytest.approx(11.0)
    assert t.events[0].recv_us == T0


def _heartbeat(compid: int, mav_type: int, autopilot: int, t_us: int) -> tuple[int, bytes]:
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=compid)
    return t_us, bytes(mav.heartbeat_encode(mav_type, autopilot, 0, 0, 0).pack(mav))


def test_a_component_that_says_it_is_a_peripheral_loses_even_when_only_it_sent_positions(tmp_path):
    # `_Heard.rank`: an autopilot HEARTBEAT, then a sender that never said it is a peripheral,
    # then one that sent positions.  A gimbal (HEARTBEAT MAV_TYPE_GIMBAL) forwarding positions
    # must not win over the silent component 1 that sent the vehicle's attitude.
    ap = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    gimbal = apm.MAVLink(None, srcSystem=1, srcComponent=154)
    recs = [_heartbeat(154, apm.MAV_TYPE_GIMBAL, apm.MAV_AUTOPILOT_GENERIC, T0)]
    for i in range(10):
        t = T0 + 100_000 * (i + 1)
        recs.append((t, bytes(ap.attitude_encode(1000 + 100 * i, 0, 0, 0.1, 0, 0, 0).pack(ap))))
        recs.append((t + 10, bytes(gimbal.attitude_encode(1000 + 100 * i, 0, 0, 0.3, 0, 0, 0).pack(gimbal))))
        recs.append((t + 20, bytes(gimbal.global_position_int_encode(
            1000 + 100 * i, 473_977_420, 85_455_940, 500_000, 12_000, 0, 0, 0, 0).pack(gimbal))))
    write_tlog(tmp_path / "g.tlog", recs)
    t = read_tlog(tmp_path / "g.tlog")
    assert (t.system_id, t.component_id, t.autopilot) == (1, 1, False)
    assert [e.yaw_rad for e in t.events_of(AttitudeSample)] == pytest.approx([0.1] * 10)
    assert not t.events_of(PositionSample)
    assert t.ignored_components == {154: (20, apm.MAV_TYPE_GIMBAL)}
