"""Ghosts — blobs where something was — told from objects and absorbed (core/ghosts.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from onboard.baselines import synthetic_sequence, texture
from onboard.core.background import BackgroundConfig, BackgroundModel
from onboard.core.blobs import label_objects
from onboard.core.ghosts import drop_ghosts, foreground_objects, ghost_contrast
from onboard.core.similarity import pixel_counts

WORLD = texture(700, 700, seed=3)
GRASS, SHIRT = (60, 140, 70), (40, 200, 230)


def _patch(inside_frame, inside_model, size=40, blob_px=(14, 26)):
    """A 40×40 window of grass around a 12×12 blob whose frame and model colours are given."""
    rng = np.random.default_rng(0)
    frame = np.clip(np.array(GRASS, float) + rng.normal(0, 6, (size, size, 3)), 0, 255)
    model = frame.copy()
    blob = np.zeros((size, size), bool)
    lo, hi = blob_px
    blob[lo:hi, lo:hi] = True
    frame[blob], model[blob] = inside_frame, inside_model
    return frame.astype(np.uint8), model.astype(np.float32), blob


def test_an_object_is_what_the_frame_shows_a_ghost_what_the_model_holds():
    # an object: the frame shows the shirt, the model still holds the grass under it
    frame, model, blob = _patch(SHIRT, GRASS)
    d_model, d_frame = ghost_contrast(frame, model, blob, blob)
    assert d_model < 5.0 and d_frame > 100.0
    # a ghost: the walker left, the frame shows grass, the model holds the shirt
    frame, model, blob = _patch(GRASS, SHIRT)
    d_model, d_frame = ghost_contrast(frame, model, blob, blob)
    assert d_model > 100.0 and d_frame < 5.0


def test_a_blob_filling_its_window_has_no_ring_and_is_no_ghost():
    frame, model, blob = _patch(GRASS, SHIRT, size=12, blob_px=(0, 12))
    assert ghost_contrast(frame, model, blob, blob) is None


def _false_and_true_pixels(seq, config):
    h, w = seq.frames[0].shape[:2]
    model = BackgroundModel(h, w, config)
    counts, per_frame_fp = np.zeros(3), []
    for k, frame in enumerate(seq.frames):
        raw = model.update(frame, seq.prev_from_cur[k])
        mask, _ = foreground_objects(model, frame, raw, min_area_px=30)
        if k >= 4:
            c = pixel_counts(mask, seq.labels[k])
            counts += c
            per_frame_fp.append(c[1])
    return counts, per_frame_fp


@pytest.mark.parametrize("velocity", [(0.0, 0.0), (1.5, 0.8)])
def test_walkers_learned_in_the_first_frame_leave_no_lasting_ghosts(velocity):
    # the synthetic walkers are in the frame the model is initialised from: as they walk off,
    # the ground they uncover is flagged until their colour fades (~20 frames at alpha 0.03;
    # sooner with the fast start and the 1.8 s learning time: ~7400 such pixels, not ~10 000)
    seq = synthetic_sequence(WORLD, n_frames=40, size_px=(192, 192), velocity_px=velocity,
                             walker_speed_px=3.0)
    (tp_on, fp_on, fn_on), fp_frames = _false_and_true_pixels(seq, BackgroundConfig())
    (tp_off, fp_off, fn_off), _ = _false_and_true_pixels(seq, BackgroundConfig(ghost_ratio=0.0))
    assert fp_off > 6000, fp_off           # the ghosts are there without the test
    assert fp_on < 0.6 * fp_off, (fp_on, fp_off)
    assert tp_on >= 0.97 * tp_off, (tp_on, tp_off)   # and the walkers are not what it drops
    assert max(fp_frames[-10:]) < 20, fp_frames


@pytest.mark.parametrize("grey", [False, True])
def test_a_ghost_is_absorbed_so_the_next_frame_does_not_flag_it(grey):
    h = w = 96
    ground = np.ascontiguousarray(WORLD[:h, :w])
    first = ground.copy()
    first[40:56, 40:52] = SHIRT  # a walker stands here in the first frame, then is gone
    if grey:  # a monochrome camera: the model holds three equal channels
        ground, first = (cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in (ground, first))
    model = BackgroundModel(h, w)
    model.update(first, None)
    raw = model.update(ground, np.eye(3))
    objects = label_objects(raw, min_area_px=30)
    assert len(objects.boxes) == 1          # the uncovered ground is flagged
    mask, boxes, ghosts = drop_ghosts(model, ground, objects, ghost_ratio=3.0, min_contrast=40.0)
    assert ghosts == 1 and boxes == () and mask.max() == 0
    assert model.update(ground, np.eye(3))[40:56, 40:52].max() == 0
    # without the test, the same ghost is still there on the next frame
    other = BackgroundModel(h, w)
    other.update(first, None)
    other.update(ground, np.eye(3))
    assert other.update(ground, np.eye(3))[40:56, 40:52].mean() > 100


def test_a_held_frame_is_not_absorbed_into():
    model = BackgroundModel(32, 32)
    frame = np.full((32, 32, 3), 100, np.uint8)
    model.update(frame, None)
    model.update(frame, np.eye(3), hold=True)
    with pytest.raises(RuntimeError, match="learned"):
        model.absorb(0, 0, np.ones((4, 4), bool), frame[:4, :4])
    # and the blob stage does not try on a held frame
    raw = np.zeros((32, 32), np.uint8)
    raw[8:20, 8:20] = 255
    assert not model.learned
    mask, boxes = foreground_objects(model, frame, raw, min_area_px=30)
    assert len(boxes) == 1


def test_ghost_ratio_is_checked():
    with pytest.raises(ValueError, match="ghost_ratio"):
        BackgroundConfig(ghost_ratio=-1.0)
