"""What test_geometry.py left unpinned (found by mutating the core): non-square pixels, the
similarity's height check."""

import math

import numpy as np
import pytest

from onboard.core.geometry import (
    apply_homography,
    ground_side_px,
    ground_sampling_distance_m,
    prev_from_cur,
    rotation_body_from_camera,
    rotation_ned_from_body,
)
from onboard.core.types import CameraModel, Pose

# pixels 1.5x as tall as they are wide: fx != fy (an anamorphic or binned sensor)
NON_SQUARE = CameraModel(width_px=640, height_px=480, fx_px=600.0, fy_px=400.0,
                         cx_px=319.5, cy_px=239.5)


def pose(n=0.0, e=0.0, h=10.0, roll=0.0, pitch=0.0, yaw=0.0) -> Pose:
    return Pose(0, n, e, h, roll, pitch, yaw)


@pytest.mark.parametrize("mount_deg", [0.0, 37.0, -90.0])
def test_similarity_equals_untilted_homography_with_non_square_pixels(mount_deg):
    cam = CameraModel(width_px=640, height_px=480, fx_px=600.0, fy_px=400.0, cx_px=319.5,
                      cy_px=239.5, mount_yaw_rad=math.radians(mount_deg))
    prev, cur = pose(1.0, 2.0, 12.0, yaw=0.3), pose(2.2, 1.5, 13.1, yaw=0.3 + math.radians(41))
    np.testing.assert_allclose(prev_from_cur(cam, prev, cur, "similarity"),
                               prev_from_cur(cam, prev, cur, "attitude"), atol=1e-9)


def test_non_square_translation_known_answers():
    # 1 m north at 10 m (image-up is north): fy/10 = 40 px up; 1 m east: fx/10 = 60 px right
    for mode in ("similarity", "attitude"):
        c = np.array([[NON_SQUARE.cx_px, NON_SQUARE.cy_px]])
        got_n = apply_homography(prev_from_cur(NON_SQUARE, pose(), pose(n=1.0), mode), c)[0]
        got_e = apply_homography(prev_from_cur(NON_SQUARE, pose(), pose(e=1.0), mode), c)[0]
        np.testing.assert_allclose(got_n, [319.5, 239.5 - 40.0], atol=1e-9)
        np.testing.assert_allclose(got_e, [319.5 + 60.0, 239.5], atol=1e-9)
    assert ground_sampling_distance_m(NON_SQUARE, 10.0) == pytest.approx(10.0 / 600.0)


def test_horizon_line_with_non_square_pixels():
    # directions on the horizon project onto a·u + b·v + c = 0; below it, positive
    roll, pitch = math.radians(20.0), math.radians(70.0)
    a, b, c = ground_side_px(NON_SQUARE, roll, pitch)
    r_ned_from_cam = rotation_ned_from_body(roll, pitch, 0.0) @ rotation_body_from_camera(0.0)
    for az, el, sign in [(0.0, 0.0, 0), (0.2, 0.0, 0), (-0.15, 0.0, 0), (0.0, -0.2, 1)]:
        ray = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])
        x = NON_SQUARE.K @ (r_ned_from_cam.T @ ray)
        u, v = x[:2] / x[2]
        f = a * u + b * v + c
        if sign == 0:
            assert f == pytest.approx(0.0, abs=1e-12)
        else:
            assert f > 0.05


def test_similarity_refuses_a_current_height_of_zero():
    with pytest.raises(ValueError, match="height"):
        prev_from_cur(NON_SQUARE, pose(h=10.0), pose(h=0.0), "similarity")
    with pytest.raises(ValueError, match="height"):
        prev_from_cur(NON_SQUARE, pose(h=0.0), pose(h=10.0), "similarity")
