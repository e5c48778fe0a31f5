"""Recording folders: happy paths (PNG frames, MJPG video), corrupt frames, and every bad-input message."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from onboard.adapters.recording import (
    CorruptFrame,
    iter_frames,
    load_camera_toml,
    load_recording,
    vehicle_system_note,
)
from onboard.adapters.tlog import iter_tlog_packets, read_tlog, write_tlog
from onboard.core.types import AttitudeSample, Frame
from onboard.errors import UserError

W, H, N = 64, 48, 6
T0 = 1_700_000_000_000_000
# a 4:3 sensor area for the 4:3 frame (4.512 x 2.88 mm, 1.57, is refused like check-config refuses it)
CAMERA = f"width = {W}\nheight = {H}\nfocal_length_mm = 3.5\nsensor_width_mm = 4.512\nsensor_height_mm = 3.384\nmount_yaw_deg = 180.0\nfps = 10\n"


def _image(k: int) -> np.ndarray:
    img = np.full((H, W, 3), 20 + 35 * k, np.uint8)
    img[5:15, 5 + k : 20 + k] = 255  # something that moves, so frames differ in content too
    return img


def _tlog(path: Path, *, attitude: bool = True, position: bool = True, seconds: float = 1.0) -> None:
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    recs = []
    for i in range(int(seconds * 10) + 5):
        t = T0 - 200_000 + 100_000 * i
        if attitude:
            recs.append((t, bytes(mav.attitude_encode(100 * i, 0, 0, 0.1, 0, 0, 0).pack(mav))))
        if position:
            recs.append((t + 10, bytes(mav.global_position_int_encode(100 * i, 473_977_420, 85_455_940, 500_000, 12_000, 0, 0, 0, 0).pack(mav))))
        recs.append((t + 20, bytes(mav.vfr_hud_encode(0, 0, 0, 0, 500.0, 0).pack(mav))))
    write_tlog(path, recs)


def make_recording(root: Path, *, kind: str = "png", n_frames: int = N, n_rows: int = N) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera.toml").write_text(CAMERA)
    rows = ["frame,t_us"] + [f"{k},{T0 + 100_000 * k}" for k in range(n_rows)]
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    _tlog(root / "telemetry.tlog")
    if kind == "png":
        (root / "frames").mkdir(exist_ok=True)
        for k in range(n_frames):
            cv2.imwrite(str(root / "frames" / f"{k:06d}.png"), _image(k))
    else:
        w = cv2.VideoWriter(str(root / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
        assert w.isOpened()
        for k in range(n_frames):
            w.write(_image(k))
        w.release()
    return root


def _err(folder: Path) -> str:
    with pytest.raises(UserError) as ei:
        load_recording(folder)
    return str(ei.value)


# --------------------------------------------------------------------------------------------
# happy paths


def test_png_recording_pairs_each_image_with_its_time(tmp_path):
    rec = load_recording(make_recording(tmp_path / "r"))
    assert rec.video.kind == "frames" and rec.video.frame_count == N
    assert rec.frame_times_us == tuple(T0 + 100_000 * k for k in range(N))
    assert rec.camera.width_px == W and rec.camera.fx_px == pytest.approx(3.5 * W / 4.512)
    assert rec.camera.mount_yaw_rad == pytest.approx(math.pi) and rec.camera.fps == 10
    frames = list(iter_frames(rec))
    assert all(isinstance(f, Frame) for f in frames)
    assert [(f.index, f.t_us) for f in frames] == [(k, T0 + 100_000 * k) for k in range(N)]
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.image, _image(k))  # PNG is lossless


def test_mjpg_video_recording(tmp_path):
    rec = load_recording(make_recording(tmp_path / "r", kind="avi"))
    assert rec.video.kind == "video" and rec.video.describe() == f"video.avi: {N} frames {W}x{H}"
    frames = list(iter_frames(rec))
    assert [f.t_us for f in frames] == list(rec.frame_times_us)
    means = [float(f.image[30:, :].mean()) for f in frames]
    assert means == pytest.approx([20 + 35 * k for k in range(N)], abs=3)  # lossy but the right frame


def test_corrupt_frame_in_the_middle_of_a_video_is_flagged(tmp_path):
    root = make_recording(tmp_path / "r", kind="avi")
    data = bytearray((root / "video.avi").read_bytes())
    soi = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
    assert len(soi) == N
    # Wreck all of frame 3's JPEG (up to the next AVI chunk header, 8 bytes before the next SOI).
    # A lightly damaged JPEG is concealed by the decoder and comes back as a (grey) image instead.
    data[soi[3] : soi[4] - 8] = bytes(soi[4] - 8 - soi[3])
    (root / "video.avi").write_bytes(bytes(data))
    frames = list(iter_frames(load_recording(root)))
    assert len(frames) == N
    bad = [f for f in frames if isinstance(f, CorruptFrame)]
    assert bad == [CorruptFrame(3, T0 + 300_000, "cannot decode video frame 3")]
    assert [f.index for f in frames] == list(range(N))


def test_corrupt_png_is_flagged(tmp_path):
    root = make_recording(tmp_path / "r")
    (root / "frames" / "000002.png").write_bytes(b"\x89PNG not really")
    frames = list(iter_frames(load_recording(root)))
    assert isinstance(frames[2], CorruptFrame) and frames[2].t_us == T0 + 200_000
    assert "000002.png" in frames[2].reason
    assert sum(isinstance(f, Frame) for f in frames) == N - 1


def test_replay_names_the_frames_it_skipped(tmp_path, capsys):
    from onboard.cli import main

    root = make_recording(tmp_path / "r")
    (root / "frames" / "000002.png").write_bytes(b"\x89PNG not really")
    assert main(["replay", str(root), "--out", str(tmp_path / "res.jsonl"), "--no-progress"]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert line.startswith(f"{N} frames -> {tmp_path / 'res.jsonl'} (")
    assert line.endswith("; 1 skipped, corrupt or an engine error: frame 2)"), line


def test_replay_says_what_a_damaged_tlog_lost(tmp_path):
    from onboard.core.engine import EngineConfig
    from onboard.replay import ReplayOptions, replay_recording

    root = make_recording(tmp_path / "r")
    clean: list[str] = []
    replay_recording(root, ReplayOptions(engine=EngineConfig()), on_note=clean.append)
    assert not any("damaged" in n for n in clean), clean
    # four records with a flipped payload byte (a bad CRC each): replayed as "0 degraded" with
    # no word that their telemetry was dropped
    recs = list(iter_tlog_packets(root / "telemetry.tlog"))
    for k in (3, 10, 17, 24):
        t, pkt = recs[k]
        recs[k] = (t, pkt[:12] + bytes([pkt[12] ^ 0xFF]) + pkt[13:])
    write_tlog(root / "telemetry.tlog", recs)
    notes: list[str] = []
    replay_recording(root, ReplayOptions(engine=EngineConfig()), on_note=notes.append)
    damaged = [n for n in notes if n.startswith("note: telemetry.tlog is damaged: ")]
    assert len(damaged) == 1 and f"4 of {len(recs)} records with a bad CRC" in damaged[0], notes


def test_camera_toml_in_another_encoding_is_named_and_a_bom_is_read_past(tmp_path):
    # Latin-1 was tomllib's UnicodeDecodeError traceback; a BOM "Invalid statement (at line 1,
    # column 1)"
    root = make_recording(tmp_path / "r")
    (root / "camera.toml").write_bytes("# caf\u00e9\n".encode("latin-1") + CAMERA.encode())
    msg = _err(root)
    assert msg.startswith("camera.toml: not UTF-8 text") and "0xe9 on line 1" in msg, msg
    (root / "camera.toml").write_bytes(b"\xef\xbb\xbf" + CAMERA.encode())
    assert load_recording(root).camera.width_px == W


def test_frames_csv_saved_by_excel_with_a_bom_and_crlf_is_read(tmp_path):
    # the BOM read as part of the header: "header must be 'frame,t_us', got '\ufeffframe,t_us'"
    root = make_recording(tmp_path / "r")
    text = (root / "frames.csv").read_text()
    (root / "frames.csv").write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    rec = load_recording(root)
    assert len(rec.frame_times_us) == N and rec.frame_times_us[0] == T0


def test_a_stray_quote_in_a_long_frames_csv_is_named(tmp_path):
    # the quote took the rest of the file into one field: _csv.Error (field larger than field
    # limit) as a traceback
    root = make_recording(tmp_path / "r")
    rows = ["frame,t_us"] + [f"{k},{T0 + 100_000 * k}" for k in range(10_000)]
    rows[3] = '"' + rows[3]
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    msg = _err(root)
    assert msg.startswith("frames.csv line 4: not CSV (") and "quote" in msg, msg


def test_camera_toml_with_pixel_intrinsics(tmp_path):
    p = tmp_path / "camera.toml"
    p.write_text("width = 640\nheight = 480\nfx = 500\nfy = 510.5\nmount_yaw_deg = 0\nfps = 15\n")
    cam = load_camera_toml(p)
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px) == (500.0, 510.5, 319.5, 239.5)
    p.write_text("width = 640\nheight = 480\nfx = 500\nfy = 500\ncx = 300\ncy = 200.5\nmount_yaw_deg = 90\nfps = 15\n")
    cam = load_camera_toml(p)
    assert (cam.cx_px, cam.cy_px) == (300.0, 200.5) and cam.mount_yaw_rad == pytest.approx(math.pi / 2)


def test_reads_a_synthetic_flight(tmp_path):
    flight = pytest.importorskip("onboard.sim.flight", reason="synthetic flight generator not present")
    from onboard.sim.config import SimConfig

    flight.generate(tmp_path / "sim", SimConfig(seconds=0.5))
    rec = load_recording(tmp_path / "sim")
    frames = list(iter_frames(rec))
    assert len(frames) == rec.frame_count > 0 and all(isinstance(f, Frame) for f in frames)
    assert rec.telemetry.stats.clean
    assert frames[0].image.shape == (rec.camera.height_px, rec.camera.width_px, 3)


# --------------------------------------------------------------------------------------------
# bad input: each message names the problem


def test_missing_folder_and_files(tmp_path):
    assert "recording folder not found" in _err(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    msg = _err(tmp_path / "empty")
    for name in ("frames.csv", "telemetry.tlog", "camera.toml", "video.*"):
        assert name in msg
    root = make_recording(tmp_path / "r")
    (root / "telemetry.tlog").unlink()
    assert _err(root) == f"recording {root}: missing telemetry.tlog"


def test_unreadable_video(tmp_path):
    root = make_recording(tmp_path / "r", kind="avi")
    (root / "video.avi").write_bytes(b"this is not a video" * 50)
    assert "video.avi" in _err(root) and "OpenCV" in _err(root)


def test_two_videos_are_ambiguous(tmp_path):
    root = make_recording(tmp_path / "r", kind="avi")
    (root / "video.mp4").write_bytes(b"x")
    assert "more than one video file (video.avi, video.mp4)" in _err(root)


def test_a_cameras_sidecar_files_beside_the_video_are_not_videos(tmp_path):
    # DJI writes a .SRT (its telemetry as subtitles) beside every video: copied along as
    # video.srt it was "more than one video file (video.avi, video.srt)"
    root = make_recording(tmp_path / "r", kind="avi")
    (root / "video.SRT").write_text("1\n00:00:00,000 --> 00:00:00,033\nF/2.8, SS 500\n")
    (root / "video.thm").write_bytes(b"\xff\xd8")
    assert load_recording(root).video.path.name == "video.avi"
    png = make_recording(tmp_path / "p")
    (png / "video.srt").write_text("")
    assert load_recording(png).video.kind == "frames"


def test_a_video_and_a_frames_folder_are_ambiguous(tmp_path):
    # the video was read and frames/ ignored without a word (a frames/ of black images: normal results)
    root = make_recording(tmp_path / "r", kind="avi")
    (root / "frames").mkdir()
    assert _err(root) == f"recording {root}: both video.avi and frames/ hold its frames; keep one"


@pytest.mark.parametrize(
    "text, expected",
    [
        ("frame,time\n0,1\n", "header must be 'frame,t_us', got 'frame,time'"),
        ("", "header must be 'frame,t_us', got 'an empty file'"),
        ("frame,t_us\n", "no frames listed"),
        ("frame,t_us\n0,1.5e15\n", "line 2: frame and t_us must be integers"),
        ("frame,t_us\n0,10\n1,20,30\n", "line 3: expected 2 columns"),
        ("frame,t_us\n0,10\n1,5\n", "line 3: out-of-order time t_us=5 for frame 1"),
        ("frame,t_us\n0,10\n1,10\n", "line 3: duplicate time t_us=10 for frame 1"),
        ("frame,t_us\n0,10\n2,20\n", "line 3: frame 2 after 0: frames.csv numbers its frames one by one, without gaps"),
        ("frame,t_us\n0,10\n1,20\n1,30\n", "line 4: frame 1 out of order (expected 2)"),
        ("frame,t_us\n0,10\n2,20\n1,30\n", "line 3: frame 2 out of order (expected 1)"),  # a swap
    ],
)
def test_bad_frames_csv(tmp_path, text, expected):
    root = make_recording(tmp_path / "r")
    (root / "frames.csv").write_text(text)
    msg = _err(root)
    assert "frames.csv" in msg and expected in msg


def test_frames_csv_shorter_than_video_says_how_many_have_no_time(tmp_path):
    root = make_recording(tmp_path / "r", kind="avi", n_rows=N - 2)
    assert _err(root) == f"video.avi has {N} frames but frames.csv lists {N - 2}: 2 frames have no time"


def test_video_shorter_than_frames_csv(tmp_path):
    root = make_recording(tmp_path / "r", kind="avi", n_frames=N - 1)
    assert _err(root) == f"video.avi has {N - 1} frames but frames.csv lists {N}: 1 rows have no frame"


def test_png_count_mismatch_names_the_files(tmp_path):
    root = make_recording(tmp_path / "r", n_frames=N - 1)
    msg = _err(root)
    assert "1 rows have no frame" in msg and f"missing {N - 1:06d}.png" in msg
    root2 = make_recording(tmp_path / "r2", n_rows=N - 1)
    msg2 = _err(root2)
    assert "1 frames have no time" in msg2 and f"not in frames.csv: {N - 1:06d}.png" in msg2


def test_frame_size_must_match_camera(tmp_path):
    root = make_recording(tmp_path / "r")
    (root / "camera.toml").write_text(CAMERA.replace(f"width = {W}", "width = 640").replace(f"height = {H}", "height = 480"))
    assert _err(root) == f"frames frames are {W}x{H} but camera.toml says 640x480"


def test_tlog_without_position_or_attitude(tmp_path):
    root = make_recording(tmp_path / "r")
    _tlog(root / "telemetry.tlog", position=False)
    assert _err(root) == "telemetry.tlog: no position (no GLOBAL_POSITION_INT or GPS_RAW_INT messages)"
    _tlog(root / "telemetry.tlog", attitude=False)
    assert _err(root) == "telemetry.tlog: no attitude (ATTITUDE or ATTITUDE_QUATERNION) messages"
    (root / "telemetry.tlog").write_bytes(b"\x00" * 100)
    assert _err(root) == ("telemetry.tlog: no MAVLink messages could be read from its 100 bytes "
                          "(0 records, 100 bytes not framed as records)")
    (root / "telemetry.tlog").write_bytes(b"")
    assert _err(root) == "telemetry.tlog: no MAVLink messages could be read: the file is empty (0 bytes)"


def test_raw_mavlink_stream_saved_as_tlog_is_named(tmp_path):
    # a serial capture saved as .tlog: the packets, but not the 8-byte timestamp before each
    root = make_recording(tmp_path / "r")
    raw = b"".join(pkt for _, pkt in iter_tlog_packets(root / "telemetry.tlog"))
    (root / "telemetry.tlog").write_bytes(raw)
    msg = _err(root)
    assert msg.startswith(f"telemetry.tlog: no MAVLink messages could be read from its {len(raw)} bytes")
    assert "it looks like a raw MAVLink stream" in msg and "8-byte big-endian" in msg
    assert "\n" not in msg


def test_frame_times_must_overlap_telemetry(tmp_path):
    root = make_recording(tmp_path / "r")
    # milliseconds instead of microseconds: a classic slip
    rows = ["frame,t_us"] + [f"{k},{T0 // 1000 + 100 * k}" for k in range(N)]
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    assert "do not overlap the vehicle's telemetry.tlog times" in _err(root)
    assert "local time" not in _err(root)  # a unit slip is no time zone


def test_a_time_offset_puts_the_frames_on_the_tlogs_clock(tmp_path):
    """frames.csv stamped by the camera's own clock: t_us + the offset is the capture time the
    tlog knows (tlog = camera + offset); the overlap check is made on the shifted times."""
    root = make_recording(tmp_path / "r")
    offset_us = 3_600_000_000  # an hour: a camera clock left on another time zone's hour
    rows = ["frame,t_us"] + [f"{k},{T0 - offset_us + 100_000 * k}" for k in range(N)]
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    assert "do not overlap the vehicle's telemetry.tlog times" in _err(root)
    # an hour apart: the message says so, and which offset puts them back
    assert "-1.0 h apart: a camera clock on local time? --time-offset-s 3600" in _err(root)
    rec = load_recording(root, time_offset_us=offset_us)
    assert rec.frame_times_us == tuple(T0 + 100_000 * k for k in range(N))
    assert rec.time_offset_us == offset_us
    assert [f.t_us for f in iter_frames(rec)] == list(rec.frame_times_us)
    with pytest.raises(UserError, match=r"frames.csv times \+ -3600.000000 s \(--time-offset-s\)"):
        load_recording(root, time_offset_us=-offset_us)


def _second_vehicle(root: Path, *, position: bool = True) -> None:
    """A second vehicle (system 2) on the ground station, sending attitude at twice the rate."""
    mav = apm.MAVLink(None, srcSystem=2, srcComponent=1)
    gcs = apm.MAVLink(None, srcSystem=255, srcComponent=190)
    recs = list(iter_tlog_packets(root / "telemetry.tlog"))
    for i in range(40):
        t = T0 - 200_000 + 50_000 * i + 5
        recs.append((t, bytes(mav.attitude_encode(50 * i, 0, 0, 2.0, 0, 0, 0).pack(mav))))
        if position and i % 4 == 0:
            recs.append((t + 1, bytes(mav.global_position_int_encode(
                50 * i, 473_987_420, 85_455_940, 500_000, 12_000, 0, 0, 0, 0).pack(mav))))
    recs.append((T0, bytes(gcs.heartbeat_encode(6, 8, 0, 0, 0).pack(gcs))))
    write_tlog(root / "telemetry.tlog", sorted(recs, key=lambda r: r[0]))


def test_the_vehicle_is_named_when_several_systems_sent_telemetry(tmp_path):
    root = make_recording(tmp_path / "r")
    assert vehicle_system_note(load_recording(root).telemetry) is None  # one vehicle: nothing to say
    _second_vehicle(root)
    voted = load_recording(root).telemetry
    note = vehicle_system_note(voted)
    assert voted.system_id == 2 and note is not None
    assert "used system 2 (50 messages, the most), not 1 (30)" in note and "--system-id" in note
    asked = load_recording(root, system_id=1).telemetry
    assert asked.system_id == 1
    assert "used system 1 (30 messages, --system-id), not 2 (50)" in vehicle_system_note(asked, asked=True)


def test_a_second_vehicle_without_position_that_won_the_vote_is_named(tmp_path):
    # "no position" alone blamed the flight: it was the other vehicle's telemetry that was read
    root = make_recording(tmp_path / "r")
    _second_vehicle(root, position=False)
    assert _err(root) == ("telemetry.tlog: no position (no GLOBAL_POSITION_INT or GPS_RAW_INT "
                          "messages) of system 2 (also sent by 1: --system-id N picks the vehicle)")
    assert load_recording(root, system_id=1).telemetry.system_id == 1


@pytest.mark.parametrize("system_id, expected", [
    (3, "--system-id 3: telemetry.tlog holds no message of system 3; the systems that sent vehicle "
        "telemetry: 2 (50 attitude/position messages), 1 (30); system 255 sent other messages only"),
    (255, "--system-id 255: telemetry.tlog holds no attitude or position of system 255 (only 1 "
          "other messages); the systems that sent vehicle telemetry: 2 (50"),
])
def test_a_system_id_that_sent_no_telemetry_names_those_that_did(tmp_path, system_id, expected):
    root = make_recording(tmp_path / "r")
    _second_vehicle(root)
    with pytest.raises(UserError) as ei:
        load_recording(root, system_id=system_id)
    assert str(ei.value).startswith(expected) and "\n" not in str(ei.value), str(ei.value)


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda s: s + "exposure = 3\n", "unknown key exposure"),
        (lambda s: s.replace("fps = 10", "fps = 'fast'"), "fps must be a number, got 'fast'"),
        (lambda s: s.replace("fps = 10", "fps = 0"), "fps must be a positive number, got 0"),
        (lambda s: s.replace(f"width = {W}", "width = -3"), "width must be a positive integer (pixels), got -3"),
        (lambda s: s.replace(f"width = {W}", "width = 64.5"), "width must be a positive integer (pixels), got 64.5"),
        (lambda s: s.replace("mount_yaw_deg = 180.0\n", ""), "missing key mount_yaw_deg"),
        (lambda s: s.replace("sensor_height_mm = 3.384\n", ""), "missing key sensor_height_mm"),
        (lambda s: s + "fx = 500\n", "give either focal_length_mm"),
        (lambda s: s.replace("focal_length_mm = 3.5", "focal_length_mm = nan"), "focal_length_mm must be a positive number"),
        (lambda s: s + "[camera\n", "not valid TOML"),
    ],
)
def test_camera_toml_errors_name_the_key(tmp_path, edit, expected):
    root = make_recording(tmp_path / "r")
    (root / "camera.toml").write_text(edit(CAMERA))
    msg = _err(root)
    assert msg.startswith("camera.toml: ") and expected in msg


def test_camera_toml_without_intrinsics(tmp_path):
    p = tmp_path / "camera.toml"
    p.write_text("width = 64\nheight = 48\nmount_yaw_deg = 0\nfps = 10\n")
    with pytest.raises(UserError, match="missing intrinsics"):
        load_camera_toml(p)
    p.write_text("width = 64\nheight = 48\nfx = 50\nmount_yaw_deg = 0\nfps = 10\n")
    with pytest.raises(UserError, match="missing key fy"):
        load_camera_toml(p)


# --------------------------------------------------------------------------------------------
# camera.toml checked as check-config checks [camera]


@pytest.mark.parametrize("edit, expected", [
    # a 16:9-cropped mode given the 4:3 sensor's full height: fy 33 % off fx, 7.0 px of error, all "ok"
    (lambda s: s.replace("sensor_height_mm = 3.384", "sensor_height_mm = 4.512"),
     "camera.toml: the frame's aspect ratio is not the sensor's: width/height = 64/48 = 1.333, "
     "sensor_width_mm/sensor_height_mm = 4.512/4.512 = 1.000 (fx and fy would differ by 33 %)"),
    (lambda s: s.replace("focal_length_mm = 3.5\nsensor_width_mm = 4.512\nsensor_height_mm = 3.384\n",
                         "fx = 50\nfy = 50\ncx = 315\ncy = 23.5\n"),
     "camera.toml: cx = 315 is not a pixel of the image, 0..63 (width 64); leave it out for the image centre"),
    (lambda s: s.replace("focal_length_mm = 3.5\nsensor_width_mm = 4.512\nsensor_height_mm = 3.384\n",
                         "fx = 50\nfy = 50\ncy = -1\n"),
     "camera.toml: cy = -1 is not a pixel of the image, 0..47 (height 48)"),
    (lambda s: s.replace("focal_length_mm = 3.5\nsensor_width_mm = 4.512\nsensor_height_mm = 3.384\n",
                         "fx = 400\nfy = 40\n"),
     "camera.toml: fx = 400 and fy = 40 differ by a factor of 10.00: square pixels have fx = fy"),
])
def test_camera_toml_intrinsics_that_cannot_be_the_frames_are_refused(tmp_path, edit, expected):
    root = make_recording(tmp_path / "r")
    (root / "camera.toml").write_text(edit(CAMERA))
    msg = _err(root)
    assert msg.startswith(expected) and "\n" not in msg and "[camera]" not in msg, msg


def test_camera_toml_keeps_a_stretched_calibration_and_the_edge_pixels(tmp_path):
    # an anamorphic recording (1440x1080 of a 16:9 view) is fy/fx 1.33 from a calibration
    p = tmp_path / "camera.toml"
    p.write_text("width = 1440\nheight = 1080\nfx = 900\nfy = 1200\ncx = 0\ncy = 1079\nmount_yaw_deg = 0\nfps = 25\n")
    cam = load_camera_toml(p)
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px) == (900.0, 1200.0, 0.0, 1079.0)


# --------------------------------------------------------------------------------------------
# a damaged stretch of video longer than 16 frames


def _long_video(root: Path, n: int, bad: range) -> None:
    """An n-frame MJPG recording whose frames `bad` are zeroed (undecodable)."""
    (root / "frames.csv").write_text("\n".join(["frame,t_us"] + [f"{k},{T0 + 20_000 * k}" for k in range(n)]) + "\n")
    w = cv2.VideoWriter(str(root / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    for k in range(n):
        w.write(_image(k % N))
    w.release()
    data = bytearray((root / "video.avi").read_bytes())
    soi = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
    assert len(soi) == n
    soi.append(len(data) + 8)  # the last frame's JPEG ends before the index (its 8-byte header)
    for k in bad:
        end = soi[k + 1] - 8 if k + 1 < n else data.rfind(b"idx1")
        data[soi[k]:end] = bytes(end - soi[k])
    (root / "video.avi").write_bytes(bytes(data))


@pytest.mark.parametrize("bad", [range(5, 25), range(0, 20)], ids=["middle", "head"])
def test_a_damaged_stretch_of_video_is_read_through(tmp_path, bad):
    # 20 zeroed frames were taken as the end of the video (cut at 16): the 24 good frames after
    # them were "cannot decode video frame N (video ended early)"; a head of 20 refused the video
    n = 40
    root = make_recording(tmp_path / "r", kind="avi")
    _long_video(root, n, bad)
    frames = list(iter_frames(load_recording(root)))
    assert [f.index for f in frames] == list(range(n))
    corrupt = [f for f in frames if isinstance(f, CorruptFrame)]
    assert [f.index for f in corrupt] == list(bad)
    assert all(f.reason == f"cannot decode video frame {f.index}" for f in corrupt), corrupt[0]
    good = [f for f in frames if isinstance(f, Frame)]
    assert [f.index for f in good] == [k for k in range(n) if k not in bad]
    means = [float(f.image[30:, :].mean()) for f in good]
    assert means == pytest.approx([20 + 35 * (f.index % N) for f in good], abs=3)  # the right frames


# --------------------------------------------------------------------------------------------
# frames that lie wholly outside the telemetry


def test_frames_wholly_after_the_tlog_within_the_slack_are_refused(tmp_path):
    # 50 s after the tlog's last record: within the 60 s slack, and replayed as 54 "stale
    # attitude (50028 ms)" frames (24.6 px off) with no line saying none had telemetry
    root = make_recording(tmp_path / "r")
    events = read_tlog(root / "telemetry.tlog").events
    first, last = events[0].recv_us, events[-1].recv_us  # the vehicle's telemetry
    # a ground station logging on after the vehicle went quiet: its HEARTBEATs are no telemetry
    gcs = apm.MAVLink(None, srcSystem=255, srcComponent=190)
    recs = list(iter_tlog_packets(root / "telemetry.tlog"))
    recs.append((last + 55_000_000, bytes(gcs.heartbeat_encode(apm.MAV_TYPE_GCS, apm.MAV_AUTOPILOT_INVALID,
                                                               0, 0, 0).pack(gcs))))
    write_tlog(root / "telemetry.tlog", recs)
    rows = ["frame,t_us"] + [f"{k},{last + 50_000_000 + 100_000 * k}" for k in range(N)]
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    assert _err(root) == (
        f"frames.csv times {last + 50_000_000}..{last + 50_000_000 + 100_000 * (N - 1)} lie wholly "
        f"outside the vehicle's telemetry.tlog times {first}..{last}: every frame is 50.0 s or more "
        f"after its last record, so none has telemetry (a tlog of another session, or cut short? a "
        f"camera clock off the tlog's: --time-offset-s S adds S to the frame times)")
    rows_before = ["frame,t_us"] + [f"{k},{T0 - 50_200_000 - 100_000 * (N - k)}" for k in range(N)]
    (root / "frames.csv").write_text("\n".join(rows_before) + "\n")
    assert "every frame is 50.1 s or more before its first record" in _err(root)
    # one frame inside is a partial overlap, replayed (the frames outside say stale per frame)
    rows[1] = f"0,{last}"
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    assert load_recording(root).frame_count == N


# --------------------------------------------------------------------------------------------
# whose telemetry: the vehicle's own other components


def test_a_gimbal_of_the_vehicle_is_ignored_and_said(tmp_path):
    root = make_recording(tmp_path / "r")
    ap = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    gimbal = apm.MAVLink(None, srcSystem=1, srcComponent=154)
    recs = list(iter_tlog_packets(root / "telemetry.tlog"))
    recs.append((T0 - 150_000, bytes(ap.heartbeat_encode(2, 3, 0, 0, 0).pack(ap))))
    recs.append((T0 - 150_000, bytes(gimbal.heartbeat_encode(apm.MAV_TYPE_GIMBAL, 8, 0, 0, 0).pack(gimbal))))
    for i in range(15):
        t = T0 - 200_000 + 100_000 * i - 1  # just before the autopilot's, same time_boot_ms
        recs.append((t, bytes(gimbal.attitude_encode(100 * i, 0, 0, 0.3, 0, 0, 0).pack(gimbal))))
    write_tlog(root / "telemetry.tlog", sorted(recs, key=lambda r: r[0]))
    tlog = load_recording(root).telemetry
    assert [e.yaw_rad for e in tlog.events if isinstance(e, AttitudeSample)] == pytest.approx([0.1] * 15)
    assert vehicle_system_note(tlog) == (
        "note: telemetry.tlog: used system 1 component 1 (an autopilot by its HEARTBEAT, as live) "
        "and ignored the telemetry of its other components: 15 messages of component 154 (GIMBAL)")
    _second_vehicle(root)  # and a second vehicle too: one note says both
    note = vehicle_system_note(load_recording(root, system_id=1).telemetry, asked=True)
    assert note.startswith("note: telemetry.tlog holds the attitude/position of 2 systems: used system 1 "
                           "(30 messages, --system-id), not 2 (50); --system-id N picks the vehicle; "
                           "used system 1 component 1 ("), note


def test_a_tied_vote_is_said_as_a_tie(tmp_path):
    root = make_recording(tmp_path / "r")
    mav = apm.MAVLink(None, srcSystem=2, srcComponent=1)
    recs = list(iter_tlog_packets(root / "telemetry.tlog"))
    for i in range(15):  # as many attitude/position messages as system 1, each heard just after
        t = T0 - 200_000 + 100_000 * i + 1
        recs.append((t, bytes(mav.attitude_encode(100 * i, 0, 0, 2.0, 0, 0, 0).pack(mav))))
        recs.append((t + 10, bytes(mav.global_position_int_encode(
            100 * i, 473_987_420, 85_455_940, 500_000, 12_000, 0, 0, 0, 0).pack(mav))))
    write_tlog(root / "telemetry.tlog", sorted(recs, key=lambda r: r[0]))
    tlog = load_recording(root).telemetry
    assert vehicle_system_note(tlog) == (
        "note: telemetry.tlog holds the attitude/position of 2 systems: used system 1 (30 messages, "
        "as many as 2: a tie, the first heard), not 2 (30); a tie cannot tell the vehicle: "
        "--system-id N picks it")


def test_a_tlog_on_an_unset_clock_is_named(tmp_path):
    root = make_recording(tmp_path / "r")
    recs = [(t - T0 + 1_000_000_000, pkt) for t, pkt in iter_tlog_packets(root / "telemetry.tlog")]
    write_tlog(root / "telemetry.tlog", recs)
    msg = _err(root)
    assert "receive times before 2000 (the first at 1970-01-01 00:16:39 UTC, 999 s after 1970): " \
           "the recorder's clock was not set" in msg and "raw MAVLink" not in msg, msg
