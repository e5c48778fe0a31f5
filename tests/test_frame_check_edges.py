"""What test_faults_camera.py left unpinned (found by mutating the core): a frame of the
camera's height but another width, and an array with more than three dimensions."""

import numpy as np

from onboard.core.frame_check import frame_problem
from onboard.core.types import CameraModel

CAM = CameraModel(160, 120, 150.0, 150.0, 79.5, 59.5)


def test_a_frame_of_the_right_height_but_another_width_is_refused():
    assert frame_problem(np.zeros((120, 80), np.uint8), CAM) == "size 80x120 is not the camera's 160x120"
    assert "size 161x120" in frame_problem(np.zeros((120, 161, 3), np.uint8), CAM)


def test_an_array_of_four_dimensions_is_not_an_image():
    for shape in ((120, 160, 3, 1), (120, 160, 1, 1), (1, 120, 160, 3)):
        assert frame_problem(np.zeros(shape, np.uint8), CAM) == f"shape {shape} is not grey or BGR"
    assert frame_problem(np.zeros((120, 160, 1), np.uint8), CAM) is None
