"""Pinned behaviour of the ground station's vehicle link that the mutation round found untested
(groundstation/receiver.py)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from groundstation.commands import CommandSender
from groundstation.link_model import LinkModel
from groundstation.receiver import Endpoint, VehicleLink, tracking_from, vehicle_fields


def test_a_heading_of_65535_means_unknown_not_655_degrees():
    gpi = mavlink.MAVLink_global_position_int_message(0, 473977420, 85455940, 500000, 12345, 0, 0, 0, 65535)
    f = vehicle_fields(gpi)
    assert "yaw_deg" not in f and f["altitude_m"] == 12.345


def test_an_empty_battery_reads_zero_percent_not_unknown():
    sys = mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 13200, -1, 0, 0, 0, 0, 0, 0, 0)
    assert vehicle_fields(sys) == {"battery_pct": 0.0, "battery_v": 13.2}
    bat = mavlink.MAVLink_battery_status_message(0, 0, 0, 0, [65535] * 10, -1, -1, -1, 0)
    assert vehicle_fields(bat) == {"battery_pct": 0.0}


def test_an_unknown_tracking_status_value_reads_as_an_error_not_idle():
    # ACTIVE|COASTING (a bitmask some cameras send) is not a status we know: the page must not
    # say "idle" (nothing tracked) for it
    st = mavlink.MAVLink_camera_tracking_image_status_message(
        mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE | 4, mavlink.CAMERA_TRACKING_MODE_RECTANGLE, 1,
        math.nan, math.nan, math.nan, 0.1, 0.2, 0.3, 0.4, 0)
    assert tracking_from(st).status == "error"


def test_another_systems_telemetry_is_not_taken_for_the_vehicles():
    model = LinkModel(vehicle_configured=True)
    sender = CommandSender(target_system=1)
    link = VehicleLink(model, sender, Endpoint.parse("udpout:127.0.0.1:9"), clock=lambda: 5.0)
    other = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)  # a second vehicle on the link
    gpi = mavlink.MAVLink_global_position_int_message(0, 10_000_000, 20_000_000, 0, 99_000, 0, 0, 0, 4500)
    link.datagram_received(gpi.pack(other), ("127.0.0.1", 9))
    assert model.vehicle.altitude_m is None and model.last_vehicle_s is None
    assert any(a["kind"] == "vehicle" for a in model.alarms(5.0))  # still "no MAVLink heard"
    ours = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    link.datagram_received(gpi.pack(ours), ("127.0.0.1", 9))
    assert model.vehicle.altitude_m == 99.0 and model.last_vehicle_s == 5.0


def test_a_negative_attitude_yaw_reads_as_a_compass_heading():
    att = mavlink.MAVLink_attitude_message(0, 0.0, 0.0, -math.pi / 2, 0.0, 0.0, 0.0)
    assert vehicle_fields(att) == {"yaw_deg": 270.0}


def test_the_autopilots_statustext_is_not_taken_for_the_cameras_reason():
    # the reason shown beside a DENIED is the camera's STATUSTEXT, not the autopilot's chatter
    model = LinkModel()
    sender = CommandSender(target_system=1)
    link = VehicleLink(model, sender, Endpoint.parse("udpout:127.0.0.1:9"), clock=lambda: 3.0)
    text = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, b"PreArm: GPS not healthy")
    link.datagram_received(text.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1)), ("127.0.0.1", 9))
    assert model.camera_text is None and not link.camera_heard
    text = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, b"point denied: negative radius")
    camera = mavlink.MAVLink(None, srcSystem=1, srcComponent=sender.target_component)
    link.datagram_received(text.pack(camera), ("127.0.0.1", 9))
    assert model.camera_text == ("point denied: negative radius", 3.0) and link.camera_heard
