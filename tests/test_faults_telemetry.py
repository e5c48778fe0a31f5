"""Telemetry faults in simulated time through the live decode path and the Engine (onboard.faults
flight rig: noise-free telemetry, so every ego-motion error is the fault's)."""

from onboard import faults


def test_gps_dropout_10_s_flags_every_frame_and_recovers():
    row = faults.fault_gps_dropout(10.0)
    f = row.figures
    assert f["outage_frames"] >= 40 and f["frames_flagged"] == f["outage_frames"]
    assert f["recovery_s"] is not None and f["recovery_s"] <= 1.0
    assert row.ok, row


def test_gps_glitch_30_m_is_flagged_wherever_the_ego_motion_is_off():
    row = faults.fault_gps_glitch(30.0)
    f = row.figures
    assert f["unflagged_over_1px"] == 0  # never a wrong ego-motion reported as "ok"
    assert f["recovery_s"] is not None and f["recovery_s"] <= 2.0
    assert row.ok, row


def test_reordered_duplicated_delayed_packets_change_nothing():
    row = faults.fault_packet_disorder()
    assert row.figures["duplicates"] > 0 and row.figures["max_ego_error_px"] < 0.5
    assert row.ok, row


def test_autopilot_reboot_restarts_the_clock_mapper():
    row = faults.fault_autopilot_reboot()
    assert row.figures["clock_resets"] >= 1 and row.figures["max_ego_error_px"] < 1.0
    assert row.ok, row


def test_companion_clock_steps_forward_and_back():
    for step in (2.0, -2.0):
        row = faults.fault_clock_step(step)
        assert row.figures["clock_resets"] >= 1
        assert row.figures["recovery_s"] is not None and row.figures["recovery_s"] <= 1.5, row


def test_the_first_frame_after_a_telemetry_gap_says_its_ego_motion_spans_it():
    """The first fresh pose after 1.85 s without telemetry was paired with the previous frame's
    held one: 22.4 px of ego-motion error, status "ok"."""
    row = faults.fault_telemetry_gap(1.85)
    f = row.figures
    assert f["frames_over_1px"] >= 1 and f["max_ego_error_px"] > 10.0  # the fault is really there
    assert f["unflagged_over_1px"] == 0
    assert f["first_after"].startswith("ego-motion against the previous frame's stale pose (stale attitude (")
    assert f["recovery_s"] is not None and f["recovery_s"] <= 1.0
    assert row.ok, row
