"""What test_window.py left unpinned (found by mutating the core): a projective Jacobian, the
closest similarity's rotation, refusals, and an empty ROI's containment."""

import math

import numpy as np
import pytest

from onboard.core.geometry import apply_homography
from onboard.core.types import Box
from onboard.core.window import containment, correct_box, local_similarity, search_window


def _numeric_jacobian(h, x, y, d=1e-5):
    f = lambda p: apply_homography(h, np.array([p]))[0]  # noqa: E731
    jx = (f([x + d, y]) - f([x - d, y])) / (2 * d)
    jy = (f([x, y + d]) - f([x, y - d])) / (2 * d)
    return np.column_stack((jx, jy))


def test_local_similarity_of_a_projective_homography_uses_its_full_jacobian():
    # a keystone (g = (4e-4, -3e-4)): the projective row changes the local scale and turn
    h = np.array([[1.1, -0.2, 5.0], [0.15, 0.95, -7.0], [4e-4, -3e-4, 1.0]])
    x, y = 300.0, 120.0
    j = _numeric_jacobian(h, x, y)
    rot, scale = local_similarity(h, x, y)
    assert scale == pytest.approx(math.sqrt(abs(np.linalg.det(j))), rel=1e-7)
    assert rot == pytest.approx(math.atan2(j[1, 0] - j[0, 1], j[0, 0] + j[1, 1]), abs=1e-7)
    # and the figures, so a wrong formula cannot agree with itself
    assert scale == pytest.approx(0.91701, abs=1e-4) and rot == pytest.approx(0.10473, abs=1e-4)


def test_local_similarity_rotation_is_the_closest_similarity_s_not_the_first_column_s():
    # stretch x by 2 after a turn of 0.3 rad: J = diag(2, 1)·R(0.3); the closest similarity
    # turns by atan2(3 sin, 3 cos) = 0.3, the first column alone says atan2(sin, 2 cos)
    a = 0.3
    c, s = math.cos(a), math.sin(a)
    h = np.array([[2 * c, -2 * s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rot, scale = local_similarity(h, 10.0, 20.0)
    assert rot == pytest.approx(a, abs=1e-12)
    assert scale == pytest.approx(math.sqrt(2.0), abs=1e-12)
    shear = np.array([[1.0, 0.4, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert local_similarity(shear, 0.0, 0.0)[0] == pytest.approx(math.atan2(-0.4, 2.0), abs=1e-12)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_homography_is_refused(bad):
    h = np.eye(3)
    h[0, 2] = bad
    with pytest.raises(ValueError, match="finite"):
        correct_box(Box(10.0, 10.0, 20.0, 20.0), h)


def test_a_window_factor_of_zero_is_refused():
    with pytest.raises(ValueError, match="positive"):
        search_window(Box(10.0, 20.0, 25.0, 15.0), factor=0.0)


def test_an_empty_roi_is_not_contained():
    assert containment(Box(5.0, 5.0, 0.0, 0.0), Box(0.0, 0.0, 10.0, 10.0)) == 0.0
