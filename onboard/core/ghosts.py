"""Ghosts: foreground blobs where something *was* — told apart from objects and absorbed.

Theory of operation
-------------------
The thesis initialises newly exposed pixels as background (Sec. 4.3.2: the pixel's own colour as
the mean, the weight of the nearest model), and the first frame initialises the whole model the
same way.  A walker in that frame, or on the strip of ground the camera uncovers, is therefore
learned as background where it stands.  When it walks on, the ground it uncovers matches nothing
the model has there and is flagged: a *ghost*, which lasts until the walker's colour has lost
enough weight (at α = 0.03 and T = 0.5 about 20 frames, 2.5 s at 8 fps).  On 512×512 transits this
was most of the false alarms after the warm-up (e.g. 300 px a frame next to the walkers' ~200).

A ghost differs from an object in what the model holds under it (Cucchiara et al., "Detecting
moving objects, ghosts, and shadows in video streams", PAMI 2003, make the same distinction with
optical flow): under an object the model holds the ground, which looks like the ground around
it, and the frame shows something else; under a ghost the model holds the object that left, and
the frame shows ground like that around it.  So for each blob, with ``ring`` the frame's mean
colour in a band a few pixels outside the blob (other blobs left out):

    d_frame = |mean of the frame in the blob − ring|,  d_model = |mean of the model in the blob − ring|

and the blob is a ghost when ``d_model > ghost_ratio · d_frame`` and ``d_model`` is a clear colour
difference (`GHOST_MIN_CONTRAST`).  Means, not pixels: the ground is textured, the objects
(people, cars) are mostly one colour, and a mean over a blob's hundreds of pixels does not care
about a pixel's noise (a nearest-colour test, pixel by pixel against the ring, was tried: one
walker pixel blurred into the ring made a walker a ghost).  A ghost is dropped from the mask and
its pixels are re-initialised from the frame (`BackgroundModel.absorb`), so it is gone from the
next frame too instead of fading for 20.

The thresholds come from the blobs of six synthetic flights (hover and transit, 512×512 and
752×480, seeds 11–16) with the ground truth's overlap: the walkers that the ratio alone would
have called ghosts scored ratios of 1.5–2.9 with ``d_model`` 18–41 grey levels (a walker in a
shirt like the ground, the model's ground under it no closer to the ring than texture allows);
pure ghosts 3.3–31 with ``d_model`` 42–136 (a few at 1.2–2.8 are missed).  A walker that has just
uncovered part of its own ghost makes one blob of both: the two means mix and the blob is
mostly kept.  With ratio 1.5 and no contrast floor one walker of a 752×480 hover was absorbed,
and the model then held its colour where it had stood: a false alarm of 110–150 px for 16 frames
(F1 0.990 -> 0.974).  Measured over 56 such 8 s flights (seeds 1-8 and 11-16), `ghost_ratio`
3 against 0: transit F1 per frame up on 24 of 28 (by up to +0.056; pooled +0.080) and equal on
4, mean 0.936 -> 0.952, the lowest 0.841 -> 0.893; hover equal or up to +0.005 (seeds 1-8 were
not looked at when the thresholds were chosen).
Cost: ~0.15 ms per blob tested, ~0.3 ms per frame on the bench's 512×512 flight (two blobs a
frame); uint8 masks and `cv2.mean` made `ghost_contrast` 150 -> 57 µs against boolean indexing.
"""

from __future__ import annotations

import cv2
import numpy as np

from .blobs import Labelled, label_objects, pixel_span

_RING_IN_PX = 2    # the band starts this far outside the blob (its blurred edge is neither)
_RING_OUT_PX = 5   # and ends this far out
_MAX_TESTED = 16   # the largest blobs only: a flooded frame's many blobs are no ghosts
_MIN_RING_PX = 8
_OUTER = np.ones((2 * _RING_OUT_PX + 1,) * 2, np.uint8)
_INNER = np.ones((2 * _RING_IN_PX + 1,) * 2, np.uint8)
_EDGE = np.ones((3, 3), np.uint8)
GHOST_MIN_CONTRAST = 40.0  # grey levels: walkers misjudged by the ratio had 18-41, ghosts 42-136


def ghost_contrast(frame_bgr: np.ndarray, model_bgr: np.ndarray, blob: np.ndarray,
                   others: np.ndarray) -> tuple[float, float] | None:
    """(d_model, d_frame) of one blob, see the module doc; None when the ring is too small.

    `frame_bgr`, `model_bgr`: the same window of the frame and of the model's dominant means;
    `blob`: the blob's pixels in it (bool); `others`: pixels of any blob (left out of the ring).
    """
    blob_u8 = blob.view(np.uint8) if blob.dtype == bool else (blob > 0).view(np.uint8)
    if not blob_u8.any():
        return None
    # masks as uint8 and cv2.mean (double sums): ~4x faster than boolean indexing at these sizes
    ring = cv2.dilate(blob_u8, _OUTER)
    ring[cv2.dilate(blob_u8, _INNER) > 0] = 0
    ring[others] = 0
    if cv2.countNonZero(ring) < _MIN_RING_PX:
        return None
    frame = np.asarray(frame_bgr)  # a window of the frame: cv2 reads the strided rows as they are
    model = np.ascontiguousarray(model_bgr, dtype=np.float32)
    around = np.array(cv2.mean(frame, ring)[:3])
    d_frame = float(np.linalg.norm(np.array(cv2.mean(frame, blob_u8)[:3]) - around))
    d_model = float(np.linalg.norm(np.array(cv2.mean(model, blob_u8)[:3]) - around))
    return d_model, d_frame


def drop_ghosts(model, image_bgr: np.ndarray, objects: Labelled, *, ghost_ratio: float,
                min_contrast: float) -> tuple[np.ndarray, tuple, int]:
    """(mask, boxes, ghosts found) of `objects` with the ghosts taken out of the mask and the
    boxes and absorbed into `model` (a `BackgroundModel` just updated on `image_bgr`, learning).

    `min_contrast`: the least ``d_model`` that counts (grey levels, the Euclidean distance over
    B, G, R).  A grey frame is compared as three equal channels, as the model holds it.
    """
    if ghost_ratio <= 0.0 or not objects.boxes:
        return objects.mask, objects.boxes, 0
    image_bgr = np.asarray(image_bgr)
    if image_bgr.ndim == 2:
        image_bgr = cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    height, width = objects.mask.shape
    pad = _RING_OUT_PX + 1
    mask = objects.mask
    kept, ghosts = [], 0
    for n, (box, label) in enumerate(zip(objects.boxes, objects.ids)):
        if n >= _MAX_TESTED:
            kept.append(box)
            continue
        bx0, by0, bx1, by1 = pixel_span(box)
        x0, y0 = max(bx0 - pad, 0), max(by0 - pad, 0)
        x1, y1 = min(bx1 + pad, width), min(by1 + pad, height)
        labels = objects.labels[y0:y1, x0:x1]
        blob = labels == label
        frame = image_bgr[y0:y1, x0:x1]
        found = ghost_contrast(frame, model.dominant_bgr(y0, y1, x0, x1), blob, labels > 0)
        if found is None or not (found[0] >= min_contrast and found[0] > ghost_ratio * found[1]):
            kept.append(box)
            continue
        if ghosts == 0:
            mask = mask.copy()
        ghosts += 1
        mask[y0:y1, x0:x1][blob] = 0
        # a pixel beyond the blob: its blurred edge was learned with the walker too
        edge = cv2.dilate(blob.view(np.uint8), _EDGE) > 0
        model.absorb(y0, x0, edge, frame)
    return mask, tuple(kept), ghosts


def foreground_objects(model, image_bgr: np.ndarray, raw_mask: np.ndarray, *,
                       min_area_px: int) -> tuple[np.ndarray, tuple]:
    """The blob stage of Method 2, as the engine and the bench run it: (mask, boxes) of the
    model's `raw_mask` for `image_bgr` — specks dropped (`blobs.label_objects`), then, when the
    model's update learned (`BackgroundModel.learned`: not a held frame), the ghosts dropped and
    absorbed (`drop_ghosts`)."""
    objects = label_objects(raw_mask, min_area_px=min_area_px)
    if not model.learned:
        return objects.mask, objects.boxes
    cfg = model.config
    mask, boxes, _ = drop_ghosts(model, image_bgr, objects, ghost_ratio=cfg.ghost_ratio,
                                 min_contrast=GHOST_MIN_CONTRAST)
    return mask, boxes
