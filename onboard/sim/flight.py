"""`generate`: write one synthetic flight in the external-recording layout plus exact ground truth.

Theory of operation
-------------------
Truth first, then observations of it.  A trajectory (scripted or a real log segment) gives the true
pose at any instant; pedestrians walk on the ground; each frame is the ground texture warped by the
true pose at the frame's capture time (:mod:`.render`), the pedestrians painted on top
(:mod:`.walkers`), then camera gain and noise.  Telemetry observes the same trajectory with its own
rates, errors and clocks (:mod:`.telemetry`).  Ground truth is written from the truth itself:

* ``gt/ego.csv`` — ``prev_from_cur`` between the TRUE poses (``attitude`` mode, exact for this flat
  world), row 0 the identity;
* ``gt/boxes.csv`` — per frame and object the axis-aligned box of the projected footprint
  (id 0 = target, clipped to the image), ``visible`` 1 when at least one pixel is drawn;
* ``gt/masks.npz`` — ``labels`` frames×H×W uint8, label = id + 1 (0 background), exactly the
  pixels painted for that object (later-painted objects occlude; the target is painted last);
* ``gt/meta.json`` — config, rig, imagery, clocks, home and the true per-frame poses (yaw unwrapped,
  radians) and walks.

Random streams are split per subsystem (trajectory, walkers, camera noise, telemetry, clocks), so
e.g. ``gps_only`` changes the telemetry but not the images.
"""

from __future__ import annotations

import contextlib
import csv
import json
import shutil
import struct
from dataclasses import asdict
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from onboard.core.geometry import prev_from_cur
from onboard.errors import UserError

from .config import DEFAULT_IMAGERY, DEFAULT_LOG, RIGS, SimConfig, SimSummary, frame_count
from .render import load_texture, render_ground
from .telemetry import Clock, Home, TelemetryErrors, build_packets, write_tlog
from .trajectory import from_dataflash, scripted
from .walkers import draw_walker, simulate_walkers

NOMINAL_HOME = Home(41.0, -81.5, 300.0)  # a nominal take-off point (the imagery is not geo-referenced)
T0_UNIX_US = 1_760_000_000_000_000
TELEMETRY_LEAD_S = 1.5  # telemetry starts this long before the first frame …
TELEMETRY_TAIL_S = 0.5  # … and ends this long after the last
#: what a flight written by `generate` consists of, in its folder (`remove_flight` removes them)
FLIGHT_FILES = ("video.avi", "frames.csv", "telemetry.tlog", "camera.toml", "frames", "gt")


def remove_flight(out_dir: Path) -> None:
    """Delete only what a `generate` writes (never the user's other files in the folder)."""
    for name in FLIGHT_FILES:
        path = Path(out_dir) / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


@contextlib.contextmanager
def _whole_flight_or_none(out_dir: Path) -> Iterator[None]:
    """Remove what the body wrote of a flight when it fails: a full disk (ENOSPC is raised by a
    write or a close, far into the flight), a video OpenCV could not finish, Ctrl-C.

    What was left looked like a flight (video, frames.csv, an empty telemetry.tlog) and a replay
    of it failed later, or worse, read a shorter one.  The folders made for it go too; an OSError
    becomes a UserError naming the folder (and the file, where the error says which).
    """
    made = [p for p in (out_dir, *out_dir.parents) if not p.exists()]  # deepest first
    try:
        yield
    except BaseException as exc:
        try:
            remove_flight(out_dir)
            for folder in made:
                folder.rmdir()  # not empty (the user's own files since): OSError, left as it is
        except OSError:
            pass
        if isinstance(exc, OSError):
            what = f"{exc.filename}: " if exc.filename else ""
            raise UserError(f"cannot write the flight to {out_dir}: {what}{exc.strerror or exc}; "
                            f"what was written of it is removed") from None
        raise


def _video_is_whole(path: Path) -> bool:
    """Whether an AVI's RIFF chunks (one, or AVI + AVIX ones past 1 GB) add up to the file.

    OpenCV's VideoWriter does not report a failed write: on a full disk it left a cut video whose
    header still said 0xFFFFFFFF bytes, and `release()` returned as after a good one."""
    size = path.stat().st_size
    at = 0
    with open(path, "rb") as f:
        while at + 8 <= size:
            f.seek(at)
            tag, n = struct.unpack("<4sI", f.read(8))
            if tag != b"RIFF":
                return False
            at += 8 + n + (n & 1)
    return at == size and size > 0


class LabelsWriter:
    """gt/masks.npz written a frame at a time: the file `np.savez_compressed(path, labels=labels)`
    writes (a deflated ``labels.npy`` in a zip), without the frames×H×W array in memory, which
    grew by H×W bytes a frame (+0.35 MB at 752×480, ~3 GB for a 10-minute flight)."""

    def __init__(self, path: Path, shape: tuple[int, int, int]) -> None:
        import zipfile

        self.shape, self.written = shape, 0
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True)
        try:
            self._member = self._zip.open("labels.npy", "w", force_zip64=True)
            np.lib.format.write_array_header_1_0(
                self._member, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.uint8)),
                               "fortran_order": False, "shape": shape})
        except BaseException:
            self._let_go()
            raise

    def write(self, frame_labels: np.ndarray) -> None:
        if self.written >= self.shape[0] or frame_labels.shape != self.shape[1:] or frame_labels.dtype != np.uint8:
            raise ValueError(f"labels of frame {self.written}: {frame_labels.shape} {frame_labels.dtype}, "
                             f"not one more uint8 frame of {self.shape}")
        self._member.write(np.ascontiguousarray(frame_labels).tobytes())
        self.written += 1

    def __enter__(self) -> "LabelsWriter":
        return self

    def __exit__(self, kind, exc, tb) -> None:
        try:
            self._member.close()
            self._zip.close()
        except BaseException:
            self._let_go()
            raise
        if kind is None and self.written != self.shape[0]:
            raise ValueError(f"{self.written} frames of labels written, not {self.shape[0]}")

    def _let_go(self) -> None:
        """Close the file whatever state the archive is in (a write failed: the flight is
        removed, `_whole_flight_or_none`); the archive's own close then does nothing."""
        fp, self._zip.fp = self._zip.fp, None
        if fp is not None:
            fp.close()


def generate(out_dir: Path, config: SimConfig) -> SimSummary:
    """Write the flight to `out_dir` (created; our files in it are overwritten).

    A write that fails (a full disk) leaves no flight there, not half of one: UserError."""
    out_dir = Path(out_dir)
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(config.seed).spawn(6)]
    rng_traj, rng_walk, rng_noise, rng_tel, rng_clock, rng_frames = streams
    rig = RIGS[config.rig]
    camera = rig.camera(config.mount_yaw_deg)

    log_seg = None
    if config.scenario == "log":
        log_path = Path(config.log_path) if config.log_path is not None else DEFAULT_LOG
        if not log_path.is_file():
            raise ValueError(f"log scenario needs the ArduCopter log, not found: {log_path}")
        traj, log_seg = from_dataflash(log_path, config.log_start_s, config.seconds, config.height_m)
        home = Home(log_seg.home_lat_deg, log_seg.home_lon_deg, log_seg.home_alt_m)
    else:
        traj = scripted(config.scenario, config.seconds, config.height_m, rng_traj)
        home = NOMINAL_HOME

    imagery = Path(config.imagery) if config.imagery is not None else DEFAULT_IMAGERY
    texture = load_texture(imagery, config.texture_m_per_px)

    clock = Clock(
        t0_unix_us=T0_UNIX_US + int(rng_clock.integers(0, 86_400_000_000)),
        boot_us_at_t0=int(rng_clock.integers(60_000_000, 600_000_000)),
        drift_ppm=config.clock_drift_ppm,
    )
    n_frames = frame_count(config.seconds, rig.fps)
    frame_t_s = np.arange(n_frames) / rig.fps + rng_frames.normal(0.0, 200e-6, n_frames)
    frame_t_s[0] = 0.0
    frame_t_us = [clock.companion_us(float(t)) for t in frame_t_s]

    walkers = simulate_walkers(
        rng_walk, (-TELEMETRY_LEAD_S, config.seconds + 1.0),
        lambda t: (float(np.interp(t, traj.t_s, traj.north_m)), float(np.interp(t, traj.t_s, traj.east_m))),
        config.n_distractors, anchor_t_s=config.seconds / 2.0)

    with _whole_flight_or_none(out_dir):
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "gt").mkdir(exist_ok=True)
        writer = None
        if config.png:
            (out_dir / "frames").mkdir(exist_ok=True)
        else:
            writer = cv2.VideoWriter(str(out_dir / "video.avi"), cv2.VideoWriter_fourcc(*config.video_codec),
                                     rig.fps, (camera.width_px, camera.height_px))
            if not writer.isOpened():
                raise RuntimeError(f"OpenCV cannot open a {config.video_codec} AVI writer")
            if config.video_codec == "MJPG":
                writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)

        with LabelsWriter(out_dir / "gt" / "masks.npz",
                          (n_frames, camera.height_px, camera.width_px)) as masks:
            labels_k = np.zeros((camera.height_px, camera.width_px), dtype=np.uint8)
            poses = []
            box_rows = []
            target_visible = 0
            draw_order = sorted(walkers, key=lambda w: -w.id)  # target (id 0) last: never occluded
            for k in range(n_frames):
                t_s = float(frame_t_s[k])
                pose = traj.pose(t_s, frame_t_us[k])
                poses.append(pose)
                ground, img_from_ground = render_ground(camera, pose, texture)
                img = ground.astype(np.float32)
                labels_k.fill(0)
                drawn = {w.id: draw_walker(img, labels_k, w, t_s, img_from_ground) for w in draw_order}
                masks.write(labels_k)
                for wid in sorted(drawn):
                    d = drawn[wid]
                    visible = int(bool((labels_k == wid + 1).any())) if d.visible else 0
                    box_rows.append((k, wid, *(round(v, 3) for v in d.box), visible))
                    target_visible += int(wid == 0 and visible)
                gain = 1.0 + config.brightness_change * _smoothstep(k / max(n_frames - 1, 1))
                img *= np.float32(gain)
                if config.noise_grey > 0:
                    img += rng_noise.standard_normal(img.shape, dtype=np.float32) * np.float32(config.noise_grey)
                frame = np.clip(np.rint(img), 0, 255).astype(np.uint8)
                if writer is not None:
                    writer.write(frame)
                else:
                    png = out_dir / "frames" / f"{k:06d}.png"
                    # encoded here and written by Python, which raises on a full disk: imwrite's
                    # libpng left a small PNG empty there and still returned True
                    ok, encoded = cv2.imencode(".png", frame)
                    if not ok:
                        raise UserError(f"cannot encode the frame {png}")
                    png.write_bytes(encoded.tobytes())
        if writer is not None:
            writer.release()
            if not _video_is_whole(out_dir / "video.avi"):
                raise UserError(f"cannot write the flight to {out_dir}: video.avi is cut short "
                                f"(is the disk full?); what was written of it is removed")

        with open(out_dir / "frames.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frame", "t_us"])
            w.writerows(enumerate(frame_t_us))

        packets = build_packets(
            traj, clock, home, -TELEMETRY_LEAD_S, config.seconds + TELEMETRY_TAIL_S, rng_tel,
            TelemetryErrors(config.attitude_noise_deg, config.gps_error_m, config.fused_error_m),
            config.gps_only)
        write_tlog(out_dir / "telemetry.tlog", packets)

        (out_dir / "camera.toml").write_text(
            f"# {rig.name} rig of the synthetic flight (onboard sim)\n"
            f"width = {rig.width_px}\nheight = {rig.height_px}\n"
            f"focal_length_mm = {rig.focal_length_mm}\nsensor_width_mm = {rig.sensor_width_mm}\n"
            f"sensor_height_mm = {rig.sensor_height_mm}\nmount_yaw_deg = {float(config.mount_yaw_deg)}\n"
            f"fps = {rig.fps}\n")

        with open(out_dir / "gt" / "boxes.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frame", "id", "x", "y", "w", "h", "visible"])
            w.writerows(box_rows)

        with open(out_dir / "gt" / "ego.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frame"] + [f"h{i}" for i in range(9)])
            w.writerow([0] + [repr(float(v)) for v in np.eye(3).ravel()])
            for k in range(1, n_frames):
                h = prev_from_cur(camera, poses[k - 1], poses[k], "attitude")
                w.writerow([k] + [repr(float(v)) for v in h.ravel()])

        meta = {
            "scenario": config.scenario,
            "rig": {"name": rig.name, "width": rig.width_px, "height": rig.height_px,
                    "focal_length_mm": rig.focal_length_mm, "sensor_width_mm": rig.sensor_width_mm,
                    "sensor_height_mm": rig.sensor_height_mm, "fps": rig.fps,
                    "fx_px": camera.fx_px, "fy_px": camera.fy_px, "cx_px": camera.cx_px, "cy_px": camera.cy_px,
                    "mount_yaw_deg": float(config.mount_yaw_deg)},
            "seed": config.seed,
            "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in _config_dict(config).items()},
            "imagery": {"path": texture.source, "texture_m_per_px": texture.m_per_px,
                        "texture_size_px": [int(texture.image_bgr.shape[1]), int(texture.image_bgr.shape[0])],
                        "placement": "texture centre at NED origin (home), texture-up = north, mirrored beyond"},
            "clock": {"t0_unix_us": clock.t0_unix_us, "boot_us_at_t0": clock.boot_us_at_t0,
                      "drift_ppm": clock.drift_ppm, "offset_us_at_t0": clock.offset_us_at_t0,
                      "relation": "boot_us = boot_us_at_t0 + (t_us - t0_unix_us) * (1 + drift_ppm * 1e-6)",
                      "send_delay_ms": {"GPS_RAW_INT": 40, "ATTITUDE": 1, "other": "1-2"},
                      "link_latency": "3 ms + exponential(mean 1.5 ms), in order at 921600 baud"},
            "home": {"lat_deg": home.lat_deg, "lon_deg": home.lon_deg, "alt_m": home.alt_m},
            "labels": "masks.npz labels: 0 background, id + 1 for object id (id 0 = target, id 1 dressed alike)",
            "frames": [{"frame": k, "t_us": p.t_us, "north_m": p.north_m, "east_m": p.east_m,
                        "height_m": p.height_m, "roll_rad": p.roll_rad, "pitch_rad": p.pitch_rad,
                        "yaw_rad": p.yaw_rad} for k, p in enumerate(poses)],
            "objects": [{"id": w.id, "shoulder_m": w.shoulder_m, "depth_m": w.depth_m,
                         "shirt_bgr": list(w.shirt_bgr), "hair_bgr": list(w.hair_bgr),
                         "track": [[round(v, 4) for v in w.state(float(t))] for t in frame_t_s]}
                        for w in walkers],
            "objects_track_fields": ["north_m", "east_m", "heading_rad (walking direction, cw from north)"],
            "log": None if log_seg is None else asdict(log_seg),
        }
        (out_dir / "gt" / "meta.json").write_text(json.dumps(meta, indent=1))

    return SimSummary(
        out_dir=out_dir, scenario=config.scenario, rig=rig.name, n_frames=n_frames,
        seconds=float(config.seconds), n_packets=len(packets), n_objects=len(walkers),
        target_visible_frames=target_visible, clock_offset_us=clock.offset_us_at_t0,
        imagery=texture.source)


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _config_dict(config: SimConfig) -> dict:
    return {name: getattr(config, name) for name in config.__dataclass_fields__}
