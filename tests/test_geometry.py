"""Known answers for the ego-motion (DESIGN.md conventions, thesis eqs. 4.3-4.12 with slips fixed)."""

import math

import numpy as np
import pytest

from onboard.core.geometry import (
    apply_homography,
    corner_ray_depressions_rad,
    ground_side_px,
    ground_sampling_distance_m,
    image_from_ground,
    prev_from_cur,
    prev_from_cur_rotation,
    rotation_body_from_camera,
    rotation_ned_from_body,
    sky_fraction,
    wrap_angle_rad,
)
from onboard.core.types import CameraModel, Pose


def camera(mount_deg: float = 0.0) -> CameraModel:
    return CameraModel.from_sensor(width_px=752, height_px=480, focal_length_mm=3.5,
                                   sensor_width_mm=4.512, sensor_height_mm=2.88,
                                   mount_yaw_deg=mount_deg, fps=15)


def pose(n=0.0, e=0.0, h=10.0, roll=0.0, pitch=0.0, yaw=0.0) -> Pose:
    return Pose(0, n, e, h, roll, pitch, yaw)


CENTRE = lambda cam: np.array([[cam.cx_px, cam.cy_px]])  # noqa: E731


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_identity_when_nothing_moves(mode):
    cam = camera()
    h = prev_from_cur(cam, pose(yaw=1.0), pose(yaw=1.0), mode)
    np.testing.assert_allclose(h, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_one_metre_north_at_ten_metres(mode):
    cam = camera()
    h = prev_from_cur(cam, pose(h=10.0), pose(n=1.0, h=10.0), mode)
    # image-up is forward = north: the current centre was fy/10 px above the previous centre
    got = apply_homography(h, CENTRE(cam))[0]
    np.testing.assert_allclose(got, [cam.cx_px, cam.cy_px - cam.fy_px / 10.0], atol=1e-9)


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_one_metre_east_facing_east(mode):
    cam = camera()
    yaw = math.pi / 2  # nose east: image-up is east
    h = prev_from_cur(cam, pose(yaw=yaw), pose(e=1.0, yaw=yaw), mode)
    got = apply_homography(h, CENTRE(cam))[0]
    np.testing.assert_allclose(got, [cam.cx_px, cam.cy_px - cam.fy_px / 10.0], atol=1e-9)


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_pure_90_degree_yaw_rotates_about_principal_point(mode):
    cam = camera()
    h = prev_from_cur(cam, pose(yaw=0.0), pose(yaw=math.pi / 2), mode)
    np.testing.assert_allclose(apply_homography(h, CENTRE(cam))[0], [cam.cx_px, cam.cy_px], atol=1e-9)
    # After turning right by 90°, the ground that is now image-up (east) was image-right before.
    got = apply_homography(h, np.array([[cam.cx_px, cam.cy_px - 100.0]]))[0]
    np.testing.assert_allclose(got, [cam.cx_px + 100.0, cam.cy_px], atol=1e-6)


@pytest.mark.parametrize("mode", ["similarity", "attitude"])
def test_ten_percent_climb_scales_about_principal_point(mode):
    cam = camera()
    h = prev_from_cur(cam, pose(h=10.0), pose(h=11.0), mode)
    # objects shrink when climbing: a current offset is 1.1x larger in the previous frame
    got = apply_homography(h, np.array([[cam.cx_px + 100.0, cam.cy_px + 50.0]]))[0]
    np.testing.assert_allclose(got, [cam.cx_px + 110.0, cam.cy_px + 55.0], atol=1e-9)


@pytest.mark.parametrize("mount_deg", [0.0, 180.0, 37.0, -90.0])
def test_similarity_equals_untilted_homography_for_any_mount(mount_deg):
    cam = camera(mount_deg)
    prev, cur = pose(1.0, 2.0, 12.0, yaw=0.3), pose(2.2, 1.5, 13.1, yaw=0.3 + math.radians(41))
    np.testing.assert_allclose(prev_from_cur(cam, prev, cur, "similarity"),
                               prev_from_cur(cam, prev, cur, "attitude"), atol=1e-9)


def test_mount_180_reverses_translation():
    h0 = prev_from_cur(camera(0), pose(), pose(n=1.0), "similarity")
    h180 = prev_from_cur(camera(180), pose(), pose(n=1.0), "similarity")
    assert h0[1, 2] == pytest.approx(-h180[1, 2])
    assert h0[1, 2] < 0


def test_ground_point_projects_consistently():
    cam = camera()
    p = pose(3.0, -2.0, 15.0, roll=0.05, pitch=-0.03, yaw=2.0)
    c = pose(3.5, -1.0, 14.0, roll=-0.02, pitch=0.06, yaw=2.2)
    ground = np.array([4.0, -1.5, 1.0])
    hp, hc = image_from_ground(cam, p), image_from_ground(cam, c)
    xp = (hp @ ground)[:2] / (hp @ ground)[2]
    xc = (hc @ ground)[:2] / (hc @ ground)[2]
    np.testing.assert_allclose(apply_homography(prev_from_cur(cam, p, c, "attitude"), [xc])[0], xp,
                               atol=1e-8)


def test_tilt_moves_footprint_by_h_tan_tilt():
    cam = camera()
    # pitching nose-up by 5° looks forward: the nadir point moves back (down the image)
    h = image_from_ground(cam, pose(h=10.0, pitch=math.radians(5)))
    x = h @ np.array([0.0, 0.0, 1.0])
    assert x[1] / x[2] - cam.cy_px == pytest.approx(cam.fy_px * math.tan(math.radians(5)), rel=1e-9)


def test_rotations_are_orthonormal():
    r = rotation_ned_from_body(0.1, -0.2, 2.5) @ rotation_body_from_camera(1.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_wrap_and_gsd():
    assert wrap_angle_rad(math.radians(350) - math.radians(10)) == pytest.approx(math.radians(-20))
    assert wrap_angle_rad(math.radians(-350)) == pytest.approx(math.radians(10))
    cam = camera()
    assert ground_sampling_distance_m(cam, 10.0) == pytest.approx(10.0 / cam.fx_px)


def test_bad_height_is_refused():
    with pytest.raises(ValueError, match="height"):
        prev_from_cur(camera(), pose(h=0.0), pose(), "attitude")


def test_the_horizon_enters_the_image_at_its_edge():
    cam = camera()
    # the image's outer edge is half a pixel beyond the corner pixels' centres
    half_w, half_h = (cam.cx_px + 0.5) / cam.fx_px, (cam.cy_px + 0.5) / cam.fy_px
    half_hfov, half_vfov = math.atan(half_w), math.atan(half_h)
    level = math.pi / 2 - math.atan(math.hypot(half_w, half_h))
    np.testing.assert_allclose(corner_ray_depressions_rad(cam, 0.0, 0.0), [level] * 4, atol=1e-12)
    # nose up until the image's top edge (forward, mount 0) looks along the horizon: corners
    # (top-left, top-right, bottom-left, bottom-right)
    top = corner_ray_depressions_rad(cam, 0.0, math.pi / 2 - half_vfov)
    np.testing.assert_allclose(top[:2], 0.0, atol=1e-12)
    # the bottom edge's centre looks 2 * half_vfov down; its corners are as far down, half_w aside
    centre_ray_length = math.hypot(1.0, half_h)
    down, forward = (centre_ray_length * f(2 * half_vfov) for f in (math.sin, math.cos))
    np.testing.assert_allclose(top[2:], math.atan2(down, math.hypot(forward, half_w)), atol=1e-12)
    # rolled right, the left of the image rises (image-right is the vehicle's right at mount 0)
    side = corner_ray_depressions_rad(cam, math.pi / 2 - half_hfov, 0.0)
    np.testing.assert_allclose(side[[0, 2]], 0.0, atol=1e-12)
    assert min(side[[1, 3]]) > 0
    # the same camera mounted looking backward turns the edge that rises
    back = corner_ray_depressions_rad(camera(180.0), 0.0, math.pi / 2 - half_vfov)
    np.testing.assert_allclose(back[2:], 0.0, atol=1e-12)
    # upside down: every corner as far above the horizon as it was below
    np.testing.assert_allclose(corner_ray_depressions_rad(cam, math.pi, 0.0), [-level] * 4,
                               atol=1e-12)


def test_the_share_of_the_image_above_the_horizon():
    cam = camera()
    half_vfov = math.atan((cam.cy_px + 0.5) / cam.fy_px)
    assert sky_fraction(cam, 0.0, 0.0) == 0.0
    assert sky_fraction(cam, 0.0, math.pi / 2 - half_vfov) == pytest.approx(0.0, abs=1e-12)
    # the optical axis on the horizon: the line goes through the principal point, the image's centre
    for roll, pitch in [(0.0, math.pi / 2), (math.pi / 2, 0.0), (-math.pi / 2, 0.0)]:
        assert sky_fraction(cam, roll, pitch) == pytest.approx(0.5, abs=1e-12)
    assert sky_fraction(cam, math.pi, 0.0) == pytest.approx(1.0, abs=1e-12)
    # nose up by θ: the horizon is the row fy·tan(90° − θ) above the centre (mount 0: image-up is
    # forward), so the share above it is (cy + 0.5 − fy·cot θ) / H
    theta = math.radians(75.0)
    row_above_centre = cam.fy_px / math.tan(theta)
    assert sky_fraction(cam, 0.0, theta) == pytest.approx(
        (cam.cy_px + 0.5 - row_above_centre) / cam.height_px, abs=1e-12)
    # the line and the share agree: pixel centres on the sky side, at a tilt both ways
    roll, pitch = math.radians(50.0), math.radians(55.0)
    a, b, c = ground_side_px(cam, roll, pitch)
    v, u = np.mgrid[0:cam.height_px, 0:cam.width_px]
    counted = np.mean(a * u + b * v + c <= 0.0)
    assert 0.05 < counted < 0.95
    assert sky_fraction(cam, roll, pitch) == pytest.approx(counted, abs=2.0 / cam.height_px)
    # and the centre of a level image looks down; yaw and the mount do not move the line
    a0, b0, c0 = ground_side_px(cam, 0.0, 0.0)
    assert a0 * cam.cx_px + b0 * cam.cy_px + c0 == pytest.approx(1.0)
    assert sky_fraction(camera(180.0), 0.0, theta) == pytest.approx(sky_fraction(cam, 0.0, theta))


def _pixel_of_direction(cam: CameraModel, p: Pose, azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    """Where a direction (a star, a far balloon) appears: NED ray -> camera -> pixel."""
    ray_ned = np.array([math.cos(elevation_rad) * math.cos(azimuth_rad),
                        math.cos(elevation_rad) * math.sin(azimuth_rad), -math.sin(elevation_rad)])
    r_ned_from_cam = rotation_ned_from_body(p.roll_rad, p.pitch_rad, p.yaw_rad) @ rotation_body_from_camera(
        cam.mount_yaw_rad)
    x = cam.K @ (r_ned_from_cam.T @ ray_ned)
    assert x[2] > 0  # in front of the camera
    return x[:2] / x[2]


def test_what_is_far_away_moves_with_the_turn_alone():
    cam = camera()
    # a pure 90° yaw at nadir: no translation, so the ground's homography is the turn's
    np.testing.assert_allclose(prev_from_cur_rotation(cam, pose(yaw=0.0), pose(yaw=math.pi / 2)),
                               prev_from_cur(cam, pose(yaw=0.0), pose(yaw=math.pi / 2), "attitude"),
                               atol=1e-9)
    # a 1 m northward move at 10 m, and a 10 % climb: the ground moves, the sky does not
    for cur in (pose(n=1.0), pose(h=11.0)):
        np.testing.assert_allclose(prev_from_cur_rotation(cam, pose(), cur), np.eye(3), atol=1e-12)
        assert not np.allclose(prev_from_cur(cam, pose(), cur, "attitude"), np.eye(3), atol=1e-3)
    # nose up 80° (the top of the image is sky), turning and moving 3 m: a direction 5° above
    # the horizon is carried exactly, where the ground's homography sends it 12 px off
    prev = pose(pitch=math.radians(80.0), yaw=0.3)
    cur = pose(n=3.0, e=-1.0, h=12.0, roll=0.05, pitch=math.radians(78.0), yaw=0.36)
    azimuth, elevation = 0.33, math.radians(5.0)
    seen_prev = _pixel_of_direction(cam, prev, azimuth, elevation)
    seen_cur = _pixel_of_direction(cam, cur, azimuth, elevation)
    a, b, c = ground_side_px(cam, cur.roll_rad, cur.pitch_rad)
    assert a * seen_cur[0] + b * seen_cur[1] + c < 0  # above the horizon, inside the image
    assert 0 <= seen_cur[0] < cam.width_px and 0 <= seen_cur[1] < cam.height_px
    np.testing.assert_allclose(apply_homography(prev_from_cur_rotation(cam, prev, cur), seen_cur[None]),
                               seen_prev[None], atol=1e-9)
    ground = apply_homography(prev_from_cur(cam, prev, cur, "attitude"), seen_cur[None])
    assert np.linalg.norm(ground - seen_prev) > 10.0
