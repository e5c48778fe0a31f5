"""Load: frames at twice the camera rate (30 fps of 752x480) through the live service on loopback,
under a frame budget the full work does not fit.

The budget must shed background work (and say so in each result's status), never the tracker: every
frame processed after the selection has a track, and the service says who it is (first HEARTBEAT)
within 3 s of starting."""

import pytest

from onboard.adapters.mcap_replay import read_flight_mcap
from onboard.core.budget import SKIP_BACKGROUND
from onboard.sim import SimConfig, generate
from onboard.sim.live import run_live


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    root = tmp_path_factory.mktemp("load")
    generate(root / "flight", SimConfig(scenario="hover", seconds=4.0, seed=5))
    # A budget of 16 ms, not the 33 ms frame period: the full work (17.7 ms median compute on the
    # 2-core dev VM in a fast hour, ~35 in a slow one) must not fit it on any machine CI runs on,
    # or nothing is shed and the test checks nothing (at 33 ms it passed on slow hours only);
    # the tracker-only frames (~8 ms) still do.
    run = run_live(root / "flight", root, speed=2.0, select_after_s=0.5,
                   sections={"budget": {"period_ms": 16.0}})
    print(f"\nload 2x: {run.summary}\npeak RSS {run.peak_rss_mb:.0f} MB, {len(run.deliveries)} frames delivered "
          f"in {run.wall_s:.1f} s")
    return run


def test_budget_sheds_background_and_keeps_tracking_every_frame(loaded):
    s = loaded.summary
    results = read_flight_mcap(loaded.mcap_path).results
    assert len(loaded.deliveries) == 60  # 4 s of 15 fps frames, delivered at 30 fps
    assert s.frames == len(results) and s.frames + s.dropped_frames == len(loaded.deliveries)
    assert s.background_skipped > 0
    assert sum(SKIP_BACKGROUND in r["status"] for r in results) == s.background_skipped
    assert loaded.selection is not None and loaded.selection.ack_result == 0
    # the command reaches the engine between two frames; on a loaded machine the frames queued
    # before it may be several (measured: the first track on shown + 1-2 idle, + 1-3 under two CPU
    # hogs; the test asked for + 2 and failed a clean CI run)
    first = next(r["frame"] for r in results if r["track"] is not None)
    assert loaded.selection.shown_frame < first <= loaded.selection.shown_frame + 6
    after = [r for r in results if r["frame"] >= first]
    assert len(after) >= 20
    assert all(r["track"] is not None for r in after), [(r["frame"], r["status"]) for r in after
                                                       if r["track"] is None]


def test_start_up(loaded):
    # peak RSS is a process-lifetime figure, meaningless inside a test process that ran other tests:
    # the 400 MB bound is checked on an `onboard run` process (test_service_process.py)
    assert loaded.summary.first_heartbeat_s is not None and loaded.summary.first_heartbeat_s < 3.0
