"""What test_camera_component.py left unpinned (found by mutating onboard/camera_component.py):
the tracking status of a lost target and its recovery, a rectangle too short, a frame named by
param7 that is the last result rather than the last preview, param6's upper bound, a new status
interval starting now, the retransmission window's edge and time_boot_ms's 32-bit wrap."""

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.camera_component import CameraComponent
from onboard.core.types import Box, FrameResult

W, H = 640, 480
TRACKING_ID = mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS


def _component(start_us=1_000_000):
    return CameraComponent(system_id=1, width_px=W, height_px=H, start_us=start_us)


def _wire(msg, sender=None):
    mav = sender or mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(mav)))


def _cmd(command, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return _wire(mavlink.MAVLink_command_long_message(1, 100, command, 0, *p))


def _result(frame, track):
    return FrameResult(frame, frame * 66_000, None, track, 0.5, None, (), 0.0, "ok")


def test_a_lost_target_says_error_with_no_coordinates_then_active_again():
    for command, params in ((mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, (0.25, 0.5, 0.3, 0.55)),
                            (mavlink.MAV_CMD_CAMERA_TRACK_POINT, (0.5, 0.5, 0.02))):
        c = _component()
        c.receive(_cmd(command, *params), 0)
        c.on_result(_result(1, None))
        st = _wire(c.tracking_status())
        assert st.tracking_status == mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR
        assert st.target_data == mavlink.CAMERA_TRACKING_TARGET_DATA_IN_STATUS
        assert all(math.isnan(v) for v in (st.point_x, st.point_y, st.radius, st.rec_top_x,
                                           st.rec_top_y, st.rec_bottom_x, st.rec_bottom_y))
        c.on_result(_result(2, Box(159.5, 239.5, 32.0, 24.0)))
        st = _wire(c.tracking_status())
        assert st.tracking_status == mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE
        if command == mavlink.MAV_CMD_CAMERA_TRACK_POINT:
            assert (st.point_x, st.point_y) == pytest.approx((176 / W, 252 / H))
        else:
            assert (st.rec_top_x, st.rec_top_y, st.rec_bottom_x, st.rec_bottom_y) == \
                pytest.approx((160 / W, 240 / H, 192 / W, 264 / H))  # float32 on the wire


def test_a_rectangle_too_short_is_denied_with_its_size():
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.25, 0.5, 0.3, 0.505), 0)
    assert out.messages[0].result == mavlink.MAV_RESULT_DENIED and out.commands == []
    assert out.messages[1].text == "rectangle denied: too small (32.0x2.4 px, min 4)"


def test_param7_may_name_the_last_result_beyond_the_last_preview():
    c = _component()
    for k in range(20):
        c.on_result(_result(k, None))
        if k in (4, 9):
            c.on_preview(k)
    (sel,) = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.25, 0.5, 0.3, 0.55, 0, 0, 20.0),
                       0).commands
    assert sel.frame_index == 19 and c.stats.selections_stamped == 1


def test_a_track_number_beyond_float32s_integers_is_not_echoed():
    c = _component()
    for number, echoed in ((2.0 ** 24, 2 ** 24), (2.0 ** 25, 0)):
        out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.02, 0, 0, number), 0)
        ack = _wire(out.messages[0], mavlink.MAVLink(None, srcSystem=1, srcComponent=100))
        assert ack.result_param2 == echoed


def test_a_new_status_interval_streams_from_now():
    c = _component()
    S = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    c.receive(_cmd(S, TRACKING_ID, 1_000_000), 0)
    assert [m.get_type() for m in c.tick(0).messages if m.get_type() != "HEARTBEAT"] == \
        ["CAMERA_TRACKING_IMAGE_STATUS"]                      # next due at 1 s
    c.receive(_cmd(S, TRACKING_ID, 100_000), 950_000)        # 50 ms before that
    assert [m.get_type() for m in c.tick(950_000).messages] == ["CAMERA_TRACKING_IMAGE_STATUS"]


def test_a_copy_exactly_at_the_window_edge_is_a_retransmission():
    c = _component()
    rect = (0.25, 0.5, 0.3, 0.55)
    assert len(c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *rect), 1_000_000).commands) == 1
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *rect), 5_000_000)  # 4 s exactly
    assert out.commands == [] and c.stats.commands_repeated == 1


def test_time_boot_ms_wraps_at_32_bits():
    c = _component(start_us=0)
    info = _wire(c.camera_information((2 ** 32 + 5) * 1000))  # 49.7 days up
    assert info.time_boot_ms == 5
