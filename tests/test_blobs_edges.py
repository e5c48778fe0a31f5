"""What test_background.py and test_ghosts.py left unpinned (found by mutating the core): the
speck floor's and the thinness floor's exact edges, the boxes' order (largest first) and the
`max_objects` cut."""

from __future__ import annotations

import numpy as np

from onboard.core.blobs import segment_mask


def test_a_component_of_exactly_the_floor_is_kept_and_one_pixel_less_is_not():
    mask = np.zeros((40, 60), np.uint8)
    mask[5:11, 5:10] = 255     # 6×5 = 30 px: the floor
    mask[20:26, 5:10] = 255
    mask[25, 9] = 0            # 29 px
    mask[5:8, 30:50] = 255     # 3 px thin, 60 px: the thinness floor
    mask[20:22, 30:50] = 255   # 2 px thin, 40 px
    clean, boxes = segment_mask(mask, min_area_px=30, min_side_px=3, close_px=1)
    assert sorted((b.x_px, b.y_px, b.w_px, b.h_px) for b in boxes) == [
        (4.5, 4.5, 5.0, 6.0), (29.5, 4.5, 20.0, 3.0)]
    assert clean.sum() == 255 * 90


def test_boxes_come_largest_first_and_are_cut_at_max_objects():
    mask = np.zeros((60, 100), np.uint8)
    sizes = [(6, 6), (10, 10), (8, 8), (12, 12), (7, 7)]
    for i, (h, w) in enumerate(sizes):
        mask[2:2 + h, 2 + 20 * i: 2 + 20 * i + w] = 255
    _, boxes = segment_mask(mask, min_area_px=30, close_px=1)
    assert [b.w_px for b in boxes] == [12.0, 10.0, 8.0, 7.0, 6.0]
    clean, boxes = segment_mask(mask, min_area_px=30, close_px=1, max_objects=2)
    assert [b.w_px for b in boxes] == [12.0, 10.0]
