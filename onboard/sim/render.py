"""Virtual nadir camera: the ground texture seen from a true pose.

Theory of operation
-------------------
The ground is the flat plane D = 0 covered by a texture image whose centre pixel sits at the NED
origin, image-up pointing north, `m_per_px` metres per texture pixel:

    (N, E, 1) = A · (u, v, 1),   A = [[0, -m, m·v0], [m, 0, -m·u0], [0, 0, 1]]

so a frame is ``warpPerspective(texture, image_from_ground(camera, pose) · A)`` — the same
plane-induced homography the core uses for ego-motion, which is what makes the ground truth exact.
Beyond the texture's edge the ground is mirrored (BORDER_REFLECT), so long flights stay textured.
"""

from __future__ import annotations

from dataclasses import dataclass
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


def render_ground(camera: CameraModel, pose: Pose, texture: GroundTexture) -> tuple[np.ndarray, np.ndarray]:
    """(frame BGR uint8, image_from_ground homography) for the pose."""
    img_from_ground = image_from_ground(camera, pose)
    img_from_tex = img_from_ground @ texture.ground_from_texture
    frame = cv2.warpPerspective(
        texture.image_bgr, img_from_tex, (camera.width_px, camera.height_px),
        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return frame, img_from_ground
