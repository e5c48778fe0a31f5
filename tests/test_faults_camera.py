"""Camera faults against the real service with the MCAP log on: a 1 s stall, corrupt frames (wrong
size, empty, float pixels, right-size garbage), a burst at twice the rate."""

from onboard import faults
from onboard.core.types import CameraModel
from onboard.core.frame_check import frame_problem

import numpy as np


def test_frame_problem_names_what_is_wrong():
    cam = CameraModel(160, 120, 150.0, 150.0, 79.5, 59.5)
    assert frame_problem(np.zeros((120, 160), np.uint8), cam) is None
    assert frame_problem(np.zeros((120, 160, 3), np.uint8), cam) is None
    assert "size 80x60" in frame_problem(np.zeros((60, 80), np.uint8), cam)
    assert "float32" in frame_problem(np.zeros((120, 160), np.float32), cam)
    assert "size 0x0" in frame_problem(np.zeros((0, 0), np.uint8), cam)
    assert "not an image" in frame_problem(None, cam)


def test_camera_stall_corrupt_frames_and_burst(tmp_path):
    # regression: with the MCAP log on, an empty or float frame raised in the JPEG encoder inside
    # the worker and the TaskGroup ended the whole service
    row = faults.fault_camera(tmp_path)
    print(row)
    f = row.figures
    assert "died" not in row.did, row.did
    assert f["corrupt_reported"] >= 1 and f["corrupt_reported"] + f["counted"] >= f["corrupt_made"]
    assert f["stall_gap_s"] >= 0.9
    assert f["missing"] == f["counted"]  # every frame the slot replaced is counted in a result
    assert f["logged"] == f["frames"]
    assert row.ok, row
