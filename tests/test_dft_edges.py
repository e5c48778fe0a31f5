"""What test_dft.py left unpinned (found by mutating the core): the peak ratio's value, the half
spectrum's Nyquist column on even-sized tiles with content there (white noise), and that
`half_whiten` needs `band_cpp`."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.core.dft import dft_register, dft_register_stack


def _fourier_shifted(image, dx, dy):
    spectrum = np.fft.fft2(image)
    fy = np.fft.fftfreq(image.shape[0])[:, None]
    fx = np.fft.fftfreq(image.shape[1])[None, :]
    return np.real(np.fft.ifft2(spectrum * np.exp(-2j * np.pi * (fx * dx + fy * dy)))).astype(np.float32)


@pytest.mark.parametrize("shape", [(64, 64), (48, 80)])
def test_the_peak_ratio_of_a_whole_pixel_shift_is_the_root_of_the_pixel_count(shape):
    # the phase correlation of an image with a rolled copy is one spike of height 1: its peak over
    # the RMS of the surface is sqrt(H·W), and the shift is exact
    rng = np.random.default_rng(5)
    a = rng.random(shape).astype(np.float32)
    shift, ratio = dft_register(a, np.roll(a, (3, -5), axis=(0, 1)), upsample=20)
    np.testing.assert_array_equal(shift, [-3.0, 5.0])
    assert ratio == pytest.approx(np.sqrt(shape[0] * shape[1]), rel=1e-4)


@pytest.mark.parametrize("shape", [(64, 64), (48, 80)])
def test_white_noise_keeps_its_nyquist_column_counted_once(shape):
    # the blurred texture of test_dft.py has nothing at Nyquist; white noise has as much there as
    # anywhere, and an even width's last half-spectrum column must count once, not twice.  An
    # exact Fourier shift of white noise comes out 0.02 px off at upsample 100 (the real part
    # taken after the shift leaves the Nyquist terms ambiguous); counted twice, 0.03 px.
    # (skimage itself differs from both here by a grid step: its full-spectrum sum is not real
    # at Nyquist for a sub-pixel offset, so test_dft.py's equality holds only for blurred tiles.)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        a = rng.random(shape).astype(np.float32)
        ours, _ = dft_register(a, _fourier_shifted(a, 0.37, -0.21), upsample=100)
        assert np.abs(ours - [0.21, -0.37]).max() < 0.025, ours


def test_half_whitening_without_a_band_is_the_plain_estimate():
    # test_dft.py's tile with a walker: its two weightings differ by more than a grid step, so
    # half-whitening (which needs the band's sub-pixel step) would show if it were applied
    import cv2

    from onboard.core.registration import _window, gradient_magnitude

    rng = np.random.default_rng(3)
    a = cv2.GaussianBlur(rng.normal(128, 25, (256, 256)).astype(np.float32), (0, 0), 1.0)
    b = _fourier_shifted(a, 0.3, -0.2)
    a[110:140, 120:134] = 230
    b[112:142, 124:138] = 230
    win = _window(96, 96)
    pairs = np.stack([gradient_magnitude(np.clip(x[80:176, 80:176], 0, 255)) * win
                      for x in (a, b)])[:, None]
    assert dft_register_stack(pairs, 10, 0.3, half_whiten=True)[2][0] > 0.1  # with a band: differ
    plain = dft_register_stack(pairs, 10)
    asked = dft_register_stack(pairs, 10, None, half_whiten=True)
    np.testing.assert_array_equal(asked[0], plain[0])
    np.testing.assert_array_equal(asked[2], [0.0])
