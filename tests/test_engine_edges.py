"""What the engine and tracker tests left unpinned (found by mutating the core): the status line
naming the objects dropped above the horizon, and the tracker's bound on the target's speed."""

import numpy as np
import pytest

from onboard.core.engine import Engine, EngineConfig
from onboard.core.tracking import TargetTracker
from onboard.core.types import Box, CameraModel

CAMERA = CameraModel(width_px=160, height_px=120, fx_px=150.0, fy_px=150.0, cx_px=79.5, cy_px=59.5,
                     fps=15.0)


def test_objects_above_the_horizon_are_dropped_and_counted_in_the_status():
    engine = Engine(CAMERA, EngineConfig())
    sky = (0.0, 1.0, -40.0)  # ground below row 40
    mask = np.full((120, 160), 255, np.uint8)
    objects = (Box(10.0, 5.0, 10.0, 10.0), Box(50.0, 20.0, 10.0, 10.0), Box(80.0, 70.0, 10.0, 10.0))
    issues: list[str] = []
    mask, kept = engine._clear_sky(sky, mask, objects, issues)
    assert kept == (objects[2],)
    assert issues == ["2 objects above the horizon dropped"]
    assert not mask[:41].any() and mask[41:].all()


@pytest.mark.parametrize("height_m, vmax_px", [(10.0, 2.5 * 150.0 / (10.0 * 15.0)),
                                               (5.0, 2.5 * 150.0 / (5.0 * 15.0)),
                                               (None, 2.5 * 150.0 / (10.0 * 15.0))])
def test_the_walk_is_bounded_to_the_fastest_pedestrian_in_pixels(height_m, vmax_px):
    tracker = TargetTracker(CAMERA)
    rng = np.random.default_rng(0)
    tracker.start(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), Box(70.0, 50.0, 20.0, 20.0))
    tracker._x = np.array([80.0, 30.0, 60.0, -40.0])  # 50 px/frame, 3:-4
    tracker._bound_speed(height_m)
    np.testing.assert_allclose(tracker._x, [80.0, 0.6 * vmax_px, 60.0, -0.8 * vmax_px], atol=1e-12)
    tracker._x = np.array([80.0, 0.1, 60.0, 0.1])  # slower than the bound: untouched
    tracker._bound_speed(height_m)
    np.testing.assert_allclose(tracker._x, [80.0, 0.1, 60.0, 0.1])


@pytest.mark.parametrize("start", [Box(60.0, 40.0, 20.0, 16.0), Box(61.5, 40.5, 20.0, 16.0)])
def test_a_still_target_is_measured_where_it_is_to_the_pixel_centre(start):
    """The best candidate's centre is x + (w - 1)/2 in pixel indices (DESIGN.md's pixel-centre
    origin); x + w/2 measured a still target half a pixel right of and below itself."""
    from onboard.baselines import texture
    from onboard.core.tracking import TrackerConfig

    image = texture(120, 160, seed=3)
    tracker = TargetTracker(CAMERA, TrackerConfig(motion_prior=False))  # the box is the measurement
    tracker.start(image, start)
    step = tracker.step(image, np.eye(3), height_m=10.0)
    assert step.status == "ok" and step.box == start


def test_the_track_is_lost_on_the_configured_low_score_frame():
    from onboard.baselines import texture
    from onboard.core.tracking import TrackerConfig

    image = texture(120, 160, seed=3)
    tracker = TargetTracker(CAMERA, TrackerConfig(min_score=1.1, lost_after_frames=3))  # every score low
    tracker.start(image, Box(60.0, 40.0, 20.0, 16.0))
    statuses = [tracker.step(image, np.eye(3), height_m=10.0).status for _ in range(3)]
    assert statuses == ["low-score", "low-score", "lost: low score for too long"]
    assert not tracker.active
