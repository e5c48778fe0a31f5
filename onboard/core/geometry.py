"""Camera geometry and frame-to-frame ego-motion `prev_from_cur`.

Theory of operation
-------------------
A nadir camera over flat ground (the thesis's planarity assumption, Sec. 4.1.1.1) sees the ground
plane through a homography.  For a pose (north, east, height, roll, pitch, yaw) the map from ground
coordinates (N, E, 1) to pixels is

    H_img_from_ground = K · R_cam_from_ned · [e_N  e_E  -C]          (plane-induced homography)

with C = (north, east, -height) the camera centre in NED and the ground plane at D = 0.  The
ego-motion of frame k is then ``prev_from_cur = H_prev · H_cur⁻¹`` (DESIGN.md): a pixel of the current
frame mapped to the previous one.  This is the *attitude* mode; it uses roll and pitch too.

The *similarity* mode is the thesis's own (eqs. 4.3–4.8, 4.12), with its slips fixed:

* rotation and scale are about the principal point, not the image origin (4.12);
* the translation signs follow from the configured mount (`mount_yaw_rad`), not one fixed mounting
  (4.7);
* the scale of prev_from_cur is h_cur / h_prev = 1 / r_h — eq. 4.12 as printed puts r_h = h_prev/h_cur
  there, which is the cur_from_prev scale (right for the window in 4.10, wrong in S);
* roll and pitch are ignored (orthogonality assumption);
* the yaw change is wrapped first and takes its sign from the wrapped difference: eq. 4.6 as
  printed takes the sign of the raw difference, so 5° -> 355° would give +10° where the yaw
  turned by -10°.

With roll = pitch = 0 the two modes agree exactly; a test holds them to that.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from .types import CameraModel, Pose

EgoMode = Literal["similarity", "attitude"]


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap to [-pi, pi): eq. 4.6 in radians, with its sign taken from the wrapped difference."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def rotation_ned_from_body(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Aerospace ZYX Euler angles (MAVLink ATTITUDE) -> rotation matrix body(FRD) -> NED."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rotation_body_from_camera(mount_yaw_rad: float) -> np.ndarray:
    """Columns are the camera axes (x right, y down the image, z optical axis) in the body frame.

    Image-up points `mount_yaw_rad` clockwise from forward seen from above, i.e. along
    (cos m, sin m, 0) in FRD; image-right is image-up turned a further 90° clockwise; the optical
    axis is body-down.
    """
    cm, sm = math.cos(mount_yaw_rad), math.sin(mount_yaw_rad)
    x_cam = (-sm, cm, 0.0)
    y_cam = (-cm, -sm, 0.0)
    z_cam = (0.0, 0.0, 1.0)
    return np.array([x_cam, y_cam, z_cam]).T


def image_from_ground(camera: CameraModel, pose: Pose, *, use_tilt: bool = True) -> np.ndarray:
    """Homography ground (N, E, 1) -> pixel (x, y, 1) for the flat ground at D = 0."""
    if not pose.height_m > 0.0:
        raise ValueError(f"height above ground must be positive, got {pose.height_m} m")
    roll, pitch = (pose.roll_rad, pose.pitch_rad) if use_tilt else (0.0, 0.0)
    r_ned_from_cam = rotation_ned_from_body(roll, pitch, pose.yaw_rad) @ rotation_body_from_camera(
        camera.mount_yaw_rad
    )
    r_cam_from_ned = r_ned_from_cam.T
    centre = np.array([pose.north_m, pose.east_m, -pose.height_m])
    plane = np.column_stack((np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), -centre))
    return camera.K @ r_cam_from_ned @ plane


def _normalised(h: np.ndarray) -> np.ndarray:
    return h / h[2, 2]


def prev_from_cur_attitude(camera: CameraModel, prev: Pose, cur: Pose) -> np.ndarray:
    """Plane-induced homography current pixel -> previous pixel using the full attitude."""
    h_prev = image_from_ground(camera, prev)
    h_cur = image_from_ground(camera, cur)
    return _normalised(h_prev @ np.linalg.inv(h_cur))


def prev_from_cur_rotation(camera: CameraModel, prev: Pose, cur: Pose) -> np.ndarray:
    """The homography of directions: current pixel -> previous pixel for what is far away.

    ``K · R_cam_from_ned(prev) · R_ned_from_cam(cur) · K⁻¹``, the plane-induced homography of
    Sec. 4.1.1.1 with the plane moved to infinity (the infinite homography H∞: the camera's
    translation no longer matters, only its turn).  It is the motion of what lies above the
    horizon, where the ground plane's homography means nothing (`corner_ray_depressions_rad`):
    a target in the sky moves with the attitude alone."""
    def r_cam_from_ned(pose: Pose) -> np.ndarray:
        return (rotation_ned_from_body(pose.roll_rad, pose.pitch_rad, pose.yaw_rad)
                @ rotation_body_from_camera(camera.mount_yaw_rad)).T

    k = camera.K
    return _normalised(k @ r_cam_from_ned(prev) @ r_cam_from_ned(cur).T @ np.linalg.inv(k))


def ground_sampling_distance_m(camera: CameraModel, height_m: float) -> float:
    """r_c of eq. 4.4: metres of ground per pixel, W_m / W_img with W_m = 2h·tan(FOV_W)."""
    fov_w_rad = math.atan(camera.width_px / (2.0 * camera.fx_px))  # eq. 4.3 in pixel units
    w_m = 2.0 * height_m * math.tan(fov_w_rad)
    return w_m / camera.width_px


def ground_side_px(camera: CameraModel, roll_rad: float, pitch_rad: float) -> tuple[float, float, float]:
    """(a, b, c) such that the ray through pixel (u, v) points below the horizon iff a·u + b·v + c > 0.

    a·u + b·v + c is the downward (NED) component of the ray K⁻¹·(u, v, 1) turned into NED by the
    attitude, so the horizon is the image line where it is zero (the vanishing line of the
    ground plane of Sec. 4.1.1.1).  Yaw and the mount turn the view about the vertical and do not
    change it."""
    r_ned_from_cam = rotation_ned_from_body(roll_rad, pitch_rad, 0.0) @ rotation_body_from_camera(
        camera.mount_yaw_rad
    )
    down_x, down_y, down_z = r_ned_from_cam[2].tolist()
    a, b = down_x / camera.fx_px, down_y / camera.fy_px
    return a, b, down_z - a * camera.cx_px - b * camera.cy_px


def sky_fraction(camera: CameraModel, roll_rad: float, pitch_rad: float) -> float:
    """The share of the image (its outer edges, half a pixel beyond the corner pixels' centres)
    whose rays point at or above the horizon: the area of the image rectangle clipped to the sky's
    half-plane (`ground_side_px`), over the image's area."""
    a, b, c = ground_side_px(camera, roll_rad, pitch_rad)
    right_px, bottom_px = camera.width_px - 0.5, camera.height_px - 0.5
    rect = [(-0.5, -0.5), (right_px, -0.5), (right_px, bottom_px), (-0.5, bottom_px)]
    sky: list[tuple[float, float]] = []
    for (u0, v0), (u1, v1) in zip(rect, rect[1:] + rect[:1]):  # clip to a·u + b·v + c <= 0
        f0, f1 = a * u0 + b * v0 + c, a * u1 + b * v1 + c
        if f0 <= 0.0:
            sky.append((u0, v0))
        if (f0 < 0.0 < f1) or (f1 < 0.0 < f0):
            t = f0 / (f0 - f1)
            sky.append((u0 + t * (u1 - u0), v0 + t * (v1 - v0)))
    twice_area = sum(u0 * v1 - u1 * v0 for (u0, v0), (u1, v1) in zip(sky, sky[1:] + sky[:1]))
    return abs(twice_area) / 2.0 / (camera.width_px * camera.height_px)


def corner_ray_depressions_rad(camera: CameraModel, roll_rad: float, pitch_rad: float) -> np.ndarray:
    """Angle below the horizon of the rays through the image's four corners (negative: above it).

    The planarity assumption (Sec. 4.1.1.1) holds only for pixels that see the ground: a ray at or
    above the horizon meets the plane D = 0 behind the camera or never, and the plane-induced
    homography means nothing there.  The part of the image above the horizon is a half-plane, so it
    reaches into the image exactly when it holds a corner; the corners therefore say whether the
    horizon is in view (some negative) and whether any ground is (some positive).  Yaw and the
    mount turn the view about the vertical and change neither."""
    r_ned_from_cam = rotation_ned_from_body(roll_rad, pitch_rad, 0.0) @ rotation_body_from_camera(
        camera.mount_yaw_rad
    )
    # the outer corners of the corner pixels (pixel centres are whole numbers: cx = (W - 1) / 2)
    right_px, bottom_px = camera.width_px - 0.5, camera.height_px - 0.5
    corners_px = np.array([[-0.5, -0.5], [right_px, -0.5], [-0.5, bottom_px], [right_px, bottom_px]])
    rays_cam = np.column_stack(((corners_px[:, 0] - camera.cx_px) / camera.fx_px,
                                (corners_px[:, 1] - camera.cy_px) / camera.fy_px,
                                np.ones(4)))
    rays_ned = rays_cam @ r_ned_from_cam.T
    return np.arctan2(rays_ned[:, 2], np.hypot(rays_ned[:, 0], rays_ned[:, 1]))


def prev_from_cur_similarity(camera: CameraModel, prev: Pose, cur: Pose) -> np.ndarray:
    """The thesis's similarity S (eq. 4.12), done right (see the module docstring).

    With u = pixel - principal point:  u_prev = s·R(Δφ)·u_cur + t, where s = h_cur/h_prev
    (1/r_h, eq. 4.8), Δφ the wrapped yaw change (4.6) and t the north/east displacement (4.5) turned
    into pixels by r_c (4.4) and rotated into the previous image's axes from the mount and the
    previous yaw (4.7, signs derived rather than copied).
    """
    if not (prev.height_m > 0.0 and cur.height_m > 0.0):
        raise ValueError("height above ground must be positive for the similarity")
    d_yaw = wrap_angle_rad(cur.yaw_rad - prev.yaw_rad)
    scale = cur.height_m / prev.height_m
    # Image axes in NED for the previous frame: heading of image-up is yaw + mount.
    up = prev.yaw_rad + camera.mount_yaw_rad
    d_north = cur.north_m - prev.north_m
    d_east = cur.east_m - prev.east_m
    # Ground displacement expressed along image-right and image-down of the previous frame.
    right_m = -d_north * math.sin(up) + d_east * math.cos(up)
    down_m = -(d_north * math.cos(up) + d_east * math.sin(up))
    tx_px = right_m / ground_sampling_distance_m(camera, prev.height_m)
    ty_px = down_m * camera.fy_px / prev.height_m
    # A yaw to the right (clockwise from above) turns the scene anticlockwise in the image, so a
    # current pixel lies clockwise-from-above, i.e. +Δφ in image coordinates (y down), in prev.
    c, s = math.cos(d_yaw), math.sin(d_yaw)
    ax = camera.fx_px / camera.fy_px  # keeps non-square pixels exact
    rot = np.array([[c, -s * ax], [s / ax, c]]) * scale
    u0 = np.array([camera.cx_px, camera.cy_px])
    t = np.array([tx_px, ty_px]) + u0 - rot @ u0
    return np.array([[rot[0, 0], rot[0, 1], t[0]], [rot[1, 0], rot[1, 1], t[1]], [0.0, 0.0, 1.0]])


def prev_from_cur(camera: CameraModel, prev: Pose, cur: Pose, mode: EgoMode) -> np.ndarray:
    if mode == "attitude":
        return prev_from_cur_attitude(camera, prev, cur)
    if mode == "similarity":
        return prev_from_cur_similarity(camera, prev, cur)
    raise ValueError(f"unknown ego-motion mode {mode!r} (similarity|attitude)")


def apply_homography(h: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Map an (N, 2) array of pixels through a 3x3 homography."""
    pts = np.asarray(points_px, dtype=float).reshape(-1, 2)
    homog = np.column_stack((pts, np.ones(len(pts))))
    out = homog @ np.asarray(h, dtype=float).T
    return out[:, :2] / out[:, 2:3]


def translation(dx_px: float, dy_px: float) -> np.ndarray:
    """The 3x3 homography that moves a pixel by (dx, dy)."""
    return np.array([[1.0, 0.0, dx_px], [0.0, 1.0, dy_px], [0.0, 0.0, 1.0]])
