"""Sync with known clocks: clock offset/drift, attitude interpolation, GPS Kalman filter, heights."""

import dataclasses
import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.core.sync import SyncConfig, TelemetrySync
from onboard.core.timebase import ClockMapper, fit_offline, live_clock_strays
from onboard.core.types import AltitudeSample, AttitudeSample, HomeSample, PositionSample, RangeSample

LAT0, LON0, ALT0 = 48.08, 11.28, 560.0
OFFSET_US = 1_760_000_000_000_000


# a clock pair's offset and drift, and the seed of its link's latencies
_CLOCKS = dict(offset=st.integers(min_value=-10**15, max_value=10**16),
               drift_ppm=st.floats(min_value=-100, max_value=100),
               seed=st.integers(0, 2**31 - 1))


def _jittered_pairs(offset, drift_ppm, seed):
    """(recv, boot) at 100 Hz for 40 s over a link of a few ms' latency, and the true companion
    time of a boot time."""
    rng = np.random.default_rng(seed)

    def truth(b):
        return b + offset + drift_ppm * 1e-6 * b

    pairs = [(int(truth(b)) + int(rng.exponential(3000)) + 200, b)  # latency >= 0, a few ms
             for b in range(0, 40_000_000, 10_000)]
    return pairs, truth


@given(**_CLOCKS)
@settings(max_examples=40, deadline=None)
def test_clock_mapper_recovers_offset_and_drift(offset, drift_ppm, seed):
    pairs, truth = _jittered_pairs(offset, drift_ppm, seed)
    m = ClockMapper()
    for recv, boot in pairs:
        m.observe(recv, boot)
    b = 39_000_000
    assert abs(m.to_companion(b) - truth(b)) < 1500  # within the minimum latency spread


@given(**_CLOCKS)
@settings(max_examples=25, deadline=None)
def test_offline_clock_recovers_offset_and_drift(offset, drift_ppm, seed):
    pairs, truth = _jittered_pairs(offset, drift_ppm, seed)
    m = fit_offline(pairs)
    assert len(m.segments) == 1 and len(m.segments[0]) == 1
    line = m.segments[0][0]
    for b in (0, 20_000_000, 39_000_000):
        assert abs(b + line.diff_us(b) - truth(b)) < 1500


def test_clock_mapper_restarts_on_autopilot_reboot():
    m = ClockMapper()
    for b in range(0, 5_000_000, 10_000):
        m.observe(b + 1_000_000_000 + 500, b)
    # autopilot reboots: boot time restarts at 0, companion time goes on
    for b in range(0, 3_000_000, 10_000):
        m.observe(b + 1_006_000_000 + 500, b)
    assert m.resets == 1
    assert abs(m.to_companion(2_000_000) - (2_000_000 + 1_006_000_000)) < 1000


def test_clock_mapper_follows_a_companion_step_backwards():
    m = ClockMapper()
    for b in range(0, 5_000_000, 10_000):
        m.observe(b + 2_000_000_000 + 300, b)
    for b in range(5_000_000, 8_000_000, 10_000):
        m.observe(b + 1_990_000_000 + 300, b)  # NTP stepped the companion clock back by 10 s
    assert m.resets >= 1
    assert abs(m.to_companion(7_000_000) - (7_000_000 + 1_990_000_000)) < 1000


def test_clock_mapper_drops_one_pair_off_its_line_and_confirms_a_real_jump():
    """One pair whose autopilot time is corrupt (an hour ahead, or back to 0 as a bridge's stray
    time_boot_ms) read as a companion step back or a reboot at once, restarting the estimate
    and moving every buffered time by the jump.  It is held; the next pair, back on the old
    line, makes it an outlier; a real step or reboot is confirmed by the pair after it."""
    for bad_boot in (5_000_000 + 3_600_000_000, 0):
        m = ClockMapper()
        for b in range(0, 5_000_000, 10_000):
            m.observe(b + 2_000_000_000 + 300, b)
        assert m.observe(5_000_000 + 2_000_000_000 + 300, bad_boot) is False
        assert m.observe(5_010_000 + 2_000_000_000 + 300, 5_010_000) is True
        assert (m.outliers, m.resets, m.companion_steps_us) == (1, 0, 0)
        assert m.to_companion(5_010_000) == 5_010_000 + 2_000_000_000 + 300
    # a duplicate of the held pair confirms nothing; a later pair on its line does
    m = ClockMapper()
    for b in range(0, 5_000_000, 10_000):
        m.observe(b + 2_000_000_000 + 300, b)
    assert m.observe(5_000_000 + 1_990_000_000 + 300, 5_000_000) is False
    assert m.observe(5_000_000 + 1_990_000_000 + 300, 5_000_000) is False
    assert m.observe(5_010_000 + 1_990_000_000 + 300, 5_010_000) is True
    assert (m.outliers, m.resets, m.companion_steps_us) == (0, 1, -10_000_000)


def test_a_corrupt_time_followed_by_a_reboot_does_not_hold_the_clock_for_good():
    """A held far-ahead pair could be replaced only by a later one: a reboot right after it (all
    its pairs earlier than the corrupt one) left every pair held, all timed telemetry refused."""
    m = ClockMapper()
    offset = 1_700_000_000_000_000
    t = 0
    for b in range(0, 60_000_000, 20_000):
        t = b
        m.observe(offset + t + 300, b)
    assert m.observe(offset + t + 20_300, 2**31 * 1000) is False  # bit 31 of time_boot_ms
    taken = [m.observe(offset + t + 40_000 + b + 300, b) for b in range(0, 20_000_000, 20_000)]
    assert sum(taken) == len(taken) - 1 and (m.resets, m.outliers) == (1, 1)


@pytest.mark.parametrize("jump_us", [600_000, 3_600_000_000])
def test_post_flight_one_corrupt_time_moves_neither_the_line_nor_the_stretches(jump_us):
    """Post-flight the fit put its line under every bucket minimum, the corrupt pair's too: one
    pair 0.6 s off mapped the whole flight 0.6 s early, one an hour ahead split the log as a
    reboot.  The pairs the online mapper drops as outliers are left out of the fit."""
    offset = 1_700_000_000_000_000
    pairs = [(offset + b + 300 + (b % 7) * 100, b) for b in range(0, 60_000_000, 20_000)]
    pairs[1500] = (pairs[1500][0], pairs[1500][1] + jump_us)
    off = fit_offline(pairs)
    assert [len(seg) for seg in off.segments] == [1]
    for k, (recv, boot) in enumerate(pairs):
        assert off.observe(recv, boot) is (k != 1500)
        if k != 1500:
            assert abs(off.to_companion(boot) - (offset + boot)) < 2_000
    assert (off.resets, off.companion_steps_us, off.outliers) == (0, 0, 1)


def test_one_corrupt_autopilot_time_leaves_the_pose_and_the_buffers_alone():
    """The sync took one sample whose time_boot_ms was an hour ahead for a companion clock
    step back: every buffered sample moved back an hour, the next frames were posed on a
    vehicle flying backwards ("GPS glitch rejected") and 5-100 px off while saying "ok".  Now
    that sample alone is refused, and said."""
    clean, hit = TelemetrySync(), TelemetrySync()
    feed_flight(clean)
    hit.add(HomeSample(OFFSET_US, LAT0, LON0, ALT0))
    events = []
    feed_flight(_Collect(events))
    bad_at = next(i for i, e in enumerate(events) if isinstance(e, AttitudeSample) and e.boot_us == 5_000_000)
    events[bad_at] = dataclasses.replace(events[bad_at], boot_us=5_000_000 + 3_600_000_000)
    for e in events:
        hit.add(e)
    t = OFFSET_US + 5_033_000
    a, b = clean.pose_at(t), hit.pose_at(t)
    assert hit._att_t[-1] == clean._att_t[-1]  # nothing moved
    assert b.pose.north_m == pytest.approx(a.pose.north_m, abs=1e-6)
    assert b.pose.yaw_rad == pytest.approx(a.pose.yaw_rad, abs=1e-6)
    assert hit.clock.outliers == 1 and hit.clock.resets == clean.clock.resets
    assert any(i.startswith("future-stamped attitude sample rejected (3.6e+03 s ahead)") for i in b.issues), b.issues


def test_a_sample_whose_autopilot_time_is_off_its_clock_is_dropped_and_said():
    """An autopilot time 0.6 s ahead (not far enough ahead to be refused as future-stamped) or an
    hour behind: held as a possible step back or reboot, then an outlier — dropped, and said."""
    for jump_us in (600_000, -3_600_000_000):
        sync = TelemetrySync()
        sync.add(HomeSample(OFFSET_US, LAT0, LON0, ALT0))
        events = []
        feed_flight(_Collect(events))
        bad_at = next(i for i, e in enumerate(events) if isinstance(e, AttitudeSample) and e.boot_us == 5_000_000)
        events[bad_at] = dataclasses.replace(events[bad_at], boot_us=5_000_000 + jump_us)
        for e in events:
            sync.add(e)
        assert sync.clock.outliers == 1 and sync.clock.resets == 0
        issues = sync.pose_at(OFFSET_US + 5_033_000).issues
        assert "1 telemetry sample with an autopilot time off its clock dropped" in issues, issues
        assert sync.pose_at(OFFSET_US + 9_000_000).issues == ()


class _Collect:
    """A stand-in sync that keeps what `feed_flight` adds (HomeSample aside)."""

    def __init__(self, events):
        self.events = events

    def add(self, event):
        if not isinstance(event, HomeSample):
            self.events.append(event)


def test_the_buffers_are_trimmed_after_the_companion_clock_steps_back():
    """After a step back of the companion clock (found through the autopilot times), the trim's
    horizon stayed on the old time line until the new clock caught up with it: nothing was
    trimmed for as long as the step (10 min: the attitude buffer 221 s long 210 s after)."""
    cfg = SyncConfig(history_s=10.0)
    sync = TelemetrySync(cfg)
    step_us = -600_000_000
    for k in range(6000):  # 60 s of 100 Hz attitude, the clock stepped back at 20 s
        t = k * 10_000
        recv = OFFSET_US + t + (step_us if t >= 20_000_000 else 0)
        sync.add(AttitudeSample(recv, t, 0.0, 0.0, 0.0))
    span_s = (sync._att_t[-1] - sync._att_t[0]) * 1e-6
    assert sync.clock.resets == 1 and 9.0 <= span_s <= 12.0, span_s


def test_clock_mapper_does_not_read_a_growing_latency_as_clock_drift():
    # A link whose backlog builds up (a saturated serial port, a radio buffering): the latency
    # grows from 2 ms to 0.4 s over 20 s, 20 000 ppm.  Unbounded, the line through the bucket
    # minima took that for the clocks drifting apart and stamped the samples as late as they
    # arrived (0.35 s at the end); two clocks drift by tens of ppm.
    m = ClockMapper()
    offset = 3_000_000_000
    for b in range(0, 40_000_000, 20_000):
        latency = 2_000 + min(max(b - 10_000_000, 0), 20_000_000) // 50
        m.observe(b + offset + latency, b)
    for b in (20_000_000, 35_000_000):
        assert abs(m.to_companion(b) - (b + offset)) < 35_000  # ±1000 ppm over the 30 s window


def test_clock_mapper_says_which_pair_would_step_it_without_changing():
    m = ClockMapper()
    for b in range(0, 5_000_000, 10_000):
        m.observe(b + 2_000_000_000 + 300, b)
    assert m.step_from(5_000_000 + 2_000_000_000 + 900, 5_000_000) is None  # a late packet
    assert m.step_from(500 + 2_000_000_000, 0) is None  # a reboot restarts, it does not step
    # back 10 s: the pair that announces it is held, and the next on its line confirms it from there
    assert m.step_from(5_000_000 + 1_990_000_000 + 300, 5_000_000) is None
    back = ClockMapper()
    for b in range(0, 5_000_000, 10_000):
        back.observe(b + 2_000_000_000 + 300, b)
    assert back.observe(5_000_000 + 1_990_000_000 + 300, 5_000_000) is False
    assert back.step_from(5_010_000 + 1_990_000_000 + 300, 5_010_000) == 5_000_000
    assert back.companion_steps_us == 0 and back.resets == 0
    assert m.companion_steps_us == 0 and m.resets == 0
    for b in range(5_000_000, 6_000_000, 10_000):  # a forward step: seen when its bucket is whole
        assert m.step_from(b + 2_003_000_000 + 300, b) is None
        m.observe(b + 2_003_000_000 + 300, b)
        # meanwhile the stepped pairs are mapped onto the time line before the step
        assert m.to_companion(b) == b + 2_000_000_000 + 300
    assert m.companion_steps_us == 0
    assert m.step_from(6_000_000 + 2_003_000_000 + 300, 6_000_000) == 5_000_000
    m.observe(6_000_000 + 2_003_000_000 + 300, 6_000_000)
    assert m.companion_steps_us == 3_000_000


def _backlogged_link(seed=1, *, offset=5_000_000_000, stalls=((0, 60_000_000), (75_000_000, 80_000_000))):
    """(recv, boot) pairs, 10 Hz for 100 s, over a link that stalls (the radio buffers what the
    autopilot sends) and then passes 200 packets/s first in, first out: each backlog drains at
    0.95 s per second, as cuav-2016-11-12's tlog does."""
    rng = np.random.default_rng(seed)
    pairs, last = [], 0
    for b in range(0, 100_000_000, 100_000):
        ready = b
        for start, end in stalls:
            if start <= b < end:
                ready = end
        recv = max(ready + 5000 + int(rng.exponential(5000)), last + 5000)
        last = recv
        pairs.append((offset + recv, b))
    return pairs, offset


def test_offline_clock_maps_a_draining_backlog_that_the_online_mapper_cannot():
    # A ground station's tlog: the first minute of telemetry arrives in a 3 s burst, another
    # 5 s stall later.  Online the lower envelope is all the mapper has, and it stamps the first
    # minute a minute late (it cannot know better until the backlog has drained); the second
    # stall reads as a companion clock step.  The whole log's bounded-drift line puts every
    # sample at its autopilot time.
    pairs, offset = _backlogged_link()
    online = ClockMapper()
    err_online = []
    for recv, boot in pairs:
        online.observe(recv, boot)
        err_online.append(online.to_companion(boot) - (boot + offset))
    assert max(map(abs, err_online)) > 50_000_000  # what the whole log is for
    assert online.resets >= 1  # the second stall: a false step
    off = fit_offline(pairs)
    assert len(off.segments) == 1 and len(off.segments[0]) == 1  # no reboot, no step
    assert abs(off.segments[0][0].drift) < 5e-6
    err = []
    for recv, boot in pairs:
        off.observe(recv, boot)
        err.append(off.to_companion(boot) - (boot + offset))
    assert off.resets == 0 and off.companion_steps_us == 0
    assert max(map(abs, err)) < 30_000  # the online mapping where it is within 50 ms, else the line
    assert float(np.median(np.abs(err))) < 6_000  # the link's 5 ms floor


def test_live_clock_strays_count_a_backlog_and_not_a_clock_step():
    # What `onboard replay` without --smooth says of a recording: how many samples the live
    # mapping stamps off the whole log's.  A forward step is confirmed a second late online, and
    # the samples meanwhile move with the buffers: not counted.
    n, strays, worst = live_clock_strays(_backlogged_link()[0])
    assert n == 1000 and strays > 600 and 59e6 < worst < 61e6
    rng = np.random.default_rng(3)
    for step_us in (-10_000_000, 3_000_000, 800_000):
        pairs = [(t + 2_000_000_000 + (step_us if t >= 10_000_000 else 0) + 200
                  + int(rng.exponential(1000)), t) for t in range(0, 30_000_000, 20_000)]
        assert live_clock_strays(pairs) == (1500, 0, 0)


def test_offline_clock_keeps_real_steps_and_reboots_as_the_online_mapper_reports_them():
    # 10 s on, NTP steps the companion clock back 10 s; 10 s later forward 3 s; 10 s later the
    # autopilot reboots.  Latency 0.2-5 ms.
    rng = np.random.default_rng(3)
    pairs, truth = [], []
    for k, (start, end, offset, boot0) in enumerate(
            ((0, 10, 2_000_000_000, 0), (10, 20, 1_990_000_000, 0), (20, 30, 1_993_000_000, 0),
             (30, 40, 1_993_000_000 + 30_000_000, -30_000_000))):
        for t in range(start * 1_000_000, end * 1_000_000, 20_000):
            boot = t + boot0
            pairs.append((boot + offset + 200 + int(rng.exponential(1000)), boot))
            truth.append(boot + offset)
    off = fit_offline(pairs)
    assert [len(seg) for seg in off.segments] == [3, 1]
    online = ClockMapper()
    steps = []
    for (recv, boot), t in zip(pairs, truth):
        before = off.companion_steps_us
        assert off.step_from(recv, boot) == (boot if boot in (10_000_000, 20_000_000) else None)
        off.observe(recv, boot)
        online.observe(recv, boot)
        if off.companion_steps_us != before:
            steps.append((boot, off.companion_steps_us - before))
        assert abs(off.to_companion(boot) - t) < 2_000
    assert [b for b, _ in steps] == [10_000_000, 20_000_000]
    assert abs(steps[0][1] + 10_000_000) < 2_000 and abs(steps[1][1] - 3_000_000) < 2_000
    assert off.resets == online.resets == 3
    assert abs(off.companion_steps_us - online.companion_steps_us) < 2_000


def geodetic(north_m, east_m):
    lat, lon, _ = pymap3d.ned2geodetic(north_m, east_m, 0.0, LAT0, LON0, ALT0)
    return lat, lon


def feed_flight(sync, *, vn=2.0, ve=-1.0, yaw_rate=0.5, seconds=10.0, gps_noise=0.0, seed=0,
                fused=True, latency_us=0):
    rng = np.random.default_rng(seed)
    sync.add(HomeSample(OFFSET_US, LAT0, LON0, ALT0))
    events = []
    for k in range(int(seconds * 100)):
        t = k * 10_000
        events.append(AttitudeSample(OFFSET_US + t + latency_us, t, 0.0, 0.0,
                                     math.remainder(yaw_rate * t * 1e-6, 2 * math.pi)))
    rate = 10 if fused else 5
    for k in range(int(seconds * rate)):
        t = k * (1_000_000 // rate)
        n, e = vn * t * 1e-6 + rng.normal(0, gps_noise), ve * t * 1e-6 + rng.normal(0, gps_noise)
        lat, lon = geodetic(n, e)
        h = 10.0 + 0.1 * t * 1e-6
        if fused:
            events.append(PositionSample(OFFSET_US + t + latency_us, t, lat, lon, ALT0 + h, h, "fused",
                                         vn_m_s=vn, ve_m_s=ve))
        else:
            events.append(PositionSample(OFFSET_US + t + latency_us, t, lat, lon, ALT0 + h, None, "gps"))
            events.append(AltitudeSample(OFFSET_US + t + latency_us, None, ALT0 + h))
    events.sort(key=lambda ev: ev.recv_us)
    for ev in events:
        sync.add(ev)


def test_pose_between_fixes_is_interpolated():
    sync = TelemetrySync()
    feed_flight(sync)
    t = 5_033_000  # between fixes and attitude samples
    est = sync.pose_at(OFFSET_US + t)
    assert est.issues == ()
    p = est.pose
    assert p.north_m == pytest.approx(2.0 * t * 1e-6, abs=0.01)
    assert p.east_m == pytest.approx(-1.0 * t * 1e-6, abs=0.01)
    assert p.height_m == pytest.approx(10.0 + 0.1 * t * 1e-6, abs=0.01)
    assert p.yaw_rad == pytest.approx(math.remainder(0.5 * t * 1e-6, 2 * math.pi), abs=1e-4)


@pytest.mark.parametrize("order_two_sided, worst_rad", [(2, 1e-6), (1, 0.012)])
def test_a_two_sided_attitude_fit_follows_an_accelerating_turn(order_two_sided, worst_rad):
    """Post-flight the ±150 ms fit window spans both sides of t.  Through a turn accelerating at
    4 rad/s² a line centred on t is a third of the quadratic term at the window's edge off
    (2 · 0.15² / 3 = 0.015 rad); the quadratic is exact.  Live (the window ends at t + 10 ms) the
    line is kept: it extrapolates with less noise."""
    sync = TelemetrySync(SyncConfig(smooth=True, attitude_fit_order_two_sided=order_two_sided))
    for k in range(200):
        t = k * 10_000
        sync.add(AttitudeSample(t, None, 0.0, 0.0, 0.5 * 4.0 * (t * 1e-6 - 1.0) ** 2 - 0.5))
    errs = [abs(sync.attitude_at(t)[0][2] - (0.5 * 4.0 * (t * 1e-6 - 1.0) ** 2 - 0.5))
            for t in range(300_000, 1_700_000, 33_000)]
    if order_two_sided == 2:
        assert max(errs) < worst_rad
    else:
        assert min(errs) > worst_rad  # every look-up that far off


def test_slerp_beats_latest_sample_under_fast_yaw():
    truth = math.remainder(2.0 * 3.0069, 2 * math.pi)
    errors = {}
    for mode in ("slerp", "latest"):
        sync = TelemetrySync(SyncConfig(attitude=mode))
        feed_flight(sync, yaw_rate=2.0, seconds=4.0)
        yaw = sync.pose_at(OFFSET_US + 3_006_900).pose.yaw_rad
        errors[mode] = abs(math.remainder(yaw - truth, 2 * math.pi))
    assert errors["slerp"] < 1e-4
    assert errors["latest"] > 10 * errors["slerp"]


def test_yaw_interpolates_across_the_wrap():
    sync = TelemetrySync()
    sync.add(AttitudeSample(100, None, 0.0, 0.0, math.radians(179)))
    sync.add(AttitudeSample(200, None, 0.0, 0.0, math.radians(-179)))
    roll, pitch, yaw = sync.attitude_at(150)[0]
    assert abs(math.remainder(yaw - math.pi, 2 * math.pi)) < 1e-9


def test_kalman_filter_reduces_gps_noise_and_smoother_reduces_it_more():
    errors = {}
    for smooth in (False, True):
        sync = TelemetrySync(SyncConfig(smooth=smooth, position_source="gps"))
        feed_flight(sync, fused=False, gps_noise=1.5, seconds=20.0, seed=3)
        errs = []
        for t in range(2_000_000, 19_000_000, 66_667):
            p = sync.pose_at(OFFSET_US + t).pose
            errs.append(math.hypot(p.north_m - 2.0 * t * 1e-6, p.east_m + 1.0 * t * 1e-6))
        errors[smooth] = float(np.median(errs))
    assert errors[False] < 1.5 * 0.8  # better than a raw fix
    assert errors[True] < errors[False]


def test_missing_and_stale_telemetry_is_reported():
    sync = TelemetrySync()
    est = sync.pose_at(1000)
    assert est.pose is None
    assert "no attitude" in est.issues and "no position" in est.issues
    feed_flight(sync, seconds=2.0)
    est = sync.pose_at(OFFSET_US + 5_000_000)  # 3 s after the last sample
    assert est.pose is not None
    assert any("stale attitude" in i for i in est.issues)
    assert any("stale position" in i for i in est.issues)


def test_height_sources_in_design_order():
    sync = TelemetrySync()
    sync.add(AttitudeSample(0, None, 0, 0, 0))
    lat, lon = geodetic(0, 0)
    sync.add(HomeSample(0, LAT0, LON0, ALT0))
    sync.add(PositionSample(10, None, lat, lon, ALT0 + 30, None, "gps"))
    sync.add(AltitudeSample(10, None, ALT0 + 20.0))
    assert sync.height_at(10)[0] == pytest.approx(20.0)  # baro minus home
    sync.add(RangeSample(10, None, 15.0))
    assert sync.height_at(10)[0] == pytest.approx(15.0)  # rangefinder beats altitude
    sync.add(PositionSample(10, None, lat, lon, ALT0 + 12, 12.0, "fused"))
    assert sync.height_at(10) == (pytest.approx(12.0), [])  # relative_alt beats all


def test_a_log_begun_in_flight_without_home_says_why_its_height_is_low():
    """A tlog a ground station began after take-off, with no HOME_POSITION and no relative
    altitude: the first baro altitude is the take-off's, every frame is "too low", and it said
    only that, blaming the height."""
    sync = TelemetrySync()
    lat, lon = geodetic(0, 0)
    sync.add(AttitudeSample(0, None, 0, 0, 0))
    sync.add(PositionSample(0, None, lat, lon, ALT0 + 30, None, "gps"))
    sync.add(AltitudeSample(0, None, ALT0 + 30.0))
    issues = sync.pose_at(10).issues
    assert any("too low" in i and f"first altitude in the telemetry, {ALT0 + 30:.0f} m" in i
               and "no HOME_POSITION" in i for i in issues), issues
    sync.add(HomeSample(20, LAT0, LON0, ALT0))
    sync.add(AltitudeSample(30, None, ALT0 + 30.0))
    assert sync.pose_at(30).pose.height_m == pytest.approx(30.0)


def test_a_height_taken_from_the_next_source_says_so():
    """GLOBAL_POSITION_INT gone: the height came from the baro minus home with no word of it,
    while the position's fallback was named ("position from gps (fused stale)")."""
    cfg = SyncConfig()
    sync = TelemetrySync(cfg)
    lat, lon = geodetic(0, 0)
    sync.add(HomeSample(0, LAT0, LON0, ALT0))
    sync.add(PositionSample(0, None, lat, lon, ALT0 + 12, 12.0, "fused"))
    later = cfg.stale_height_us + 500_000
    sync.add(AltitudeSample(later, None, ALT0 + 12.4))
    height, issues = sync.height_at(later)
    assert height == pytest.approx(12.4)
    assert issues == ["height from altitude (relative stale)"]


def _frame_heights(mode, *, climb_m_s, noise_m, vd_noise_m_s=0.05, with_vd=True, seed=0, fps=8.0,
                   seconds=6.0):
    """Heights the sync gives at each frame time of a flight whose relative altitude comes at
    10 Hz, each frame asked once the telemetry up to capture + 10 ms is in (what live and replay
    see), against the true heights."""
    rng = np.random.default_rng(seed)
    sync = TelemetrySync(SyncConfig(height=mode))
    lat, lon = geodetic(0, 0)
    samples = [(t, 12.0 + climb_m_s * t * 1e-6 + rng.normal(0, noise_m),
                -climb_m_s + rng.normal(0, vd_noise_m_s) if with_vd else None)
               for t in range(0, int(seconds * 1e6), 100_000)]
    got, truth, k = [], [], 0
    for i in range(1, int(seconds * fps)):
        t = int(i * 1e6 / fps) + 3_000  # not on a sample
        while k < len(samples) and samples[k][0] <= t + 10_000:
            ts, h, vd = samples[k]
            sync.add(PositionSample(ts, None, lat, lon, ALT0 + h, h, "fused", vd_m_s=vd))
            k += 1
        got.append(sync.height_at(t)[0])
        truth.append(12.0 + climb_m_s * t * 1e-6)
    return np.array(got[8:]), np.array(truth[8:])  # after the first second


@pytest.mark.parametrize("with_vd", [True, False])
def test_height_filter_follows_a_climb_the_latest_sample_lags(with_vd):
    got, truth = _frame_heights("kalman", climb_m_s=2.0, noise_m=0.0, vd_noise_m_s=0.0,
                                with_vd=with_vd)
    # a steady climb is what a constant-velocity model predicts (3e-6 m; 1e-5 m when it has had
    # to learn the rate from the heights alone)
    assert np.max(np.abs(got - truth)) < 0.001
    held, _ = _frame_heights("latest", climb_m_s=2.0, noise_m=0.0)
    # the latest fix is 3-78 ms old at these frame times: 2 m/s of climb
    assert np.max(np.abs(held - truth)) > 0.1


def test_height_filter_steadies_the_frame_to_frame_ratio():
    """The ego-motion's scale is h_cur / h_prev (eq. 4.12): the filter averages each fix's 3 cm of
    noise instead of passing it on."""
    errs = {}
    for mode in ("kalman", "latest"):
        got, truth = _frame_heights(mode, climb_m_s=0.5, noise_m=0.03, seed=4)
        errs[mode] = float(np.sqrt(np.mean((got[1:] / got[:-1] - truth[1:] / truth[:-1]) ** 2)))
    assert errs["latest"] > 0.002  # 3 cm / 12 m, times about √2
    assert errs["kalman"] < 0.35 * errs["latest"]  # 0.18x here, 0.13-0.20x over seeds 0-5


def test_height_filter_takes_a_step_at_once():
    """A rangefinder passing over a roof (or an EKF altitude reset) steps the height: beyond the
    gate the filter restarts on the new value, where a constant-velocity filter would overshoot
    (down to 4.8 m from a 12 -> 6 m step, a second to settle)."""
    sync = TelemetrySync(SyncConfig(height="kalman"))
    got = []
    for i in range(60):
        t = i * 50_000
        sync.add(RangeSample(t, None, 12.0 if i < 30 else 6.0))
        got.append(sync.height_at(t + 20_000)[0])
    assert got[29] == pytest.approx(12.0, abs=0.01)
    assert np.max(np.abs(np.array(got[30:]) - 6.0)) < 0.01


@pytest.mark.parametrize("smooth", [False, True])
def test_a_height_step_is_not_smoothed_into_the_heights_before_it(smooth):
    """Post-flight, or live once the sample after t is in, the states on either side of t are
    interpolated: not across a step, which has no in-between.  Smoothed across it, the heights of
    the second before a 12 -> 6 m step came out from 11.9 m down to 6 m."""
    sync = TelemetrySync(SyncConfig(height="kalman", smooth=smooth))
    for i in range(60):
        sync.add(RangeSample(i * 50_000, None, 12.0 if i < 30 else 6.0))
    before = [sync.height_at(t)[0] for t in range(1_000_000, 1_500_000, 10_000)]
    after = [sync.height_at(t)[0] for t in range(1_500_000, 2_950_000, 10_000)]
    assert np.max(np.abs(np.array(before) - 12.0)) < 0.01
    assert np.max(np.abs(np.array(after) - 6.0)) < 0.01


@pytest.mark.parametrize("vd_m_s", [0.0, 2.0])
def test_a_climb_rate_the_heights_contradict_is_not_used(vd_m_s):
    """An autopilot that reports vz as 0, or with the sign flipped, in a 2 m/s climb: trusted, the
    filter was 0.31-0.43 m off; the check leaves it to the heights."""
    sync = TelemetrySync(SyncConfig(height="kalman"))
    lat, lon = geodetic(0, 0)
    errs = []
    for i in range(100):
        t = i * 100_000
        h = 12.0 + 2.0 * t * 1e-6
        sync.add(PositionSample(t, None, lat, lon, ALT0 + h, h, "fused", vd_m_s=vd_m_s))
        errs.append(sync.height_at(t + 60_000)[0] - (12.0 + 2.0 * (t + 60_000) * 1e-6))
    assert np.max(np.abs(errs[20:])) < 0.01
    assert sync.counts["climb_rejected"] == 100


@pytest.mark.parametrize("reported", ["zero", "reversed", "true"])
def test_a_horizontal_velocity_the_fixes_contradict_is_set_aside(reported):
    # A 5 m/s transit whose GLOBAL_POSITION_INT carries zeros (or the opposite sign) in vx/vy:
    # trusted to 0.3 m/s, such a velocity put the filtered position 2 m (median) and up to
    # 4.2 m behind its own exact fixes.  Checked over the last 2 s against what the fixes did,
    # it is set aside and the fixes go alone.
    sync = TelemetrySync()
    sync.add(HomeSample(OFFSET_US, LAT0, LON0, ALT0))
    v = 5.0
    for k in range(600):
        t = k * 10_000
        sync.add(AttitudeSample(OFFSET_US + t, t, 0.0, 0.0, 0.0))
        if k % 20 == 0:
            lat, lon = geodetic(v * t * 1e-6, 0.0)
            vn = {"zero": 0.0, "reversed": -v, "true": v}[reported]
            sync.add(PositionSample(OFFSET_US + t, t, lat, lon, ALT0 + 10, 10.0, "fused",
                                    vn_m_s=vn, ve_m_s=0.0))
    errors = [abs(sync.pose_at(OFFSET_US + t).pose.north_m - v * t * 1e-6)
              for t in range(3_000_000, 5_900_000, 70_000)]
    assert max(errors) < 0.02
    if reported == "true":  # the first fix's, with nothing to check it against
        assert sync.counts["velocity_rejected"] == 1
    else:
        assert sync.counts["velocity_rejected"] == 30


def test_bad_samples_are_rejected_not_used():
    sync = TelemetrySync()
    sync.add(AttitudeSample(0, None, float("nan"), 0, 0))
    sync.add(PositionSample(0, None, 0.0, 0.0, 0.0, None, "gps", fix_type=0))
    assert sync.counts["rejected"] == 2
    assert sync.pose_at(0).pose is None


def test_gps_glitch_is_gated_out_and_reported():
    sync = TelemetrySync()
    feed_flight(sync, seconds=6.0)
    clean = sync.pose_at(OFFSET_US + 5_950_000).pose
    sync2 = TelemetrySync()
    # same flight, but two fused fixes 40 m off at t = 3.0 s and 3.1 s
    feed = TelemetrySync.add

    def add(ev):
        if isinstance(ev, PositionSample) and ev.boot_us in (3_000_000, 3_100_000):
            lat, lon = geodetic(2.0 * ev.boot_us * 1e-6 + 40.0, -1.0 * ev.boot_us * 1e-6)
            ev = PositionSample(ev.recv_us, ev.boot_us, lat, lon, ev.alt_m, ev.relative_alt_m,
                                ev.source, vn_m_s=ev.vn_m_s, ve_m_s=ev.ve_m_s)
        feed(sync2, ev)

    sync2.add = add
    feed_flight(sync2, seconds=6.0)
    est = sync2.pose_at(OFFSET_US + 3_150_000)
    assert any("GPS glitch rejected" in i for i in est.issues)
    assert est.pose.north_m == pytest.approx(2.0 * 3.15, abs=0.05)  # the glitch did not move it
    late = sync2.pose_at(OFFSET_US + 5_950_000).pose
    assert late.north_m == pytest.approx(clean.north_m, abs=1e-6)


def test_post_flight_each_frame_reports_the_glitch_before_it_not_the_latest_one():
    # Post-flight the fixes of the next 2 s (or the whole log) are in before a frame is asked
    # for, so "the filter's latest rejection" is a later one: a frame just after the first
    # glitch lost its status to the second, and a frame before a glitch would report it early.
    def add_with_glitches(sync, ev):
        if isinstance(ev, PositionSample) and ev.boot_us in (3_000_000, 4_500_000):
            lat, lon = geodetic(2.0 * ev.boot_us * 1e-6 + 40.0, -1.0 * ev.boot_us * 1e-6)
            ev = PositionSample(ev.recv_us, ev.boot_us, lat, lon, ev.alt_m, ev.relative_alt_m,
                                ev.source, vn_m_s=ev.vn_m_s, ve_m_s=ev.ve_m_s)
        TelemetrySync.add(sync, ev)

    for config in (SyncConfig(smooth=True), SyncConfig()):
        sync = TelemetrySync(config)
        sync.add = lambda ev, sync=sync: add_with_glitches(sync, ev)
        feed_flight(sync, seconds=6.0)  # the whole flight first, as realcheck and --smooth do
        assert any("GPS glitch rejected" in i for i in sync.pose_at(OFFSET_US + 3_150_000).issues)
        assert any("GPS glitch rejected" in i for i in sync.pose_at(OFFSET_US + 4_550_000).issues)
        assert not any("glitch" in i for i in sync.pose_at(OFFSET_US + 2_950_000).issues)
        assert not any("glitch" in i for i in sync.pose_at(OFFSET_US + 4_200_000).issues)


def test_a_persistent_jump_is_accepted_after_it_lasts_and_a_short_one_is_not():
    def fly(jump_fixes: int) -> TelemetrySync:
        sync = TelemetrySync()
        sync.add(AttitudeSample(0, None, 0, 0, 0))
        for k in range(60):
            n = 100.0 if 10 <= k < 10 + jump_fixes else 0.0
            lat, lon = geodetic(n, 0.0)
            sync.add(PositionSample(k * 100_000, None, lat, lon, ALT0 + 10, 10.0, "fused"))
        return sync

    moved = fly(50)  # the position really moved (e.g. a new GPS reference): taken after 3 s
    assert moved.pose_at(59 * 100_000).pose.north_m == pytest.approx(100.0, abs=0.5)
    assert moved.pose_at(30 * 100_000).pose.north_m == pytest.approx(0.0, abs=0.5)
    glitch = fly(10)  # a 1 s excursion: every fix of it rejected, the track never jumps
    for k in range(60):
        assert glitch.pose_at(k * 100_000 + 50_000).pose.north_m == pytest.approx(0.0, abs=0.5)


def _accelerating_fixes(intervals_us, accel_m_s2=2.0, v0_m_s=1.0):
    """Fused fixes (with their velocity) of a northward run at constant acceleration, at the
    given intervals: (events, truth(t_us) -> north_m)."""
    t, events = 0, [HomeSample(OFFSET_US, LAT0, LON0, ALT0)]
    for dt in intervals_us:
        t += dt
        s = t * 1e-6
        lat, lon = geodetic(v0_m_s * s + 0.5 * accel_m_s2 * s * s, 0.0)
        events.append(PositionSample(OFFSET_US + t, t, lat, lon, ALT0 + 10.0, 10.0, "fused",
                                     vn_m_s=v0_m_s + accel_m_s2 * s, ve_m_s=0.0))
    return events, lambda t_us: v0_m_s * t_us * 1e-6 + 0.5 * accel_m_s2 * (t_us * 1e-6) ** 2


def test_smoother_carries_each_interval_by_its_own_length():
    # Uneven fixes (a dropped one every other interval).  Each RTS step must carry a state by the
    # interval that follows it; with the preceding interval's length a constant-velocity run
    # came out up to 0.6 m off between the fixes, although every fix and velocity was exact.
    events, _ = _accelerating_fixes([100_000, 400_000] * 10, accel_m_s2=0.0, v0_m_s=2.0)
    sync = TelemetrySync(SyncConfig(smooth=True))
    for ev in events:
        sync.add(ev)
    for t_us in range(150_000, 2_500_000, 70_000):
        north, _ = sync.position_at(OFFSET_US + t_us)[0]
        # 4 mm at the start: the first fix's velocity, with nothing to check it against, is
        # not used (TelemetrySync._velocity_agrees)
        assert north == pytest.approx(2.0 * t_us * 1e-6, abs=4e-3 if t_us < 200_000 else 2e-3)


def test_live_look_up_uses_the_fix_after_t_once_it_has_arrived():
    # 2 Hz fixes of an accelerating run, a frame half-way between two of them.  Before the later
    # fix arrives t is predicted from the earlier state, a constant velocity that falls behind
    # (a·dt²/2 = 6 cm); once it is in, the two states around t pin it.
    events, truth = _accelerating_fixes([500_000] * 8)
    t_us = 3_250_000  # the first fix's velocity is not used: 2.4 cm off still at 2.25 s
    sync = TelemetrySync()
    errors = []
    for ev in events:
        sync.add(ev)
        if ev.recv_us - OFFSET_US in (3_000_000, 3_500_000):
            (north, _), issues = sync.position_at(OFFSET_US + t_us)
            assert issues == []
            errors.append(abs(north - truth(t_us)))
    predicted, bracketed = errors
    assert predicted > 0.04
    assert bracketed < 0.01


def test_smoothing_only_the_fixes_after_a_frame_gives_the_whole_smoother():
    """A post-flight replay adds fixes between frames; each look-up then smooths only the fixes
    after its frame (RTS runs backwards), which must equal smoothing the whole history held; and
    the 2 s of fixes a replay holds past a frame leave it within a few cm of the whole flight's
    smoother (3 cm at worst here, on fixes 0.3 m noisy)."""
    rng = np.random.default_rng(5)
    events, _ = _accelerating_fixes(rng.integers(60_000, 250_000, 300).tolist())
    noisy = [dataclasses.replace(e, lat_deg=e.lat_deg + rng.normal(0, 3e-6)) if isinstance(e, PositionSample)
             else e for e in events]

    first_fix_us = next(e.recv_us for e in noisy if isinstance(e, PositionSample))
    sync, held = TelemetrySync(SyncConfig(smooth=True)), TelemetrySync(SyncConfig(smooth=True))
    pending, tail, full = list(noisy), [], []
    for t_us in range(1_000_000, 40_000_000, 125_000):
        while pending and pending[0].recv_us <= OFFSET_US + t_us + 2_000_000:
            ev = pending.pop(0)
            sync.add(ev)
            held.add(ev)
        tail.append(sync.position_at(OFFSET_US + t_us)[0])
        held.position_at(first_fix_us)  # smooths the whole history held, kept for later look-ups
        full.append(held.position_at(OFFSET_US + t_us)[0])
    assert tail == full
    whole = TelemetrySync(SyncConfig(smooth=True))
    for ev in noisy:
        whole.add(ev)
    worst = max(abs(n - whole.position_at(OFFSET_US + t)[0][0])
                for (n, _), t in zip(tail, range(1_000_000, 40_000_000, 125_000)))
    assert worst < 0.05


def _flight_with_clock_step(step_us, at_us=3_000_000, seconds=6.0, reboot_at_us=None):
    """A 0.5 rad/s yaw and a 2 m/s northward run; the companion clock steps by `step_us` at
    time `at_us` (of the flight, the autopilot's time until it reboots), moving receive and
    capture times alike.  `reboot_at_us`: the autopilot reboots then (its clock, 100 s in,
    restarts at 0).  Returns the inputs in the order received, as ("t", event) and ("f", Frame)
    entries, and each frame's time of the flight."""
    from onboard.core.types import Frame

    def companion(b):
        return OFFSET_US + b + (step_us if b >= at_us else 0)

    def autopilot(b):
        if reboot_at_us is None:
            return b
        return b - reboot_at_us if b >= reboot_at_us else b + 100_000_000

    timed = [(0, 0, ("t", HomeSample(companion(0), LAT0, LON0, ALT0)))]  # (flight time, recv, entry)
    for b in range(0, int(seconds * 1e6), 10_000):
        recv = companion(b) + 2000
        timed.append((b, recv, ("t", AttitudeSample(recv, autopilot(b), 0.0, 0.0, 0.5 * b * 1e-6))))
        if b % 100_000 == 0:
            lat, lon = geodetic(2.0 * b * 1e-6, 0.0)
            timed.append((b, recv, ("t", PositionSample(recv, autopilot(b), lat, lon, ALT0 + 10.0, 10.0,
                                                        "fused", vn_m_s=2.0, ve_m_s=0.0))))
    boot_of = {}
    for k, b in enumerate(range(62_500, int(seconds * 1e6), 125_000)):
        boot_of[k] = b
        timed.append((b, companion(b), ("f", Frame(k, companion(b), np.zeros((2, 2), np.uint8)))))
    # received in time order on either side of the step, which comes where it happened
    timed.sort(key=lambda x: (x[0] >= at_us, x[1]))
    return [entry for *_, entry in timed], boot_of


@pytest.mark.parametrize("offline", [False, True])
@pytest.mark.parametrize("step_us, reboot_at_us", [(-2_000_000, None), (800_000, None),
                                                   (-2_000_000, 2_500_000)])
def test_post_flight_frames_on_either_side_of_a_clock_step_keep_their_time_line(step_us, reboot_at_us,
                                                                                offline):
    # Post-flight each frame waits for the telemetry of the next 2 s.  A companion clock step in
    # that time moves the buffered telemetry onto the new time line, and the frames captured
    # before it, stamped on the old one, were posed that far away without a word: 16 frames
    # 1.0 rad off in yaw for a 2 s step back, 2 frames 0.4 rad off for 0.8 s forward.  They now
    # go before the packet that reveals the step, and those after the step (a forward step is
    # only seen a second later) stay held until it is.
    # `reboot_at_us`: the autopilot rebooted half a second before the step; the frames before
    # the reboot were compared by autopilot time with the step's, which had restarted, and stayed
    # held: the 16 frames before the step 1.0 rad off, as without the barrier.
    # `offline`: the samples stamped with the whole log's mapping (sync.post_flight_clock), which
    # reports the step where the online mapper does.
    from onboard.core.sync import post_flight_clock
    from onboard.replay import POST_FLIGHT_LOOKAHEAD_US, telemetry_ahead

    at_us = 3_000_000
    for barrier in (False, True):
        entries, boot_of = _flight_with_clock_step(step_us, at_us, reboot_at_us=reboot_at_us)
        clock = post_flight_clock([x for kind, x in entries if kind == "t"]) if offline else None
        sync = TelemetrySync(SyncConfig(smooth=True), clock=clock)
        errors = {}
        for kind, x in telemetry_ahead(entries, POST_FLIGHT_LOOKAHEAD_US,
                                       telemetry_of=lambda e: e[1] if e[0] == "t" else None,
                                       capture_us_of=lambda e: e[1].t_us,
                                       clock_step_from=sync.clock_step_from if barrier else None):
            if kind == "t":
                sync.add(x)
                continue
            est = sync.pose_at(x.t_us)
            assert not est.issues
            b = boot_of[x.index]
            errors[b] = abs(math.remainder(est.pose.yaw_rad - 0.5 * b * 1e-6, 2 * math.pi))
        assert sync.clock.companion_steps_us == step_us
        assert len(errors) == len(boot_of)
        if barrier:
            assert max(errors.values()) < 0.005  # the 2 ms latency is 0.001 rad
        else:  # what the barrier is for
            assert max(e for b, e in errors.items() if b < at_us) > 0.3


def _turning(t_s: float):
    """A turn that speeds up, with a roll and pitch sway: world_from_body as a scipy Rotation."""
    from scipy.spatial.transform import Rotation

    yaw = 0.3 * t_s + 0.4 * t_s ** 2
    return Rotation.from_euler("ZYX", [yaw, 0.1 * math.sin(3.0 * t_s), 0.2 * math.sin(2.0 * t_s)])


def _body_rates(t_s: float) -> tuple[float, float, float]:
    d = 1e-6
    w = (_turning(t_s - d).inv() * _turning(t_s + d)).as_rotvec() / (2 * d)
    return (float(w[0]), float(w[1]), float(w[2]))


def _sample(t_us: int, angles_noise=(0.0, 0.0, 0.0), rates: bool = True) -> AttitudeSample:
    yaw, pitch, roll = _turning(t_us * 1e-6).as_euler("ZYX")
    return AttitudeSample(t_us, None, roll + angles_noise[0], pitch + angles_noise[1],
                          yaw + angles_noise[2], _body_rates(t_us * 1e-6) if rates else None)


def _turn_error_rad(att0, att1, t0_us: int, t1_us: int) -> float:
    """The angle of the error in the turn between two (roll, pitch, yaw) look-ups at t0 and t1,
    as a frame pair's ego-motion sees it."""
    from scipy.spatial.transform import Rotation

    a0 = Rotation.from_euler("ZYX", att0[::-1])
    a1 = Rotation.from_euler("ZYX", att1[::-1])
    truth = _turning(t0_us * 1e-6).inv() * _turning(t1_us * 1e-6)
    return float(np.linalg.norm(((a0.inv() * a1).inv() * truth).as_rotvec()))


def test_the_rates_carry_a_constant_turn_between_sparse_samples_exactly():
    """A steady turn about a tilted body axis, sampled at a ground station's 3 Hz: the cubic that
    keeps each sample's body rate is the turn itself, between the samples and (live) after the
    last one.  Rates taken on the wrong side of the rotation would bend it off."""
    from scipy.spatial.transform import Rotation

    axis_rate = np.array([0.3, -0.2, 0.9])
    r0 = Rotation.from_euler("ZYX", [0.2, 0.1, -0.15])
    sync = TelemetrySync(SyncConfig(stale_attitude_us=400_000))
    for k in range(4):
        t = k * 333_000
        yaw, pitch, roll = (r0 * Rotation.from_rotvec(axis_rate * t * 1e-6)).as_euler("ZYX")
        sync.add(AttitudeSample(t, None, roll, pitch, yaw, tuple(axis_rate)))
    for t in (500_000, 1_100_000):  # between samples; 101 ms after the last
        got = Rotation.from_euler("ZYX", sync.attitude_at(t)[0][::-1])
        truth = r0 * Rotation.from_rotvec(axis_rate * t * 1e-6)
        assert np.linalg.norm((got.inv() * truth).as_rotvec()) < 1e-9


def test_the_rates_follow_an_accelerating_turn_between_sparse_samples():
    errs = {}
    for rates in (True, False):
        sync = TelemetrySync(SyncConfig(attitude_rates=rates))
        for k in range(10):
            sync.add(_sample(k * 333_000))
        errs[rates] = max(_turn_error_rad(sync.attitude_at(t)[0], sync.attitude_at(t + 125_000)[0],
                                          t, t + 125_000)
                          for t in range(400_000, 2_500_000, 50_000))
    # measured: 0.36 mrad at worst against 14.9 mrad by slerp
    assert errs[True] < 0.05 * errs[False]


@pytest.mark.parametrize("smooth", [False, True])
def test_the_gyro_turn_between_frames_is_finer_than_the_fitted_angles(smooth):
    """100 Hz ATTITUDE with 0.25° of noise per angle and exact rates, frames at 8 fps.  Live each
    look-up sees the samples up to 10 ms after it."""
    rng = np.random.default_rng(7)
    samples = [(k * 10_000, rng.normal(0.0, math.radians(0.25), 3)) for k in range(400)]
    frames = range(700_000, 3_300_000, 125_000)
    errs = {}
    for rates in (True, False):
        sync = TelemetrySync(SyncConfig(attitude_rates=rates, smooth=smooth))
        if smooth:
            for t, noise in samples:
                sync.add(_sample(t, noise))
        fed, turns, previous = 0, [], None
        for t in frames:
            while not smooth and fed < len(samples) and samples[fed][0] <= t + 10_000:
                sync.add(_sample(*samples[fed]))
                fed += 1
            att = sync.attitude_at(t)[0]
            if previous is not None:
                turns.append((previous, att, t))
            previous = att
        e = [_turn_error_rad(a0, a1, t - 125_000, t) for a0, a1, t in turns]
        errs[rates] = float(np.sqrt(np.mean(np.square(e))))
    print(f"\nframe-to-frame turn error RMS: {1e3 * errs[True]:.2f} mrad with the rates, "
          f"{1e3 * errs[False]:.2f} without")
    assert errs[True] < 0.35 * errs[False]


def test_a_sample_without_rates_in_the_window_keeps_the_polynomial_fit():
    rng = np.random.default_rng(3)
    noise = [rng.normal(0.0, math.radians(0.25), 3) for _ in range(200)]
    looks = {}
    for rates in (True, False):
        sync = TelemetrySync(SyncConfig(attitude_rates=rates))
        for k in range(200):
            sync.add(_sample(k * 10_000, noise[k], rates=k != 100))
        looks[rates] = sync.attitude_at(1_000_000)[0]
    assert looks[True] == looks[False]


def test_the_gyro_fit_does_not_carry_samples_across_a_gap_in_the_telemetry():
    # 300 ms of ATTITUDE lost while the vehicle turned 0.3 rad: the rates on either side say
    # "still", so samples carried across the gap would pull the yaw after it back to 0
    sync = TelemetrySync()
    for k in range(300):
        t = k * 10_000
        if 1_000_000 < t < 1_300_000:
            continue
        sync.add(AttitudeSample(t, None, 0.0, 0.0, 0.3 if t >= 1_300_000 else 0.0, (0.0, 0.0, 0.0)))
    assert sync.attitude_at(1_500_000)[0][2] == pytest.approx(0.3, abs=1e-9)


@pytest.mark.parametrize("bad", [1e6, -40.0, math.nan])
def test_a_corrupt_body_rate_is_counted_and_the_angles_kept_without_it(bad):
    clean, corrupt = TelemetrySync(), TelemetrySync()
    for k in range(200):
        t = k * 10_000
        rates = (0.0, 0.1, 0.2)
        clean.add(AttitudeSample(t, None, 0.01, 0.02, 0.2 * t * 1e-6, rates if k != 100 else None))
        corrupt.add(AttitudeSample(t, None, 0.01, 0.02, 0.2 * t * 1e-6, rates if k != 100 else (0.0, bad, 0.0)))
    assert corrupt.counts["rates_rejected"] == 1
    assert corrupt.attitude_at(1_000_000) == clean.attitude_at(1_000_000)


@given(st.lists(st.floats(-1.0, 1.0), min_size=8, max_size=8), st.floats(0.0, 1.0))
@settings(max_examples=60, deadline=None)
def test_the_slerp_between_samples_is_scipys(components, s):
    from scipy.spatial.transform import Rotation, Slerp

    from onboard.core.sync import _slerp

    q = np.array(components, float).reshape(2, 4)
    if np.any(np.linalg.norm(q, axis=1) < 0.1):
        return
    q /= np.linalg.norm(q, axis=1)[:, None]
    ours = Rotation.from_quat(_slerp(q[0], q[1], s))
    theirs = Slerp([0.0, 1.0], Rotation.from_quat(q))([s])[0]
    assert np.linalg.norm((ours.inv() * theirs).as_rotvec()) < 1e-9


# ------------------------------------------------------------------ corrupt and missing telemetry
# A hover-then-stop flight at 12 m: 50 Hz attitude, 10 Hz fused fixes flying north at 3 m/s for
# 1 s then holding, each with its relative altitude; companion receive times only.


def _stop_north_m(t_us: int) -> float:
    return 3.0 * min(t_us * 1e-6, 1.0)


def _fused(t_us: int, north_m: float = 0.0, height_m: float = 12.0, **kw) -> PositionSample:
    lat, lon = geodetic(north_m, 0.0)
    return PositionSample(OFFSET_US + t_us, None, lat, lon, ALT0 + height_m, height_m, "fused", **kw)


def _hover(sync, seconds: float, *, fix=None, attitude=None, start_us: int = 0):
    """Feed the flight to `sync` in receive order; `fix(k, t_us)` / `attitude(k, t_us)` may
    replace the k-th sample (the default: the truth)."""
    fix = fix or (lambda k, t: _fused(t, _stop_north_m(t)))
    attitude = attitude or (lambda k, t: AttitudeSample(OFFSET_US + t, None, 0.0, 0.0, 0.0))
    n_fix = 0
    for k in range(int(seconds * 50)):
        t = start_us + k * 20_000
        sync.add(attitude(k, t))
        if k % 5 == 0:
            sync.add(fix(n_fix, t))
            n_fix += 1


@pytest.mark.parametrize("stamp_us", [lambda t: t + 3_600_000_000, lambda t: 2**62 - OFFSET_US],
                         ids=["an hour ahead", "at 2**62"])
def test_a_fix_stamped_far_ahead_is_refused_and_said(stamp_us):
    """One fix received an hour ahead of the rest (or at 2**62 µs): taken, it froze the position
    (every later fix out of order: 7 m off after 4 s) or made every look-up raise LinAlgError in
    the smoother.  Refused, counted and said for a second; the time line does not move."""
    sync = TelemetrySync()
    _hover(sync, 4.0, fix=lambda k, t: (_fused(stamp_us(t)) if k == 3
                                         else _fused(t, _stop_north_m(t))))
    assert sync.counts["future_rejected"] == 1
    assert sync._latest_t_us == OFFSET_US + 3_980_000  # the last sample's, not the refused one's
    for t in (350_000, 1_500_000, 3_970_000):
        est = sync.pose_at(OFFSET_US + t)
        assert est.pose.north_m == pytest.approx(_stop_north_m(t), abs=0.3)
    said = [i for i in sync.pose_at(OFFSET_US + 350_000).issues if i.startswith("future-stamped")]
    assert said and "fused sample rejected" in said[0]
    assert not any("future" in i for i in sync.pose_at(OFFSET_US + 3_000_000).issues)


def test_an_attitude_sample_stamped_far_ahead_is_refused():
    sync = TelemetrySync()
    _hover(sync, 2.0, attitude=lambda k, t: AttitudeSample(
        OFFSET_US + (t if k != 20 else 3_600_000_000), None, 0.0, 0.0, 0.1 * t * 1e-6))
    assert sync.counts["future_rejected"] == 1
    est = sync.pose_at(OFFSET_US + 1_960_000)
    assert est.pose.yaw_rad == pytest.approx(0.196, abs=1e-3)
    assert not any("stale attitude" in i for i in est.issues)


def test_telemetry_that_moves_on_together_after_a_silence_is_taken():
    """A link back after a minute of silence (or the companion clock stepped forward): every
    stream jumps together, the second sample confirms the first's jump, and the telemetry is
    taken from there on (one sample lost)."""
    sync = TelemetrySync()
    _hover(sync, 2.0)
    _hover(sync, 2.0, start_us=62_000_000)
    assert sync.counts["future_rejected"] == 1
    est = sync.pose_at(OFFSET_US + 63_500_000)
    assert not any("stale" in i for i in est.issues)
    assert est.pose.north_m == pytest.approx(3.0, abs=0.05)


@pytest.mark.parametrize("bad_m", [3.0, 120.0, 1e9])
def test_a_corrupt_height_sample_is_rejected_and_named(bad_m):
    """One relative altitude of 3 m, 120 m or 1e9 m amid 12 m at 10 Hz: the height filters
    restarted on any jump, so the frame's scale was off by 4x-1e8x and the track lost with no
    reason given.  Faster than 30 m/s (or beyond 20 km) it is a glitch: rejected and named."""
    sync = TelemetrySync()
    _hover(sync, 3.0, fix=lambda k, t: _fused(t, _stop_north_m(t), bad_m if k == 12 else 12.0))
    for t in range(1_000_000, 2_980_000, 30_000):
        assert sync.height_at(t + OFFSET_US)[0] == pytest.approx(12.0, abs=0.01)
    assert any(i.startswith("height glitch rejected") and i.endswith("relative)")
               for i in sync.pose_at(OFFSET_US + 1_230_000).issues)
    assert not any("glitch" in i for i in sync.pose_at(OFFSET_US + 2_900_000).issues)
    if bad_m > 20_000:
        assert sync.counts["height_rejected"] == 1


@pytest.mark.parametrize("smooth", [False, True])
def test_a_height_step_that_the_next_sample_confirms_is_taken(smooth):
    """An EKF altitude reset steps the relative altitude 12 -> 6 m at 10 Hz: impossible as a
    climb, so held as a glitch until the next sample agrees; then the filter restarts on the
    first stepped sample, at its own time, and the glitch is no longer said."""
    sync = TelemetrySync(SyncConfig(smooth=smooth))
    _hover(sync, 3.0, fix=lambda k, t: _fused(t, _stop_north_m(t), 6.0 if k >= 12 else 12.0))
    assert sync.height_at(OFFSET_US + 1_150_000)[0] == pytest.approx(12.0, abs=0.01)
    for t in range(1_200_000, 2_980_000, 30_000):
        assert sync.height_at(OFFSET_US + t)[0] == pytest.approx(6.0, abs=0.01)
    assert not any("glitch" in i for i in sync.pose_at(OFFSET_US + 1_250_000).issues)
    assert sync._height_filters["relative"].rejected_glitches == 0


@pytest.mark.parametrize("h_acc_m", [float("nan"), float("inf"), 1e200, -1.0, 0.0])
def test_a_corrupt_horizontal_accuracy_is_no_accuracy(h_acc_m):
    """h_acc NaN made the fused state NaN for good (max(nan, 0.05) is nan), 1e200 raised
    OverflowError out of `add`: not finite, not positive or absurd, it is unknown."""
    clean, bad = TelemetrySync(), TelemetrySync()
    _hover(clean, 2.0)
    _hover(bad, 2.0, fix=lambda k, t: _fused(t, _stop_north_m(t), h_acc_m=h_acc_m if k == 4 else None))
    for t in (300_000, 900_000, 1_970_000):
        assert bad.pose_at(OFFSET_US + t).pose.north_m == pytest.approx(
            clean.pose_at(OFFSET_US + t).pose.north_m, abs=1e-9)


_ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                       st.sampled_from([0.0, -1.0, 1e10, 1e300, -1e308, 2.0**62, 91.0, 181.0]))
_ANY_INT = st.one_of(st.integers(-2**63, 2**63 - 1),
                     st.sampled_from([0, -1, OFFSET_US + 3_600_000_000, 2**62]))


def _any_sample(draw, t_us: int):
    """A well-typed sample near t with any field possibly corrupt."""
    f = lambda v: draw(st.one_of(st.just(v), _ANY_FLOAT))  # noqa: E731
    i = lambda v: draw(st.one_of(st.just(v), _ANY_INT))  # noqa: E731
    boot = draw(st.one_of(st.none(), st.just(t_us), _ANY_INT))
    lat, lon = geodetic(0.3 * t_us * 1e-6, 0.0)
    kind = draw(st.sampled_from(["attitude", "fused", "gps", "range", "altitude", "home", "clock"]))
    recv = i(OFFSET_US + t_us)
    if kind == "attitude":
        rates = draw(st.one_of(st.none(), st.just((f(0.0), f(0.0), f(0.1)))))
        return AttitudeSample(recv, boot, f(0.01), f(0.02), f(0.1), rates)
    if kind in ("fused", "gps"):
        return PositionSample(recv, boot, f(lat), f(lon), f(ALT0 + 12.0), f(12.0), kind, i(3),
                              f(1.0), f(0.3), f(0.0), f(0.0))
    if kind == "range":
        return RangeSample(recv, boot, f(12.0))
    if kind == "altitude":
        return AltitudeSample(recv, boot, f(ALT0 + 12.0))
    if kind == "home":
        return HomeSample(recv, f(LAT0), f(LON0), f(ALT0))
    from onboard.core.types import ClockSample

    return ClockSample(recv, i(t_us))


@given(st.data(), st.booleans())
@settings(max_examples=40, deadline=None)
def test_add_never_raises_and_no_pose_is_nan_whatever_the_fields(data, smooth):
    sync = TelemetrySync(SyncConfig(smooth=smooth))
    for k in range(60):
        t = k * 50_000
        sync.add(_any_sample(data.draw, t))
        if k % 10 == 9:
            for q in (OFFSET_US + t, OFFSET_US + t - 70_000, OFFSET_US + t + 3_600_000_000,
                      data.draw(_ANY_INT)):
                pose = sync.pose_at(q).pose
                if pose is not None:
                    assert all(math.isfinite(v) for v in (pose.north_m, pose.east_m, pose.height_m,
                                                          pose.roll_rad, pose.pitch_rad, pose.yaw_rad))
    for f in (*sync._filters.values(), *sync._height_filters.values()):
        assert all(np.all(np.isfinite(x)) for x in f.xs)


def test_a_gap_in_the_fixes_is_said():
    """8 s without a fix: the cubic between the fixes around it overshot to 9 m where the vehicle
    had stopped at 3 m, and nothing said so.  Between samples farther apart than the stale limit
    the pose says "position gap" / "height gap", as the attitude says "attitude gap"."""
    sync = TelemetrySync()
    _hover(sync, 10.0, fix=lambda k, t: _fused(t, _stop_north_m(t)) if not 10 < k < 90 else
           AttitudeSample(OFFSET_US + t + 1, None, 0.0, 0.0, 0.0))
    issues = sync.pose_at(OFFSET_US + 5_000_000).issues
    assert "position gap (8000 ms, fused)" in issues and "height gap (8000 ms, relative)" in issues
    assert sync.pose_at(OFFSET_US + 9_550_000).issues == ()


def test_extrapolation_past_the_telemetry_stops_at_the_stale_limit():
    """A frame stamped far beyond the telemetry was extrapolated at constant velocity (1.4e13 m
    north for a frame stamped 2**62; a height 12 -> 3612 m an hour after a 1 m/s climb): carried
    for the stale limit (1 s) and then held, still said stale."""
    sync = TelemetrySync()
    lat0, lon0 = geodetic(0.0, 0.0)
    for k in range(40):
        t = k * 100_000
        lat, lon = geodetic(3.0 * t * 1e-6, 0.0)
        h = 12.0 + 1.0 * t * 1e-6
        sync.add(AttitudeSample(OFFSET_US + t, None, 0.0, 0.0, 0.0))
        sync.add(PositionSample(OFFSET_US + t, None, lat, lon, ALT0 + h, h, "fused",
                                vn_m_s=3.0, ve_m_s=0.0, vd_m_s=-1.0))
    last_us = 3_900_000
    for t in (last_us + 3_600_000_000, 2**62):
        est = sync.pose_at(OFFSET_US + t if t < 2**61 else t)
        assert est.pose.north_m == pytest.approx(3.0 * (last_us * 1e-6 + 1.0), abs=0.05)
        assert est.pose.height_m == pytest.approx(12.0 + last_us * 1e-6 + 1.0, abs=0.05)
        assert any("stale position" in i for i in est.issues)
        assert any("stale height" in i for i in est.issues)


@pytest.mark.parametrize("angles", [(0.0, 0.0, 1e10), (1e300, 0.0, 0.0), (0.0, -7.0, 0.0)])
def test_attitude_angles_beyond_a_full_turn_are_refused(angles):
    """A yaw of 1e10 rad was taken as a heading, a roll of 1e300 as a 125° tilt."""
    sync = TelemetrySync()
    sync.add(AttitudeSample(0, None, 0.1, 0.2, 0.3))
    sync.add(AttitudeSample(10_000, None, *angles))
    assert sync.counts["rejected"] == 1
    assert sync.attitude_at(10_000)[0] == pytest.approx((0.1, 0.2, 0.3), abs=1e-9)
    sync.add(AttitudeSample(20_000, None, 0.0, 0.0, 2 * math.pi))  # a yaw in [0, 2π) is fine
    assert sync.counts["rejected"] == 1


def test_each_buffer_is_trimmed_to_the_history_by_itself():
    """The attitude buffer's length decided for all: with no attitude stream 300 s of fixes
    and heights were all kept (history_s = 120: 1200 at 10 Hz)."""
    sync = TelemetrySync()
    for k in range(3000):
        sync.add(_fused(k * 100_000))
    for buffer in (sync._filters["fused"].t_us, sync._heights["relative"].t_us,
                   sync._height_filters["relative"].t_us):
        assert 1200 <= len(buffer) <= 1212  # trimmed once a second, one sample before the horizon
