"""What test_registration.py left unpinned (found by mutating the core): the GPS bound on each
axis, on the tiles' path as on the central crop's, and the weak-peak rejection."""

import numpy as np
import pytest

from onboard.baselines import synthetic_sequence, texture
from onboard.core.registration import refine_translation, translation


def _pair(world, *, yaw=0.01, size=(320, 320)):
    seq = synthetic_sequence(world, n_frames=2, size_px=size, velocity_px=(4.0, 2.0),
                             yaw_rate_rad=yaw, n_walkers=1, noise_std=1.0)
    return seq.frames[0], seq.frames[1], seq.prev_from_cur[1]


@pytest.mark.parametrize("error", [(12.0, 0.0), (0.0, 12.0), (0.0, -12.0)])
def test_an_error_within_the_tiles_reach_but_beyond_the_bound_is_rejected_on_either_axis(error):
    prev, cur, true = _pair(texture(800, 800, seed=6))
    tel = true @ translation(*error)
    within = refine_translation(prev, cur, tel, bound_px=20.0)
    assert within.accepted  # measurable: the tiles and the crop see it
    ref = refine_translation(prev, cur, tel, bound_px=8.0)
    assert not ref.accepted and ref.reason == "beyond-bound" and ref.suspect
    np.testing.assert_allclose(ref.shift_px, [-error[0], -error[1]], atol=1.0)
    np.testing.assert_array_equal(ref.prev_from_cur, tel)


def test_a_peak_under_the_required_ratio_is_weak_and_keeps_the_telemetry():
    prev, cur, true = _pair(texture(800, 800, seed=6))
    tel = true @ translation(3.0, -2.0)
    clear = refine_translation(prev, cur, tel, bound_px=20.0, fit="translation")
    assert clear.accepted and clear.peak_ratio > 3.0
    ref = refine_translation(prev, cur, tel, bound_px=20.0, fit="translation",
                             min_peak_ratio=1.5 * clear.peak_ratio)
    assert not ref.accepted and ref.reason == "weak-peak" and not ref.suspect
    assert ref.peak_ratio == pytest.approx(clear.peak_ratio)
    np.testing.assert_allclose(ref.shift_px, [-3.0, 2.0], atol=0.5)  # measured, not applied
    np.testing.assert_array_equal(ref.prev_from_cur, tel)
