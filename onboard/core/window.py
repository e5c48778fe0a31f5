"""Telemetry-corrected search window (thesis Sec. 4.3.1, eqs. 4.9–4.11, done right).

Theory of operation
-------------------
The source corrects the tracker's search window in three separate steps: shift by the ground
displacement in pixels (4.9), scale by r_h = h_{t-1}/h_t (4.10) and rotate the window centre about
the image centre by the yaw change (4.11).  All three are the frame's ego-motion seen *locally* at
the window: given ``prev_from_cur`` (DESIGN.md: current pixel -> previous pixel, the source's S of
4.12–4.13) the window centre in the current frame is ``inv(prev_from_cur)`` applied to the previous
centre, and the local Jacobian J of that inverse map at the centre carries the rest:

* scale = sqrt(|det J|)                  (= r_h of 4.10 for the similarity),
* rotation = atan2(J10 - J01, J00 + J11)  (the rotation of the closest similarity to J).

Doing it this way fixes eq. 4.11 as printed (with Δφ = 0 it gives c' = (-c_x, -c_x), so the
centre keeps w_x but its y becomes o_y + c_x: the second component has c_x and c_y swapped),
rotates about the principal point rather than W/2, H/2, gets the direction that undoes the
ego-motion from the same homography the background model uses, and works unchanged for the
full-attitude (plane-induced) homography.

The direction matters because the thesis is not consistent about it.  Eq. 4.7's Δx, Δy are the
translation of S (4.12), which maps current pixels to previous ones (4.13); eq. 4.9 adds the same
Δx, Δy to the previous window to get the current one, and 4.11 (second component fixed) turns the
centre by S's own rotation.  So 4.9 and 4.11 move the window the way S moves pixels, while the
window needs the inverse map: flying towards image-up, a static target moves down the image, and
4.9 as printed moves the window up.  (4.10's r_h is already the window's direction.)

Angles are in image coordinates (x right, y down): a positive ``rotation_rad`` turns image content
from +x towards +y, i.e. clockwise as seen on the screen.  A vehicle yawing right (clockwise seen
from above) makes the ground turn anticlockwise on the screen: negative ``rotation_rad``.

The window size is kept as the unrotated footprint (w, h) scaled; the caller that needs the
axis-aligned extent of the rotated footprint uses :func:`rotated_aabb`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import apply_homography
from .types import Box


@dataclass(frozen=True, slots=True)
class CorrectedBox:
    """A box carried from the previous frame into the current one.

    `box` has the mapped centre and the size scaled by `scale`; `rotation_rad` is how much the
    image content around the box turned (image coordinates, see module docstring).
    """

    box: Box
    rotation_rad: float
    scale: float


def local_similarity(cur_from_prev: np.ndarray, x_px: float, y_px: float) -> tuple[float, float]:
    """(rotation_rad, scale) of the homography `cur_from_prev` linearised at pixel (x, y).

    The Jacobian of a homography is taken analytically (no finite differences): for
    p' = (A p + t) / (g·p + 1) it is (A - p' gᵀ) / (g·p + 1).
    """
    h = np.asarray(cur_from_prev, dtype=float)
    h = h / h[2, 2]
    p = np.array([x_px, y_px, 1.0])
    w = float(h[2] @ p)
    mapped = (h[:2] @ p) / w
    jac = (h[:2, :2] - np.outer(mapped, h[2, :2])) / w
    scale = math.sqrt(abs(float(np.linalg.det(jac))))
    rotation = math.atan2(jac[1, 0] - jac[0, 1], jac[0, 0] + jac[1, 1])
    return rotation, scale


def correct_box(box: Box, prev_from_cur: np.ndarray) -> CorrectedBox:
    """Carry a box (or search window) of the previous frame into the current frame.

    Eq. 4.9 (shift), 4.10 (scale by r_h) and 4.11 (rotation about the principal point), all from
    one homography and in the direction that undoes the ego-motion: ``inv(prev_from_cur)``, not
    the S direction that 4.9 and 4.11 as printed use; see the module docstring.
    """
    h = np.asarray(prev_from_cur, dtype=float)
    if h.shape != (3, 3) or not np.all(np.isfinite(h)):
        raise ValueError("prev_from_cur must be a finite 3x3 homography")
    cur_from_prev = np.linalg.inv(h)
    centre = apply_homography(cur_from_prev, np.array([[box.cx_px, box.cy_px]]))[0]
    rotation, scale = local_similarity(cur_from_prev, box.cx_px, box.cy_px)
    out = Box.centred(float(centre[0]), float(centre[1]), box.w_px * scale, box.h_px * scale)
    return CorrectedBox(box=out, rotation_rad=rotation, scale=scale)


def correct_box_uncorrected(box: Box, prev_from_cur: np.ndarray | None = None) -> CorrectedBox:
    """The thesis baseline (``--no-correction``): the window stays where the last box was."""
    return CorrectedBox(box=box, rotation_rad=0.0, scale=1.0)


def search_window(target: Box, factor: float = 2.0) -> Box:
    """Window centred on the target with sides `factor` times the target's (Sec. 4.4.2: twice)."""
    if not factor > 0.0:
        raise ValueError(f"window factor must be positive, got {factor}")
    return Box.centred(target.cx_px, target.cy_px, target.w_px * factor, target.h_px * factor)


def rotated_aabb(w_px: float, h_px: float, angle_rad: float) -> tuple[float, float]:
    """Axis-aligned extent (w, h) of a w×h rectangle turned by `angle_rad`."""
    c, s = abs(math.cos(angle_rad)), abs(math.sin(angle_rad))
    return w_px * c + h_px * s, w_px * s + h_px * c


def rotated_ellipse_aabb(w_px: float, h_px: float, angle_rad: float) -> tuple[float, float]:
    """Axis-aligned extent (w, h) of the ellipse inscribed in a w×h box, turned by `angle_rad`.

    A person seen from above is closer to an ellipse than to a rectangle; at 45° the rectangle
    model inflates a 24×14 box to 27×27 where the ellipse model gives 20×20.
    """
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return math.hypot(w_px * c, h_px * s), math.hypot(w_px * s, h_px * c)


def containment(roi: Box, window: Box) -> float:
    """C-measure of eq. 4.15: the fraction of the ROI's area inside the window."""
    ix = max(0.0, min(roi.x_px + roi.w_px, window.x_px + window.w_px) - max(roi.x_px, window.x_px))
    iy = max(0.0, min(roi.y_px + roi.h_px, window.y_px + window.h_px) - max(roi.y_px, window.y_px))
    area = roi.area_px2
    return ix * iy / area if area > 0.0 else 0.0


def overlap(a: Box, b: Box) -> float:
    """Jaccard overlap J of eq. 4.14 (intersection over union)."""
    ix = max(0.0, min(a.x_px + a.w_px, b.x_px + b.w_px) - max(a.x_px, b.x_px))
    iy = max(0.0, min(a.y_px + a.h_px, b.y_px + b.h_px) - max(a.y_px, b.y_px))
    inter = ix * iy
    union = a.area_px2 + b.area_px2 - inter
    return inter / union if union > 0.0 else 0.0
