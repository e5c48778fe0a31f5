"""What test_ghosts.py left unpinned (found by mutating the core): the contrast floor on
d_model, other blobs left out of the ring, the ring's minimum size, the one-pixel edge absorbed
with a ghost, and no ghost test on a held frame."""

from __future__ import annotations

import numpy as np

from onboard.core.background import BackgroundModel
from onboard.core.blobs import label_objects
from onboard.core.ghosts import drop_ghosts, foreground_objects, ghost_contrast

GRASS, SHIRT, RED = (60, 140, 70), (40, 200, 230), (20, 20, 220)


def _grass(h, w):
    rng = np.random.default_rng(0)
    return np.clip(np.array(GRASS, float) + rng.normal(0, 6, (h, w, 3)), 0, 255)


def test_other_blobs_are_left_out_of_the_ring():
    frame = _grass(40, 40)
    blob = np.zeros((40, 40), bool)
    blob[14:26, 14:26] = True
    other = np.zeros((40, 40), bool)
    other[14:26, 29:36] = True          # a red car 3 px right of the blob: inside its ring
    model = frame.copy()
    model[blob] = SHIRT                 # a ghost: the frame shows grass, the model the shirt
    frame[other] = RED
    d_model, d_frame = ghost_contrast(frame.astype(np.uint8), model.astype(np.float32), blob,
                                      blob | other)
    assert d_frame < 5.0 and d_model > 100.0


def test_a_ring_of_fewer_than_eight_pixels_says_nothing():
    frame, model = _grass(5, 12), _grass(5, 12)
    model[:, :9] = SHIRT
    blob = np.zeros((5, 12), bool)
    blob[:, :9] = True                  # the ring (3-5 px out) is column 11 alone: 5 px
    assert ghost_contrast(frame.astype(np.uint8), model.astype(np.float32), blob, blob) is None
    frame, model, blob = _grass(8, 12), _grass(8, 12), np.zeros((8, 12), bool)
    blob[:, :9] = True                  # 8 px: enough
    model[blob] = SHIRT
    assert ghost_contrast(frame.astype(np.uint8), model.astype(np.float32), blob, blob) is not None


def _learned_a_walker(colour, hold=False):
    h = w = 96
    ground = _grass(h, w).astype(np.uint8)
    first = ground.copy()
    first[40:56, 40:52] = colour        # a walker in the first frame, gone in the second
    model = BackgroundModel(h, w)
    model.update(first, None)
    raw = model.update(ground, np.eye(3), hold=hold)
    return model, ground, raw


def test_a_ghost_under_the_contrast_floor_is_kept_however_high_its_ratio():
    # the walker was grass + 34 grey levels per channel; after one learning update the model
    # holds about half of that: d_model near 30, under the 40 floor
    model, ground, _ = _learned_a_walker(tuple(v + 34 for v in GRASS))
    mask = np.zeros((96, 96), np.uint8)
    mask[40:56, 40:52] = 255
    objects = label_objects(mask, min_area_px=30)
    blob = objects.labels[30:66, 30:62] == objects.ids[0]
    d_model, d_frame = ghost_contrast(ground[30:66, 30:62], model.dominant_bgr(30, 66, 30, 62),
                                      blob, blob)
    assert 20.0 < d_model < 40.0 and d_model > 3.0 * d_frame, (d_model, d_frame)
    kept = drop_ghosts(model, ground, objects, ghost_ratio=3.0, min_contrast=40.0)
    assert kept[2] == 0 and len(kept[1]) == 1
    assert drop_ghosts(model, ground, objects, ghost_ratio=3.0, min_contrast=20.0)[2] == 1


def test_the_pixel_beyond_a_ghost_is_absorbed_with_it():
    model, ground, _ = _learned_a_walker(SHIRT)
    mask = np.zeros((96, 96), np.uint8)
    mask[41:55, 41:51] = 255            # the blob stops a pixel inside what the model learned
    objects = label_objects(mask, min_area_px=30, close_px=1)
    _, boxes, ghosts = drop_ghosts(model, ground, objects, ghost_ratio=3.0, min_contrast=40.0)
    assert ghosts == 1 and boxes == ()
    edge = np.zeros((96, 96), bool)
    edge[40:56, 40:52] = True
    edge[41:55, 41:51] = False          # the one-pixel band around the blob
    learned = model.dominant_bgr(0, 96, 0, 96)[edge]
    np.testing.assert_allclose(learned, ground[edge].astype(np.float32), atol=1.0)


def test_a_held_frame_keeps_its_ghost_and_does_not_raise():
    model, ground, raw = _learned_a_walker(SHIRT, hold=True)
    assert not model.learned and raw[40:56, 40:52].mean() > 100  # the ghost is in the raw mask
    mask, boxes = foreground_objects(model, ground, raw, min_area_px=30)
    assert len(boxes) == 1 and mask[40:56, 40:52].mean() > 100
