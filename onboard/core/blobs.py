"""Foreground mask -> moving-object boxes (thesis Sec. 4.3.2, Fig. 4.3 "labelled foreground").

Theory of operation
-------------------
The mixture's mask is speckled by sensor noise and by residual misalignment on strong edges.  A
closing joins the fragments of one pedestrian (limbs, shadow), connected components label the
objects, and components smaller than `min_area_px` or thinner than `min_side_px` are dropped.  Boxes
are axis-aligned in current-frame pixels, top-left corner and size (types.Box), with DESIGN.md's
origin at the top-left pixel's centre: a component whose pixels are columns 10..19 spans x = 9.5 to
19.5, the box [9.5, y, 10, h] (OpenCV's statistics, [10, y, 10, h], count pixel indices, and put
the box half a pixel right of and below the ground truth's and the track's).  `pixel_span` turns
a box back into the array slice of the pixels whose centres it holds.

The dropped components are specks, and they are dropped from the mask as well (`segment_mask`):
the mask the pipeline reports is the one its objects come from.  A pedestrian is ~190-260 px on
both rigs at 12 m; a speck of 5-30 px on a frame with nobody in it otherwise makes the whole frame
a false alarm (measured transit F1 after the warm-up, 16 flights: min 0.45 -> 0.65, mean 0.83 ->
0.92).

A pedestrian's size in pixels follows the height flown: ~220 px at 12 m on the 512² rig, 49 at
25 m, 20 at 40 m, 9 at 60 m (sim walkers, gt/masks.npz medians).  A fixed 30-px speck floor
drops every walker above ~32 m (measured on 6 s transits, seed 3: F1 0.98 at 25 m, 0 at 40 m),
and a floor low enough for 40 m lets the specks through at 25 m (7 px: F1 0.86).  So the floor is
an area on the ground, `min_object_m2` (about half a person seen from above), in pixels at the
frame's ground sampling distance, within 4..30 px (`speck_area_px`): 30 up to 24 m on the 512²
rig (nothing changes there), 28 at 25 m (F1 0.98), 11 at 40 m (0.86), 5 at 60 m, where a walker
is 9 px and hardly tells from noise (0.27: a limit of the camera's resolution, not of the floor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from .types import Box


SPECK_AREA_RANGE_PX = (4, 30)


def pixel_span(box: Box) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the slice [y0:y1, x0:x1] of the pixels whose centres lie inside `box`
    (pixel-centre origin), for a box of whole pixels such as a component's; not clipped."""
    x0, y0 = math.ceil(box.x_px), math.ceil(box.y_px)
    return x0, y0, math.floor(box.x_px + box.w_px) + 1, math.floor(box.y_px + box.h_px) + 1


def speck_area_px(ground_sampling_distance_m: float | None, min_object_m2: float) -> int:
    """Smallest component kept, in pixels: `min_object_m2` of ground at r_c (eq. 4.4) metres
    per pixel, within SPECK_AREA_RANGE_PX; the upper end when r_c is unknown (no telemetry)."""
    lo, hi = SPECK_AREA_RANGE_PX
    gsd = ground_sampling_distance_m
    if gsd is None or not gsd > 0.0 or not math.isfinite(gsd):
        return hi
    return int(min(hi, max(lo, round(min_object_m2 / (gsd * gsd)))))


@dataclass(frozen=True, slots=True, eq=False)
class Labelled:
    """The objects of one mask: the cleaned mask, their boxes (largest first), the label image of
    the closed mask and each box's label in it (what `ghosts.drop_ghosts` needs to see a blob's
    own pixels when boxes overlap)."""

    mask: np.ndarray
    boxes: tuple[Box, ...]
    labels: np.ndarray
    ids: tuple[int, ...]


def segment_mask(
    mask: np.ndarray,
    *,
    min_area_px: int = SPECK_AREA_RANGE_PX[1],
    min_side_px: int = 3,
    close_px: int = 5,
    max_objects: int = 64,
) -> tuple[np.ndarray, tuple[Box, ...]]:
    """(cleaned mask, boxes) of the foreground `mask` (nonzero = foreground), one labelling pass.

    The cleaned mask (uint8 0/255) keeps the pixels of `mask` that belong to a component (of the
    closed mask) of at least `min_area_px` pixels and `min_side_px` on each side; the boxes are
    those components, largest first, at most `max_objects` of them.
    """
    out = label_objects(mask, min_area_px=min_area_px, min_side_px=min_side_px,
                        close_px=close_px, max_objects=max_objects)
    return out.mask, out.boxes


def label_objects(
    mask: np.ndarray,
    *,
    min_area_px: int = SPECK_AREA_RANGE_PX[1],
    min_side_px: int = 3,
    close_px: int = 5,
    max_objects: int = 64,
) -> Labelled:
    """`segment_mask`, with the label image and the boxes' labels kept."""
    raw = np.asarray(mask) > 0
    m = raw.astype(np.uint8)
    if close_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel)
    # Grana's block-based labelling: same components and statistics as the default (Spaghetti),
    # measured 0.37 vs 1.3 ms at 512² single-threaded, where the default's statistics dominate
    n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(m, 8, cv2.CV_32S,
                                                                        cv2.CCL_BBDT)
    area, width, height = stats[:, cv2.CC_STAT_AREA], stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]
    keep = (area >= min_area_px) & (np.minimum(width, height) >= min_side_px)
    keep[0] = False  # the background label
    kept = np.flatnonzero(keep)
    clean = np.zeros(raw.shape, np.uint8)
    # Each box is that of the object's own (raw) pixels, not of its closed component: OpenCV's
    # closing treats beyond the image as foreground when it erodes, so a blob at the edge kept
    # the 1-2 px its dilation had grown into the border, and its box reached past its mask.
    spans: dict[int, tuple[int, int, int, int]] = {}  # label -> (x, y, w, h) of its raw pixels
    if len(kept) <= 16:
        # a few objects: fill each inside its own box (a full-frame lookup costs ~0.6 ms at 512²)
        for i in kept:
            x, y, w, h = (int(v) for v in stats[i, :4])
            inside = (labels[y : y + h, x : x + w] == i) & raw[y : y + h, x : x + w]
            clean[y : y + h, x : x + w][inside] = 255
            cols, rows = np.flatnonzero(inside.any(axis=0)), np.flatnonzero(inside.any(axis=1))
            if len(cols):
                spans[int(i)] = (x + int(cols[0]), y + int(rows[0]),
                                 int(cols[-1] - cols[0]) + 1, int(rows[-1] - rows[0]) + 1)
    else:
        own = keep[labels] & raw
        clean[own] = 255
        for i, found in enumerate(ndimage.find_objects(np.where(own, labels, 0)), start=1):
            if found is not None:
                ys, xs = found
                spans[i] = (xs.start, ys.start, xs.stop - xs.start, ys.stop - ys.start)
    order = [int(i) for i in kept[np.argsort(-area[kept], kind="stable")] if int(i) in spans]
    order = order[:max_objects]
    # pixel indices; a box's edges lie half a pixel outside its pixels' centres
    boxes = tuple(Box(spans[i][0] - 0.5, spans[i][1] - 0.5, float(spans[i][2]), float(spans[i][3]))
                  for i in order)
    return Labelled(clean, boxes, labels, tuple(order))
