"""Region covariance descriptor: integral images against direct sums, the metric, the mean, search."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from onboard.core.covariance import (
    N_FEATURES,
    dissimilarity,
    feature_image,
    integral_stats,
    rect_covariances,
    region_covariance,
    riemannian_mean,
    search,
)


def random_spd(rng: np.random.Generator, d: int = N_FEATURES) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.5 * np.eye(d)


def test_integral_covariance_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    patch = rng.integers(0, 256, size=(30, 50, 3), dtype=np.uint8)
    feats = feature_image(patch)
    stats = integral_stats(feats)
    x0, y0, w, h = np.array([3, 20]), np.array([4, 11]), 17, 9
    covs = rect_covariances(stats, x0, y0, w, h)
    for i in range(2):
        region = feats[y0[i] : y0[i] + h, x0[i] : x0[i] + w].reshape(-1, N_FEATURES).copy()
        region[:, 0] /= w
        region[:, 1] /= h
        np.testing.assert_allclose(covs[i], np.cov(region, rowvar=False), atol=1e-10)
    np.testing.assert_allclose(region_covariance(feats[4:13, 3:20]), covs[0], atol=1e-10)


def test_features_are_the_porikli_set() -> None:
    patch = np.zeros((8, 10, 3), np.uint8)
    patch[:, :, 2] = 255  # pure red in BGR
    patch[:, 5:, :] = 255  # a vertical edge
    f = feature_image(patch)
    assert f.shape == (8, 10, 9)
    assert f[3, 7, 0] == 7 and f[3, 7, 1] == 3  # x, y
    np.testing.assert_allclose(f[3, 1, 2:5], [1.0, 0.0, 0.0])  # R, G, B
    # |Ix| is the per-pixel derivative: half the gray jump (1 - 0.299 for red) at each edge pixel.
    jump = 1.0 - 0.299
    assert f[3, 4, 5] == pytest.approx(jump / 2, abs=0.01) and f[3, 1, 5] == 0.0
    assert np.all(f[:, :, 6] == 0.0)  # no vertical change: |Iy| = 0


def test_dissimilarity_is_the_affine_invariant_metric() -> None:
    rng = np.random.default_rng(1)
    c1, c2 = random_spd(rng), random_spd(rng)
    lam = scipy.linalg.eigh(c2, c1, eigvals_only=True)
    expected = np.sqrt(np.sum(np.log(lam) ** 2))
    assert dissimilarity(c1, c2[None], eps=0.0)[0] == pytest.approx(expected, rel=1e-9)
    assert dissimilarity(c2, c1[None], eps=0.0)[0] == pytest.approx(expected, rel=1e-9)  # symmetric
    assert dissimilarity(c1, c1[None], eps=0.0)[0] == pytest.approx(0.0, abs=1e-6)
    a = rng.normal(size=(N_FEATURES, N_FEATURES))
    moved = dissimilarity(a @ c1 @ a.T, (a @ c2 @ a.T)[None], eps=0.0)[0]
    assert moved == pytest.approx(expected, rel=1e-6)  # invariant under any congruence


def test_riemannian_mean_known_answers() -> None:
    # Commuting matrices: the affine-invariant mean is the elementwise geometric mean.
    d1, d2 = np.diag(np.arange(1.0, 10.0)), np.diag(np.arange(9.0, 0.0, -1.0))
    np.testing.assert_allclose(
        riemannian_mean(np.array([d1, d2]), eps=0.0, iterations=20), np.sqrt(d1 @ d2), atol=1e-9
    )
    # Two general matrices: the geodesic midpoint A # B = A^½ (A^-½ B A^-½)^½ A^½.
    rng = np.random.default_rng(2)
    a, b = random_spd(rng), random_spd(rng)
    ah = scipy.linalg.sqrtm(a).real
    ahi = np.linalg.inv(ah)
    mid = ah @ scipy.linalg.sqrtm(ahi @ b @ ahi).real @ ah
    got = riemannian_mean(np.array([a, b]), eps=0.0, iterations=30)
    assert dissimilarity(mid, got[None], eps=0.0)[0] < 1e-6
    # Equidistant from both ends, as a midpoint must be.
    da, db = dissimilarity(got, np.array([a, b]), eps=0.0)
    assert da == pytest.approx(db, rel=1e-6)


def test_search_finds_a_planted_target() -> None:
    rng = np.random.default_rng(3)
    scene = rng.integers(60, 140, size=(34, 54, 3), dtype=np.uint8)
    target = np.zeros((15, 25, 3), np.uint8)
    target[:, :, 2] = 200
    target[:, 17:, :] = (30, 60, 90)  # a "head" at one end: an asymmetric covariance
    model = region_covariance(feature_image(target)[1:-1, 1:-1])
    scene[9 : 9 + 15, 21 : 21 + 25] = target
    stats = integral_stats(feature_image(scene))
    found = search(stats, model, (23, 13), scales=(0.9, 1.0, 1.1), stride=2)
    assert found is not None
    assert (found.x_px, found.y_px, found.w_px, found.h_px) == (22, 10, 23, 13)
    assert found.rho < 0.5 and found.scale == 1.0
    # A penalty can move the choice: forbid everything right of x = 10.
    far = search(stats, model, (23, 13), penalty=lambda x0, y0, w, h: np.where(x0 > 10, 1e9, 0.0))
    assert far is not None and far.x_px <= 10 and far.rho > found.rho
