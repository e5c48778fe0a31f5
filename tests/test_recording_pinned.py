"""Behaviours a mutation review found untested: camera.toml's pixel aspect, 2-D fixes, frames that do not decode."""

from __future__ import annotations

import cv2
import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm

from onboard.adapters.recording import CorruptFrame, iter_frames, load_recording
from onboard.adapters.tlog import write_tlog
from onboard.core.types import Frame
from test_recording import CAMERA, H, N, T0, W, _err, _long_video, make_recording


def test_fy_far_above_fx_is_refused_like_fx_far_above_fy(tmp_path):
    root = make_recording(tmp_path / "r")
    (root / "camera.toml").write_text(CAMERA.replace(
        "focal_length_mm = 3.5\nsensor_width_mm = 4.512\nsensor_height_mm = 3.384\n", "fx = 40\nfy = 400\n"))
    assert _err(root).startswith("camera.toml: fx = 40 and fy = 400 differ by a factor of 10.00")


def test_a_tlog_whose_gps_has_only_a_2d_fix_has_no_position(tmp_path):
    root = make_recording(tmp_path / "r")
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    recs = []
    for i in range(15):
        t = T0 - 200_000 + 100_000 * i
        recs.append((t, bytes(mav.attitude_encode(100 * i, 0, 0, 0.1, 0, 0, 0).pack(mav))))
        recs.append((t + 10, bytes(mav.gps_raw_int_encode(
            100_000 * i, 2, 473_977_420, 85_455_940, 500_000, 120, 200, 0, 0, 7).pack(mav))))  # 2-D fix
    write_tlog(root / "telemetry.tlog", recs)
    assert _err(root) == "telemetry.tlog: no position (only GPS_RAW_INT without a 3D fix)"


def test_rows_whose_video_frames_never_decode_at_the_end_are_reported_not_dropped(tmp_path):
    n = 30
    root = make_recording(tmp_path / "r", kind="avi")
    _long_video(root, n, range(n - 5, n))  # the last 5 frames zeroed
    frames = list(iter_frames(load_recording(root)))
    assert [f.index for f in frames] == list(range(n))  # every row of frames.csv comes back
    tail = [f for f in frames if isinstance(f, CorruptFrame)]
    assert [f.index for f in tail] == list(range(n - 5, n))
    assert all(f.reason == f"cannot decode video frame {f.index} (video ended early)" for f in tail)


def test_a_png_of_another_size_in_the_middle_is_a_corrupt_frame(tmp_path):
    root = make_recording(tmp_path / "r")
    cv2.imwrite(str(root / "frames" / "000003.png"), np.zeros((H // 2, W // 2, 3), np.uint8))
    frames = list(iter_frames(load_recording(root)))
    assert [f.index for f in frames] == list(range(N))
    bad = frames[3]
    assert isinstance(bad, CorruptFrame) and bad.reason == f"frames/000003.png is {W // 2}x{H // 2}"
    assert all(isinstance(f, Frame) and f.image.shape == (H, W, 3) for k, f in enumerate(frames) if k != 3)
