"""Known answers for the corrected search window (eqs. 4.9–4.11 done right) and the C-measure."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.core.geometry import apply_homography, image_from_ground, prev_from_cur
from onboard.core.types import Box, CameraModel, Pose
from onboard.core.window import (
    containment,
    correct_box,
    correct_box_uncorrected,
    local_similarity,
    overlap,
    rotated_aabb,
    rotated_ellipse_aabb,
    search_window,
)

# The thesis's first configuration: 752x480, 3.5 mm lens, 6 µm pixels.
CAMERA = CameraModel.from_sensor(
    width_px=752,
    height_px=480,
    focal_length_mm=3.5,
    sensor_width_mm=4.512,
    sensor_height_mm=2.88,
    fps=15.0,
)


def pose(**kw: float) -> Pose:
    base = dict(t_us=0, north_m=0.0, east_m=0.0, height_m=10.0, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0)
    base.update(kw)
    return Pose(**base)


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_no_motion_returns_the_input(mode: str) -> None:
    h = prev_from_cur(CAMERA, pose(yaw_rad=0.3), pose(yaw_rad=0.3), mode)
    box = Box(500.0, 100.0, 50.0, 30.0)
    out = correct_box(box, h)
    assert out.box.x_px == pytest.approx(box.x_px, abs=1e-9)
    assert out.box.y_px == pytest.approx(box.y_px, abs=1e-9)
    assert out.box.w_px == pytest.approx(50.0, abs=1e-9)
    assert out.rotation_rad == pytest.approx(0.0, abs=1e-12)
    assert out.scale == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_yaw_right_90_turns_the_scene_anticlockwise(mode: str) -> None:
    prev, cur = pose(), pose(yaw_rad=math.pi / 2)
    cx, cy = CAMERA.cx_px, CAMERA.cy_px
    box = Box.centred(cx + 100.0, cy, 24.0, 14.0)
    out = correct_box(box, prev_from_cur(CAMERA, prev, cur, mode))
    # Vehicle yaws right -> ground turns anticlockwise on screen: right of centre goes to above.
    assert out.box.cx_px == pytest.approx(cx, abs=1e-6)
    assert out.box.cy_px == pytest.approx(cy - 100.0, abs=1e-6)
    assert out.rotation_rad == pytest.approx(-math.pi / 2, abs=1e-9)
    # Cross-check against the ground point seen at that pixel in the previous frame.
    ground = apply_homography(np.linalg.inv(image_from_ground(CAMERA, prev)), [[cx + 100.0, cy]])
    seen_now = apply_homography(image_from_ground(CAMERA, cur), ground)[0]
    assert out.box.cx_px == pytest.approx(seen_now[0], abs=1e-6)
    assert out.box.cy_px == pytest.approx(seen_now[1], abs=1e-6)
    # The footprint turns with it: a 24x14 box becomes 14x24.
    w, h = rotated_aabb(out.box.w_px, out.box.h_px, out.rotation_rad)
    assert (w, h) == pytest.approx((14.0, 24.0), abs=1e-9)


def test_climb_10_percent_shrinks_by_1_over_1_1() -> None:
    box = Box.centred(CAMERA.cx_px + 120.0, CAMERA.cy_px - 60.0, 50.0, 30.0)
    out = correct_box(box, prev_from_cur(CAMERA, pose(height_m=10.0), pose(height_m=11.0), "similarity"))
    assert out.scale == pytest.approx(1 / 1.1, rel=1e-12)
    assert out.box.w_px == pytest.approx(50.0 / 1.1, rel=1e-12)
    assert out.box.h_px == pytest.approx(30.0 / 1.1, rel=1e-12)
    # And the centre moves towards the principal point by the same factor (eq. 4.10 about u0).
    assert out.box.cx_px - CAMERA.cx_px == pytest.approx(120.0 / 1.1, rel=1e-9)
    assert out.box.cy_px - CAMERA.cy_px == pytest.approx(-60.0 / 1.1, rel=1e-9)


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_one_metre_north_at_10_m_shifts_by_fy_over_10(mode: str) -> None:
    box = Box.centred(300.0, 200.0, 50.0, 30.0)
    out = correct_box(box, prev_from_cur(CAMERA, pose(), pose(north_m=1.0), mode))
    # Mount 0, yaw 0: image-up is north; flying north moves the ground down the image.
    assert out.box.cx_px == pytest.approx(300.0, abs=1e-9)
    assert out.box.cy_px == pytest.approx(200.0 + CAMERA.fy_px / 10.0, abs=1e-9)
    assert out.box.w_px == pytest.approx(50.0, abs=1e-12)


def test_local_similarity_of_a_known_similarity() -> None:
    a, s = 0.4, 1.3
    h = np.array([[s * math.cos(a), -s * math.sin(a), 5.0], [s * math.sin(a), s * math.cos(a), -7.0], [0, 0, 1]])
    rot, scale = local_similarity(h, 123.0, 45.0)
    assert rot == pytest.approx(a, abs=1e-12)
    assert scale == pytest.approx(s, abs=1e-12)


def test_search_window_rotated_aabb_and_baseline() -> None:
    win = search_window(Box(10.0, 20.0, 25.0, 15.0))
    assert (win.cx_px, win.cy_px, win.w_px, win.h_px) == (22.5, 27.5, 50.0, 30.0)
    assert rotated_aabb(24.0, 14.0, 0.0) == pytest.approx((24.0, 14.0))
    w45, h45 = rotated_aabb(24.0, 14.0, math.pi / 4)
    assert w45 == pytest.approx(38.0 / math.sqrt(2)) and h45 == pytest.approx(w45)
    assert rotated_ellipse_aabb(24.0, 14.0, math.pi / 2) == pytest.approx((14.0, 24.0))
    assert rotated_ellipse_aabb(24.0, 14.0, math.pi / 4) == pytest.approx((math.sqrt(386.0), math.sqrt(386.0)))
    box = Box(1.0, 2.0, 3.0, 4.0)
    assert correct_box_uncorrected(box, np.eye(3)).box == box
    assert overlap(Box(0, 0, 10, 10), Box(5, 0, 10, 10)) == pytest.approx(1 / 3)
    assert containment(Box(0, 0, 10, 10), Box(5, 0, 10, 10)) == pytest.approx(0.5)


def _footprint_box(camera: CameraModel, p: Pose, north_m: float, east_m: float, heading_rad: float) -> Box:
    """Axis-aligned image box of a 0.45 m x 0.25 m ground rectangle (a person seen from above)."""
    half_l, half_w = 0.225, 0.125
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    corners = [
        (north_m + c * dl - s * dw, east_m + s * dl + c * dw)
        for dl in (-half_l, half_l)
        for dw in (-half_w, half_w)
    ]
    px = apply_homography(image_from_ground(camera, p), np.array(corners))
    x0, y0 = px.min(axis=0)
    x1, y1 = px.max(axis=0)
    return Box(float(x0), float(y0), float(x1 - x0), float(y1 - y0))


def test_perfect_tracker_window_containment() -> None:
    """Experiment 1 of Sec. 4.4.2: window from the true ROI at t-1, corrected, must contain ROI(t).

    The vehicle yaws 90° in 2 s (15 fps), drifts 1.5 m/s east with 0.5 m/s climb and rocks ±3°;
    the person walks 1.4 m/s.  Ego-motion in the full-attitude mode (what the engine uses).
    """
    n = 30
    cs_corr, cs_base = [], []
    prev_pose = None
    prev_roi = None
    for k in range(n):
        t = k / CAMERA.fps
        p = pose(
            east_m=1.5 * t,
            height_m=10.0 + 0.5 * t,
            yaw_rad=(math.pi / 2) * k / (n - 1),
            roll_rad=math.radians(3.0) * math.sin(2.0 * t),
            pitch_rad=math.radians(2.0) * math.cos(1.3 * t),
        )
        roi = _footprint_box(CAMERA, p, 4.0 + 1.4 * t, 2.0 + 1.5 * t, 0.3)
        if prev_pose is not None:
            h = prev_from_cur(CAMERA, prev_pose, p, "attitude")
            win = search_window(prev_roi)
            cs_corr.append(containment(roi, correct_box(win, h).box))
            cs_base.append(containment(roi, correct_box_uncorrected(win, h).box))
        prev_pose, prev_roi = p, roi
    assert np.mean(cs_corr) >= 0.995
    assert min(cs_corr) >= 0.98
    assert np.mean(cs_base) < 0.9  # without correction the ROI leaves the window
