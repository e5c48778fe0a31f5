"""Warped Gaussian-mixture background model and mask -> boxes (thesis Sec. 4.3.2)."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.baselines import synthetic_sequence, texture
from onboard.core.background import BackgroundConfig, BackgroundModel
from onboard.core.blobs import objects_from_mask
from onboard.core.similarity import segmentation_scores

WORLD = texture(700, 700, seed=3)


def _run(seq, config=BackgroundConfig(), warmup=30, egos=None):
    h, w = seq.frames[0].shape[:2]
    model = BackgroundModel(h, w, config)
    scores, masks = [], []
    for k, frame in enumerate(seq.frames):
        ego = seq.prev_from_cur[k] if egos is None else egos[k]
        mask = model.update(frame, ego)
        masks.append(mask)
        if k >= warmup:
            scores.append(segmentation_scores(mask, seq.labels[k]))
    return model, np.mean(scores, axis=0), masks


def test_first_frame_gives_empty_mask_and_counts():
    seq = synthetic_sequence(WORLD, n_frames=2, size_px=(128, 96))
    model = BackgroundModel(96, 128)
    assert model.update(seq.frames[0], None).max() == 0
    model.update(seq.frames[1], seq.prev_from_cur[1])
    assert model.frames_seen == 2
    model.reset()
    assert model.frames_seen == 0


@pytest.mark.parametrize(
    "velocity, yaw", [((0.0, 0.0), 0.0), ((1.5, 0.8), 0.0), ((1.2, 0.5), 0.004)]
)
def test_f1_after_warmup_on_warped_texture(velocity, yaw):
    seq = synthetic_sequence(WORLD, n_frames=42, size_px=(192, 192), velocity_px=velocity, yaw_rate_rad=yaw)
    _, (p, r, f1), _ = _run(seq)
    assert f1 >= 0.6, (p, r, f1)


def test_nearest_neighbour_drifts_under_slow_yaw_auto_does_not():
    seq = synthetic_sequence(WORLD, n_frames=42, size_px=(192, 192), velocity_px=(0, 0), yaw_rate_rad=0.004)
    f_auto = _run(seq)[1][2]
    f_nn = _run(seq, BackgroundConfig(interpolation="nearest"))[1][2]
    assert f_auto > f_nn + 0.2


def test_brightness_step_floods_for_at_most_two_frames():
    seq = synthetic_sequence(WORLD, n_frames=40, size_px=(160, 160), velocity_px=(1.0, 0.5))
    frames = list(seq.frames)
    for k in range(32, 40):
        frames[k] = np.clip(frames[k].astype(np.float32) * 1.3, 0, 255).astype(np.uint8)
    model = BackgroundModel(160, 160)
    fractions = []
    for k, frame in enumerate(frames):
        mask = model.update(frame, seq.prev_from_cur[k])
        fractions.append(np.mean((mask > 0) & (seq.labels[k] == 0)))
    assert max(fractions[34:]) < 0.05, fractions[30:]
    raw = BackgroundModel(160, 160, BackgroundConfig(compensate_gain=False))
    for k, frame in enumerate(frames):
        mask = raw.update(frame, seq.prev_from_cur[k])
        if k == 33:
            assert np.mean(mask > 0) > 0.3  # without compensation the step does flood


def test_glitch_held_frame_does_not_corrupt_model():
    seq = synthetic_sequence(WORLD, n_frames=44, size_px=(160, 160), velocity_px=(1.0, 0.5))
    glitch = np.array([[1.0, 0, 60.0], [0, 1.0, -45.0], [0, 0, 1.0]])
    egos = list(seq.prev_from_cur)
    egos[36] = egos[36] @ glitch
    egos[37] = np.linalg.inv(glitch) @ egos[37]
    f1 = {}
    for hold in (True, False):
        model = BackgroundModel(160, 160)
        after = []
        for k, frame in enumerate(seq.frames):
            mask = model.update(frame, egos[k], hold=hold and k == 36)
            if k >= 37:
                after.append(segmentation_scores(mask, seq.labels[k])[2])
        f1[hold] = float(np.mean(after))
    assert f1[True] >= 0.8, f1
    assert f1[True] > f1[False] + 0.1, f1


def test_newly_exposed_pixels_are_background():
    seq = synthetic_sequence(WORLD, n_frames=12, size_px=(160, 160), velocity_px=(4.0, 0.0), n_walkers=0)
    model = BackgroundModel(160, 160)
    for k, frame in enumerate(seq.frames):
        mask = model.update(frame, seq.prev_from_cur[k])
    assert np.mean(mask[:, -8:] > 0) < 0.05


def test_objects_from_mask_finds_blobs_and_drops_speckle():
    mask = np.zeros((100, 120), np.uint8)
    mask[10:35, 20:35] = 255
    mask[60:75, 70:100] = 255
    mask[90, 5] = 255
    boxes = objects_from_mask(mask, min_area_px=30)
    assert len(boxes) == 2
    assert (boxes[0].w_px, boxes[0].h_px) == (30.0, 15.0) or (boxes[0].w_px, boxes[0].h_px) == (15.0, 25.0)
    assert {(b.x_px, b.y_px) for b in boxes} == {(20.0, 10.0), (70.0, 60.0)}


def test_segmentation_scores_known_values():
    gt = np.zeros((10, 10), np.uint8)
    gt[:, :5] = 1
    pred = np.zeros((10, 10), np.uint8)
    pred[:, 3:8] = 255
    p, r, f = segmentation_scores(pred, gt)
    assert (p, r) == pytest.approx((0.4, 0.4))
    assert f == pytest.approx(0.4)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        BackgroundConfig(learning_rate=0.0)
    with pytest.raises(ValueError):
        BackgroundConfig(interpolation="cubic")  # type: ignore[arg-type]
