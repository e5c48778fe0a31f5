"""Synthetic flights: the written layout parses, and the ground truth is exact.

Every test here runs on the bundled CC0 imagery (no ../shared needed) except the log scenario.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from onboard.errors import UserError
from onboard.sim import SimConfig, generate
from onboard.sim import cli as sim_cli

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
LOG = SHARED / "data" / "flights" / "arducopter-log171.bin"


# ------------------------------------------------------------------------------------ helpers


def read_tlog(path: Path) -> list[tuple[int, object]]:
    """(recv_us, message) for each packet: 8-byte big-endian time, then one MAVLink 2 packet."""
    data = path.read_bytes()
    mav = mavlink2.MAVLink(None)
    out, i = [], 0
    while i < len(data):
        (recv_us,) = struct.unpack(">Q", data[i:i + 8])
        i += 8
        assert data[i] == 0xFD, f"no MAVLink 2 magic at byte {i}"
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append((recv_us, mav.decode(bytearray(data[i:i + n]))))
        i += n
    return out


def read_frames(folder: Path) -> list[np.ndarray]:
    if (folder / "frames").is_dir():
        return [cv2.imread(str(p)) for p in sorted((folder / "frames").glob("*.png"))]
    cap = cv2.VideoCapture(str(folder / "video.avi"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def boxes_by_frame(folder: Path) -> dict[tuple[int, int], tuple[float, float, float, float, int]]:
    header, rows = read_csv(folder / "gt" / "boxes.csv")
    assert header == ["frame", "id", "x", "y", "w", "h", "visible"]
    return {(int(r[0]), int(r[1])): (float(r[2]), float(r[3]), float(r[4]), float(r[5]), int(r[6]))
            for r in rows}


def ego_rows(folder: Path) -> dict[int, np.ndarray]:
    header, rows = read_csv(folder / "gt" / "ego.csv")
    assert header == ["frame"] + [f"h{i}" for i in range(9)]
    return {int(r[0]): np.array([float(v) for v in r[1:]]).reshape(3, 3) for r in rows}


@pytest.fixture(scope="module")
def flights(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("sim")
    specs = {
        "hover-yaw": SimConfig(scenario="hover-yaw", seconds=4.0, seed=5),
        "transit": SimConfig(scenario="transit", seconds=2.0, seed=2),
        "hover0": SimConfig(scenario="hover", seconds=1.0, seed=9, mount_yaw_deg=0.0, png=True),
        "hover180": SimConfig(scenario="hover", seconds=1.0, seed=9, mount_yaw_deg=180.0, png=True),
        "climb512": SimConfig(scenario="climb", rig="512x512", seconds=2.0, seed=4, gps_only=True,
                              brightness_change=0.2),
    }
    for name, cfg in specs.items():
        generate(base / name, cfg)
    return {name: base / name for name in specs}


# ------------------------------------------------------------------------------------ layout


@pytest.mark.parametrize("name", ["hover-yaw", "hover0", "climb512"])
def test_layout_parses(flights, name):
    folder = flights[name]
    meta = json.loads((folder / "gt" / "meta.json").read_text())
    header, rows = read_csv(folder / "frames.csv")
    assert header == ["frame", "t_us"]
    idx = [int(r[0]) for r in rows]
    t_us = np.array([int(r[1]) for r in rows])
    assert idx == list(range(len(rows)))
    assert np.all(np.diff(t_us) > 0)
    fps = meta["rig"]["fps"]
    assert np.allclose(np.diff(t_us), 1e6 / fps, atol=2000)  # capture jitter well under a period
    assert t_us[0] > 1.7e15  # companion Unix microseconds
    frames = read_frames(folder)
    assert len(frames) == len(rows)
    assert frames[0].shape == (meta["rig"]["height"], meta["rig"]["width"], 3)
    cam = (folder / "camera.toml").read_text()
    for key in ("width", "height", "focal_length_mm", "sensor_width_mm", "sensor_height_mm",
                "mount_yaw_deg", "fps"):
        assert f"\n{key} = " in cam
    labels = np.load(folder / "gt" / "masks.npz")["labels"]
    assert labels.shape == (len(rows), frames[0].shape[0], frames[0].shape[1])
    assert labels.dtype == np.uint8
    assert len(ego_rows(folder)) == len(rows)


def test_video_is_lossless_and_noisy(tmp_path):
    """FFV1 video decodes to exactly the PNG frames of the same flight; camera noise is present."""
    cfg = dict(scenario="transit", seconds=0.4, seed=3)
    generate(tmp_path / "v", SimConfig(**cfg))
    generate(tmp_path / "p", SimConfig(**cfg, png=True))
    video, png = read_frames(tmp_path / "v"), read_frames(tmp_path / "p")
    assert len(video) == len(png) == 6
    assert all(np.array_equal(x, y) for x, y in zip(video, png))
    # Noise: the high-pass residual of a frame is a couple of grey levels (configured σ = 2).
    g = video[0].astype(np.float32)
    resid = g - cv2.GaussianBlur(g, (0, 0), 1.0)
    assert 0.8 < float(np.median(np.abs(resid))) < 6.0


def test_tlog_rates_clock_and_content(flights):
    folder = flights["hover-yaw"]
    meta = json.loads((folder / "gt" / "meta.json").read_text())
    packets = read_tlog(folder / "telemetry.tlog")
    recv = np.array([r for r, _ in packets])
    assert np.all(np.diff(recv) > 0)
    span_s = (recv[-1] - recv[0]) / 1e6
    counts: dict[str, int] = {}
    for _, m in packets:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    rates = {k: v / span_s for k, v in counts.items()}
    assert 90 < rates["ATTITUDE"] < 110
    assert 4.0 < rates["GPS_RAW_INT"] < 6.0
    assert 9.0 < rates["GLOBAL_POSITION_INT"] < 11.0
    assert 4.0 < rates["VFR_HUD"] < 6.0
    assert 0.6 < rates["SYSTEM_TIME"] < 1.4
    assert counts["HOME_POSITION"] == 1

    clock = meta["clock"]

    def companion_of_boot_us(boot_us):
        return clock["t0_unix_us"] + (boot_us - clock["boot_us_at_t0"]) / (1 + clock["drift_ppm"] * 1e-6)

    # Latency: receive time after the sample instant, by a few milliseconds (GPS ~40 ms later).
    att = [(r, m) for r, m in packets if m.get_type() == "ATTITUDE"]
    lat_ms = np.array([(r - companion_of_boot_us(m.time_boot_ms * 1000)) / 1e3 for r, m in att])
    assert lat_ms.min() >= 0.0 and 2.0 < np.median(lat_ms) < 10.0 and lat_ms.max() < 30.0
    gps = [(r, m) for r, m in packets if m.get_type() == "GPS_RAW_INT"]
    gps_lat_ms = np.array([(r - companion_of_boot_us(m.time_usec)) / 1e3 for r, m in gps])
    assert 35.0 < np.median(gps_lat_ms) < 60.0
    # The boot clock is far behind the companion clock (offset in meta is the truth).
    assert abs(clock["offset_us_at_t0"] - (clock["t0_unix_us"] - clock["boot_us_at_t0"])) == 0
    st = [m for _, m in packets if m.get_type() == "SYSTEM_TIME"]
    for m in st:
        assert abs(m.time_unix_usec - companion_of_boot_us(m.time_boot_ms * 1000)) < 5000

    # Content: attitude near each frame equals the true pose within noise + 5 ms of motion.
    poses = meta["frames"]
    att_t = np.array([companion_of_boot_us(m.time_boot_ms * 1000) for _, m in att])
    for p in poses[::5]:
        j = int(np.argmin(np.abs(att_t - p["t_us"])))
        m = att[j][1]
        assert abs(math.degrees(m.roll - p["roll_rad"])) < 1.5
        assert abs(math.degrees(m.pitch - p["pitch_rad"])) < 1.5
        d_yaw = (m.yaw - p["yaw_rad"] + math.pi) % (2 * math.pi) - math.pi
        assert abs(math.degrees(d_yaw)) < 3.0
    # Fused relative altitude within decimetres of the true height.
    gpi = [m for _, m in packets if m.get_type() == "GLOBAL_POSITION_INT"]
    true_h = np.mean([p["height_m"] for p in poses])
    assert abs(np.mean([m.relative_alt for m in gpi]) / 1000 - true_h) < 0.5


def test_gps_only_omits_fused_position(flights):
    types = {m.get_type() for _, m in read_tlog(flights["climb512"] / "telemetry.tlog")}
    assert "GLOBAL_POSITION_INT" not in types
    assert {"GPS_RAW_INT", "VFR_HUD", "HOME_POSITION", "ATTITUDE", "SYSTEM_TIME"} <= types


# ------------------------------------------------------------------------------------ ground truth


@pytest.mark.parametrize("name", ["hover-yaw", "transit", "climb512", "hover180"])
def test_boxes_match_masks(flights, name):
    folder = flights[name]
    labels = np.load(folder / "gt" / "masks.npz")["labels"]
    boxes = boxes_by_frame(folder)
    n_checked = 0
    for (k, oid), (x, y, w, h, visible) in boxes.items():
        ys, xs = np.nonzero(labels[k] == oid + 1)
        assert visible == int(xs.size > 0)
        if not visible:
            continue
        # A pixel is painted when its centre lies inside the footprint, so the painted centres lie
        # inside the box and reach close to each of its sides (within a pixel, plus a little at the
        # footprint's pointed ends, where the row nearest the tip may hold no pixel centre).
        mx0, mx1, my0, my1 = xs.min(), xs.max(), ys.min(), ys.max()
        assert mx0 >= x - 1e-6 and my0 >= y - 1e-6
        assert mx1 <= x + w + 1e-6 and my1 <= y + h + 1e-6
        if oid == 0:  # the target is painted last, so never occluded: its mask fills its box
            assert max(mx0 - x, my0 - y, x + w - mx1, y + h - my1) < 1.5
            if x > 0 and y > 0 and x + w < labels.shape[2] - 1 and y + h < labels.shape[1] - 1:
                # Wholly inside: an ellipse fills pi/4 of its box upright, ~0.7 of it at 45°.
                assert 0.6 < xs.size / (w * h) < 0.85
            n_checked += 1
    assert n_checked > 0
    # A person from 12 m through the 752x480 rig's 3.5 mm lens is about 25x15 px.
    if name == "hover-yaw":
        sizes = np.array([(b[2], b[3]) for (k, i), b in boxes.items() if i == 0 and b[4]])
        assert 20 < np.max(sizes) < 34 and 11 < np.min(sizes) < 20


def _align_error(prev: np.ndarray, cur: np.ndarray, prev_from_cur: np.ndarray, exclude: np.ndarray):
    """Mean |prev − warp(cur)| over the overlap, with and without the ego-motion."""
    h, w = prev.shape[:2]
    g_prev, g_cur = (cv2.cvtColor(i, cv2.COLOR_BGR2GRAY).astype(np.float32) for i in (prev, cur))
    # WARP_INVERSE_MAP: dst(p) = src(M·p) with M = cur_from_prev, i.e. cur seen in prev's pixels.
    m = np.linalg.inv(prev_from_cur)
    warped = cv2.warpPerspective(g_cur, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    valid = cv2.warpPerspective(np.ones((h, w), np.uint8), m, (w, h),
                                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
    valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    valid &= ~exclude
    return float(np.mean(np.abs(g_prev - warped)[valid])), float(np.mean(np.abs(g_prev - g_cur)[valid]))


@pytest.mark.parametrize("name", ["hover-yaw", "transit", "climb512", "hover180"])
def test_gt_ego_aligns_consecutive_frames(flights, name):
    folder = flights[name]
    frames = read_frames(folder)
    ego = ego_rows(folder)
    labels = np.load(folder / "gt" / "masks.npz")["labels"]
    assert np.allclose(ego[0], np.eye(3))
    kernel = np.ones((9, 9), np.uint8)
    ratios = []
    for k in range(1, len(frames), max(1, len(frames) // 6)):
        movers = cv2.dilate(((labels[k - 1] > 0) | (labels[k] > 0)).astype(np.uint8), kernel) > 0
        err, err_identity = _align_error(frames[k - 1], frames[k], ego[k], movers)
        # Two frames' noise (σ 2 each) and linear resampling: ~2.5 grey levels on average.
        assert err < 4.0, f"frame {k}: aligned error {err:.2f}"
        ratios.append(err / err_identity)
    if name in ("hover-yaw", "transit"):  # the ground moves a lot there: ego-motion removes most of it
        assert np.median(ratios) < 0.5


def test_ninety_degrees_of_yaw_swap_the_target_box_aspect(flights):
    """Shoulders across the image -> wide box; shoulders along it -> tall box (24x14 <-> 14x24)."""
    folder = flights["hover-yaw"]
    meta = json.loads((folder / "gt" / "meta.json").read_text())
    boxes = boxes_by_frame(folder)
    mount = math.radians(meta["rig"]["mount_yaw_deg"])
    target = next(o for o in meta["objects"] if o["id"] == 0)
    wide, tall = [], []
    for k, p in enumerate(meta["frames"]):
        x, y, w, h, visible = boxes[(k, 0)]
        if not visible:
            continue
        heading = target["track"][k][2]
        # Angle of the shoulder axis from image-up (ground headings minus the image-up heading).
        rel = heading + math.pi / 2 - p["yaw_rad"] - mount
        if abs(math.sin(rel)) > 0.95:
            wide.append(w / h)
        elif abs(math.cos(rel)) > 0.95:
            tall.append(h / w)
    assert wide and tall, "the yaw swings should show the target both ways"
    assert min(wide) > 1.3 and min(tall) > 1.3


def test_mount_180_is_the_same_flight_turned_half_round(flights):
    a, b = flights["hover0"], flights["hover180"]
    fa, fb = read_frames(a), read_frames(b)
    h, w = fa[0].shape[:2]
    for x, y in zip(fa, fb):
        # Principal point at the image centre: a half turn is a flip of both axes (noise differs).
        diff = np.abs(x.astype(np.float32) - np.flip(y, axis=(0, 1)).astype(np.float32))
        assert float(np.median(diff)) < 4.0
    ba, bb = boxes_by_frame(a), boxes_by_frame(b)
    for key, (x, y, bw, bh, vis) in ba.items():
        if vis and x > 0 and y > 0 and x + bw < w - 1 and y + bh < h - 1:
            x2, y2, bw2, bh2, vis2 = bb[key]
            assert vis2 == 1
            assert abs((w - 1 - x - bw) - x2) < 0.01 and abs((h - 1 - y - bh) - y2) < 0.01
            assert abs(bw - bw2) < 0.01 and abs(bh - bh2) < 0.01
    assert "mount_yaw_deg = 180.0" in (b / "camera.toml").read_text()


def test_deterministic_for_a_seed(tmp_path):
    cfg = SimConfig(scenario="hover-yaw", seconds=0.5, seed=11, png=True)
    generate(tmp_path / "a", cfg)
    generate(tmp_path / "b", cfg)
    generate(tmp_path / "c", SimConfig(scenario="hover-yaw", seconds=0.5, seed=12, png=True))
    for rel in ("telemetry.tlog", "frames.csv", "gt/boxes.csv", "gt/ego.csv", "frames/000003.png"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    assert (tmp_path / "a" / "telemetry.tlog").read_bytes() != (tmp_path / "c" / "telemetry.tlog").read_bytes()
    la = np.load(tmp_path / "a" / "gt" / "masks.npz")["labels"]
    lb = np.load(tmp_path / "b" / "gt" / "masks.npz")["labels"]
    assert np.array_equal(la, lb)


def test_brightness_change_brightens_the_scene(flights):
    frames = read_frames(flights["climb512"])
    # 20 % gain over the flight; the climb (+10–20 % height) barely changes the mean colour.
    ratio = frames[-1].mean() / frames[0].mean()
    assert 1.12 < ratio < 1.28


def test_dressed_alike_distractor(flights):
    meta = json.loads((flights["hover-yaw"] / "gt" / "meta.json").read_text())
    objs = {o["id"]: o for o in meta["objects"]}
    assert objs[1]["shirt_bgr"] == objs[0]["shirt_bgr"] and objs[1]["hair_bgr"] == objs[0]["hair_bgr"]
    speeds = []
    for o in objs.values():
        tr = np.array(o["track"])
        speeds.append(np.hypot(*np.diff(tr[:, :2], axis=0).T).max() * meta["rig"]["fps"])
    assert max(speeds) < 2.5 * 1.2  # <= 2.5 m/s (frame jitter tolerance)


# ------------------------------------------------------------------------------------ real log, CLI


def test_log_scenario(tmp_path):
    if not LOG.is_file():
        pytest.skip(f"real ArduCopter log not present at {LOG} (../shared/data is not in this checkout)")
    generate(tmp_path / "log", SimConfig(scenario="log", seconds=1.0, seed=1))
    meta = json.loads((tmp_path / "log" / "gt" / "meta.json").read_text())
    heights = np.array([p["height_m"] for p in meta["frames"]])
    assert abs(heights.mean() - 12.0) < 0.5
    moved = np.hypot(meta["frames"][-1]["north_m"] - meta["frames"][0]["north_m"],
                     meta["frames"][-1]["east_m"] - meta["frames"][0]["east_m"])
    assert 0.0 < moved < 15.0  # a real vehicle, at most ~11 m/s in this log
    assert meta["log"]["home_lat_deg"] == pytest.approx(-35.36, abs=0.01)


def _parser():
    p = argparse.ArgumentParser(prog="onboard")
    sim_cli.add_parser(p.add_subparsers(dest="cmd", required=True))
    return p


def test_cli_writes_a_flight_and_refuses_bad_input(tmp_path, capsys):
    args = _parser().parse_args(["sim", str(tmp_path / "f"), "--scenario", "hover", "--seconds", "0.5",
                                 "--rig", "512x512", "--mount-yaw-deg", "180", "--png"])
    assert args.func(args) == 0
    line, nxt = capsys.readouterr().out.strip().split("\n")  # the summary, then what to run next
    assert line.startswith("sim hover 512x512: 4 frames")
    assert nxt.startswith(f"next: `onboard replay {tmp_path / 'f'} --roi gt")
    again = _parser().parse_args(["sim", str(tmp_path / "f")])
    with pytest.raises(UserError, match="not empty"):
        again.func(again)
    bad = _parser().parse_args(["sim", str(tmp_path / "g"), "--imagery", str(tmp_path / "none.jpg")])
    with pytest.raises(UserError, match="imagery not found"):
        bad.func(bad)
    neg = _parser().parse_args(["sim", str(tmp_path / "h"), "--seconds", "-1"])
    with pytest.raises(UserError, match="seconds"):
        neg.func(neg)


@pytest.mark.parametrize("start", ["-100", "nan", "inf", "-0.5"])
def test_cli_refuses_a_log_start_that_is_not_seconds_after_take_off(tmp_path, start):
    # -100 and nan were an IndexError from the splines of an empty sample array; -0.5 was a
    # trajectory on the ground before take-off, without a word
    args = _parser().parse_args(["sim", str(tmp_path / "f"), "--scenario", "log", "--seconds", "1",
                                 f"--log-start-s={start}"])
    with pytest.raises(UserError, match=r"^--log-start-s must be a finite number of seconds >= 0 "
                                        r"\(after take-off\), got "):
        args.func(args)
    assert not (tmp_path / "f").exists()


@pytest.mark.parametrize("start, seconds", [("131.4", "1"), ("1e9", "1"), ("0", "200")])
def test_cli_names_the_logs_usable_span_for_a_segment_outside_it(tmp_path, start, seconds):
    if not LOG.is_file():
        pytest.skip(f"real ArduCopter log not present at {LOG} (../shared/data is not in this checkout)")
    args = _parser().parse_args(["sim", str(tmp_path / "f"), "--scenario", "log", "--rig", "320x256",
                                 "--seconds", seconds, "--log-start-s", start, "--log", str(LOG)])
    with pytest.raises(UserError) as ei:
        args.func(args)
    # log171: take-off, then ACRO 134.4 s later; 2 s of telemetry either side of the frames
    span = (f"{LOG} is airborne with a GPS fix and attitude from 0.0 to 134.4 s after take-off, "
            f"and the telemetry needs 2 s of that either side of the frames")
    if seconds == "200":
        assert str(ei.value) == f"--seconds 200 is too long a flight for the log: {span}"
    else:
        assert str(ei.value) == (f"--log-start-s must be in [0.0, 131.3] for a 1 s flight: {span}; "
                                 f"got {float(start)}")
    assert not (tmp_path / "f").exists()
    # the bounds it names are accepted
    args = _parser().parse_args(["sim", str(tmp_path / "g"), "--scenario", "log", "--rig", "320x256",
                                 "--seconds", "1", "--log-start-s", "131.3", "--log", str(LOG)])
    assert args.func(args) == 0


FULL = Path("/dev/full")  # every write fails with ENOSPC, as on a full disk: no mount, no root


@pytest.mark.parametrize("name", ["video.avi", "frames.csv", "telemetry.tlog", "camera.toml",
                                  "gt/boxes.csv", "gt/ego.csv", "gt/masks.npz", "gt/meta.json",
                                  "frames/000002.png"])
def test_a_disk_that_fills_mid_flight_leaves_no_half_flight(tmp_path, name):
    # it was an OSError traceback (frames.csv, after a video cut short without a word) and a
    # folder that looked like a flight; an early PNG left empty was not noticed at all
    if not FULL.exists():
        pytest.skip("no /dev/full on this machine")
    out = tmp_path / "flight"
    (out / Path(name).parent).mkdir(parents=True, exist_ok=True)
    (out / name).symlink_to(FULL)
    (tmp_path / "mine.txt").write_text("not the sim's")
    png = name.startswith("frames/")
    with pytest.raises(UserError, match=rf"^cannot write the flight to {out}: "
                                        rf"(No space left on device|video.avi is cut short \(is the "
                                        rf"disk full\?\)); what was written of it is removed$"):
        generate(out, SimConfig(scenario="hover", rig="320x256", seconds=0.5, png=png))
    assert list(out.iterdir()) == []  # the folder was there before: it stays, empty
    assert (tmp_path / "mine.txt").read_text() == "not the sim's"


@pytest.mark.parametrize("png, limit_bytes, why", [
    (False, 300_000, r"video.avi is cut short \(is the disk full\?\)"),  # the video: ~1.1 MB
    (True, 100_000, "File too large"),  # a frame's PNG: ~150 kB
])
def test_cli_on_a_file_size_limit_says_so_and_removes_the_folders_it_made(tmp_path, png, limit_bytes, why):
    # RLIMIT_FSIZE (a quota's way to fail, settable without root): a write past it fails, inside
    # OpenCV's video writer (which does not say) or Python's (EFBIG)
    import resource
    import signal
    import subprocess
    import sys

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails instead of killing us
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    out = tmp_path / "a" / "b"
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "sim", str(out), "--scenario", "hover",
                           "--rig", "320x256", "--seconds", "1", *(["--png"] if png else [])],
                          capture_output=True, text=True, timeout=120, preexec_fn=limit)
    assert done.returncode == 2, done.stderr
    err = [line for line in done.stderr.splitlines() if "WARN" not in line]  # FFmpeg's own lines
    assert len(err) == 1 and re.match(rf"onboard: error: cannot write the flight to {out}: .*{why}.*; "
                                      rf"what was written of it is removed$", err[0]), done.stderr
    assert done.stdout == "" and list(tmp_path.iterdir()) == []  # a/ and a/b/ were made for it


def test_cli_overwrite_says_the_previous_flight_is_gone_when_the_new_one_fails(tmp_path, monkeypatch):
    # --overwrite removes the previous flight before writing the new one (its space may be what
    # the new one needs): a failed write must not read as if the old one were still there
    from onboard.sim import flight

    out = tmp_path / "f"
    args = _parser().parse_args(["sim", str(out), "--scenario", "hover", "--seconds", "0.5",
                                 "--rig", "320x256"])
    assert args.func(args) == 0
    (out / "notes.txt").write_text("mine")

    def full(out_dir, config):
        raise UserError(f"cannot write the flight to {out_dir}: No space left on device; what was "
                        f"written of it is removed")

    monkeypatch.setattr(flight, "generate", full)
    again = _parser().parse_args(["sim", str(out), "--scenario", "hover", "--overwrite"])
    with pytest.raises(UserError, match=r"removed \(--overwrite had removed the previous flight\)$"):
        again.func(again)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


# ------------------------------------------------------------------------------------ render


def _checkerboard_texture(m_per_px: float, size_px: int = 1800):
    from onboard.sim.render import GroundTexture

    board = ((np.indices((size_px, size_px)).sum(axis=0) % 2) * 255).astype(np.uint8)
    return GroundTexture(cv2.merge([board] * 3), m_per_px, "checkerboard")


def _nadir(height_m: float, north_m: float = 0.0):
    from onboard.core.types import Pose

    return Pose(t_us=0, north_m=north_m, east_m=0.0, height_m=height_m, roll_rad=0.0,
                pitch_rad=0.0, yaw_rad=0.3)


def test_a_minified_texture_is_low_passed_not_aliased():
    # A 1-px checkerboard seen at ~3 texture pixels per frame pixel: a camera pixel integrates
    # it to grey; bilinear point sampling reads moiré that changes with every sub-pixel move,
    # which a background model takes for motion (the 40 m flights' false alarms)
    from onboard.sim.config import RIGS
    from onboard.sim.render import render_ground, texture_px_per_frame_px

    camera = RIGS["512x512"].camera(0.0)
    texture = _checkerboard_texture(0.01)
    frames = []
    for north_m in (0.0, 0.003):  # a third of a texture pixel apart
        frame, img_from_ground = render_ground(camera, _nadir(16.2, north_m), texture)
        s = texture_px_per_frame_px(img_from_ground @ texture.ground_from_texture, 512, 512)
        assert s == pytest.approx(3.0, rel=0.01)
        frames.append(frame[64:-64, 64:-64].astype(np.float32))
        assert abs(frames[-1].mean() - 127.5) < 1.0 and frames[-1].std() < 2.0
    assert np.abs(frames[1] - frames[0]).mean() < 2.0
    # the unfiltered warp of the same pose, to show the test can fail
    raw = cv2.warpPerspective(texture.image_bgr, img_from_ground @ texture.ground_from_texture,
                              (512, 512), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    assert raw[64:-64, 64:-64].std() > 30.0


def test_a_magnified_texture_renders_as_a_plain_bilinear_warp():
    # a frame pixel smaller than a texture pixel (every default flight): no prefilter at all
    from onboard.sim.config import RIGS
    from onboard.sim.render import prefilter_sigma_px, render_ground

    camera = RIGS["512x512"].camera(0.0)
    texture = _checkerboard_texture(0.05, 600)
    frame, img_from_ground = render_ground(camera, _nadir(12.0), texture)
    plain = cv2.warpPerspective(texture.image_bgr, img_from_ground @ texture.ground_from_texture,
                                (512, 512), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    assert np.array_equal(frame, plain)
    assert prefilter_sigma_px(1.0) == 0.0 and prefilter_sigma_px(3.0) == pytest.approx(2.0**0.5)


def test_the_attitude_rates_are_the_body_rates_a_gyro_measures():
    """ATTITUDE's rollspeed/pitchspeed/yawspeed are body rates (p, q, r), not the Euler angles'
    derivatives: while yawing at ~2 rad/s with a few degrees of tilt the two differ by up to
    0.11 rad/s, which the attitude fit along the rates would integrate into the frame's turn."""
    from scipy.spatial.transform import Rotation

    from onboard.sim.trajectory import RATE_HZ, scripted

    traj = scripted("hover-yaw", 6.0, 12.0, np.random.default_rng(3))
    ts = np.linspace(0.5, 5.5, 200)
    s = traj.at(ts)
    d = 1.0 / RATE_HZ  # the span of the simulator's own differences
    a, b = traj.at(ts - d), traj.at(ts + d)
    rot = lambda x: Rotation.from_euler("ZYX", np.stack([x["yaw_rad"], x["pitch_rad"], x["roll_rad"]], axis=1))
    body = (rot(a).inv() * rot(b)).as_rotvec() / (2 * d)
    got = np.stack([s["roll_rate_rad_s"], s["pitch_rate_rad_s"], s["yaw_rate_rad_s"]], axis=1)
    assert np.abs(body[:, 2]).max() > 1.0  # a real yaw sweep
    np.testing.assert_allclose(got, body, atol=2e-3)


def test_the_labels_are_written_a_frame_at_a_time_as_savez_compressed_writes_them(tmp_path):
    # the frames×H×W array was held to the end of the flight (+0.35 MB a frame at 752×480)
    import tracemalloc

    from onboard.segmentation_eval import open_labels
    from onboard.sim.flight import LabelsWriter

    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 3, (240, 320), np.uint8) for _ in range(4)]
    (tmp_path / "gt").mkdir()
    tracemalloc.start()
    try:
        with LabelsWriter(tmp_path / "gt" / "masks.npz", (100, 240, 320)) as masks:
            for k in range(100):
                masks.write(frames[k % 4])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100 * 240 * 320 / 10, peak  # 7.7 MB of labels
    with np.load(tmp_path / "gt" / "masks.npz") as data:
        assert data.files == ["labels"]
        assert np.array_equal(data["labels"], np.stack([frames[k % 4] for k in range(100)]))
    with open_labels(tmp_path) as labels:
        assert np.array_equal(labels[99], frames[3])
    with pytest.raises(ValueError, match="1 frames of labels written, not 2"):
        with LabelsWriter(tmp_path / "short.npz", (2, 240, 320)) as masks:
            masks.write(frames[0])
    with pytest.raises(ValueError, match="not one more uint8 frame"):
        with LabelsWriter(tmp_path / "wrong.npz", (2, 240, 320)) as masks:
            masks.write(frames[0][:10])


def test_labels_that_cannot_be_written_leave_no_flight(tmp_path, monkeypatch):
    """A full disk under gt/masks.npz, far into the flight (it is written as the frames come):
    one UserError, no half flight, and no file left open (pytest fails on one)."""
    import errno
    import os

    from onboard.sim import flight as sim_flight

    real_write = sim_flight.LabelsWriter.write

    def filling(self, frame_labels):
        if self.written == 5:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_write(self, frame_labels)

    monkeypatch.setattr(sim_flight.LabelsWriter, "write", filling)
    out = tmp_path / "f"
    with pytest.raises(UserError, match=f"cannot write the flight to {out}: No space left on device"):
        generate(out, SimConfig(scenario="hover", seconds=1.0, seed=1, rig="320x256", n_distractors=0))
    assert not out.exists()
