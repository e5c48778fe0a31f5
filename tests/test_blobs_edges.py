"""What test_background.py and test_ghosts.py left unpinned (found by mutating the core): the
speck floor's and the thinness floor's exact edges, the boxes' order (largest first) and the
`max_objects` cut."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.core.blobs import label_objects, segment_mask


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


@pytest.mark.parametrize("many", [False, True])
def test_each_box_is_that_of_its_own_pixels_at_the_image_edge_too(many):
    # OpenCV's closing takes beyond the image as foreground when it erodes: a blob ending 2 px
    # above the bottom edge kept the rows its dilation grew up to the edge, and its box reached
    # 2 px past its mask; two fragments the closing joins are one object boxed by their pixels
    m = np.zeros((200, 200), np.uint8)
    m[193:198, 10:20] = 255
    m[20:26, 30:33] = 255
    m[20:26, 35:38] = 255
    if many:  # past 16 objects the boxes come from another branch
        for k in range(20):
            y, x = 60 + (k // 5) * 30, 20 + (k % 5) * 30
            m[y:y + 6, x:x + 6] = 255
    out = label_objects(m, min_area_px=4)
    boxes = {(b.x_px, b.y_px, b.w_px, b.h_px) for b in out.boxes}
    assert (9.5, 192.5, 10.0, 5.0) in boxes and (29.5, 19.5, 8.0, 6.0) in boxes, boxes
    assert len(boxes) == (22 if many else 2)
    for b in out.boxes:  # every box's four edges touch a pixel of the cleaned mask
        x0, y0 = int(b.x_px + 0.5), int(b.y_px + 0.5)
        inside = out.mask[y0:y0 + int(b.h_px), x0:x0 + int(b.w_px)] > 0
        assert inside[0].any() and inside[-1].any() and inside[:, 0].any() and inside[:, -1].any()
