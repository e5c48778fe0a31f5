"""Foreground mask -> moving-object boxes (thesis Sec. 4.3.2, Fig. 4.3 "labelled foreground").

Theory of operation
-------------------
The mixture's mask is speckled by sensor noise and by residual misalignment on strong edges.  A
closing joins the fragments of one pedestrian (limbs, shadow), connected components label the
objects, and components smaller than `min_area_px` or thinner than `min_side_px` are dropped.  Boxes
are axis-aligned in current-frame pixels, top-left corner and size (types.Box).
"""

from __future__ import annotations

import cv2
import numpy as np

from .types import Box


def objects_from_mask(
    mask: np.ndarray,
    *,
    min_area_px: int = 40,
    min_side_px: int = 3,
    close_px: int = 5,
    max_objects: int = 64,
) -> tuple[Box, ...]:
    """Boxes of the connected foreground components of `mask` (nonzero = foreground).

    Components are returned largest first, at most `max_objects` of them.
    """
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if close_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel)
    n, _, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    found = []
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < min_area_px or min(w, h) < min_side_px:
            continue
        found.append((area, Box(float(x), float(y), float(w), float(h))))
    found.sort(key=lambda item: -item[0])
    return tuple(box for _, box in found[:max_objects])
