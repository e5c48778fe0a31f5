"""What test_sync.py, test_tlog.py and test_mcap_replay.py left unpinned in timebase.py (found
by mutating the core): no drift from fewer than three buckets, and a last pair still held (a
jump nothing confirmed) left out post-flight."""

from onboard.core.timebase import ClockMapper, fit_offline, without_outliers


def test_two_buckets_give_an_offset_and_no_drift():
    m = ClockMapper()
    m.observe(1_000, 0)                    # latency floor 1000 µs in the first second
    m.observe(1_001_300, 1_000_000)        # 1300 µs in the next: a latency change, not a drift
    assert m.to_companion(1_500_000) == 1_501_000
    m.observe(2_001_000, 2_000_000)        # a third bucket: now a line (under every minimum)
    assert m.to_companion(3_000_000) == 3_001_000


def test_a_last_pair_that_nothing_confirmed_is_left_out_post_flight():
    pairs = [(t + 2_000_000_000 + 500, t) for t in range(0, 5_000_000, 20_000)]
    stray = (5_000_000 + 2_000_000_000 + 500, 1_000)  # reads as a reboot; the log ends there
    kept, left_out = without_outliers([*pairs, stray])
    assert kept == pairs and left_out == frozenset({stray})
    off = fit_offline([*pairs, stray])
    assert len(off.segments) == 1
