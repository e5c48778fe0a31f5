"""The one-pass windowed gradient (`onboard.core.gradient`) is bit for bit the OpenCV + numpy lines
it replaces, and its flat-tile answer is theirs."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.core.gradient import windowed_gradient
from onboard.core.registration import _std, _window, gradient_magnitude


def _tiles(rng, h, w):
    yield rng.integers(0, 256, (h, w), np.uint8)                      # the largest derivatives
    yield (rng.random((h, w)) * 30 + 100).astype(np.uint8)            # low contrast, like snow
    sparse = np.full((h, w), 255, np.uint8)
    sparse[rng.integers(0, h, 3), rng.integers(0, w, 3)] = 0
    yield sparse                                                      # three dark specks
    yield np.full((h, w), 77, np.uint8)                               # flat
    columns = np.zeros((h, w), np.uint8)
    columns[:, 1::2] = 200
    yield columns  # not flat, but the 5×5 Sobel of alternating columns is zero everywhere
    edge = np.zeros((h, w), np.uint8)
    edge[:, -1] = 1
    yield edge                                                        # one grey level, at a border


@pytest.mark.parametrize("h, w", [(96, 96), (256, 256), (32, 48), (5, 7), (3, 3)])
def test_windowed_gradient_is_the_opencv_gradient_times_the_window_to_the_bit(h, w):
    rng = np.random.default_rng(h * 1000 + w)
    win = _window(h, w)
    for tile in _tiles(rng, h, w):
        out = np.full((h, w), np.nan, np.float32)
        varied = windowed_gradient(tile, win, out)
        reference = gradient_magnitude(tile) * win
        assert np.array_equal(out.view(np.uint32), reference.view(np.uint32))
        assert varied == (not _std(gradient_magnitude(tile)) < 1e-3)


def test_alternating_columns_and_a_flat_tile_are_flat_and_a_speck_is_not():
    win = _window(96, 96)
    out = np.empty((96, 96), np.float32)
    columns = np.zeros((96, 96), np.uint8)
    columns[:, 1::2] = 200
    assert not windowed_gradient(columns, win, out)
    assert not windowed_gradient(np.full((96, 96), 3, np.uint8), win, out)
    speck = np.zeros((96, 96), np.uint8)
    speck[40, 50] = 1
    assert windowed_gradient(speck, win, out)


def _warmed_up_on_colour(seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """A textured 512² colour pair 2 and 3 px apart, refined once, as the service warms up;
    -> (previous, current, the pass's compilations after it)."""
    import cv2

    from onboard.core.registration import refine_translation

    rng = np.random.default_rng(seed)
    a = cv2.resize(rng.integers(0, 255, (64, 64, 3), np.uint8), (512, 512))
    b = np.roll(a, (2, 3), axis=(0, 1))
    refine_translation(a, b, np.eye(3), bound_px=20.0)
    return a, b, len(windowed_gradient.signatures)


def test_a_grey_frame_uses_the_compilation_a_colour_frame_warmed_up():
    # the service warms the refinement up on colour frames; a mono camera's crops are strided
    # views of its frame, and must not make the first real frame compile another specialisation
    import cv2

    from onboard.core.registration import refine_translation

    a, b, compiled = _warmed_up_on_colour(0)
    grey = refine_translation(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), cv2.cvtColor(b, cv2.COLOR_BGR2GRAY),
                              np.eye(3), bound_px=20.0)
    assert grey.accepted
    assert len(windowed_gradient.signatures) == compiled


def test_a_float_previous_frame_takes_the_opencv_lines_not_the_pass():
    # the pass is the OpenCV lines' bits only on uint8 crops: a float previous frame beside a
    # uint8 current one must not reach it (before, only the current crop's dtype was checked)
    from onboard.core.registration import refine_translation

    a, b, compiled = _warmed_up_on_colour(1)
    mixed = refine_translation(a.astype(np.float32), b, np.eye(3), bound_px=20.0)
    assert mixed.accepted
    assert len(windowed_gradient.signatures) == compiled
