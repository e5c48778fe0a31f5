"""Pinned behaviour of the ground station's link model that the mutation round found untested
(groundstation/link_model.py).  Meant to sit beside tests/test_gs_link_model.py (reuses its helpers)."""

from __future__ import annotations

from groundstation.link_model import CameraTracking, CommandRecord, LinkModel
from onboard.wire import LinkStats, ResultMessage, StatusMessage
from test_gs_link_model import _r


def _untracked(frame: int, t_us: int, status: str = "ok") -> ResultMessage:
    return ResultMessage(frame=frame, t_us=t_us, prev_from_cur=None, track=None, score=None,
                         window=None, objects=(), ms=1.0, status=status)


def test_the_onboard_status_gives_the_image_size_when_camera_information_never_came():
    m = LinkModel()
    m.on_message(StatusMessage(t_us=1, fps=15.0, budget_misses=0, dropped_frames=0, log_state="off",
                               log_alarm=False, width_px=752, height_px=480), 1.0)
    assert m.image_size == (752, 480)
    assert m.snapshot(1.1)["image_size"] == [752, 480]
    # a status that does not say (0) leaves it as it was
    m.on_message(StatusMessage(t_us=2, fps=15.0, budget_misses=0, dropped_frames=0, log_state="off",
                               log_alarm=False), 2.0)
    assert m.image_size == (752, 480)


def test_a_restart_while_a_pick_is_still_unanswered_loses_that_pick():
    # the operator picked; before the ACK came (result "pending") the onboard restarted: the pick
    # is gone with the old run, and the page must say so
    m = LinkModel()
    for f in range(3):
        m.on_message(_untracked(100 + f, 1_000_000 + f), 1.0 + f / 10)
    m.on_command(CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "pending", 1.5))
    m.on_datagram(2.0, LinkStats(received=50, restarts=1))
    s = m.snapshot(2.1)
    assert s["restart_notice"] and [a["kind"] for a in s["alarms"]] == ["restart"]
    assert s["command"]["outcome_kind"] == "restart"


def test_the_restart_notice_goes_when_the_new_run_tracks_a_target():
    m = LinkModel()
    for f in range(3):
        m.on_message(_r(100 + f), 1.0 + f / 10)  # the old run tracks
    m.on_datagram(2.0, LinkStats(received=50, restarts=1))
    m.on_message(_untracked(1, 10), 2.0)
    assert m.restart_notice()
    # the new run tracks (the vehicle's own ground station selected, or the onboard picked one up)
    m.on_message(_r(2), 2.1)
    assert not m.restart_notice()
    assert "restart" not in [a["kind"] for a in m.alarms(2.2)]


def test_the_ack_line_keeps_the_engines_first_word_on_the_pick():
    m = LinkModel()
    m.on_command(CommandRecord("track_point", (0.5, 0.5, 0.02), "accepted", 1.0, 1.1))
    m.on_message(_r(10, "target picked on frame 5, no longer held: applied to frame 10; "
                        "tracker: lost: low score for too long", track=None), 1.2)
    c = m.snapshot(1.2)["command"]
    assert c["outcome_kind"] == "late", c
    assert c["outcome"].startswith("target picked on frame 5")


def test_a_degraded_result_is_not_alarmed_as_now_once_the_link_is_lost():
    m = LinkModel()
    m.on_message(_r(1, "stale attitude (180 ms)"), 1.0)
    assert [a["kind"] for a in m.alarms(1.1)] == ["degraded"]
    # the link goes: the red LINK LOST alone, not a DEGRADED of a frame seconds old
    assert [a["kind"] for a in m.alarms(1.0 + m.lost_after_s + 0.5)] == ["link"]


def test_the_vehicle_alarm_rises_once_nothing_is_heard_for_lost_after_s():
    m = LinkModel(vehicle_configured=True)
    assert [a["kind"] for a in m.alarms(0.0) if a["kind"] == "vehicle"] == ["vehicle"]  # none ever
    m.on_vehicle(1.0, altitude_m=20.0)
    assert all(a["kind"] != "vehicle" for a in m.alarms(1.0 + m.lost_after_s))
    assert any(a["kind"] == "vehicle" for a in m.alarms(1.0 + m.lost_after_s + 0.1))
    m.on_tracking(CameraTracking("active", "rectangle", (0.1, 0.1, 0.2, 0.2)), 5.0)  # the camera counts
    assert all(a["kind"] != "vehicle" for a in m.alarms(5.1))


def test_a_camera_that_says_error_reads_as_lost_not_tracking():
    m = LinkModel()
    m.on_message(_r(3), 1.0)
    m.on_tracking(CameraTracking("error", "rectangle"), 1.0)
    assert m.tracking_state(1.1) == "lost"
    assert m.snapshot(1.1)["tracking_state"] == "lost"
