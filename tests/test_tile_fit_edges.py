"""What test_tile_fit.py left unpinned (found by mutating the core): each term's weight in
`weighted_change`, `turn_and_stretch`'s off-diagonal terms, the contrast a lone tile's four must
show, and that three tiles off a line get the keystone."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.core.geometry import apply_homography, translation
from onboard.core.tile_fit import (
    fit_homography, fit_similarity, odd_tile, three_tiles, turn_and_stretch, weighted_change,
)

from homographies import rotation_about_centre

CENTRE = np.array([255.5, 255.5])


def _c(c00=1.0, c01=0.0, c10=0.0, c11=1.0, g=0.0, h=0.0):
    return np.array([[c00, c01, 0.7], [c10, c11, -1.2], [g, h, 1.0]])


def test_each_term_of_the_change_has_its_weight():
    assert weighted_change(_c(1.02, c11=1.02), CENTRE) == pytest.approx(0.4 * 0.02)      # scale
    assert weighted_change(_c(1.003, c11=0.997), CENTRE) == pytest.approx(2 * 0.003)     # aspect
    assert weighted_change(_c(c01=0.004, c10=0.004), CENTRE) == pytest.approx(0.004)     # shear
    assert weighted_change(_c(c01=-0.005, c10=0.005), CENTRE) == pytest.approx(0.005)    # rotation
    assert weighted_change(_c(g=1e-5), CENTRE) == pytest.approx(2 * 1e-5 * 255.5)        # keystone
    assert weighted_change(_c(h=-2e-5), CENTRE) == pytest.approx(2 * 2e-5 * 255.5)
    # rotation 0.005 and shear 0.002: the yaw allowance comes off the rotation only
    turned = _c(c01=-0.003, c10=0.007)
    assert weighted_change(turned, CENTRE) == pytest.approx(0.007)
    assert weighted_change(turned, CENTRE, yaw_allowance_rad=0.004) == pytest.approx(0.003)
    assert weighted_change(turned, CENTRE, yaw_allowance_rad=0.01) == pytest.approx(0.002)


def test_turn_and_stretch_counts_the_turn():
    assert turn_and_stretch(_c(c01=-0.003, c10=0.007)) == pytest.approx(0.007)
    assert turn_and_stretch(_c(c01=0.004)) == pytest.approx(0.004)
    assert turn_and_stretch(2.0 * _c(1.001, c11=0.998)) == pytest.approx(0.002)  # C[2,2] ≠ 1


def test_a_lone_tile_is_not_trusted_when_its_four_agree_under_three_times_closer():
    points = np.array([[60.0, 60.0], [452.0, 60.0], [60.0, 452.0], [452.0, 452.0], [256.0, 256.0]])
    h = rotation_about_centre(0.002, 1.001, (512, 512)) @ translation(2.0, -3.0)
    rng = np.random.default_rng(2)
    shifts = apply_homography(h, points) - points + rng.normal(0.0, 0.02, (5, 2))
    shifts[4] += (0.3, -0.2)                      # the centre tile pulled by a walker
    shifts[:4] += rng.normal(0, 0.05, (4, 2))     # and the others rough, as on real frames
    four = [float(np.max(fit_similarity(points[np.delete(np.arange(5), i)],
                                        shifts[np.delete(np.arange(5), i)], CENTRE)[1]))
            for i in range(5)]
    assert four[4] < 0.1 and 2.0 * four[4] < min(four[:4]) < 3.0 * four[4]   # 0.042 vs 0.111
    _, resid = fit_homography(points, shifts, CENTRE)
    assert 0.1 < float(np.max(resid)) < 0.25      # the lone-tile test is the one that decides
    assert odd_tile(points, shifts, CENTRE, resid) is None
    assert odd_tile(points, shifts, CENTRE, resid, contrast=2.0) == 4


def test_three_tiles_off_a_line_get_the_keystone_and_three_on_a_line_do_not():
    points = np.array([[59.5, 59.5], [691.5, 59.5], [59.5, 419.5], [691.5, 419.5], [375.5, 239.5]])
    centre = np.array([375.5, 239.5])
    keyed = np.array([[1.001, -0.002, 1.5], [0.002, 1.001, -2.0], [4e-6, -3e-6, 1.0]])
    shifts = apply_homography(keyed, points) - points

    def explains(fit):
        return float(np.max(fit[1])) <= 0.75 and weighted_change(fit[0], centre) <= 0.02

    for used, model in ((np.array([0, 1, 3]), "similarity"), (np.array([0, 3, 4]), "plain")):
        found = three_tiles(points, shifts, np.full(5, 30.0), used, centre, explains, 0.75)
        assert found is not None and found[4] == model, (used, found)
        err = np.abs(apply_homography(found[1], points[used]) - points[used] - shifts[used]).max()
        assert err < 0.005 if model == "similarity" else err > 0.05, err  # 0.0027 / 0.15 px
