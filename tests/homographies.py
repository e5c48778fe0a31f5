"""Test support: the homographies the registration tests build their telemetry errors from."""

from __future__ import annotations

import numpy as np


def rotation_about_centre(angle_rad: float, scale: float, size: tuple[int, int] = (320, 320)
                          ) -> np.ndarray:
    """A turn by `angle_rad` and a scale by `scale` about the centre of a `size` (w, h) frame."""
    c = np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0])
    a = scale * np.array([[np.cos(angle_rad), -np.sin(angle_rad)], [np.sin(angle_rad), np.cos(angle_rad)]])
    m = np.eye(3)
    m[:2, :2] = a
    m[:2, 2] = c - a @ c
    return m
