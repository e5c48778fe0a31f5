"""Hostile inputs at the engine's door, each with a visible reason and the flight going on:
frames the core cannot read, a grey frame amid colour ones, telemetry that overflows the
geometry, a telemetry sample the sync cannot take, stamps that are not Python ints, a camera too
small to track in, target selections for a frame not captured yet or lost on the held frames."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from onboard.core.engine import Engine, EngineConfig
from onboard.core.types import AttitudeSample, Box, CameraModel, Frame, PositionSample, SelectTarget

CAMERA = CameraModel(160, 128, 408.0, 408.0, 79.5, 63.5, fps=10)
GROUND = cv2.GaussianBlur((np.random.default_rng(0).random((128, 160, 3)) * 255).astype(np.uint8), (5, 5), 1.5)
T0_US = 1_760_000_000_000_000


def _scene(k: int) -> np.ndarray:
    """A hover over still ground, with one red walker moving 2 px a frame."""
    img = GROUND.copy()
    img[60:76, 30 + 2 * k:40 + 2 * k] = (20, 20, 200)
    return img


def _fix(t_us: int, height_m: float = 12.0) -> PositionSample:
    return PositionSample(t_us, None, 47.0, 8.0, 400.0 + height_m, height_m, "fused")


def _fly(n_frames: int, *, image=_scene, height_m=lambda k: 12.0, engine: Engine | None = None,
         select: int | None = None, north_m_s: float = 0.0,
         commands: dict[int, list] | None = None) -> tuple[Engine, list]:
    """`commands`: events fed just before the frame of each key (after its telemetry)."""
    engine = engine or Engine(CAMERA, EngineConfig())
    out = []
    for k in range(n_frames):
        for t in range(T0_US + (k - 1) * 100_000 + 20_000, T0_US + k * 100_000 + 20_000, 20_000):
            engine.feed(AttitudeSample(t, None, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
            if (t - T0_US) % 100_000 == 0:
                fix = _fix(t, height_m(k))
                if north_m_s:
                    lat_deg = 47.0 + north_m_s * (t - T0_US) / 1e6 / 111_195.0
                    fix = dataclasses.replace(fix, lat_deg=lat_deg)
                engine.feed(fix)
        if select == k:
            engine.feed(SelectTarget(Box(30 + 2 * k, 58, 12, 20)))
        for command in (commands or {}).get(k, []):
            engine.feed(command)
        out += engine.feed(Frame(k, T0_US + k * 100_000, image(k)))
    return engine, out


@pytest.mark.parametrize("bad, why", [
    (lambda img: img.astype(np.float32) / 255, "pixels are float32, not uint8"),
    (lambda img: img.astype(np.uint16) * 257, "pixels are uint16, not uint8"),
    (lambda img: img[:, :, :2].copy(), "shape (128, 160, 2) is not grey or BGR"),
    (lambda img: img.reshape(-1), "shape (61440,) is not grey or BGR"),
])
def test_a_frame_the_core_cannot_read_is_a_corrupt_frame_not_ok_nor_a_bug(bad, why):
    """A float frame in 0..1 and a 16-bit one went through every stage "ok" and found nothing;
    a 2-channel one raised in OpenCV and counted as a bug.  Now they are corrupt frames, said
    so, and the next frame pairs with the last good one."""
    engine, out = _fly(14, image=lambda k: bad(_scene(k)) if k == 10 else _scene(k))
    assert out[10].status == f"corrupt frame: {why}" and out[10].prev_from_cur is None
    assert engine.errors == 0
    assert out[11].status == "ego-motion from frame 9 (1 frame skipped)" and out[11].prev_from_cur is not None
    assert all(len(r.objects) == 1 for r in out[11:]), [r.objects for r in out[11:]]


def test_a_grey_frame_amid_colour_ones_restarts_the_model_and_says_why():
    """The model learned colour; a grey frame (a camera renegotiating) flooded the mask with
    33 objects and said "ok"."""
    _, out = _fly(16, image=lambda k: cv2.cvtColor(_scene(k), cv2.COLOR_BGR2GRAY) if k == 10 else _scene(k))
    assert out[10].status.startswith("frames turned grey; background model restarted"), out[10].status
    assert out[11].status.startswith("frames turned colour; background model restarted"), out[11].status
    assert all(len(r.objects) <= 1 for r in out[10:]), [len(r.objects) for r in out[10:]]


def test_a_height_beyond_physics_is_refused_by_the_sync_and_nothing_non_finite_is_published():
    """A relative altitude of 1e308 m: the ego-motion overflowed to NaN and inf, published as
    such with "ok" on the next frame (json with allow_nan=False refused the result)."""
    _, out = _fly(8, height_m=lambda k: 1e308 if k == 3 else 12.0, select=1)
    for r in out:
        json.dumps(r.to_json_dict(), allow_nan=False)  # raises on a NaN or an inf
    assert [r.status for r in out[3:6]] == ["height glitch rejected (1e+308 m jump, relative)"] * 3


@pytest.mark.parametrize("bad, why", [
    (dict(height_m=1e308), "ego-motion not finite (telemetry out of range)"),
    (dict(north_m=math.nan), "pose not finite (telemetry out of range); no ego-motion"),
])
def test_a_pose_that_would_publish_non_finite_values_is_stopped_at_the_engine(bad, why):
    """The engine's own guard, behind the sync's limits: a pose the sync let through (injected
    here: the sync refuses such values itself) that is not finite, or whose ego-motion
    overflows, is never published nor paired with the next frame."""
    import dataclasses

    engine = Engine(CAMERA, EngineConfig())
    real_pose_at = engine.sync.pose_at

    def pose_at(t_us):
        estimate = real_pose_at(t_us)
        if t_us == T0_US + 3 * 100_000:
            return dataclasses.replace(estimate, pose=dataclasses.replace(estimate.pose, **bad))
        return estimate

    engine.sync.pose_at = pose_at
    with np.errstate(over="ignore", invalid="ignore"):
        _, out = _fly(6, select=1, engine=engine)
    for r in out:
        json.dumps(r.to_json_dict(), allow_nan=False)
    assert out[3].status.startswith(why) and out[3].prev_from_cur is None, out[3].status
    # the frame after it has no motion from that pose either (none, or one that overflows too);
    # the one after that pairs two good poses again
    assert out[4].prev_from_cur is None and out[4].status != "ok", out[4].status
    assert out[5].status == "ok" and all(map(math.isfinite, out[5].prev_from_cur))


@pytest.mark.parametrize("config", [EngineConfig(segment=False), EngineConfig()])
def test_the_frame_after_one_without_a_pose_says_it_has_no_ego_motion(config):
    """Only a missing pose on the frame itself was named: the frame after one without a pose
    (stale telemetry, the ground out of view) had prev_from_cur null and said "ok" with Method 2
    off (or only "background skipped (budget)" when the budget skipped it)."""
    from onboard.core.types import WorkPlan

    engine = Engine(CAMERA, config)
    real_pose_at = engine.sync.pose_at

    def pose_at(t_us):  # frame 3's attitude missing (injected; a stale one gives the same)
        estimate = real_pose_at(t_us)
        if t_us == T0_US + 3 * 100_000:
            return dataclasses.replace(estimate, pose=None, issues=("no attitude",))
        return estimate

    engine.sync.pose_at = pose_at
    engine.feed = lambda ev: ([engine.process_frame(ev, WorkPlan(segment=False, refine=False))]
                              if isinstance(ev, Frame) else Engine.feed(engine, ev))
    _, out = _fly(6, engine=engine)
    skipped = "" if config.segment is False else "; background skipped (budget)"
    assert [(r.status, r.prev_from_cur is None) for r in out[2:]] == [
        ("ok" if not skipped else skipped[2:], False),
        ("no attitude; no ego-motion" + skipped, True),  # the wording it always had
        ("no ego-motion (previous frame had no pose)" + skipped, True),
        ("ok" if not skipped else skipped[2:], False),
    ]


def test_a_target_lost_while_carried_from_the_frame_it_was_picked_on_says_so():
    """A pick on an older, held frame is carried through the frames since; a loss there left the
    tracker stopped and the frame said "ok" with no track, the pick gone without a word (a loss
    on the frame's own step says "tracker: lost: ...")."""
    box = Box(30, 100, 12, 20)  # near the bottom edge, which a flight north moves it across
    config = EngineConfig(refine=False)  # telemetry-only ego-motion: 34 px a frame at 12 m
    _, out = _fly(8, engine=Engine(CAMERA, config), north_m_s=10.0,
                  commands={6: [SelectTarget(box, frame_index=2)]})
    assert out[6].track is None and out[6].status == (
        "tracker: lost: window left the image (on frame 4, carrying the target picked on frame 2)")
    assert out[7].status == "ok" and out[7].track is None  # said once: then nothing is tracked
    # a pick carried through the held frames without a loss goes on as before
    _, out = _fly(8, commands={6: [SelectTarget(Box(34, 58, 12, 20), frame_index=2)]})
    assert all(r.status == "ok" and r.track is not None for r in out[6:]), [r.status for r in out[6:]]


def test_the_engines_word_on_a_pick_names_the_frame_it_was_picked_on():
    """The ground shows the engine's word on a pick beside its last command: a refusal or a loss
    of an earlier pick that arrives after the next one was sent showed on the new one, until
    each such clause named its pick's frame, which the ground compares with the one it drew on
    (`groundstation.link_model.picked_frame`)."""
    from groundstation.link_model import pick_outcomes, picked_frame

    outside = Box(150, 58, 40, 20)
    box = Box(30, 100, 12, 20)
    _, out = _fly(8, engine=Engine(CAMERA, EngineConfig(refine=False)), north_m_s=10.0,
                  commands={2: [SelectTarget(outside, frame_index=1)], 4: [SelectTarget(box, frame_index=4)]})
    said = [(r.frame, kind, picked_frame(clause)) for r in out for kind, clause in pick_outcomes(r.status)]
    assert said == [(2, "refused", 1), (6, "lost", 4)], [r.status for r in out]
    assert out[2].status.endswith(" is not inside the 160x128 image (picked on frame 1)")
    assert out[6].status == "tracker: lost: window left the image (picked on frame 4)"
    # the other outcome clauses name it already
    for clause, frame in (("target selection waiting for frame 22", 22),
                          ("target picked on frame 30, no longer held: applied to frame 40", 30),
                          ("target refused: picked on frame 60, 50 frames ahead of this one", 60),
                          ("tracker: lost: low score for too long", None)):
        assert picked_frame(clause) == frame


def test_a_target_picked_on_a_frame_not_captured_yet_waits_a_while_and_says_so_then_is_refused():
    """A selection for a frame ahead of the flight's was held until that frame came, without a
    word: one from another numbering (camera indices restarted after a reconnect) waited forever,
    every frame "ok" with no track."""
    far = 10**9
    engine, out = _fly(8, commands={3: [SelectTarget(Box(36, 58, 12, 20), frame_index=far)]})
    assert out[3].status == (f"target refused: picked on frame {far}, {far - 3} frames ahead of "
                             "this one (not captured yet)") and out[3].track is None
    assert all(r.status == "ok" and r.track is None for r in out[4:]) and engine._pending is None
    # a few frames ahead (within the frames the engine holds back): it waits, said, and starts there
    box = Box(30 + 2 * 5, 58, 12, 20)
    _, out = _fly(8, commands={3: [SelectTarget(box, frame_index=5)]})
    assert [r.status for r in out[3:5]] == ["target selection waiting for frame 5"] * 2
    assert out[5].status == "ok" and out[5].track == box
    assert all(r.status == "ok" and r.track is not None for r in out[6:])
    ahead = EngineConfig().select_history_frames
    _, out = _fly(4, commands={2: [SelectTarget(box, frame_index=2 + ahead + 1)]})
    assert out[2].status.startswith(f"target refused: picked on frame {2 + ahead + 1}, {ahead + 1} frames")
    # fed before the flight (a replay's or an evaluation's pick into its recording): it waits
    # for its frame, however far in, as it always did
    _, out = _fly(40, commands={0: [SelectTarget(Box(30 + 2 * 35, 58, 12, 20), frame_index=35)]})
    assert all(r.status == "ok" and r.track is None for r in out[:35])
    assert out[35].track == Box(30 + 2 * 35, 58, 12, 20)


def test_a_telemetry_sample_the_sync_cannot_take_is_counted_and_said_once():
    engine = Engine(CAMERA, EngineConfig())
    _fly(5, engine=engine)
    real_add = engine.sync.add

    def add(event):  # a fault injected where a real one could surface (an overflow in a filter)
        if isinstance(event, PositionSample) and event.recv_us == T0_US + 5 * 100_000:
            raise OverflowError("(34, 'Numerical result out of range')")
        real_add(event)

    engine.sync.add = add
    for t in range(T0_US + 4 * 100_000 + 20_000, T0_US + 5 * 100_000 + 20_000, 20_000):
        engine.feed(AttitudeSample(t, None, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0)))
        if (t - T0_US) % 100_000 == 0:
            engine.feed(_fix(t))  # raises inside the sync: not out of Engine.feed
    first = engine.feed(Frame(5, T0_US + 5 * 100_000, _scene(5)))[0]
    second = engine.feed(Frame(6, T0_US + 6 * 100_000, _scene(6)))[0]
    assert first.status == "1 telemetry samples refused (OverflowError: (34, 'Numerical result out of range'))"
    assert second.status == "ok" and engine.telemetry_errors == 1


def test_numpy_stamps_become_python_ints_and_a_nan_stamp_is_refused():
    frame = Frame(np.int64(4), np.int64(T0_US), _scene(0))
    assert type(frame.index) is int and type(frame.t_us) is int
    json.dumps(Engine(CAMERA, EngineConfig()).feed(frame)[0].to_json_dict())
    with pytest.raises(ValueError, match="frame t_us must be finite, got nan"):
        Frame(1, float("nan"), _scene(0))


@pytest.mark.parametrize("fields, why", [
    (dict(width_px=160.5), "camera size must be whole pixels"),
    (dict(fx_px=math.inf), "focal lengths must be positive and finite"),
    (dict(cx_px=math.nan), "principal point and mount must be finite"),
    (dict(mount_yaw_rad=math.inf), "principal point and mount must be finite"),
    (dict(fps=math.inf), "fps must be positive and finite"),
    # OpenCV's assertion on the registration window's size, on every frame after the first
    (dict(width_px=1), r"at least 8x8 px \(no target fits in a smaller image\), got 1x128"),
    (dict(height_px=1), "camera size must be at least 8x8 px"),
    (dict(width_px=64, height_px=7), "camera size must be at least 8x8 px"),
])
def test_a_camera_model_that_could_not_work_is_refused_where_it_is_made(fields, why):
    """Each of these was taken, and every frame then failed: "corrupt frame: ... 160.5x128",
    an engine error (ZeroDivisionError, NaN to integer), or "horizon in view" for cx = NaN."""
    import dataclasses

    with pytest.raises(ValueError, match=why):
        dataclasses.replace(CAMERA, **fields)
    with pytest.raises(ValueError, match="sensor size must be positive"):
        CameraModel.from_sensor(width_px=160, height_px=128, focal_length_mm=3.5, sensor_width_mm=0.0,
                                sensor_height_mm=2.88)


def test_the_smallest_camera_taken_fits_the_smallest_target_and_runs():
    """The minimum is what the tracker needs (its smallest box within its largest share of the
    image); such a camera's frames are processed, degraded at worst, never an engine error."""
    from onboard.core.tracking import MAX_TARGET_FRACTION, MIN_TARGET_PX
    from onboard.core.types import MIN_CAMERA_SIDE_PX

    assert MIN_CAMERA_SIDE_PX * MAX_TARGET_FRACTION >= MIN_TARGET_PX
    assert (MIN_CAMERA_SIDE_PX - 1) * MAX_TARGET_FRACTION < MIN_TARGET_PX
    rng = np.random.default_rng(1)
    for w_px, h_px in [(8, 8), (8, 64), (200, 8)]:
        camera = CameraModel(w_px, h_px, 400.0, 400.0, (w_px - 1) / 2, (h_px - 1) / 2, fps=10)
        engine = Engine(camera, EngineConfig())
        _, out = _fly(6, engine=engine, north_m_s=1.0,
                      image=lambda k: (rng.random((h_px, w_px, 3)) * 255).astype(np.uint8),
                      commands={2: [SelectTarget(Box(0, 0, 4, 4))]})
        assert engine.errors == 0 and out[2].track == Box(0, 0, 4, 4), [r.status for r in out]
