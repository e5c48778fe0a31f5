"""Pinned behaviour of the MAVLink camera component that the mutation round found untested
(onboard/camera_component.py).  Meant to sit beside tests/test_camera_component.py (reuses its helpers)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from onboard.camera_component import roi_problem
from test_camera_component import H, W, _cmd, _component


def test_a_box_taller_than_half_the_image_is_refused_though_narrower_than_half_its_width():
    # 640x480: 0.6 of the height is 288 px, over 240 (half the height) but under 320 (half the width)
    assert roi_problem(0.4, 0.2, 0.5, 0.8, width_px=W, height_px=H) == "larger than the trackable size"
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.4, 0.2, 0.5, 0.8), 0)
    assert out.messages[0].result == mavlink.MAV_RESULT_DENIED and out.commands == []
    # exactly half the height is still accepted
    assert roi_problem(0.4, 0.25, 0.5, 0.75, width_px=W, height_px=H) is None


def test_the_ground_stations_first_command_number_is_echoed():
    # our ground station numbers its track commands from 1: the very first box's ACK must carry it
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.25, 0.5, 0.3, 0.55, 0, 1.0), 0)
    (ack,) = [m for m in out.messages if m.get_type() == "COMMAND_ACK"]
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.result_param2 == 1


def test_a_command_for_another_system_is_not_answered_or_carried_out():
    c = _component()  # system 1
    msg = mavlink.MAVLink(None).decode(bytearray(mavlink.MAVLink_command_long_message(
        2, 100, mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0, 0.25, 0.5, 0.3, 0.55, 0, 0, 0).pack(
        mavlink.MAVLink(None, srcSystem=255, srcComponent=190))))
    out = c.receive(msg, 0)
    assert out.messages == [] and out.commands == []
