"""The pure link model: made-up times in, exact figures out (no sockets, no clock)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from groundstation.link_model import CameraTracking, LinkModel
from groundstation.receiver import Endpoint, tracking_from, vehicle_fields
from onboard.wire import LinkStats, ResultMessage, StatusMessage


def _r(frame: int, status: str = "ok", track=(1.0, 2.0, 3.0, 4.0)) -> ResultMessage:
    return ResultMessage(frame=frame, t_us=frame, prev_from_cur=None, track=track, score=float("nan"),
                         window=None, objects=((0.0, 0.0, float("inf"), 1.0), (1.0, 1.0, 2.0, 2.0)),
                         ms=3.0, status=status, yaw_rad=math.pi / 2)


def test_link_lost_after_threshold_and_recovers():
    m = LinkModel()
    assert m.link_lost(0.0) and m.alarms(0.0)[0]["kind"] == "link"
    m.on_message(_r(0), 10.0)
    assert not m.link_lost(11.5) and m.alarms(11.5) == []
    assert m.link_lost(11.51)
    assert m.alarms(12.0) == [{"kind": "link", "level": "alarm", "text": "LINK LOST: no packet for 2.0 s"}]
    m.on_message(_r(1), 12.0)
    assert not m.link_lost(12.0)


def test_fps_over_window_and_degraded_alarm():
    m = LinkModel()
    for i in range(31):
        m.on_message(_r(i), 100.0 + i / 15)
    assert m.fps(102.0) == pytest.approx(15.0)
    assert m.fps(110.0) == 0.0  # nothing in the last two seconds
    m.on_message(_r(31, "stale attitude (180 ms)"), 102.1)
    kinds = [a["kind"] for a in m.alarms(102.1)]
    assert kinds == ["degraded"] and m.degraded_received == 1
    # a late (reordered) older result does not replace the newest on screen
    m.on_message(_r(20), 102.2)
    assert m.result.frame == 31


def test_snapshot_is_json_clean():
    import json

    m = LinkModel(vehicle_configured=True)
    m.on_message(_r(5), 1.0)
    m.on_message(StatusMessage(t_us=1, fps=float("nan"), budget_misses=2, dropped_frames=1,
                               log_state="stopped: disk full", log_alarm=True, log_dropped=7), 1.0)
    m.on_datagram(1.0, LinkStats(received=12, bad=1, lost=2, duplicates=1))
    s = m.snapshot(1.2)
    json.dumps(s, allow_nan=False)
    assert s["result"]["score"] is None and s["result"]["yaw_deg"] == 90.0
    assert s["result"]["objects"] == [[1.0, 1.0, 2.0, 2.0]]  # the non-finite box is not drawn
    assert s["link"]["loss"] == pytest.approx(2 / 12, abs=1e-4)  # 10 distinct arrived, 2 lost
    assert [a["kind"] for a in s["alarms"]] == ["log", "vehicle"]
    assert s["onboard"]["fps"] is None


def test_recent_loss_window():
    m = LinkModel()
    m.on_datagram(0.0, LinkStats(received=100, lost=50))
    m.on_datagram(10.0, LinkStats(received=200, lost=50))
    m.on_datagram(12.0, LinkStats(received=290, lost=60))
    assert m.recent_loss(12.0) == pytest.approx(10 / 100)  # the 10 s sample is inside 5 s
    assert m.recent_loss(30.0) is None


def test_vehicle_messages_to_plain_values():
    gpi = mavlink.MAVLink_global_position_int_message(0, 473977420, 85455940, 500000, 12345, 0, 0, 0, 9000)
    assert vehicle_fields(gpi) == {"altitude_m": 12.345, "lat_deg": pytest.approx(47.397742),
                                   "lon_deg": pytest.approx(8.545594), "yaw_deg": 90.0}
    gps = mavlink.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 0, 0, 0, 0, 11)
    assert vehicle_fields(gps) == {"gps_fix": 3, "satellites": 11}
    sys = mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 15800, -1, 76, 0, 0, 0, 0, 0, 0)
    assert vehicle_fields(sys) == {"battery_pct": 76.0, "battery_v": 15.8}
    unknown = mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 65535, -1, -1, 0, 0, 0, 0, 0, 0)
    assert vehicle_fields(unknown) == {}
    st = mavlink.MAVLink_camera_tracking_image_status_message(
        mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, mavlink.CAMERA_TRACKING_MODE_RECTANGLE, 1,
        float("nan"), float("nan"), float("nan"), 0.1, 0.2, 0.3, 0.4, 0)
    t = tracking_from(st)
    assert t == CameraTracking("active", "rectangle", pytest.approx((0.1, 0.2, 0.3, 0.4)), None)


def test_endpoints():
    assert Endpoint.parse("udpout:127.0.0.1:14550") == Endpoint("udpout", "127.0.0.1", 14550)
    assert Endpoint.parse("udpin:0.0.0.0:14551") == Endpoint("udpin", "0.0.0.0", 14551)
    assert Endpoint.parse("127.0.0.1:5760") == Endpoint("udpout", "127.0.0.1", 5760)
    assert Endpoint.parse("udpout:[::1]:14550") == Endpoint("udpout", "::1", 14550)
    for bad in ("udpout:host", "udpin:h:0", "udpin:h:99999", ":14550", "h:p", "tcp:127.0.0.1:5760",
                "serial:/dev/ttyUSB0:57600"):
        with pytest.raises(ValueError):
            Endpoint.parse(bad)


def test_a_camera_tracking_status_that_stopped_is_not_the_state():
    # a restarted camera streams no CAMERA_TRACKING_IMAGE_STATUS until asked again; its last
    # "active" held the page at "tracking" for good, over results that had no track
    model = LinkModel()
    model.on_tracking(CameraTracking("active", "rectangle", (0.1, 0.2, 0.3, 0.4), None), 10.0)
    model.on_message(ResultMessage(frame=1, t_us=1, prev_from_cur=None, track=None, score=None,
                                   window=None, objects=(), ms=1.0, status="ok"), 10.0)
    assert model.snapshot(10.5)["tracking_state"] == "tracking"
    # the downlink goes on (a lost one would make it "unknown")
    model.on_message(ResultMessage(frame=2, t_us=2, prev_from_cur=None, track=None, score=None,
                                   window=None, objects=(), ms=1.0, status="ok"), 11.0)
    later = model.snapshot(10.0 + model.lost_after_s + 0.1)
    assert later["tracking_state"] == "idle" and later["camera_tracking"] is None


def test_the_camera_is_asked_again_for_its_tracking_status_when_it_stops():
    # asked only until the first status came: a camera restarted after that was never asked again
    import asyncio

    from groundstation.commands import CommandSender
    from groundstation.receiver import VehicleLink

    now = [0.0]
    sender = CommandSender(target_system=1)
    link = VehicleLink(LinkModel(), sender, Endpoint.parse("udpout:127.0.0.1:9"), clock=lambda: now[0])
    sent: list[bytes] = []
    link.transmit = sent.append  # type: ignore[method-assign]
    status = mavlink.MAVLink_camera_tracking_image_status_message(
        mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, mavlink.CAMERA_TRACKING_MODE_RECTANGLE, 1,
        0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0)
    camera = mavlink.MAVLink(None, srcSystem=1, srcComponent=sender.target_component)
    datagram = status.pack(camera)

    def asks() -> int:  # datagrams one turn of the link's loop sends
        sent.clear()

        async def one_turn():
            task = asyncio.ensure_future(link.run(period_s=10.0))
            await asyncio.sleep(0)
            task.cancel()
        asyncio.run(one_turn())
        return len(sent)

    before = asks()  # heartbeat, camera information, the tracking stream
    link.datagram_received(datagram, ("127.0.0.1", 9))
    assert link.status_streaming and asks() == before - 1
    now[0] += link.model.lost_after_s + 0.5  # the camera went quiet (restarted)
    assert not link.status_streaming and asks() == before


def test_the_cameras_reason_goes_with_the_command_it_refused():
    from groundstation.link_model import CommandRecord

    model = LinkModel()
    model.on_camera_text("rectangle denied: too small (2.0x3.0 px, min 4)", 0.5)  # an older one
    model.on_command(CommandRecord("track_point", (0.5, 0.5, 0.0), "denied", 1.0, 1.1))
    assert model.snapshot(1.2)["command"]["reason"] is None
    model.on_camera_text("point denied: larger than the trackable size", 1.15)
    assert model.snapshot(1.2)["command"]["reason"] == "point denied: larger than the trackable size"
    model.on_command(CommandRecord("track_point", (0.5, 0.5, 0.01), "accepted", 2.0, 2.1))
    assert model.snapshot(2.2)["command"]["reason"] is None


def test_the_onboard_status_is_marked_stale_when_the_link_is_lost():
    # after a stop the page went on showing fps 30 and log "recording" beside LINK LOST
    model = LinkModel()
    model.on_message(StatusMessage(t_us=1, fps=30.0, budget_misses=0, dropped_frames=0, log_state="recording",
                                   log_alarm=False, log_dropped=0), 1.0)
    assert model.snapshot(1.5)["onboard"]["stale"] is False
    later = model.snapshot(1.0 + model.lost_after_s + 0.1)
    assert later["onboard"]["stale"] is True and later["link"]["lost"]


def test_a_stray_datagram_does_not_take_the_udpin_commands_address():
    """`--vehicle udpin:`: the commands went to whoever sent the last datagram, so a port scan or
    another ground tool took them over.  Only a datagram with a MAVLink message of the vehicle's
    system moves the address."""
    import asyncio
    import socket

    from groundstation.commands import CommandSender
    from groundstation.receiver import open_vehicle_link

    async def main():
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        sender = CommandSender(target_system=1)
        link = await open_vehicle_link(LinkModel(), sender, Endpoint.parse(f"udpin:127.0.0.1:{port}"))
        vehicle, stray, other = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3))
        try:
            for s in (vehicle, stray, other):
                s.bind(("127.0.0.1", 0))
            camera = mavlink.MAVLink(None, srcSystem=1, srcComponent=sender.target_component)
            hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID,
                                                   0, 0, mavlink.MAV_STATE_ACTIVE, 3)
            vehicle.sendto(hb.pack(camera), ("127.0.0.1", port))
            await asyncio.sleep(0.1)
            assert link.peer == vehicle.getsockname()
            stray.sendto(b"\x00" * 20, ("127.0.0.1", port))  # not MAVLink
            gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)  # another system's
            other.sendto(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3).pack(gcs), ("127.0.0.1", port))
            await asyncio.sleep(0.1)
            return link.peer, vehicle.getsockname()
        finally:
            link.transport.close()
            for s in (vehicle, stray, other):
                s.close()

    peer, vehicle = asyncio.run(main())
    assert peer == vehicle


def test_a_lost_link_does_not_leave_the_last_result_as_the_tracking_state():
    # with the downlink gone (and no camera status heard) the page showed "tracking" in green
    # beside LINK LOST, from a result seconds old
    m = LinkModel()
    m.on_message(_r(3), 1.0)
    assert m.tracking_state(1.5) == "tracking"
    assert m.tracking_state(1.0 + m.lost_after_s + 0.1) == "unknown"
    assert m.snapshot(5.0)["tracking_state"] == "unknown"
    # the camera's own status (the vehicle link) is now, downlink or not
    m.on_tracking(CameraTracking("active", "rectangle", (0.1, 0.1, 0.2, 0.2)), 4.9)
    assert m.tracking_state(5.0) == "tracking"
    m.on_message(_r(4, track=None), 6.45)
    assert m.tracking_state(6.5) == "idle"  # the camera's status too old; the link back


def test_previews_are_kept_by_frame_with_their_own_frames_result():
    from onboard.wire import PreviewMessage

    from groundstation.link_model import PREVIEWS_KEPT

    m = LinkModel()
    for f in range(60):
        m.on_message(_r(f, track=(float(f), 0.0, 5.0, 5.0)), 1.0 + f / 10)
        if f % 3 == 0:  # previews every third frame, as the real service sends them
            m.on_message(PreviewMessage(f, f * 100, bytes([f])), 1.05 + f / 10)
    m.on_message(_r(60), 7.1)
    assert m.preview_for(57).jpeg == bytes([57]) and m.preview_for(58) is None
    assert m.preview_for(57 - 3 * PREVIEWS_KEPT) is None  # no longer kept
    assert m.preview_for(57 - 3 * (PREVIEWS_KEPT - 1)) is not None
    s = m.snapshot(7.2)
    # the newest result is frame 60; the picture is frame 57, drawn with frame 57's boxes
    assert s["result"]["frame"] == 60
    assert s["preview"]["frame"] == 57 and s["preview"]["result"]["track"] == [57.0, 0.0, 5.0, 5.0]
    assert s["preview"]["age_s"] == pytest.approx(7.2 - (1.05 + 5.7), abs=1e-3)
    m.on_message(PreviewMessage(500, 0, b"x"), 7.3)  # its result never came
    assert m.snapshot(7.3)["preview"]["result"] is None


def _tracked_run(m: LinkModel, frames=range(100, 114), t0_s: float = 1.0) -> None:
    """An onboard run that tracks: a result of each frame (t_us = frame), a preview of every third."""
    from onboard.wire import PreviewMessage

    for f in frames:
        m.on_message(_r(f), t0_s + f / 100)
        if f % 3 == 0:
            m.on_message(PreviewMessage(f, f, bytes([f % 256])), t0_s + f / 100)


def test_an_onboard_restart_drops_the_old_runs_result_and_says_so():
    # after a restart the page kept the old run's result ("tracking", frame 113) and drew its
    # boxes of frame N over the new run's picture N until the new numbers passed 113; the camera's
    # own fresh "idle" lost to the old result's track
    m = LinkModel()
    _tracked_run(m)
    m.on_tracking(CameraTracking("active", "rectangle", (0.1, 0.1, 0.2, 0.2)), 2.1)
    assert m.snapshot(2.2)["tracking_state"] == "tracking" and m.snapshot(2.2)["run"] == 0
    # the decoder saw the sequence numbers start again
    m.on_datagram(5.0, LinkStats(received=50, restarts=1))
    m.on_tracking(CameraTracking("idle", "none"), 5.0)
    m.on_message(ResultMessage(frame=6, t_us=10_000, prev_from_cur=None, track=None, score=None,
                               window=None, objects=(), ms=1.0, status="ok"), 5.0)
    s = m.snapshot(5.1)
    assert s["result"]["frame"] == 6 and s["run"] == 1
    assert m.result_for(105) is None and m.preview_for(105) is None and s["preview"] is None
    assert s["tracking_state"] == "idle" and s["restart_notice"]
    assert [a["kind"] for a in s["alarms"]] == ["restart"] and "select again" in s["alarms"][0]["text"]
    # said until the operator selects again
    from groundstation.link_model import CommandRecord

    m.on_command(CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "pending", 5.5))
    assert not m.snapshot(5.6)["restart_notice"] and m.alarms(5.6) == []


def test_a_restart_voids_the_last_picks_accepted():
    from groundstation.link_model import CommandRecord

    m = LinkModel()
    m.on_command(CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "accepted", 0.5, 0.6))
    _tracked_run(m)
    m.on_datagram(5.0, LinkStats(received=50, restarts=1))
    c = m.snapshot(5.1)["command"]
    assert c["result"] == "accepted" and c["outcome_kind"] == "restart" and "restarted" in c["outcome"]


def test_a_restart_with_no_target_to_lose_raises_no_notice():
    # before any pick, after Stop, or after a refused pick the red "ONBOARD RESTARTED: the old
    # target is lost" stood until the operator's next command: all flight if none came
    from groundstation.link_model import CommandRecord

    for command in (None, CommandRecord("stop_tracking", (), "accepted", 0.5, 0.6),
                    CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "denied", 0.5, 0.6)):
        m = LinkModel()
        if command is not None:
            m.on_command(command)
        for f in range(3):  # results with no track
            m.on_message(ResultMessage(frame=100 + f, t_us=1_000_000 + f, prev_from_cur=None, track=None,
                                       score=None, window=None, objects=(), ms=1.0, status="ok"), 1.0 + f)
        m.on_tracking(CameraTracking("idle", "none"), 3.0)
        m.on_datagram(5.0, LinkStats(received=50, restarts=1))
        m.on_message(ResultMessage(frame=6, t_us=10_000, prev_from_cur=None, track=None, score=None,
                                   window=None, objects=(), ms=1.0, status="ok"), 5.0)
        s = m.snapshot(5.1)
        # the old run's frames are dropped all the same
        assert s["run"] == 1 and s["result"]["frame"] == 6 and m.result_for(101) is None, command
        assert not s["restart_notice"] and [a["kind"] for a in s["alarms"]] == [], (command, s["alarms"])
        assert s["command"] is None or s["command"]["outcome"] is None, command


def test_a_pick_lost_after_its_ack_says_so_on_the_ack_line_and_a_restart_then_is_no_loss():
    # a pick at the edge, accepted, lost five frames later ("target left the image"): the ack line
    # stayed green "accepted" beside a red "lost" whose reason was gone the next frame; a restart
    # after that said "ONBOARD RESTARTED: the old target is lost" of a target already lost
    from groundstation.link_model import CommandRecord

    m = LinkModel()
    m.on_command(CommandRecord("track_rectangle", (0.0, 0.0, 0.05, 0.05), "accepted", 0.5, 0.6))
    for f, status in enumerate(["ok", "ok", "tracker: lost: target left the image", "ok"]):
        m.on_message(ResultMessage(frame=100 + f, t_us=1_000_000 + f, prev_from_cur=None, track=None,
                                   score=None, window=None, objects=(), ms=1.0, status=status), 1.0 + f)
    c = m.snapshot(4.1)["command"]
    assert (c["result"], c["outcome_kind"], c["outcome"]) == (
        "accepted", "lost", "tracker: lost: target left the image"), c
    m.on_datagram(5.0, LinkStats(received=50, restarts=1))
    assert not m.restart_notice()


def test_an_older_frame_captured_later_is_a_new_run():
    # the decoder need not see the restart (a few datagrams of the new run so far): a result of an
    # older frame captured after the newest is the new run's, not a reordered one
    m = LinkModel()
    _tracked_run(m)
    m.on_message(ResultMessage(frame=5, t_us=5_000, prev_from_cur=None, track=None, score=None,
                               window=None, objects=(), ms=1.0, status="ok"), 3.0)
    assert m.result.frame == 5 and m.result_for(113) is None and m.runs == 1
    m.on_message(_r(4), 3.1)  # a reordered one of the new run (captured earlier): not a restart
    assert m.result.frame == 5 and m.runs == 1 and m.result_for(4) is not None
    _tracked_run(m, range(2000, 2010))
    m.on_message(_r(3), 4.0)  # a rebooted computer: its clock starts again with the frames
    assert m.result.frame == 3 and m.runs == 2


def test_a_fresh_idle_camera_status_wins_over_the_results_track():
    m = LinkModel()
    m.on_message(_r(3), 1.0)
    m.on_tracking(CameraTracking("idle", "none"), 1.0)
    assert m.tracking_state(1.1) == "idle"
    assert m.tracking_state(1.0 + m.lost_after_s + 0.1) == "unknown"  # neither is now
    # an "idle" from before a pick: the pick's first tracked result comes before the camera's next
    # status ("active")
    from groundstation.link_model import CommandRecord

    m.on_command(CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "accepted", 3.0, 3.05))
    m.on_tracking(CameraTracking("idle", "none"), 2.9)
    m.on_message(_r(4), 3.1)
    assert m.tracking_state(3.1) == "tracking"
    m.on_tracking(CameraTracking("idle", "none"), 3.2)  # heard after it: the camera tracks nothing
    assert m.tracking_state(3.2) == "idle"


def test_the_engines_word_on_a_pick_stays_with_the_command():
    # "target refused: ..." came after the camera's "accepted", in one frame's status: on screen
    # for 1/15 s, and "accepted" stayed in green over a pick the engine had refused
    from groundstation.link_model import CommandRecord

    m = LinkModel()
    m.on_message(_r(10), 1.0)
    rec = CommandRecord("track_rectangle", (0.0, 0.0, 0.1, 0.1), "pending", 1.05)
    m.on_command(rec)
    m.on_message(_r(11, "target refused: ROI [-0.5, -0.5, 30.08, 30.08] is not inside the 752x480 image; "
                        "background skipped (budget)", track=None), 1.1)
    m.on_command(CommandRecord(rec.name, rec.params, "accepted", rec.sent_s, 1.12))  # its ACK
    for f in range(12, 20):
        m.on_message(_r(f, track=None), 1.1 + f / 100)
    c = m.snapshot(1.5)["command"]
    assert c["result"] == "accepted" and c["outcome_kind"] == "refused"
    assert c["outcome"].startswith("target refused: ROI [-0.5")
    # a new pick: its own word, waiting while it waits, then nothing (applied as drawn)
    m.on_command(CommandRecord("track_point", (0.5, 0.5, 0.02), "accepted", 2.0, 2.1))
    assert m.snapshot(2.1)["command"]["outcome"] is None
    m.on_message(_r(21, "target selection waiting for frame 22"), 2.2)
    assert m.snapshot(2.2)["command"]["outcome_kind"] == "waiting"
    m.on_message(_r(22), 2.3)
    assert m.snapshot(2.3)["command"]["outcome"] is None
    m.on_command(CommandRecord("track_point", (0.5, 0.5, 0.02), "accepted", 3.0, 3.1))
    m.on_message(_r(40, "target picked on frame 30, no longer held: applied to frame 40"), 3.2)
    m.on_message(_r(41), 3.3)
    assert m.snapshot(3.3)["command"]["outcome_kind"] == "late"


def test_the_engines_word_on_an_earlier_pick_is_not_shown_on_the_next_one():
    # the refusal of pick A (drawn on frame 10) reached the ground after pick B (frame 14) was
    # sent: the ack line said "accepted, then target refused" over the target B tracked
    from groundstation.link_model import CommandRecord

    m = LinkModel()
    m.on_message(_r(10), 0.5)
    m.on_command(CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "accepted", 0.5, 0.55,
                               shown_frame=10))
    m.on_message(_r(14), 1.0)
    m.on_command(CommandRecord("track_rectangle", (0.4, 0.4, 0.5, 0.5), "accepted", 1.0, 1.05,
                               shown_frame=14))
    m.on_message(_r(15, "target refused: ROI [740.0, 200.0, 40.0, 30.0] is not inside the 752x480 "
                        "image (picked on frame 10)", track=None), 1.1)
    m.on_message(_r(16, "tracker: lost: low score for too long (picked on frame 10)", track=None), 1.2)
    assert m.snapshot(1.2)["command"]["outcome"] is None
    # B's own word is kept, and one that names no pick (an onboard older than this) counts too
    m.on_message(_r(17, "tracker: lost: target left the image (picked on frame 14)", track=None), 1.3)
    assert m.snapshot(1.3)["command"]["outcome"] == "tracker: lost: target left the image (picked on frame 14)"
    m.on_command(CommandRecord("track_point", (0.5, 0.5, 0.02), "accepted", 2.0, 2.1, shown_frame=20))
    m.on_message(_r(21, "tracker: lost: low score for too long", track=None), 2.2)
    assert m.snapshot(2.2)["command"]["outcome_kind"] == "lost"
    # a pick the ground could not stamp (no preview yet) takes any word, as before
    m.on_command(CommandRecord("track_point", (0.5, 0.5, 0.02), "accepted", 3.0, 3.1))
    m.on_message(_r(30, "target refused: ROI [1.0, 1.0, 0.0, 0.0] is empty (picked on frame 3)"), 3.2)
    assert m.snapshot(3.2)["command"]["outcome_kind"] == "refused"
    # one the onboard stamped itself (param7 named a frame it had not sent: its camera's numbers
    # restarted) names a frame no pick of ours was stamped with: it is the last pick's
    m.on_command(CommandRecord("track_rectangle", (0.2, 0.2, 0.3, 0.35), "accepted", 4.0, 4.1,
                               shown_frame=104))
    m.on_message(_r(6, "tracker: lost: window left the image (picked on frame 4)", track=None), 4.2)
    assert m.snapshot(4.2)["command"]["outcome_kind"] == "lost"


def test_budget_notes_are_a_note_not_the_red_alarm():
    # the frame budget's routine skips raised the same red DEGRADED banner as stale telemetry
    m = LinkModel()
    m.on_message(_r(1, "background skipped (budget); 2 frames dropped (late)"), 1.0)
    assert m.alarms(1.0) == [{"kind": "budget", "level": "info",
                              "text": "frame 1: background skipped (budget); 2 frames dropped (late)"}]
    m.on_message(_r(2, "registration skipped (budget); stale attitude (1342 ms)"), 1.1)
    assert m.alarms(1.1) == [
        {"kind": "degraded", "level": "alarm", "text": "DEGRADED frame 2: stale attitude (1342 ms)"},
        {"kind": "budget", "level": "info", "text": "frame 2: registration skipped (budget)"}]


def test_the_recent_loss_is_unknown_while_the_link_is_lost():
    # counted from the gaps a later datagram closes: "0.0 %" all through a total outage
    m = LinkModel()
    m.on_message(_r(1), 1.0)
    m.on_datagram(1.0, LinkStats(received=10))
    m.on_message(_r(2), 1.5)
    m.on_datagram(1.5, LinkStats(received=20))
    assert m.snapshot(1.6)["link"]["recent_loss"] == 0.0
    assert m.snapshot(4.0)["link"]["recent_loss"] is None


def test_a_restart_the_decoder_sees_keeps_the_new_runs_first_message():
    # the receiver handed the new run's first message on before the counts that said "restart":
    # the new run's first preview went with the old run's
    from onboard.wire import PreviewMessage, WireEncoder

    from groundstation.receiver import DownlinkReceiver

    rx = DownlinkReceiver(LinkModel(), clock=lambda: 1.0)
    old = WireEncoder()
    for f in range(100, 110):
        rx.datagram_received(old.result(_r(f)), ("127.0.0.1", 1))
    new = WireEncoder(first_seq=0x9E3779B9)  # a jump the decoder takes for a restart at once
    for d in new.preview(PreviewMessage(0, 20_000, b"jpeg")):
        rx.datagram_received(d, ("127.0.0.1", 1))
    m = rx.model
    assert m.stats.restarts == 1 and m.result is None and m.result_for(105) is None
    assert m.preview is not None and m.preview.frame == 0 and m.preview_for(0) is not None
