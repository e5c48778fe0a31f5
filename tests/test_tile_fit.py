"""The tile shifts' fit (similarity + keystone, homography) and the choice of tiles to trust."""

from __future__ import annotations

import numpy as np

from onboard.core.geometry import apply_homography, translation
from onboard.core.tile_fit import fit_homography, fit_similarity, odd_tile, three_tiles, weighted_change

from homographies import rotation_about_centre


def test_fit_homography_is_exact_on_five_points():
    points = np.array([[60.0, 60.0], [452.0, 60.0], [60.0, 452.0], [452.0, 452.0], [256.0, 256.0]])
    centre = np.array([255.5, 255.5])
    h = np.array([[1.004, 0.003, -2.5], [-0.001, 0.997, 3.2], [2e-6, -3e-6, 1.0]])
    shifts = apply_homography(h, points) - points
    c, resid = fit_homography(points, shifts, centre)
    assert float(np.max(resid)) < 1e-3
    np.testing.assert_allclose(c, h / h[2, 2], atol=1e-4)
    _, resid6 = fit_similarity(points, shifts, centre)
    assert float(np.max(resid6)) > 0.3  # the similarity + keystone cannot


def _five_tiles(rng, noise_px):
    """The five tile centres of a 512² frame, its centre, and their shifts under a small turn,
    scale and translation, each with `noise_px` of measurement noise."""
    points = np.array([[60.0, 60.0], [452.0, 60.0], [60.0, 452.0], [452.0, 452.0], [256.0, 256.0]])
    h = rotation_about_centre(0.002, 1.001, (512, 512)) @ translation(2.0, -3.0)
    shifts = apply_homography(h, points) - points + rng.normal(0.0, noise_px, (5, 2))
    return points, np.array([255.5, 255.5]), shifts


def test_odd_tile_is_found_by_the_other_four():
    rng = np.random.default_rng(1)
    points, centre, clean = _five_tiles(rng, 0.03)
    pulled = clean.copy()
    pulled[4] += (0.55, -0.3)  # a walker in the centre tile: within the 0.75 px the five accept
    assert float(np.max(fit_similarity(points, pulled, centre)[1])) < 0.75
    _, resid = fit_homography(points, pulled, centre)
    assert odd_tile(points, pulled, centre, resid) == 4
    _, resid = fit_homography(points, clean, centre)
    assert odd_tile(points, clean, centre, resid) is None


def test_a_lone_tile_pulled_less_than_half_a_pixel_is_found_when_the_other_four_agree():
    # three small walkers seen from 30 m pull the centre tile by 0.2-0.5 px: under the 0.5 px
    # that the other four's prediction must exceed when they do not agree closely
    rng = np.random.default_rng(2)
    points, centre, clean = _five_tiles(rng, 0.015)
    pulled = clean.copy()
    pulled[4] += (0.3, -0.2)
    _, resid = fit_homography(points, pulled, centre)
    assert odd_tile(points, pulled, centre, resid, lone_px=np.inf) is None  # the 0.5 px test alone
    assert odd_tile(points, pulled, centre, resid) == 4
    _, resid = fit_homography(points, clean, centre)
    assert odd_tile(points, clean, centre, resid) is None
    # tiles that disagree by a few tenths (real frames: parallax, lens, JPEG) say nothing
    rough = pulled.copy()
    rough[:4] += rng.normal(0.0, 0.6, (4, 2))
    agreement = [float(np.max(fit_similarity(points[four], rough[four], centre)[1]))
                 for four in (np.delete(np.arange(5), i) for i in range(5))]
    assert min(agreement) > 0.1, agreement
    _, resid = fit_homography(points, rough, centre)
    assert odd_tile(points, rough, centre, resid) is None


def _three_tile_case():
    # the five tiles of a 752×480 frame and their shifts against the telemetry, as measured on a
    # transit with walkers in the bottom-left (2) and the centre (4) tile
    points = np.array([[59.5, 59.5], [691.5, 59.5], [59.5, 419.5], [691.5, 419.5], [375.5, 239.5]])
    centre = np.array([375.5, 239.5])
    shifts = np.array([[-1.25, 0.1], [0.4, -3.4], [-0.65, -1.8], [2.25, -2.6], [3.6, -4.95]])

    def explains(fit):
        c, resid = fit
        return float(np.max(resid)) <= 0.75 and weighted_change(c, centre) <= 0.02
    return points, centre, shifts, explains


def test_three_tiles_are_not_refused_for_a_triple_that_fits_ten_times_worse():
    points, centre, shifts, explains = _three_tile_case()
    ground = np.array([0, 1, 3])
    _, resid = fit_similarity(points[ground], shifts[ground], centre, keystone=False)
    assert float(np.max(resid)) < 0.1
    # a triple with the bottom-left walker in it also passes the 0.75 px test, at 0.71 px
    _, resid = fit_similarity(points[[1, 2, 3]], shifts[[1, 2, 3]], centre, keystone=False)
    assert 0.5 < float(np.max(resid)) <= 0.75
    found = three_tiles(points, shifts, np.full(5, 30.0), np.arange(5), centre, explains, 0.75)
    assert found is not None
    worst, c, _, sub, _ = found
    assert sorted(sub.tolist()) == [0, 1, 3]
    assert worst < 0.1
    np.testing.assert_allclose(apply_homography(c, points[ground]) - points[ground], shifts[ground],
                               atol=0.1)


def test_three_tiles_refuse_two_triples_that_fit_alike():
    points, centre, shifts, explains = _three_tile_case()
    # the two walkers moving as the ground would if it turned 4 mrad about the top-left tile:
    # the triple (0, 2, 4) then fits as well as the ground's (0, 1, 3) but puts the frame centre
    # 1.4 px elsewhere; nothing says which is the ground
    ground, _ = fit_similarity(points[[0, 1, 3]], shifts[[0, 1, 3]], centre, keystone=False)
    x, y = points[0]
    turn = translation(x, y) @ rotation_about_centre(0.004, 1.0, (1, 1)) @ translation(-x, -y)
    rival = shifts.copy()
    moved = apply_homography(ground @ turn, points) - points
    rival[[2, 4]] = moved[[2, 4]] + [[0.03, -0.02], [-0.02, 0.03]]
    found = three_tiles(points, rival, np.full(5, 30.0), np.arange(5), centre, explains, 0.75)
    assert found is None


def test_change_weighs_scale_loosely_and_aspect_and_keystone_tightly():
    centre = np.array([255.5, 255.5])
    # the true corrections of two frames of a transit whose altitude was 2.2-2.4 % off
    legit = [np.array([[0.98023, -0.01031, 6.57], [0.00405, 0.97606, 8.50], [0.0, -2e-5, 1.0]]),
             np.array([[1.01906, 0.00622, -6.36], [-0.00061, 1.02099, -7.07], [1e-5, 2e-5, 1.0]])]
    # what two walkers made up on a Caliterra frame: aspect 0.014, keystone 0.018
    made_up = np.array([[1.03327, -0.01454, -5.51], [0.01975, 1.005, -8.28], [7e-5, -5e-5, 1.0]])
    assert all(weighted_change(c, centre) <= 0.02 for c in legit)
    assert weighted_change(made_up, centre) > 0.02
    assert weighted_change(rotation_about_centre(0.03, 1.0, (512, 512)), centre) > 0.02   # a 1.7° yaw
    assert weighted_change(rotation_about_centre(0.0, 1.06, (512, 512)), centre) > 0.02   # 6 % scale
