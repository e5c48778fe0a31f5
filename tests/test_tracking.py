"""The telemetry-corrected covariance tracker on synthetic flights with exact ground truth.

A textured ground image is viewed by the thesis's camera (752×480, 3.5 mm) from a known trajectory
(cv2.warpPerspective of the ground through the plane-induced homography); a small two-coloured
"person" (an ellipse 0.45 m × 0.26 m, about 26×15 px from 10 m) walks on the ground and is drawn with the scene's
rotation.  The ego-motion handed to the tracker is the exact prev_from_cur of the two poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard.core.geometry import apply_homography, image_from_ground, prev_from_cur
from onboard.core.tracking import TargetTracker, TrackerConfig, TrackStep
from onboard.core.types import Box, CameraModel, Pose
from onboard.core.window import overlap

CAMERA = CameraModel.from_sensor(
    width_px=752, height_px=480, focal_length_mm=3.5, sensor_width_mm=4.512, sensor_height_mm=2.88, fps=15.0
)
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
GSD_WORLD_M = 0.017  # metres per ground-image pixel (about the camera's at 10 m)
WORLD_PX = 1400


def generated_texture(seed: int, size_px: int = WORLD_PX) -> np.ndarray:
    """Colour ground texture from octaves of smoothed noise (grass/gravel-like, no structure)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((size_px, size_px, 3), np.float32)
    for octave, amp in ((8, 60.0), (32, 35.0), (128, 25.0), (512, 15.0)):
        noise = rng.normal(size=(octave, octave, 3)).astype(np.float32)
        out += amp * cv2.resize(noise, (size_px, size_px), interpolation=cv2.INTER_CUBIC)
    base = np.array([70.0, 110.0, 100.0], np.float32)  # BGR: greenish-brown ground
    return np.clip(base + out, 0, 255).astype(np.uint8)


def real_texture() -> np.ndarray | None:
    path = SHARED / "data" / "imagery" / "odm-aukerman-mosaic.png"
    if not path.exists():
        return None
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return cv2.resize(img, (WORLD_PX, WORLD_PX), interpolation=cv2.INTER_LINEAR)


def world_from_ground() -> np.ndarray:
    """Ground (N, E, 1) in metres -> ground-image pixel; north is up, origin at the image centre."""
    c = (WORLD_PX - 1) / 2.0
    return np.array([[0.0, 1.0 / GSD_WORLD_M, c], [-1.0 / GSD_WORLD_M, 0.0, c], [0.0, 0.0, 1.0]])


@dataclass
class Flight:
    frames: list[np.ndarray] = field(default_factory=list)
    ego: list[np.ndarray | None] = field(default_factory=list)  # prev_from_cur per frame (None first)
    truth: list[Box] = field(default_factory=list)
    masks: list[np.ndarray] = field(default_factory=list)


def fly(
    ground: np.ndarray,
    *,
    n: int = 40,
    yaw_deg_total: float = 90.0,
    yaw_frames: int = 30,
    east_m_s: float = 0.0,
    climb_m_s: float = 0.0,
    walk_m_s: float = 0.26,
    walk_heading_rad: float = 0.8,
    start_ne_m: tuple[float, float] = (1.2, 3.0),
    body_heading_rad: float = math.pi / 2,  # long axis east = along image x at yaw 0
    body_bgr: tuple[int, int, int] = (40, 30, 200),
    head_bgr: tuple[int, int, int] = (30, 60, 90),
    noise_sigma: float = 0.0,
    seed: int = 0,
) -> Flight:
    """Render a hover-and-yaw flight over `ground` with a walking target (exact ground truth)."""
    flight = Flight()
    rng = np.random.default_rng(seed)
    w2g = world_from_ground()
    prev_pose = None
    for k in range(n):
        t = k / CAMERA.fps
        yaw = math.radians(yaw_deg_total) * min(k, yaw_frames) / yaw_frames
        pose = Pose(
            t_us=int(t * 1e6), north_m=0.0, east_m=east_m_s * t, height_m=10.0 + climb_m_s * t,
            roll_rad=0.0, pitch_rad=0.0, yaw_rad=yaw,
        )
        img_from_g = image_from_ground(CAMERA, pose)
        frame = cv2.warpPerspective(
            ground, img_from_g @ np.linalg.inv(w2g), (CAMERA.width_px, CAMERA.height_px),
            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT,
        )
        n_m = start_ne_m[0] + walk_m_s * t * math.cos(walk_heading_rad)
        e_m = start_ne_m[1] + walk_m_s * t * math.sin(walk_heading_rad)
        corners = _rect_ne(n_m, e_m, 0.45, 0.26, body_heading_rad)
        px = apply_homography(img_from_g, corners)
        head = apply_homography(img_from_g, _rect_ne(n_m, e_m, 0.16, 0.16, body_heading_rad, ahead_m=0.12))
        mask = np.zeros(frame.shape[:2], np.uint8)
        for poly, colour in ((px, body_bgr), (head, head_bgr)):
            pts = np.round(poly * 16).astype(np.int32)  # 4 fractional bits: sub-pixel edges
            cv2.fillConvexPoly(frame, pts, colour, lineType=cv2.LINE_AA, shift=4)
            cv2.fillConvexPoly(mask, pts, 255, lineType=cv2.LINE_8, shift=4)
        if noise_sigma > 0.0:
            frame = np.clip(frame + rng.normal(0.0, noise_sigma, frame.shape), 0, 255).astype(np.uint8)
        x0, y0 = px.min(axis=0)
        x1, y1 = px.max(axis=0)
        flight.frames.append(frame)
        flight.truth.append(Box(float(x0), float(y0), float(x1 - x0), float(y1 - y0)))
        flight.masks.append(mask)
        flight.ego.append(None if prev_pose is None else prev_from_cur(CAMERA, prev_pose, pose, "attitude"))
        prev_pose = pose
    return flight


def _rect_ne(n_m: float, e_m: float, length_m: float, width_m: float, heading: float, ahead_m: float = 0.0) -> np.ndarray:
    """A person's footprint: the ellipse (32-gon) of the given length and width, turned to heading."""
    c, s = math.cos(heading), math.sin(heading)
    n_m, e_m = n_m + c * ahead_m, e_m + s * ahead_m
    t = np.linspace(0.0, 2.0 * math.pi, 32, endpoint=False)
    a, b = np.cos(t) * length_m / 2, np.sin(t) * width_m / 2
    return np.column_stack((n_m + c * a - s * b, e_m + s * a + c * b))


def run(flight: Flight, *, corrected: bool = True, use_masks: bool = False, config: TrackerConfig | None = None) -> tuple[np.ndarray, list[TrackStep]]:
    tracker = TargetTracker(CAMERA, config or TrackerConfig())
    tracker.start(flight.frames[0], flight.truth[0])
    ious, steps = [], []
    for k in range(1, len(flight.frames)):
        st = tracker.step(
            flight.frames[k], flight.ego[k], corrected=corrected,
            foreground=flight.masks[k] if use_masks else None,
        )
        steps.append(st)
        ious.append(0.0 if st.box is None else overlap(st.box, flight.truth[k]))
    return np.array(ious), steps


@pytest.fixture(scope="module")
def yaw_flight() -> Flight:
    return fly(generated_texture(1))


def test_corrected_tracker_holds_a_fast_yaw(yaw_flight: Flight) -> None:
    ious, steps = run(yaw_flight)
    assert np.mean(ious > 0.5) >= 0.9, ious.round(2)
    assert all(s.status == "ok" for s in steps)
    assert all(s.score is not None and 0.0 <= s.score <= 1.0 for s in steps)
    # After the 90° yaw the 26x15 footprint is reported turned: the box got taller than wide.
    last, truth = steps[-1].box, yaw_flight.truth[-1]
    assert truth.h_px > truth.w_px and last is not None and last.h_px > last.w_px


def test_uncorrected_baseline_does_clearly_worse(yaw_flight: Flight) -> None:
    corr, _ = run(yaw_flight)
    base, _ = run(yaw_flight, corrected=False)
    assert np.mean(base > 0.5) < 0.5 * np.mean(corr > 0.5), (base.round(2), corr.round(2))


def test_window_is_twice_the_target_and_follows_the_ego_motion(yaw_flight: Flight) -> None:
    tracker = TargetTracker(CAMERA)
    first = yaw_flight.truth[0]
    tracker.start(yaw_flight.frames[0], first)
    st = tracker.step(yaw_flight.frames[1], yaw_flight.ego[1])
    assert st.window is not None
    # 3° of yaw: the window's extent is that of a 2w x 2h rectangle turned by 3°.
    a = math.radians(-3.0)
    w2 = 2 * first.w_px * abs(math.cos(a)) + 2 * first.h_px * abs(math.sin(a))
    assert st.window.w_px == pytest.approx(w2, rel=1e-6)
    # The window centre is where the ground under the last box went (plus ~1 px of walk).
    centre = apply_homography(np.linalg.inv(yaw_flight.ego[1]), [[first.cx_px, first.cy_px]])[0]
    assert math.hypot(st.window.cx_px - centre[0], st.window.cy_px - centre[1]) < 1e-6


def test_unknown_ego_motion_is_reported(yaw_flight: Flight) -> None:
    tracker = TargetTracker(CAMERA)
    tracker.start(yaw_flight.frames[0], yaw_flight.truth[0])
    st = tracker.step(yaw_flight.frames[1], None)
    assert "no ego-motion" in st.status
    tracker.stop()
    assert not tracker.active
    assert tracker.step(yaw_flight.frames[2], yaw_flight.ego[2]).status == "inactive"


@pytest.mark.parametrize("scale, why", [
    (83.0, r"lost: target grew to \d+x\d+ px, larger than half the image"),
    (1 / 8.0, r"lost: target shrank to \d\.\dx\d\.\d px, smaller than 4x4"),
])
def test_a_target_the_ego_motion_blows_up_or_shrinks_away_is_lost(yaw_flight: Flight, scale, why) -> None:
    """A height sample 1000 m off, then 12 m: the ego-motion's scale made a 16 px target 1333 px
    on a 160 px image, searched for 7 s a frame in 8.6 GB, every frame "ok".  Now the operator's
    own limits hold for the carried target too."""
    import re

    tracker = TargetTracker(CAMERA)
    tracker.start(yaw_flight.frames[0], yaw_flight.truth[0])
    centre = np.array([CAMERA.cx_px, CAMERA.cy_px])
    # prev_from_cur of a climb/descent by `scale` about the principal point
    zoom = np.array([[1 / scale, 0, centre[0] * (1 - 1 / scale)], [0, 1 / scale, centre[1] * (1 - 1 / scale)],
                     [0, 0, 1.0]])
    st = tracker.step(yaw_flight.frames[1], zoom)
    assert re.fullmatch(why, st.status) and st.box is None and not tracker.active, st.status


def test_climb_and_drift_with_foreground_mask() -> None:
    flight = fly(generated_texture(2), n=30, yaw_deg_total=30.0, yaw_frames=29, east_m_s=1.0, climb_m_s=1.0, walk_m_s=1.0)
    ious, steps = run(flight, use_masks=True)
    assert np.mean(ious > 0.5) >= 0.9, ious.round(2)
    # 2 m of climb from 10 m: the target shrank to ~1/1.2 and the box followed within 10 %.
    last, truth = steps[-1].box, flight.truth[-1]
    assert last is not None and last.area_px2 == pytest.approx(truth.area_px2, rel=0.2)


def test_on_real_imagery() -> None:
    ground = real_texture()
    if ground is None:
        pytest.skip(f"real imagery not found under {SHARED / 'data' / 'imagery'}")
    flight = fly(ground)
    ious, _ = run(flight)
    base, _ = run(flight, corrected=False)
    assert np.mean(ious > 0.5) >= 0.9, ious.round(2)
    assert np.mean(base > 0.5) < np.mean(ious > 0.5)


def test_foreground_mask_rescues_a_low_contrast_target() -> None:
    """Measured choice: a brownish target on brownish ground, 1.4 m/s walk, sensor noise.

    The covariance alone slides onto the ground texture; the (noisy) foreground mask keeps it on.
    """
    flight = fly(
        generated_texture(3), n=45, walk_m_s=1.4, walk_heading_rad=-2.5, start_ne_m=(0.5, 1.5),
        body_bgr=(70, 95, 120), head_bgr=(50, 80, 95), noise_sigma=4.0,
    )
    rng = np.random.default_rng(0)
    noisy = []
    for m in flight.masks:  # a background model's mask: blobby and speckled
        m = cv2.dilate(m, np.ones((5, 5), np.uint8))
        m[rng.random(m.shape) < 0.01] = 255
        noisy.append(m)
    flight.masks = noisy
    with_mask, _ = run(flight, use_masks=True)
    without, _ = run(flight)
    assert np.mean(with_mask > 0.5) >= 0.9, with_mask.round(2)
    assert np.mean(without > 0.5) < 0.6, without.round(2)


def test_dropped_frames_are_predicted_over_the_time_they_span(tmp_path: Path) -> None:
    """An overloaded service drops frames: the engine tells the tracker how many camera frames each
    step spans (their indices), so the walk is predicted over that time.  Measured with every other
    frame of 16 synthetic flights dropped (tracker only, as the budget runs it when loaded):
    PASCAL 0.83 mean against 0.48 when every step was predicted over one frame interval; this
    flight 0.95 against 0.00."""
    from onboard.adapters.recording import iter_frames, load_recording
    from onboard.core.engine import Engine, EngineConfig
    from onboard.core.types import SelectTarget
    from onboard.evaluate import load_ground_truth, operator_pick
    from onboard.replay import DEFAULT_LOOKAHEAD_US, merged_events
    from onboard.sim import SimConfig, generate

    generate(tmp_path, SimConfig(scenario="hover-yaw", seconds=8.0, seed=2))
    rec, gt = load_recording(tmp_path), load_ground_truth(tmp_path)
    engine = Engine(rec.camera, EngineConfig(segment=False, refine=False))
    first, _ = operator_pick(tmp_path)
    pick = min(k for k in gt.boxes if k >= first and k % 2 == 0)
    engine.feed(SelectTarget(gt.boxes[pick], frame_index=pick))
    kept = (f for f in iter_frames(rec) if f.index % 2 == 0)
    ious = [0.0 if r.track is None else overlap(r.track, gt.boxes[r.frame])
            for ev in merged_events(rec.telemetry.events, kept, lookahead_us=DEFAULT_LOOKAHEAD_US)
            for r in engine.feed(ev) if r.frame > pick and r.frame in gt.boxes]
    assert len(ious) >= 40
    assert np.mean(np.array(ious) > 0.5) >= 0.8, np.round(ious, 2)


def test_a_target_carried_off_the_image_is_not_tracked_on_the_replicated_border_and_found_again():
    # A target at the top edge, the ground moved 16 px up: its box lies wholly above the image.
    # The search there matched the border rows the patch replicates, and the step said "ok"
    # (score ~0.9) with the box at y = -16 on every frame after; lost there for good, a target the
    # vehicle's motion brought back (an 8 s 512² transit, seed 3) was not found again.
    ground = generated_texture(1)[: CAMERA.height_px, : CAMERA.width_px].copy()
    up16 = np.array([[1.0, 0, 0], [0, 1.0, 16.0], [0, 0, 1.0]])
    tracker = TargetTracker(CAMERA, TrackerConfig(motion_prior=False))
    tracker.start(ground, Box(300.0, 0.0, 12.0, 12.0))
    moved_up = np.roll(ground, -16, axis=0)
    step = tracker.step(moved_up, up16)
    assert (step.box, step.score, step.status) == (None, None, "target out of view (1 frame)"), step
    assert tracker.step(moved_up, np.eye(3)).status == "target out of view (2 frames)"
    # the ground comes back: carried by the ego-motion, the target is found where it was
    step = tracker.step(ground, np.linalg.inv(up16))
    assert step.status == "ok" and abs(step.box.x_px - 300.0) < 2 and abs(step.box.y_px) < 2, step
    # out for longer than the walk is predicted (max_predict_frames): lost
    tracker.step(moved_up, up16)
    steps = [tracker.step(moved_up, np.eye(3)).status for _ in range(TrackerConfig().max_predict_frames)]
    assert steps[-2] == f"target out of view ({TrackerConfig().max_predict_frames} frames)", steps
    assert steps[-1] == "lost: target left the image" and tracker.step(ground, np.eye(3)).status == "inactive"
    # half of it still inside (its centre on the top row): tracked
    tracker.start(ground, Box(300.0, 0.0, 12.0, 12.0))
    step = tracker.step(np.roll(ground, -6, axis=0), np.array([[1.0, 0, 0], [0, 1.0, 6.0], [0, 0, 1.0]]))
    assert step.box is not None and step.status == "ok", step
