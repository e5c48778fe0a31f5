"""Virtual nadir camera: the ground texture seen from a true pose.

Theory of operation
-------------------
The ground is the flat plane D = 0 covered by a texture image whose centre pixel sits at the NED
origin, image-up pointing north, `m_per_px` metres per texture pixel:

    (N, E, 1) = A · (u, v, 1),   A = [[0, -m, m·v0], [m, 0, -m·u0], [0, 0, 1]]

so a frame is ``warpPerspective(texture, image_from_ground(camera, pose) · A)`` — the same
plane-induced homography the core uses for ego-motion, which is what makes the ground truth exact.
Beyond the texture's edge the ground is mirrored (BORDER_REFLECT), so long flights stay textured.

A camera pixel integrates the light over its footprint; bilinear sampling reads four texture
pixels at its centre.  Magnifying (a frame pixel smaller than a texture pixel, the default
flights) the two agree: the photo's own camera did the integrating.  Minifying (the frame pixel
covers s > 1 texture pixels: a 5 cm/px texture seen from above ~27 m on the 512x512 rig) point
sampling aliases the texture's fine detail, differently at each sub-pixel phase, so the ground
twinkles from frame to frame where a real camera's would not, and a background model takes the
twinkle for motion.  The texture is therefore low-passed first, as a scale space resamples
(Lowe's convention: an image carries a blur of σ = 0.5 of its own pixels, so at s texture pixels
per frame pixel it needs σ = 0.5·s, i.e. 0.5·√(s² − 1) added; `prefilter_sigma_px`), with s
taken at the frame centre.  s ≤ 1 renders exactly as before.  Measured
by `onboard replay` of `onboard sim` 512x512 transits (seed 3, 6 s): at 40 m precision 0.78 ->
1.00 and F1 0.83 -> 0.95, at 60 m F1 0.29 -> 0.47.  The walkers are drawn afterwards at the
frame's own pixels, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from onboard.core.geometry import image_from_ground
from onboard.core.types import CameraModel, Pose


@dataclass(frozen=True, slots=True, eq=False)
class GroundTexture:
    image_bgr: np.ndarray
    m_per_px: float
    source: str
    # Pure cache of the low-passed texture (deterministic in σ; see `render_ground`): the last
    # two, since a flight holds its height (its attitude moves σ between two neighbours) and a
    # climb moves σ slowly.
    _blurred: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def ground_from_texture(self) -> np.ndarray:
        h, w = self.image_bgr.shape[:2]
        u0, v0, m = (w - 1) / 2.0, (h - 1) / 2.0, self.m_per_px
        return np.array([[0.0, -m, m * v0], [m, 0.0, -m * u0], [0.0, 0.0, 1.0]])


def load_texture(path: Path, m_per_px: float) -> GroundTexture:
    """Read imagery as BGR (alpha dropped); raises ValueError naming the file when unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read imagery {path}")
    return GroundTexture(img, float(m_per_px), str(path))


#: σ is rounded to this many texture pixels, so that a flight at one height blurs its texture
#: once or twice (a 4000x3000 photo takes ~70 ms) rather than at every frame
SIGMA_STEP_PX = 0.05


def texture_px_per_frame_px(img_from_tex: np.ndarray, width_px: int, height_px: int) -> float:
    """s at the frame centre: √|det J| of the frame -> texture map there (for a nadir camera, the
    ground sampling distance over the texture's metres per pixel).

    For a homography T (texture from image) the Jacobian determinant at pixel p is
    det T / (t₃·p)³.  The centre, not the corners: a transit's pitch moves the corners' s by
    ±25 % at 40 m, which would blur the texture anew every few frames.
    """
    t = np.linalg.inv(np.asarray(img_from_tex, dtype=np.float64))
    centre = np.array([(width_px - 1) / 2.0, (height_px - 1) / 2.0, 1.0])
    return math.sqrt(abs(float(np.linalg.det(t))) / abs(float(centre @ t[2])) ** 3)


def prefilter_sigma_px(s: float) -> float:
    """Gaussian σ (texture pixels) to add before sampling at `s` texture pixels per frame pixel."""
    return 0.5 * math.sqrt(s * s - 1.0) if s > 1.0 else 0.0


def _prefiltered(texture: GroundTexture, sigma_px: float) -> np.ndarray:
    if sigma_px <= 0.0:
        return texture.image_bgr
    blurred = texture._blurred.get(sigma_px)
    if blurred is None:
        blurred = cv2.GaussianBlur(texture.image_bgr, (0, 0), sigma_px,
                                   borderType=cv2.BORDER_REFLECT)
        if len(texture._blurred) >= 2:
            del texture._blurred[next(iter(texture._blurred))]  # the older of the two
        texture._blurred[sigma_px] = blurred
    return blurred


def render_ground(camera: CameraModel, pose: Pose, texture: GroundTexture) -> tuple[np.ndarray, np.ndarray]:
    """(frame BGR uint8, image_from_ground homography) for the pose; the texture low-passed
    first where the frame minifies it (see the module docstring)."""
    img_from_ground = image_from_ground(camera, pose)
    img_from_tex = img_from_ground @ texture.ground_from_texture
    s = texture_px_per_frame_px(img_from_tex, camera.width_px, camera.height_px)
    sigma = round(prefilter_sigma_px(s) / SIGMA_STEP_PX) * SIGMA_STEP_PX
    frame = cv2.warpPerspective(
        _prefiltered(texture, sigma), img_from_tex, (camera.width_px, camera.height_px),
        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return frame, img_from_ground
