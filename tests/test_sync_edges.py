"""What the sync and timebase tests left unpinned (found by mutating the core): the attitude-gap
and too-low thresholds, the "latest" height's interpolation, staleness before the first sample,
a reordered clock pair, the online fit's 30 s window and the post-flight map keeping the live
stamps."""

import math

import pymap3d
import pytest

from onboard.core.sync import SyncConfig, TelemetrySync
from onboard.core.timebase import ClockMapper, fit_offline
from onboard.core.types import AttitudeSample, HomeSample, PositionSample, RangeSample

LAT0, LON0, ALT0 = 48.08, 11.28, 560.0


def test_an_attitude_gap_is_said_beyond_twice_the_stale_limit_and_not_within():
    # stale_attitude_us = 100 ms: samples 250 ms apart are a gap, 150 ms apart are not
    for attitude in ("fit", "slerp"):
        sync = TelemetrySync(SyncConfig(attitude=attitude))
        sync.add(AttitudeSample(0, None, 0.0, 0.0, 0.0))
        sync.add(AttitudeSample(250_000, None, 0.0, 0.0, 0.5))
        sync.add(AttitudeSample(400_000, None, 0.0, 0.0, 0.8))
        (_, _, yaw), issues = sync.attitude_at(125_000)
        assert issues == ["attitude gap (250 ms)"]
        assert yaw == pytest.approx(0.25, abs=1e-9)  # the slerp half-way
        assert sync.attitude_at(325_000)[1] == []


def _level_fix(sync, t_us, relative_alt_m):
    lat, lon, _ = pymap3d.ned2geodetic(0.0, 0.0, 0.0, LAT0, LON0, ALT0)
    sync.add(AttitudeSample(t_us, None, 0.0, 0.0, 0.0))
    sync.add(PositionSample(t_us, None, lat, lon, ALT0 + relative_alt_m, relative_alt_m, "fused"))


@pytest.mark.parametrize("height_m, too_low", [(0.3, True), (0.45, True), (0.6, False)])
def test_a_height_under_half_a_metre_is_too_low_for_ground_geometry(height_m, too_low):
    sync = TelemetrySync()
    sync.add(HomeSample(0, LAT0, LON0, ALT0))
    _level_fix(sync, 0, height_m)
    est = sync.pose_at(0)
    if too_low:
        assert est.pose is None
        assert est.issues == (f"height {height_m:.1f} m too low for ground geometry",)
    else:
        assert est.pose is not None and est.pose.height_m == pytest.approx(height_m)
        assert est.issues == ()


def test_latest_height_is_interpolated_linearly_between_samples():
    sync = TelemetrySync(SyncConfig(height="latest"))
    sync.add(RangeSample(0, None, 10.0))
    sync.add(RangeSample(1_000_000, None, 12.0))
    assert sync.height_at(250_000) == (pytest.approx(10.5), [])
    assert sync.height_at(900_000) == (pytest.approx(11.8), [])


@pytest.mark.parametrize("height", ["kalman", "latest"])
def test_a_frame_long_before_the_first_height_sample_is_stale(height):
    sync = TelemetrySync(SyncConfig(height=height))
    sync.add(RangeSample(3_000_000, None, 10.0))
    assert sync.height_at(1_000_000) == (pytest.approx(10.0), ["stale height (2000 ms, range)"])
    assert sync.height_at(2_500_000) == (pytest.approx(10.0), [])  # 0.5 s before: within the limit


def test_a_pair_received_out_of_order_is_not_a_reboot():
    # two adjacent telemetry messages swapped on the link: the autopilot time runs back 10 ms,
    # far less than a reboot's `reboot_jump_us`
    pairs = [(b + 5_000_000 + 300, b) for b in range(0, 5_000_000, 10_000)]
    pairs[200], pairs[201] = pairs[201], pairs[200]
    m = ClockMapper()
    assert all(m.observe(*p) for p in pairs)
    assert (m.resets, m.outliers, m.pairs) == (0, 0, len(pairs))
    assert m.to_companion(4_000_000) == 4_000_000 + 5_000_000 + 300


def test_the_online_fit_follows_the_last_30_buckets_only():
    # 60 s of one rate, then the companion clock running 200 ppm faster (a slew): after 40 s more
    # the last 30 buckets lie on the new line, and only those are fitted
    def diff(b):
        return 1_000 + (0 if b < 60_000_000 else (b - 60_000_000) * 200 // 1_000_000)

    m = ClockMapper()
    for b in range(0, 100_000_000, 100_000):
        m.observe(b + diff(b), b)
    b = 99_950_000
    assert abs(m.to_companion(b) - (b + diff(b))) <= 2


def test_post_flight_keeps_the_live_stamps_of_a_healthy_log():
    # the link's floor wanders ±20 ms over five minutes: no line fits it, the online mapper
    # follows it, and post-flight keeps the online stamps wherever they are within 50 ms
    pairs = [(b + 7_000_000 + int(20_000 * math.sin(2 * math.pi * b / 300e6)), b)
             for b in range(0, 300_000_000, 100_000)]
    offline = fit_offline(pairs)
    live = ClockMapper()
    differ = 0
    for k, (recv, boot) in enumerate(pairs):
        offline.observe(recv, boot)
        live.observe(recv, boot)
        if k % 100 == 50:
            assert offline.to_companion(boot) == live.to_companion(boot)
            line = int(round(boot + offline.line.diff_us(boot)))
            differ += abs(line - live.to_companion(boot)) > 2_000
    assert differ >= 10  # the line alone would have stamped these differently
