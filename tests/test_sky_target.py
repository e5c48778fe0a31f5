"""A target above the horizon (a balloon, a far aircraft) is carried by the vehicle's turn alone.

The frames are rendered here from directions: a sky panorama with a dark disc at a fixed azimuth
and elevation (infinitely far), and a textured ground plane below the horizon, seen by a camera
pitched nose-up to near the horizon while the vehicle flies north and turns.  The target's pixel
in every frame is known exactly, so the tracker's error is too.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from onboard.core.engine import Engine, EngineConfig
from onboard.core.geometry import rotation_body_from_camera, rotation_ned_from_body
from onboard.core.types import AttitudeSample, Box, CameraModel, Frame, PositionSample, SelectTarget
from onboard.replay import DEFAULT_LOOKAHEAD_US, merged_events

CAMERA = CameraModel(width_px=320, height_px=240, fx_px=260.0, fy_px=260.0, cx_px=159.5, cy_px=119.5, fps=10.0)
LAT0, LON0, ALT0 = 47.0, 8.0, 400.0
EARTH_R_M = 6_378_137.0
TARGET_AZ_RAD, TARGET_EL_RAD, TARGET_RADIUS_RAD = math.radians(12.0), math.radians(9.0), math.radians(2.0)
SPEED_M_S, YAW_RATE_RAD_S, HEIGHT_M, PITCH_RAD = 5.0, math.radians(6.0), 20.0, math.radians(82.0)


def _texture(seed: int, size: int, blur: float, base, spread: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (size, size, 3)).astype(np.float32), (0, 0), blur)
    noise /= noise.std()
    return np.clip(np.array(base, np.float32) + spread * noise, 0, 255).astype(np.uint8)


SKY = _texture(1, 1024, 6.0, (215, 170, 120), 14.0)  # pale blue with faint cloud
GROUND = _texture(2, 1024, 2.0, (70, 110, 90), 40.0)


def _pose(t_s: float):
    yaw = 0.2 + YAW_RATE_RAD_S * t_s
    return SPEED_M_S * t_s, 0.0, HEIGHT_M, 0.02 * math.sin(t_s), PITCH_RAD, yaw


def _render(t_s: float) -> np.ndarray:
    north, east, height, roll, pitch, yaw = _pose(t_s)
    r = rotation_ned_from_body(roll, pitch, yaw) @ rotation_body_from_camera(CAMERA.mount_yaw_rad)
    v, u = np.mgrid[0:CAMERA.height_px, 0:CAMERA.width_px].astype(np.float64)
    rays = np.stack(((u - CAMERA.cx_px) / CAMERA.fx_px, (v - CAMERA.cy_px) / CAMERA.fy_px, np.ones_like(u)), -1)
    rays = rays @ r.T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    az = np.arctan2(rays[..., 1], rays[..., 0])
    el = np.arcsin(np.clip(-rays[..., 2], -1, 1))
    sky = cv2.remap(SKY, ((az / (2 * math.pi)) % 1.0 * 1023).astype(np.float32),
                    (el / (math.pi / 2) * 1023).clip(0, 1023).astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    down = np.maximum(rays[..., 2], 1e-6)
    gn, ge = north + height / down * rays[..., 0], east + height / down * rays[..., 1]
    ground = cv2.remap(GROUND, ((ge / 0.05) % 1024).astype(np.float32), ((gn / 0.05) % 1024).astype(np.float32),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    image = np.where((rays[..., 2] > 0)[..., None], ground, sky)
    target = np.array([math.cos(TARGET_EL_RAD) * math.cos(TARGET_AZ_RAD),
                       math.cos(TARGET_EL_RAD) * math.sin(TARGET_AZ_RAD), -math.sin(TARGET_EL_RAD)])
    image[np.arccos(np.clip(rays @ target, -1, 1)) < TARGET_RADIUS_RAD] = (40, 30, 160)  # a red balloon
    return np.ascontiguousarray(image)


def _target_px(t_s: float) -> np.ndarray:
    _, _, _, roll, pitch, yaw = _pose(t_s)
    r = rotation_ned_from_body(roll, pitch, yaw) @ rotation_body_from_camera(CAMERA.mount_yaw_rad)
    d = np.array([math.cos(TARGET_EL_RAD) * math.cos(TARGET_AZ_RAD),
                  math.cos(TARGET_EL_RAD) * math.sin(TARGET_AZ_RAD), -math.sin(TARGET_EL_RAD)])
    x = CAMERA.K @ (r.T @ d)
    return x[:2] / x[2]


def _telemetry(seconds: float) -> list:
    events = []
    for k in range(int(seconds * 50) + 1):  # ATTITUDE at 50 Hz
        t_s = k / 50
        _, _, _, roll, pitch, yaw = _pose(t_s)
        events.append(AttitudeSample(1_000_000 + int(t_s * 1e6), int(t_s * 1e6), roll, pitch,
                                     (yaw + math.pi) % (2 * math.pi) - math.pi))
    for k in range(int(seconds * 10) + 1):  # GLOBAL_POSITION_INT at 10 Hz
        t_s = k / 10
        north, east, height, *_ = _pose(t_s)
        events.append(PositionSample(1_000_000 + int(t_s * 1e6), int(t_s * 1e6),
                                     LAT0 + math.degrees(north / EARTH_R_M),
                                     LON0 + math.degrees(east / (EARTH_R_M * math.cos(math.radians(LAT0)))),
                                     ALT0 + height, height, "fused", vn_m_s=SPEED_M_S, ve_m_s=0.0, vd_m_s=0.0))
    return sorted(events, key=lambda e: e.recv_us)


def _fly(engine: Engine, seconds: float) -> list:
    frames = [Frame(i, 1_000_000 + int(i / CAMERA.fps * 1e6) + 5_000, _render(i / CAMERA.fps + 0.005))
              for i in range(int(seconds * CAMERA.fps))]
    first = _target_px(frames[0].t_us / 1e6 - 1.0)
    side = 2 * TARGET_RADIUS_RAD * CAMERA.fx_px + 6
    engine.feed(SelectTarget(Box(first[0] - side / 2, first[1] - side / 2, side, side), frame_index=0))
    results = []
    for ev in merged_events(_telemetry(seconds + 1), frames, lookahead_us=DEFAULT_LOOKAHEAD_US):
        results.extend(engine.feed(ev))
    return results


@pytest.fixture(scope="module")
def flights():
    carried = _fly(Engine(CAMERA, EngineConfig()), 4.0)
    ground_only = Engine(CAMERA, EngineConfig())
    ground_only._target_ego = lambda ego, sky_before, turn: ego  # the window as before: the ground's motion
    return carried, _fly(ground_only, 4.0)


def _errors_px(results) -> np.ndarray:
    return np.array([np.hypot(r.track.cx_px - _target_px(r.t_us / 1e6 - 1.0)[0],
                              r.track.cy_px - _target_px(r.t_us / 1e6 - 1.0)[1])
                     if r.track is not None else np.inf for r in results])


def test_a_target_above_the_horizon_moves_with_the_turn(flights):
    carried, ground_only = flights
    assert len(carried) == 40
    assert all(r.status.startswith("horizon in view") for r in carried[1:]), {r.status for r in carried}
    err, before = _errors_px(carried), _errors_px(ground_only)
    assert np.isfinite(err).all() and err.max() < 3.0, err
    assert before.mean() > 2 * err.mean(), (before.mean(), err.mean())
