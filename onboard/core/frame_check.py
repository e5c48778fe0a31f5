"""Whether a camera image is one the core can process (8-bit grey or BGR of the camera's size)."""

from __future__ import annotations

from typing import Any

import numpy as np


def frame_problem(image: Any, camera: Any) -> str | None:
    """Why a captured image cannot be processed (None if it can): the engine and the JPEG log take
    8-bit grey, (H, W, 1) grey or BGR images of the camera's size.

    Checked by the engine itself, not only by the live service: a float frame in 0..1 or a
    16-bit one went through every stage "ok" and found nothing (the background model clipped
    it to 8 bits, the tracker's features divided it by 255), and a 2-channel one raised in
    OpenCV, which counted as a bug rather than a bad frame."""
    if not isinstance(image, np.ndarray):
        return f"not an image ({type(image).__name__})"
    if image.dtype != np.uint8:
        return f"pixels are {image.dtype}, not uint8"
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        return f"shape {image.shape} is not grey or BGR"
    if image.shape[0] != camera.height_px or image.shape[1] != camera.width_px:
        return (f"size {image.shape[1]}x{image.shape[0]} is not the camera's "
                f"{camera.width_px}x{camera.height_px}")
    return None
