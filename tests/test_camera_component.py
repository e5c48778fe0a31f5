"""The MAVLink camera component as a sans-I/O state machine: messages in -> messages + commands out."""

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.camera_component import CameraComponent
from onboard.core.types import SelectTarget, StopTracking

W, H = 640, 480


def _component() -> CameraComponent:
    return CameraComponent(system_id=1, width_px=W, height_px=H, start_us=1_000_000)


def _gcs() -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def _wire(msg, sender=None):
    """Encode and decode through pymavlink, as over a real link (so types and ids are real)."""
    mav = sender or _gcs()
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(mav)))


def _cmd(command, *params, target_component=100):
    p = list(params) + [0.0] * (7 - len(params))
    return _wire(mavlink.MAVLink_command_long_message(1, target_component, command, 0, *p))


def test_heartbeat_is_a_camera_at_1hz():
    c = _component()
    beats = [m for t in range(1_000_000, 4_000_001, 20_000) for m in c.tick(t).messages]
    assert len(beats) == 4  # t = 1, 2, 3, 4 s
    hb = _wire(beats[0], mavlink.MAVLink(None, srcSystem=1, srcComponent=100))
    assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 100)


def test_heartbeat_says_boot_while_the_engine_loads_then_standby_then_active():
    from onboard.core.types import FrameResult

    c = _component()
    c.booting = True  # the service, while its worker loads the engine
    assert c.heartbeat().system_status == mavlink.MAV_STATE_BOOT
    c.booting = False
    assert c.heartbeat().system_status == mavlink.MAV_STATE_STANDBY  # no frame yet
    c.on_result(FrameResult(0, 66_000, None, None, None, None, (), 1.0, "ok"))
    assert c.heartbeat().system_status == mavlink.MAV_STATE_ACTIVE


def test_heartbeat_says_critical_while_the_frames_have_stopped():
    """A camera unplugged mid-flight: the HEARTBEAT stayed ACTIVE, so a ground station showed
    a healthy camera whose tracking status had frozen."""
    from onboard.camera_component import FRAMES_STOPPED_US
    from onboard.core.types import FrameResult

    c = _component()
    c.on_result(FrameResult(7, 1_000_000, None, None, None, None, (), 1.0, "ok"))
    assert c.heartbeat(1_000_000 + FRAMES_STOPPED_US).system_status == mavlink.MAV_STATE_ACTIVE
    late = 1_000_001 + FRAMES_STOPPED_US
    assert c.heartbeat(late).system_status == mavlink.MAV_STATE_CRITICAL
    assert c.tick(late).messages[0].system_status == mavlink.MAV_STATE_CRITICAL
    c.on_result(FrameResult(8, late, None, None, None, None, (), 1.0, "ok"))
    assert c.heartbeat(late + 100_000).system_status == mavlink.MAV_STATE_ACTIVE


def test_request_camera_information_advertises_tracking():
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION), 2_000_000)
    ack, info = out.messages
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (
        mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_ACCEPTED, 255, 190)
    info = _wire(info)
    assert info.flags & mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_RECTANGLE
    assert info.flags & mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT
    assert (info.resolution_h, info.resolution_v, info.time_boot_ms) == (W, H, 1000)
    out = c.receive(_cmd(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345), 2_000_000)
    assert out.messages[0].result == mavlink.MAV_RESULT_DENIED and len(out.messages) == 1


def test_track_rectangle_selects_a_pixel_box_and_acks():
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.25, 0.5, 0.3, 0.55), 0)
    assert out.messages[0].result == mavlink.MAV_RESULT_ACCEPTED
    (sel,) = out.commands
    assert isinstance(sel, SelectTarget)
    assert sel.box.x_px == pytest.approx(0.25 * W - 0.5) and sel.box.y_px == pytest.approx(0.5 * H - 0.5)
    assert sel.box.w_px == pytest.approx(0.05 * W) and sel.box.h_px == pytest.approx(0.05 * H)
    st = _wire(c.tracking_status())
    assert st.tracking_status == mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE
    assert st.tracking_mode == mavlink.CAMERA_TRACKING_MODE_RECTANGLE
    assert st.rec_top_x == pytest.approx(0.25) and st.rec_bottom_y == pytest.approx(0.55)
    assert math.isnan(st.point_x) and math.isnan(st.radius)


def ground_has_had(c: CameraComponent, results: int, previews: tuple[int, ...]) -> None:
    """Tell `c` the ground has had results 0..results-1 and the previews of `previews`."""
    from onboard.core.types import FrameResult
    for k in range(results):
        c.on_result(FrameResult(k, k * 66_000, None, None, None, None, (), 1.0, "ok"))
        if k in previews:
            c.on_preview(k)


def test_a_track_command_names_the_preview_it_was_drawn_on():
    # our ground station puts the preview's frame + 1 in param7 (reserved, 0 by default)
    c = _component()
    ground_has_had(c, 20, previews=(4, 9, 14, 19))
    rect = (0.25, 0.5, 0.3, 0.55)
    (sel,) = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *rect, 0, 0, 15.0), 0).commands
    assert sel.frame_index == 14  # drawn on preview 14, though 19 went out since
    (sel,) = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.02, 0, 0, 0, 10.0), 0).commands
    assert sel.frame_index == 9
    # the same through COMMAND_INT (param7 is its z)
    msg = _wire(mavlink.MAVLink_command_int_message(1, 100, 0, mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE,
                                                     0, 0, *rect, 0, 0, 5.0))
    (sel,) = c.receive(msg, 0).commands
    assert sel.frame_index == 4
    assert c.stats.selections_stamped == 3
    # QGroundControl's 0, and anything that names no frame the ground has had: the last preview
    for p7 in (0.0, float("nan"), 14.5, -3.0, 21.0, 1e9):
        (sel,) = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *rect, 0, 0, p7), 0).commands
        assert sel.frame_index == 19, p7
    assert c.stats.selections_stamped == 3 and c.stats.commands_accepted == 9


def test_a_track_command_before_anything_was_sent_starts_on_the_next_frame():
    c = _component()
    (sel,) = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.25, 0.5, 0.3, 0.55, 0, 0, 3.0), 0).commands
    assert sel.frame_index is None and c.stats.selections_stamped == 0


@pytest.mark.parametrize("roi, why", [
    ((0.2, 0.2, 0.2, 0.3), "empty"),              # zero width
    ((0.3, 0.3, 0.2, 0.4), "empty"),              # inverted (negative width)
    ((float("nan"), 0.2, 0.3, 0.3), "non-finite"),
    ((0.9, 0.9, 1.2, 1.1), "outside the image"),
    ((-0.1, 0.1, 0.1, 0.2), "outside the image"),  # negative coordinate
    ((0.0, 0.0, 1.0, 1.0), "larger than"),         # absurdly large (whole image)
    ((0.5, 0.5, 0.501, 0.501), "too small"),       # below 4 px
])
def test_bad_rectangles_are_denied_without_a_command(roi, why):
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *roi), 0)
    ack, text = out.messages
    assert (ack.get_type(), ack.result) == ("COMMAND_ACK", mavlink.MAV_RESULT_DENIED)
    # the reason, for the operator: a STATUSTEXT after the ack (as it arrives over the link)
    text = _wire(text, mavlink.MAVLink(None, srcSystem=1, srcComponent=100))
    assert text.severity == mavlink.MAV_SEVERITY_WARNING
    assert text.text.startswith("rectangle denied: ") and why in text.text, text.text
    assert out.commands == [] and c.stats.commands_denied == 1
    assert _wire(c.tracking_status()).tracking_status == mavlink.CAMERA_TRACKING_STATUS_FLAGS_IDLE


def test_a_rectangle_of_exactly_the_minimum_size_is_accepted():
    # 4 px in normalised coordinates: (x2 - x1) * W comes out 3.99999... in floating point
    for x1 in (0.1, 0.3, 0.7):
        c = _component()
        out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, x1, 0.5, x1 + 4 / W, 0.5 + 4 / H), 0)
        assert out.messages[0].result == mavlink.MAV_RESULT_ACCEPTED, x1
        assert out.commands[0].box.w_px == pytest.approx(4.0, abs=1e-3)


@pytest.mark.parametrize("size", [(640, 480), (320, 240), (752, 480), (1920, 1080)])
@pytest.mark.parametrize("radius", [0.0, 0.001, 0.003, 0.007])
def test_a_point_with_a_small_radius_selects_the_smallest_box(size, radius):
    # radius 0 is a click: the smallest box (4 px), not a refusal; the clamped 4 px box used to
    # fail its own size check by rounding ("too small (4.0x4.0 px)")
    w, h = size
    c = CameraComponent(system_id=1, width_px=w, height_px=h, start_us=0)
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, radius), 0)
    assert [m.get_type() for m in out.messages] == ["COMMAND_ACK"]
    assert out.messages[0].result == mavlink.MAV_RESULT_ACCEPTED
    (sel,) = out.commands
    side = max(4.0, 2 * radius * w)
    assert (sel.box.w_px, sel.box.h_px) == pytest.approx((side, side))
    assert (sel.box.cx_px, sel.box.cy_px) == pytest.approx((0.5 * w - 0.5, 0.5 * h - 0.5))


@pytest.mark.parametrize("x, y, left, top", [
    (0.01, 0.5, True, None), (0.0, 0.0, True, True), (1.0, 1.0, False, False), (0.999, 0.002, False, True),
])
def test_a_point_at_the_edge_selects_the_box_touching_the_edge(x, y, left, top):
    # the page's click (radius 0.02) near the edge: the box is shifted inside, not refused
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, x, y, 0.02), 0)
    assert out.messages[0].result == mavlink.MAV_RESULT_ACCEPTED and len(out.messages) == 1
    b = out.commands[0].box
    assert (b.w_px, b.h_px) == pytest.approx((0.04 * W, 0.04 * W))  # the size asked for, kept
    # edges: x_px is the left pixel's centre, so the image's left edge is x_px = -0.5
    lo_x, hi_x, lo_y, hi_y = b.x_px + 0.5, b.x_px + 0.5 + b.w_px, b.y_px + 0.5, b.y_px + 0.5 + b.h_px
    assert lo_x >= -1e-9 and hi_x <= W + 1e-9 and lo_y >= -1e-9 and hi_y <= H + 1e-9
    assert (lo_x == pytest.approx(0.0)) if left else (hi_x == pytest.approx(W))
    if top is not None:
        assert (lo_y == pytest.approx(0.0)) if top else (hi_y == pytest.approx(H))
    else:
        assert b.cy_px == pytest.approx(y * H - 0.5)
    # the status reports the selected box's centre
    st = _wire(c.tracking_status())
    assert st.point_x == pytest.approx((lo_x + hi_x) / 2 / W, abs=1e-6)
    assert st.point_y == pytest.approx((lo_y + hi_y) / 2 / H, abs=1e-6)


@pytest.mark.parametrize("point, why", [
    ((0.5, 0.5, -1.0), "negative radius"),
    ((0.5, 0.5, float("nan")), "non-finite"),
    ((1.2, 0.5, 0.0), "outside the image"),
    ((0.5, -0.1, 0.0), "outside the image"),
    ((0.5, 0.5, 0.3), "larger than"),
])
def test_bad_points_are_denied_with_the_reason(point, why):
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, *point), 0)
    ack, text = out.messages
    assert ack.result == mavlink.MAV_RESULT_DENIED and out.commands == []
    text = _wire(text, mavlink.MAVLink(None, srcSystem=1, srcComponent=100))
    assert text.text.startswith("point denied: ") and why in text.text, text.text


def test_track_point_and_stop():
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.02), 0)
    (sel,) = out.commands
    assert sel.box.w_px == pytest.approx(2 * 0.02 * W) and sel.box.cx_px == pytest.approx(0.5 * W - 0.5)
    st = _wire(c.tracking_status())
    assert (st.tracking_mode, st.point_x, st.radius) == (mavlink.CAMERA_TRACKING_MODE_POINT, 0.5, pytest.approx(0.02))
    assert math.isnan(st.rec_top_x)
    assert c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, -1.0), 0).messages[0].result == \
        mavlink.MAV_RESULT_DENIED
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_STOP_TRACKING), 0)
    assert out.commands == [StopTracking()] and out.messages[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert c.tracking_status().tracking_mode == mavlink.CAMERA_TRACKING_MODE_NONE


def test_status_stream_at_requested_interval_and_stop():
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS,
                         100_000), 10_000_000)
    assert out.messages[0].result == mavlink.MAV_RESULT_ACCEPTED
    n = sum(m.get_type() == "CAMERA_TRACKING_IMAGE_STATUS"
            for t in range(10_000_000, 11_000_000, 20_000) for m in c.tick(t).messages)
    assert n == 10  # 1 s at 10 Hz
    c.receive(_cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS, -1), 0)
    assert not any(m.get_type() == "CAMERA_TRACKING_IMAGE_STATUS"
                   for t in range(11_000_000, 12_000_000, 20_000) for m in c.tick(t).messages)
    out = c.receive(_cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 1000), 0)
    assert out.messages[0].result == mavlink.MAV_RESULT_DENIED


def test_addressing_and_unsupported_commands():
    c = _component()
    assert c.receive(_cmd(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, target_component=1), 0).messages == []
    out = c.receive(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), 0)
    assert out.messages[0].result == mavlink.MAV_RESULT_UNSUPPORTED
    # a broadcast we do not handle is silently ignored (it was meant for someone else)
    assert c.receive(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_component=0), 0).messages == []


def test_every_refusal_reason_fits_one_statustext():
    from onboard.camera_component import point_roi, roi_problem

    reasons = {roi_problem(*roi, width_px=W, height_px=H) for roi in (
        (0.2, 0.2, 0.2, 0.3), (float("nan"), 0, 0, 0), (-1, 0, 0, 0), (0, 0, 1, 1), (0.5, 0.5, 0.5001, 0.9))}
    reasons |= {point_roi(*pt, width_px=W, height_px=H)[1] for pt in (
        (0.5, 0.5, -1), (0.5, 0.5, float("inf")), (2, 0, 0), (0.5, 0.5, 0.4))}
    assert None not in reasons and len(reasons) == 7  # two are shared
    for why in reasons:
        assert len(f"rectangle denied: {why}".encode()) <= 50, why


# ------------------------------------------------------------------------------- compliance review 4


def _cmd_from(command, *params, confirmation=0, target_component=100, src=(255, 190)):
    p = list(params) + [0.0] * (7 - len(params))
    return _wire(mavlink.MAVLink_command_long_message(1, target_component, command, confirmation, *p),
                 mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))


def _acks(out):
    return [(m.command, m.result) for m in out.messages if m.get_type() == "COMMAND_ACK"]


@pytest.mark.parametrize("command, params", [
    (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, (0.25, 0.5, 0.3, 0.55)),
    (mavlink.MAV_CMD_CAMERA_TRACK_POINT, (0.5, 0.5, 0.02, float("nan"))),  # MAVSDK: camera id NaN
])
def test_a_retransmitted_track_command_is_acked_again_but_not_carried_out_again(command, params):
    # the ACK was lost; the client sends the command again, with confirmation 1.. (the MAVLink
    # command protocol, QGC) or, as MAVSDK 4.1 does, the same command with confirmation 0.  It used
    # to start a new selection on the frame shown now, moving the operator's box
    c = _component()
    ground_has_had(c, 5, previews=(4,))
    first = c.receive(_cmd_from(command, *params), 10_000_000)
    assert _acks(first) == [(command, mavlink.MAV_RESULT_ACCEPTED)] and len(first.commands) == 1
    c.on_preview(9)  # the operator's picture moved on meanwhile
    for t_us, confirmation in ((10_500_000, 0), (11_500_000, 1), (14_000_000, 2), (17_500_000, 3)):
        again = c.receive(_cmd_from(command, *params, confirmation=confirmation), t_us)
        assert _acks(again) == [(command, mavlink.MAV_RESULT_ACCEPTED)], t_us
        assert again.commands == [], t_us
        ack = _wire(again.messages[0], mavlink.MAVLink(None, srcSystem=1, srcComponent=100))
        assert (ack.target_system, ack.target_component) == (255, 190)
    assert c.stats.commands_repeated == 4 and c.stats.commands_accepted == 1
    # long after the last copy: a new command
    (sel,) = c.receive(_cmd_from(command, *params), 17_500_000 + 4_000_001).commands
    assert sel.frame_index == 9


def test_a_different_command_params_or_sender_is_a_new_command():
    c = _component()
    rect = (0.25, 0.5, 0.3, 0.55)
    R, P, X = (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_CMD_CAMERA_TRACK_POINT,
               mavlink.MAV_CMD_CAMERA_STOP_TRACKING)
    assert len(c.receive(_cmd_from(R, *rect), 0).commands) == 1
    assert len(c.receive(_cmd_from(R, 0.25, 0.5, 0.3, 0.56), 100_000).commands) == 1  # other params
    assert len(c.receive(_cmd_from(R, *rect), 200_000).commands) == 1  # params back: new again
    assert len(c.receive(_cmd_from(R, *rect, src=(254, 190)), 300_000).commands) == 1  # other sender
    assert c.receive(_cmd_from(R, *rect), 400_000).commands == []  # repeat of (255, 190)'s last
    # track, stop, the same track: the operator selected the same box again
    assert c.receive(_cmd_from(X), 500_000).commands == [StopTracking()]
    assert len(c.receive(_cmd_from(R, *rect), 600_000).commands) == 1
    assert len(c.receive(_cmd_from(P, 0.5, 0.5, 0.02), 700_000).commands) == 1
    # a repeated stop is carried out again (it is idempotent), as a repeated request is answered
    assert c.receive(_cmd_from(X), 800_000).commands == [StopTracking()]
    assert c.receive(_cmd_from(X), 900_000).commands == [StopTracking()]
    req = _cmd_from(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION)
    for t in (1_000_000, 1_100_000):
        assert [m.get_type() for m in c.receive(req, t).messages] == ["COMMAND_ACK", "CAMERA_INFORMATION"]
    assert c.stats.commands_repeated == 1


def test_the_ack_of_a_numbered_track_command_echoes_its_number():
    """Our ground station numbers each track command in param6 (reserved); the ACK's
    result_param2 echoes it, so a late ACK of a box the operator replaced is not taken for the
    new box's.  A command without a number (QGroundControl's 0, MAVSDK's NaN) gets 0 as before;
    the same box sent again under a new number is a new selection, not a retransmission."""
    c = _component()
    ground_has_had(c, 5, previews=(4,))
    R = mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE
    rect = (0.25, 0.5, 0.3, 0.55)

    def ack(out):
        (m,) = [m for m in out.messages if m.get_type() == "COMMAND_ACK"]
        return _wire(m, mavlink.MAVLink(None, srcSystem=1, srcComponent=100))

    first = c.receive(_cmd_from(R, *rect, 0.0, 7.0), 1_000_000)
    assert ack(first).result_param2 == 7 and len(first.commands) == 1
    again = c.receive(_cmd_from(R, *rect, 0.0, 8.0), 1_100_000)  # the same box, drawn again
    assert ack(again).result_param2 == 8 and len(again.commands) == 1
    for k, unnumbered in enumerate((0.0, float("nan"), 2.5, -1.0)):
        out = c.receive(_cmd_from(mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.02, 0.0, 0.0, unnumbered),
                        2_000_000 + k * 100_000)
        assert ack(out).result_param2 == 0, unnumbered


def test_a_retransmitted_denied_track_command_gets_its_denial_again():
    c = _component()
    bad = (0.2, 0.2, 0.2, 0.3)
    assert _acks(c.receive(_cmd_from(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *bad), 0)) == [
        (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_RESULT_DENIED)]
    out = c.receive(_cmd_from(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *bad, confirmation=1), 500_000)
    assert _acks(out) == [(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_RESULT_DENIED)]
    assert out.commands == [] and c.stats.commands_denied == 1


@pytest.mark.parametrize("command, params", [
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (float("nan"),)),
    (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000)),
])
def test_a_broadcast_request_for_a_message_we_do_not_provide_is_not_answered(command, params):
    # the autopilot answers it; our DENIED raced its real answer
    c = _component()
    assert c.receive(_cmd(command, *params, target_component=0), 0).messages == []
    assert c.stats.commands_denied == 0 and c.stats.commands_ignored == 1
    # addressed to the camera, it is refused as before
    assert _acks(c.receive(_cmd(command, *params), 0)) == [(command, mavlink.MAV_RESULT_DENIED)]


def test_a_broadcast_request_for_what_we_provide_is_answered():
    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                         target_component=0), 0)
    assert [m.get_type() for m in out.messages] == ["COMMAND_ACK", "CAMERA_INFORMATION"]
    out = c.receive(_cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, TRACKING_ID, -5, target_component=0), 0)
    assert _acks(out) == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_DENIED)]  # ours, bad


TRACKING_ID = mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS
RECT = (0.25, 0.5, 0.3, 0.55)


@pytest.mark.parametrize("command, params", [
    (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, RECT + (101,)),        # param5
    (mavlink.MAV_CMD_CAMERA_TRACK_POINT, (0.5, 0.5, 0.02, 101)),    # param4
    (mavlink.MAV_CMD_CAMERA_TRACK_POINT, (0.5, 0.5, 0.02, 3)),      # a camera on the autopilot
    (mavlink.MAV_CMD_CAMERA_STOP_TRACKING, (101,)),                  # param1
])
def test_a_command_for_another_camera_id_is_not_carried_out(command, params):
    c = _component()
    c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.1, 0.1, 0.2, 0.2), 0)  # we track
    # broadcast: silently ignored (camera 101 answers it)
    out = c.receive(_cmd(command, *params, target_component=0), 100_000)
    assert out.messages == [] and out.commands == []
    assert _wire(c.tracking_status()).rec_top_x == pytest.approx(0.1)  # our tracking untouched
    # addressed to us: DENIED with the reason
    out = c.receive(_cmd(command, *params), 200_000)
    assert _acks(out) == [(command, mavlink.MAV_RESULT_DENIED)] and out.commands == []
    text = _wire(out.messages[1], mavlink.MAVLink(None, srcSystem=1, srcComponent=100)).text
    assert "denied: for camera" in text and str(int(params[-1])) in text, text
    assert _wire(c.tracking_status()).tracking_mode == mavlink.CAMERA_TRACKING_MODE_RECTANGLE


@pytest.mark.parametrize("camera_id", [0.0, float("nan"), 100.0])
def test_camera_id_zero_nan_or_ours_means_us(camera_id):
    c = _component()
    for target in (0, 100):
        out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, camera_id,
                             target_component=target), target)
        assert _acks(out) == [(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_RESULT_ACCEPTED)]
        assert len(out.commands) == 1
        out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, camera_id, target_component=target), target)
        assert out.commands == [StopTracking()]


def test_the_status_stays_normalised_when_the_box_reaches_over_the_edge():
    from onboard.core.types import Box, FrameResult

    c = CameraComponent(system_id=1, width_px=320, height_px=256, start_us=0)
    c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.0, 0.0, 0.2, 0.2), 0)
    c.on_result(FrameResult(1, 0, None, Box(-20.0, -10.0, 64.0, 51.0), 0.5, None, (), 0.0, "ok"))
    st = _wire(c.tracking_status())
    assert (st.rec_top_x, st.rec_top_y) == (0.0, 0.0)  # the part inside the image
    assert st.rec_bottom_x == pytest.approx((-20 + 0.5 + 64) / 320) and st.rec_bottom_y == pytest.approx(41.5 / 256)
    c.on_result(FrameResult(2, 0, None, Box(300.0, 240.0, 64.0, 51.0), 0.5, None, (), 0.0, "ok"))
    st = _wire(c.tracking_status())
    assert st.rec_top_x == pytest.approx(300.5 / 320) and st.rec_top_y == pytest.approx(240.5 / 256)
    assert (st.rec_bottom_x, st.rec_bottom_y) == (1.0, 1.0)
    c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0.02, 0.02, 0.05), 0)
    c.on_result(FrameResult(3, 0, None, Box(-40.0, -40.0, 32.0, 32.0), 0.5, None, (), 0.0, "ok"))
    st = _wire(c.tracking_status())
    assert (st.point_x, st.point_y) == (0.0, 0.0) and st.radius == pytest.approx(0.05)
    for v in (st.rec_top_x, st.rec_top_y, st.rec_bottom_x, st.rec_bottom_y):
        assert math.isnan(v)


def test_camera_information_carries_the_identity_it_is_given():
    from onboard.camera_component import CameraIdentity

    c = CameraComponent(system_id=1, width_px=W, height_px=H, start_us=0,
                        identity=CameraIdentity(focal_length_mm=3.5, sensor_width_mm=3.68, sensor_height_mm=2.76))
    info = _wire(c.camera_information(0))
    assert (info.focal_length, info.sensor_size_h, info.sensor_size_v) == pytest.approx((3.5, 3.68, 2.76))


def test_set_message_interval_only_minus_one_stops_and_the_floor_is_the_tick():
    c = _component()
    S = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    assert _acks(c.receive(_cmd(S, TRACKING_ID, 100_000), 0)) == [(S, mavlink.MAV_RESULT_ACCEPTED)]
    for bad in (-2, -0.5, -1e6, float("nan"), float("-inf")):
        assert _acks(c.receive(_cmd(S, TRACKING_ID, bad), 0)) == [(S, mavlink.MAV_RESULT_DENIED)], bad
        assert c.status_interval_us == 100_000, bad  # the stream goes on as it was
    c.receive(_cmd(S, TRACKING_ID, 0), 0)
    assert c.status_interval_us == 200_000  # 0: the default rate
    # below the floor (the service's 20 ms tick): accepted, streamed at the floor
    from onboard.camera_component import MIN_STATUS_INTERVAL_US
    from onboard.service import TICK_S

    assert MIN_STATUS_INTERVAL_US == round(TICK_S * 1e6) == 20_000
    assert _acks(c.receive(_cmd(S, TRACKING_ID, 1_000), 10_000_000)) == [(S, mavlink.MAV_RESULT_ACCEPTED)]
    assert c.status_interval_us == 20_000
    n = sum(m.get_type() == "CAMERA_TRACKING_IMAGE_STATUS"
            for t in range(10_000_000, 11_000_000, 10_000) for m in c.tick(t).messages)
    assert n == 50
    c.receive(_cmd(S, TRACKING_ID, -1), 0)
    assert c.status_interval_us is None


def test_a_track_command_before_the_first_frame_is_accepted_as_the_docstring_says():
    import onboard.camera_component as cc

    c = _component()
    out = c.receive(_cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), 0)
    assert _acks(out) == [(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_RESULT_ACCEPTED)]
    assert out.commands[0].frame_index is None  # the next frame
    # the docstring used to promise FAILED for "no camera frame seen yet", which was never sent
    assert "no camera frame seen yet" not in cc.__doc__
    assert "FAILED and TEMPORARILY_REJECTED are not used" in cc.__doc__


def test_request_camera_information_param1():
    c = _component()
    R = mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION
    out = c.receive(_cmd(R, 1), 0)
    assert [m.get_type() for m in out.messages] == ["COMMAND_ACK", "CAMERA_INFORMATION"]
    out = c.receive(_cmd(R, 0), 0)  # "no action"
    assert _acks(out) == [(R, mavlink.MAV_RESULT_ACCEPTED)] and len(out.messages) == 1
    for bad in (2, 0.5, -1, float("nan")):
        out = c.receive(_cmd(R, bad), 0)
        assert _acks(out) == [(R, mavlink.MAV_RESULT_DENIED)] and len(out.messages) == 1, bad


@pytest.mark.parametrize("step_us", [-600_000_000, -1_500_000, 600_000_000])
def test_a_step_of_the_clock_neither_silences_nor_bursts_the_periodic_messages(step_us):
    """tick() runs on the companion's wall clock, which NTP/chrony/GPS time may step: stepped
    back 10 min, no HEARTBEAT or status went out for 10 min (the ground dropped the camera);
    stepped forward, the heartbeat went out twice in 20 ms."""
    c = _component()
    c.receive(_cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, TRACKING_ID, 100_000), 1_000_000)

    def sent(start_us, seconds):
        types = [m.get_type() for t in range(start_us, start_us + seconds * 1_000_000, 20_000)
                 for m in c.tick(t).messages]
        return types.count("HEARTBEAT"), types.count("CAMERA_TRACKING_IMAGE_STATUS")

    assert sent(1_000_000, 3) == (3, 30)  # 1 Hz and 10 Hz; both due next at 4 s
    stepped_us = 4_000_000 + step_us
    # every step here leaves both overdue or more than a period ahead: sent now, once
    assert sorted(m.get_type() for m in c.tick(stepped_us).messages) == \
        ["CAMERA_TRACKING_IMAGE_STATUS", "HEARTBEAT"]
    # then on rate from the step (the 3 s after it): no gap, no second one catching up
    assert sent(stepped_us + 20_000, 3) == (3, 30)


def test_heartbeat_says_critical_when_the_frames_stop_after_the_clock_stepped_back():
    """The clock stepped back 10 min (NTP), then the camera was unplugged: the last result's
    capture time stood 10 min ahead of the clock, and the HEARTBEAT said ACTIVE for those 10 min."""
    from onboard.camera_component import FRAMES_STOPPED_US
    from onboard.core.types import FrameResult

    c = _component()
    t_us = 700_000_000
    c.on_result(FrameResult(7, t_us, None, None, None, None, (), 1.0, "ok"))
    stepped = t_us - 600_000_000
    states = [c.heartbeat(stepped + k * 1_000_000).system_status for k in range(6)]
    assert states[:4] == [mavlink.MAV_STATE_ACTIVE] * 4  # 0..3 s since the step: not yet
    assert states[4:] == [mavlink.MAV_STATE_CRITICAL] * 2
    assert (FRAMES_STOPPED_US // 1_000_000) == 3


def test_elapsed_counts_only_forward_moves():
    from onboard.elapsed import Elapsed

    e = Elapsed(1_000)
    assert e.at(1_500) == 500
    assert e.at(200) == 500  # stepped back: nothing added, the count goes on from here
    assert e.at(700) == 1_000
    e.restart(5_000)
    assert e.at(4_000) == 0 and e.at(4_250) == 250


@pytest.mark.parametrize("command, params", [
    (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, (0.0, 0.0, 0.05, 0.05)),     # the top-left corner
    (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, (0.3, 0.0, 0.35, 0.06)),     # the top edge
    (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, (0.95, 0.94, 1.0, 1.0)),     # the bottom-right corner
    (mavlink.MAV_CMD_CAMERA_TRACK_POINT, (0.0, 0.0, 0.02)),               # a click in the corner
    (mavlink.MAV_CMD_CAMERA_TRACK_POINT, (1.0, 1.0, 0.02)),
])
def test_a_box_at_the_image_edge_that_the_camera_accepts_the_engine_tracks(command, params):
    # the camera acked the top and left edges "accepted" with x = x1·W − 0.5 = −0.5, and the
    # engine then refused them ("ROI [-0.5, -0.5, ...] is not inside the image"), said on one
    # frame's status only
    from onboard.core.engine import validate_roi
    from onboard.core.types import CameraModel

    camera = CameraModel.from_sensor(width_px=W, height_px=H, focal_length_mm=3.5, sensor_width_mm=4.8,
                                     sensor_height_mm=3.6, fps=15.0)
    out = _component().receive(_cmd(command, *params), 0)
    assert out.messages[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert validate_roi(out.commands[0].box, camera) is None, out.commands[0].box
