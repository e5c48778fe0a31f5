"""What test_covariance.py left unpinned (found by mutating the core): weighted and regularised
Karcher means, the ±stride refinement on both sides of a coarse grid point, and candidates that
touch the patch's far edges or fill it."""

from __future__ import annotations

import numpy as np

from onboard.core.covariance import (
    feature_image,
    integral_stats,
    region_covariance,
    riemannian_mean,
    search,
)


def test_weighted_mean_of_commuting_matrices_is_the_weighted_geometric_mean():
    d1, d2 = np.diag(np.arange(1.0, 10.0)), np.diag(np.arange(9.0, 0.0, -1.0))
    expected = np.diag(np.arange(1.0, 10.0) ** 0.75 * np.arange(9.0, 0.0, -1.0) ** 0.25)
    for weights in ([3.0, 1.0], [0.3, 0.1], [6.0, 2.0]):  # only their ratio counts
        got = riemannian_mean(np.array([d1, d2]), np.array(weights), eps=0.0, iterations=20)
        np.testing.assert_allclose(got, expected, atol=1e-9)


def test_the_regularised_mean_of_one_matrix_is_that_matrix():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(9, 9))
    c = a @ a.T + 0.5 * np.eye(9)
    np.testing.assert_allclose(riemannian_mean(np.array([c, c, c])), c, atol=1e-10)  # eps 1e-4
    flat = np.zeros((9, 9))  # a flat patch: regularised to stay positive definite, then undone
    np.testing.assert_allclose(riemannian_mean(np.array([flat, flat])), flat, atol=1e-10)


def _scene_with(target_at, crop=None):
    """Integral stats of a 34×54 scene holding a 15×25 target at `target_at`, whose features may
    be cropped to `crop` (h, w) after they are computed, and the model of the target's inside."""
    rng = np.random.default_rng(3)
    scene = rng.integers(60, 140, size=(34, 54, 3), dtype=np.uint8)
    target = np.zeros((15, 25, 3), np.uint8)
    target[:, :, 2] = 200
    target[:, 17:, :] = (30, 60, 90)
    model = region_covariance(feature_image(target)[1:-1, 1:-1])
    x, y = target_at
    scene[y:y + 15, x:x + 25] = target
    feats = feature_image(scene)
    if crop is not None:
        feats = feats[:crop[0], :crop[1]]
    return integral_stats(feats), model


def test_the_refinement_reaches_a_target_on_either_side_of_the_coarse_grid():
    # stride 2: the coarse grid has even corners only; the target's inner 23×13 sits at odd ones
    for at, expected in (((20, 8), (21, 9)), ((22, 10), (23, 11))):
        stats, model = _scene_with(at)
        found = search(stats, model, (23, 13), stride=2)
        assert (found.x_px, found.y_px) == expected, (at, found)
        assert found.rho < 0.5


def test_a_target_at_the_far_corner_or_filling_the_patch_is_found():
    # the target's inside ends on the patch's last column and row: at an odd corner (reached by
    # the refinement) and at an even one (the coarse grid's last point)
    for at in ((28, 18), (29, 19)):
        x, y = at[0] + 1, at[1] + 1
        stats, model = _scene_with(at, crop=(y + 13, x + 23))
        found = search(stats, model, (23, 13), stride=2)
        assert (found.x_px, found.y_px) == (x, y) and found.rho < 0.5, (at, found)
    # a candidate the size of the whole patch is a candidate
    stats = integral_stats(feature_image(np.random.default_rng(1).integers(0, 256, (13, 23, 3), np.uint8)))
    whole = search(stats, region_covariance(feature_image(np.zeros((5, 5, 3), np.uint8))), (23, 13))
    assert whole is not None and (whole.x_px, whole.y_px, whole.w_px, whole.h_px) == (0, 0, 23, 13)
