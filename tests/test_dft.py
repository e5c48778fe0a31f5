"""The batched Guizar-Sicairos DFT registration (thesis [85]): skimage's result, and what the tiles add."""

from __future__ import annotations

import cv2
import numpy as np
from skimage.registration import phase_cross_correlation

from onboard.core.dft import MAX_WEIGHTING_DISAGREEMENT_PX, dft_register, dft_register_stack
from onboard.core.registration import _window, gradient_magnitude


def test_dft_register_equals_skimage():
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.random((128, 128)).astype(np.float32), (0, 0), 2)
    b = np.roll(a, (3, -5), axis=(0, 1))
    b = cv2.warpAffine(b, np.float32([[1, 0, 0.37], [0, 1, -0.21]]), (128, 128))
    ours, ratio = dft_register(a, b, upsample=20)
    ref, _, _ = phase_cross_correlation(a, b, upsample_factor=20, normalization="phase")
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    assert ratio > 10


def _fourier_shifted(image, dx, dy):
    """`image` moved by (dx, dy) px exactly (a band-limited shift): out(u) = image(u − d)."""
    spectrum = np.fft.fft2(image)
    fy = np.fft.fftfreq(image.shape[0])[:, None]
    fx = np.fft.fftfreq(image.shape[1])[None, :]
    return np.real(np.fft.ifft2(spectrum * np.exp(-2j * np.pi * (fx * dx + fy * dy)))).astype(np.float32)


def test_sub_pixel_peak_is_not_quantised_to_the_upsampled_grid():
    rng = np.random.default_rng(3)
    big = cv2.GaussianBlur(rng.normal(0, 40, (256, 256)).astype(np.float32), (0, 0), 0.7)
    win = _window(96, 96)
    for dx, dy in [(0.37, -0.213), (1.13, 0.46), (-0.081, 0.29)]:
        moved = _fourier_shifted(big, dx, dy)
        pairs = np.stack([big[80:176, 80:176] * win, moved[80:176, 80:176] * win])[:, None]
        plain, _, _ = dft_register_stack(pairs, 20)         # skimage's: on the 0.05 px grid
        fitted, _, _ = dft_register_stack(pairs, 20, 0.25)
        truth = np.array([-dy, -dx])                         # (row, col) that registers moved
        np.testing.assert_allclose(plain[0] * 20, np.round(plain[0] * 20), atol=1e-9)
        assert np.max(np.abs(plain[0] - truth)) > 0.015      # 0.37 -> 0.35, 0.213 -> 0.2 ...
        assert np.max(np.abs(fitted[0] - truth)) < 0.005


def test_a_tile_with_two_motions_is_told_by_its_two_weightings():
    # the half-whitened and the whitened sub-pixel estimates of a tile with one motion agree to
    # a few hundredths of a pixel; with a walker that moves against the ground they blend the
    # two motions differently, and the tile keeps its whitened estimate
    rng = np.random.default_rng(3)
    ground = cv2.GaussianBlur(rng.normal(128, 25, (256, 256)).astype(np.float32), (0, 0), 1.0)
    moved = _fourier_shifted(ground, 0.3, -0.2)
    win = _window(96, 96)
    found = {}
    for walker in (False, True):
        a, b = ground.copy(), moved.copy()
        if walker:  # 14 x 30 px, 4 px right and 2 down between the frames
            a[110:140, 120:134] = 230
            b[112:142, 124:138] = 230
        pairs = np.stack([gradient_magnitude(np.clip(x[80:176, 80:176], 0, 255)) * win
                          for x in (a, b)])[:, None]
        shifts, _, disagreement = dft_register_stack(pairs, 10, 0.3, half_whiten=True)
        whitened, _, none = dft_register_stack(pairs, 10, 0.3)
        assert none[0] == 0.0
        found[walker] = (shifts[0], whitened[0], disagreement[0])
    shifts, whitened, disagreement = found[False]
    np.testing.assert_allclose(shifts, [0.2, -0.3], atol=0.03)  # (row, col) = (-dy, -dx)
    assert disagreement < 0.03 and 0.0 < np.abs(shifts - whitened).max() == disagreement
    shifts, whitened, disagreement = found[True]
    assert disagreement > MAX_WEIGHTING_DISAGREEMENT_PX
    np.testing.assert_array_equal(shifts, whitened)
