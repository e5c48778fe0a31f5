"""External recordings (DESIGN.md "Contract: external recording"): folder -> camera, frames, telemetry.

Theory of operation
-------------------
``load_recording(folder)`` checks everything that can be checked before the first frame is decoded
and raises :class:`onboard.errors.UserError` naming the problem: missing files, camera.toml keys and
values, frames.csv header / integers / order, the number of frames against the rows of frames.csv
(never silently dropped: the message says how many frames have no time, or how many rows no frame),
an unreadable video, a frame size that disagrees with camera.toml, a tlog that gives no MAVLink message
(empty, garbage, a raw MAVLink stream without the tlog's timestamps), a tlog without attitude or position,
frame times that do not overlap the telemetry at all (usually a unit slip).

``iter_frames(recording)`` then decodes lazily, pairing the k-th image with the k-th row of
frames.csv.  An undecodable frame (a corrupt JPEG in an MJPG stream, an unreadable PNG) does not
end the replay: it is yielded as :class:`CorruptFrame` so the engine can report that frame as
degraded, and a video is read on through any damaged stretch up to its frame count (what
frames.csv's rows were matched against); only past it do 16 failures in a row end it.  A video
that turns out to hold *more* frames than frames.csv (its header lied at load) raises UserError
when the surplus is met.
"""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal

import cv2
import numpy as np

from onboard.config import aspect_problem
from onboard.core.types import AttitudeSample, CameraModel, Frame, PositionSample
from onboard.errors import UserError

from .tlog import TlogContents, mav_type_name, read_tlog

FRAMES_CSV = "frames.csv"
TELEMETRY = "telemetry.tlog"
CAMERA_TOML = "camera.toml"
FRAMES_DIR = "frames"
# Frame times may lie this far outside the telemetry span before we call it a mismatch.
TIME_OVERLAP_SLACK_US = 60_000_000
# Consecutive undecodable frames past the container's frame count (which frames.csv's rows
# match) after which a video is taken to have ended.  Within the count a damaged stretch is read
# through: cut at 16, 20 zeroed MJPG frames lost the 24 good ones after them as "ended early".
_MAX_CONSECUTIVE_FAILURES = 16
# fy/fx of camera.toml's pixel form beyond which it is refused as a slip: a calibration of square
# pixels gives 1 within about 1 %, an anamorphic recording (1440x1080 of a 16:9 view, PAL DV 16:9)
# at most ~1.46; fy = 40 with fx = 400 was accepted.
MAX_PIXEL_ASPECT = 1.5


@dataclass(frozen=True, slots=True)
class CorruptFrame:
    """A frame whose image could not be decoded; `reason` says why (reported as the frame's status)."""

    index: int
    t_us: int
    reason: str


@dataclass(frozen=True, slots=True)
class VideoSource:
    """Where the images come from: one video file or a folder of PNGs."""

    kind: Literal["video", "frames"]
    path: Path
    frame_count: int
    width_px: int
    height_px: int

    def describe(self) -> str:
        what = self.path.name if self.kind == "video" else f"{self.path.name}/NNNNNN.png"
        return f"{what}: {self.frame_count} frames {self.width_px}x{self.height_px}"


@dataclass(frozen=True, slots=True)
class Recording:
    """An opened recording.  `frame_times_us` are the capture times on the telemetry's clock:
    frames.csv's t_us + `time_offset_us` (0 unless the camera's clock was not the tlog's,
    ``onboard replay --time-offset-s``), so everything downstream poses a frame at the time the
    tlog knows it by."""

    folder: Path
    camera: CameraModel
    frame_times_us: tuple[int, ...]
    telemetry: TlogContents
    video: VideoSource
    first_frame: int = 0
    time_offset_us: int = 0

    @property
    def frame_count(self) -> int:
        return len(self.frame_times_us)


# --------------------------------------------------------------------------------------------
# camera.toml

_INT_KEYS = ("width", "height")
_SENSOR_KEYS = ("focal_length_mm", "sensor_width_mm", "sensor_height_mm")
_PIXEL_KEYS = ("fx", "fy")
_OPTIONAL_PIXEL_KEYS = ("cx", "cy")
_REQUIRED = ("width", "height", "mount_yaw_deg", "fps")
_KNOWN = frozenset(_REQUIRED + _SENSOR_KEYS + _PIXEL_KEYS + _OPTIONAL_PIXEL_KEYS)


def _number(where: str, key: str, value: object, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{where}: {key} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise UserError(f"{where}: {key} must be a {'positive' if positive else 'finite'} number, got {value!r}")
    return v


def load_camera_toml(path: Path | str) -> CameraModel:
    """camera.toml -> CameraModel.

    Keys: ``width``, ``height`` (pixels, integers), ``mount_yaw_deg``, ``fps``, and either
    ``focal_length_mm`` + ``sensor_width_mm`` + ``sensor_height_mm`` (thesis eq. 4.3) or ``fx``, ``fy``
    (pixels) with optional ``cx``, ``cy`` (default: the image centre, (W-1)/2, (H-1)/2).  An unknown
    key, a missing one or a wrong value is a UserError naming it.

    TOML is UTF-8: a file in another encoding (Latin-1 "café" in a comment) is a UserError naming
    it, not tomllib's UnicodeDecodeError traceback; a UTF-8 BOM (Windows editors write one) is
    read past, where tomllib called it "Invalid statement (at line 1, column 1)".
    """
    p = Path(path)
    where = p.name
    if not p.is_file():
        raise UserError(f"camera file not found: {p}")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read {p}: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise UserError(f"{where}: not UTF-8 text (TOML is UTF-8): byte 0x{raw[exc.start]:02x} "
                        f"on line {line} ({exc.reason}); save it as UTF-8") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{where}: not valid TOML: {exc}") from exc
    unknown = sorted(set(doc) - _KNOWN)
    if unknown:
        raise UserError(f"{where}: unknown key {', '.join(unknown)} (known: {', '.join(sorted(_KNOWN))})")
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise UserError(f"{where}: missing key {', '.join(missing)}")
    for k in _INT_KEYS:
        v = doc[k]
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise UserError(f"{where}: {k} must be a positive integer (pixels), got {v!r}")
    width, height = int(doc["width"]), int(doc["height"])
    mount = _number(where, "mount_yaw_deg", doc["mount_yaw_deg"], positive=False)
    fps = _number(where, "fps", doc["fps"], positive=True)
    has_sensor = [k for k in _SENSOR_KEYS if k in doc]
    has_pixel = [k for k in _PIXEL_KEYS + _OPTIONAL_PIXEL_KEYS if k in doc]
    if has_sensor and has_pixel:
        raise UserError(
            f"{where}: give either {', '.join(_SENSOR_KEYS)} or fx, fy[, cx, cy], not both"
            f" (found {', '.join(has_sensor + has_pixel)})"
        )
    if has_sensor:
        absent = [k for k in _SENSOR_KEYS if k not in doc]
        if absent:
            raise UserError(f"{where}: missing key {', '.join(absent)}")
        vals = {k: _number(where, k, doc[k], positive=True) for k in _SENSOR_KEYS}
        # as check-config checks [camera]: a 16:9 frame on the 4:3 sensor's full height made fy 33 %
        # smaller than fx, and the replay 7.0 px off (0.39 px right) with every frame "ok"
        why = aspect_problem(width, height, vals["sensor_width_mm"], vals["sensor_height_mm"])
        if why is not None:
            raise UserError(f"{where}: {why}")
        return CameraModel.from_sensor(
            width_px=width, height_px=height, mount_yaw_deg=mount, fps=fps, **vals
        )
    if not has_pixel:
        raise UserError(f"{where}: missing intrinsics: give {', '.join(_SENSOR_KEYS)} or fx, fy")
    absent = [k for k in _PIXEL_KEYS if k not in doc]
    if absent:
        raise UserError(f"{where}: missing key {', '.join(absent)}")
    fx = _number(where, "fx", doc["fx"], positive=True)
    fy = _number(where, "fy", doc["fy"], positive=True)
    cx = _number(where, "cx", doc["cx"], positive=False) if "cx" in doc else (width - 1) / 2.0
    cy = _number(where, "cy", doc["cy"], positive=False) if "cy" in doc else (height - 1) / 2.0
    # the principal point typed x10 (cx = 1595 on a 320-pixel frame) replayed 359 px off: the
    # same bound check-config puts on [camera] cx, cy
    for k, v, size, dim in (("cx", cx, width, "width"), ("cy", cy, height, "height")):
        if not 0 <= v <= size - 1:
            raise UserError(f"{where}: {k} = {v:g} is not a pixel of the image, 0..{size - 1} "
                            f"({dim} {size}); leave it out for the image centre")
    if max(fx / fy, fy / fx) > MAX_PIXEL_ASPECT:
        raise UserError(f"{where}: fx = {fx:g} and fy = {fy:g} differ by a factor of "
                        f"{max(fx / fy, fy / fx):.2f}: square pixels have fx = fy (within ~1 %), a "
                        f"stretched frame at most {MAX_PIXEL_ASPECT:g}; a typo?")
    return CameraModel(
        width_px=width, height_px=height, fx_px=fx, fy_px=fy, cx_px=cx, cy_px=cy,
        mount_yaw_rad=math.radians(mount), fps=fps,
    )


# --------------------------------------------------------------------------------------------
# frames.csv


def _csv_rows(path: Path, text: str) -> list[list[str]]:
    """The rows of a CSV file's `text`; UserError naming the line where a row that is not CSV
    starts.  A stray opening quote takes the rest of the file into one field, and in a long
    file that ended in ``_csv.Error: field larger than field limit (131072)``."""
    reader = csv.reader(text.splitlines())
    rows: list[list[str]] = []
    while True:
        start = reader.line_num + 1  # a quoted field may run on: the error is met lines later
        try:
            row = next(reader)
        except StopIteration:
            return rows
        except csv.Error as exc:
            raise UserError(f"{path.name} line {start}: not CSV ({exc}): a quote that is never "
                            f"closed?") from None
        rows.append(row)


def _frame_numbers(rows: list[list[str]]) -> set[int]:
    numbers = set()
    for row in rows:
        try:
            numbers.add(int(row[0]))
        except (IndexError, ValueError):
            pass
    return numbers


def load_frame_times(path: Path) -> tuple[int, tuple[int, ...]]:
    """frames.csv -> (first frame number, capture times).  Frames must count up by one; times must be
    integers (µs) and strictly increasing."""
    if not path.is_file():
        raise UserError(f"missing {path.name} in {path.parent}")
    try:
        # utf-8-sig: Excel's "CSV UTF-8" starts with a BOM, which read as part of "frame"
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read {path}: {exc}") from exc
    rows = _csv_rows(path, text)
    if not rows or [c.strip() for c in rows[0]] != ["frame", "t_us"]:
        got = ",".join(rows[0]) if rows else "an empty file"
        raise UserError(f"{path.name}: header must be 'frame,t_us', got {got!r}")
    first = None
    times: list[int] = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 2:
            raise UserError(f"{path.name} line {lineno}: expected 2 columns 'frame,t_us', got {len(row)}")
        try:
            frame, t_us = int(row[0].strip()), int(row[1].strip())
        except ValueError:
            raise UserError(
                f"{path.name} line {lineno}: frame and t_us must be integers (microseconds), got {','.join(row)!r}"
            ) from None
        if first is None:
            first = frame
        expected = first + len(times)
        if frame > expected and expected not in _frame_numbers(rows[lineno:]):
            # a gap (no row of frame `expected` follows): "out of order" sent one looking for a swap
            raise UserError(f"{path.name} line {lineno}: frame {frame} after {expected - 1}: "
                            f"{path.name} numbers its frames one by one, without gaps")
        if frame != expected:
            raise UserError(f"{path.name} line {lineno}: frame {frame} out of order (expected {expected})")
        if times and t_us <= times[-1]:
            what = "duplicate" if t_us == times[-1] else "out-of-order"
            raise UserError(
                f"{path.name} line {lineno}: {what} time t_us={t_us} for frame {frame}"
                f" (previous frame at {times[-1]}); times must strictly increase"
            )
        times.append(t_us)
    if not times:
        raise UserError(f"{path.name}: no frames listed")
    return int(first or 0), tuple(times)


# --------------------------------------------------------------------------------------------
# images


#: Files a camera writes beside its video that are not one: DJI's telemetry subtitles (.srt), its
#: low-resolution proxy (.lrf) and thumbnail (.thm), GoPro's (.thm, .lrv); copied along as
#: video.srt they made "more than one video file (video.avi, video.srt)".
SIDECAR_SUFFIXES = frozenset({".srt", ".lrf", ".lrv", ".thm", ".txt", ".json", ".xml"})


def _find_video(folder: Path) -> Path | None:
    cands = sorted(p for p in folder.glob("video.*")
                   if p.is_file() and p.suffix.lower() not in SIDECAR_SUFFIXES)
    if len(cands) > 1:
        raise UserError(f"{folder}: more than one video file ({', '.join(p.name for p in cands)}); keep one")
    return cands[0] if cands else None


def _png_path(folder: Path, frame: int) -> Path:
    return folder / FRAMES_DIR / f"{frame:06d}.png"


def _count_mismatch(n_images: int, n_times: int, source: str) -> str:
    if n_images > n_times:
        return (
            f"{source} has {n_images} frames but {FRAMES_CSV} lists {n_times}:"
            f" {n_images - n_times} frames have no time"
        )
    return (
        f"{source} has {n_images} frames but {FRAMES_CSV} lists {n_times}:"
        f" {n_times - n_images} rows have no frame"
    )


def _probe_video(path: Path) -> tuple[int, int, int]:
    """(frame count, width, height); the count from the container, else by reading through."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise UserError(f"cannot open video {path.name}: OpenCV does not read it (wrong format or corrupt)")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        image = None
        # the first decodable frame, looked for through the container's count: a head of 20
        # undecodable frames, given up on at 16, refused a video whose other 34 frames decode
        for _ in range(max(count, _MAX_CONSECUTIVE_FAILURES)):
            ok, img = cap.read()
            if ok and img is not None:
                image = img
                break
        if image is None:
            raise UserError(f"cannot decode video {path.name}: no frame could be read")
    finally:
        cap.release()
    if count <= 0:  # container gives no count (raw streams): count by grabbing
        cap = cv2.VideoCapture(str(path))
        count = 0
        while cap.grab():
            count += 1
        cap.release()
    return count, int(image.shape[1]), int(image.shape[0])


def _probe_frames_dir(folder: Path, first: int, n: int) -> tuple[int, int, int]:
    d = folder / FRAMES_DIR
    pngs = sorted(d.glob("*.png"))
    listed = {_png_path(folder, first + k).name for k in range(n)}
    names = {p.name for p in pngs}
    extra, missing = sorted(names - listed), sorted(listed - names)
    if extra or missing:
        parts = [_count_mismatch(len(pngs), n, f"{FRAMES_DIR}/")]
        if missing:
            parts.append(f"missing {', '.join(missing[:3])}{' …' if len(missing) > 3 else ''}")
        if extra:
            parts.append(f"not in {FRAMES_CSV}: {', '.join(extra[:3])}{' …' if len(extra) > 3 else ''}")
        raise UserError("; ".join(parts))
    for k in range(n):
        img = cv2.imread(str(_png_path(folder, first + k)), cv2.IMREAD_UNCHANGED)
        if img is not None:
            return n, int(img.shape[1]), int(img.shape[0])
    raise UserError(f"cannot decode any image in {d}")


# --------------------------------------------------------------------------------------------
# the recording


def _zone_hint(times: tuple[int, ...], lo_us: int, hi_us: int) -> str:
    """A hint when the frames sit a whole number of hours (or half hours) from the telemetry:
    a camera clock on local time against the tlog's UTC, not a unit slip."""
    gap_us = (times[0] + times[-1]) / 2 - (lo_us + hi_us) / 2
    half_hours = gap_us / 1.8e9
    span_us = max(hi_us - lo_us, times[-1] - times[0])
    if 1 <= abs(round(half_hours)) <= 28 and abs(gap_us - round(half_hours) * 1.8e9) <= span_us / 2 + 60e6:
        return (f"; they are {gap_us / 3.6e9:+.1f} h apart: a camera clock on local time? "
                f"--time-offset-s {-round(half_hours) * 1800} shifts the frames by that")
    return ""


def _check_telemetry(tlog: TlogContents, name: str) -> None:
    # when several systems sent vehicle telemetry, which one was read: a second vehicle that won
    # the vote with attitude alone gave "no position", and the flight was blamed
    whose = ""
    if len(tlog.vehicle_systems) > 1:
        others = ", ".join(str(s) for s in tlog.vehicle_systems if s != tlog.system_id)
        whose = f" of system {tlog.system_id} (also sent by {others}: --system-id N picks the vehicle)"
    if not any(isinstance(e, AttitudeSample) for e in tlog.events):
        raise UserError(f"{name}: no attitude (ATTITUDE or ATTITUDE_QUATERNION) messages{whose}")
    if not any(isinstance(e, PositionSample) and e.fix_type >= 3 for e in tlog.events):
        has_any = any(isinstance(e, PositionSample) for e in tlog.events)
        why = "only GPS_RAW_INT without a 3D fix" if has_any else "no GLOBAL_POSITION_INT or GPS_RAW_INT messages"
        raise UserError(f"{name}: no position ({why}){whose}")


def _check_system(tlog: TlogContents, system_id: int) -> None:
    """UserError unless `system_id` sent attitude/position, naming the systems that did: an id
    absent from the log gave "no attitude", which blamed the flight for a mistyped id."""
    if system_id in tlog.vehicle_messages:
        return
    present = ", ".join(f"{s} ({tlog.vehicle_messages[s]}{' attitude/position messages' if k == 0 else ''})"
                        for k, s in enumerate(tlog.vehicle_systems)) or "none"
    quiet = sorted(set(tlog.system_messages) - set(tlog.vehicle_messages))
    rest = (f"; system{'s' if len(quiet) > 1 else ''} {', '.join(map(str, quiet))} sent other "
            f"messages only" if quiet else "")
    what = (f"no attitude or position of system {system_id} (only "
            f"{tlog.system_messages[system_id]} other messages)"
            if system_id in tlog.system_messages else f"no message of system {system_id}")
    raise UserError(f"--system-id {system_id}: {TELEMETRY} holds {what}; the systems that sent "
                    f"vehicle telemetry: {present}{rest}")


def _components_note(tlog: TlogContents) -> str | None:
    """What the vehicle's own other components (a gimbal, a companion) sent that was ignored:
    mixed in, a gimbal's ATTITUDE was 25 px of error with every frame "ok"."""
    if not tlog.ignored_components:
        return None
    why = ("an autopilot by its HEARTBEAT, as live" if tlog.autopilot
           else "no autopilot HEARTBEAT: one that sent positions, with the most attitude/position messages")
    rest = ", ".join(f"{n} messages of component {c}{f' ({mav_type_name(t)})' if t is not None else ''}"
                     for c, (n, t) in sorted(tlog.ignored_components.items()))
    return (f"used system {tlog.system_id} component {tlog.component_id} ({why}) and ignored the "
            f"telemetry of its other components: {rest}")


def vehicle_system_note(tlog: TlogContents, *, asked: bool = False) -> str | None:
    """A note naming the system the telemetry was taken from when more than one system sent
    attitude/position (two vehicles on one ground station), and the component when other
    components of that system sent telemetry too; None when there is nothing to say.

    Without it the vote went silently to a second vehicle sending attitude at twice the rate,
    and its ego-motion was 32 px off with every frame "ok".  `asked`: `tlog.system_id` was given
    (``--system-id``) rather than voted.  A tie (two vehicles at the same rate) is said as one:
    the first heard won it, which in a tlog written in another order was the other vehicle."""
    parts: list[str] = []
    others = [s for s in tlog.vehicle_systems if s != tlog.system_id]
    if others:
        n = tlog.vehicle_messages.get(tlog.system_id, 0) if tlog.system_id is not None else 0
        if asked:
            how = "--system-id"
        elif tlog.tied_systems:
            how = f"as many as {', '.join(map(str, tlog.tied_systems))}: a tie, the first heard"
        else:
            how = "the most"
        rest = ", ".join(f"{s} ({tlog.vehicle_messages[s]})" for s in others)
        pick = ("a tie cannot tell the vehicle: --system-id N picks it" if tlog.tied_systems and not asked
                else "--system-id N picks the vehicle")
        parts.append(f"{TELEMETRY} holds the attitude/position of {len(others) + 1} systems: used "
                     f"system {tlog.system_id} ({n} messages, {how}), not {rest}; {pick}")
    components = _components_note(tlog)
    if components is not None:
        parts.append(components if parts else f"{TELEMETRY}: {components}")
    return f"note: {'; '.join(parts)}" if parts else None


def load_recording(folder: Path | str, *, time_offset_us: int = 0,
                   system_id: int | None = None) -> Recording:
    """Open and check a recording folder (DESIGN.md contract); UserError names any problem.

    `time_offset_us` is added to frames.csv's times (the tlog's clock = the camera's + the
    offset, the sign realcheck reports), before the overlap check, so a recording whose camera
    ran on its own clock is checked and replayed on the tlog's.  `system_id`: the MAVLink system
    whose telemetry is used (None: the one that sent the most attitude/position); one that sent
    none is refused, naming those that did."""
    f = Path(folder)
    if not f.is_dir():
        raise UserError(f"recording folder not found: {f}")
    missing = [n for n in (FRAMES_CSV, TELEMETRY, CAMERA_TOML) if not (f / n).is_file()]
    video = _find_video(f)
    has_frames_dir = (f / FRAMES_DIR).is_dir()
    if video is None and not has_frames_dir:
        missing.append(f"video.* or {FRAMES_DIR}/")
    if video is not None and has_frames_dir:
        # which one the frames are was a silent choice (the video); two videos are refused alike
        raise UserError(f"recording {f}: both {video.name} and {FRAMES_DIR}/ hold its frames; keep one")
    if missing:
        raise UserError(f"recording {f}: missing {', '.join(missing)}")
    camera = load_camera_toml(f / CAMERA_TOML)
    first, times = load_frame_times(f / FRAMES_CSV)
    if time_offset_us:
        times = tuple(t + time_offset_us for t in times)
    if video is not None:
        count, w, h = _probe_video(video)
        source = VideoSource("video", video, count, w, h)
    else:
        count, w, h = _probe_frames_dir(f, first, len(times))
        source = VideoSource("frames", f / FRAMES_DIR, count, w, h)
    if count != len(times):
        raise UserError(_count_mismatch(count, len(times), source.path.name))
    if (w, h) != (camera.width_px, camera.height_px):
        raise UserError(
            f"{source.path.name} frames are {w}x{h} but {CAMERA_TOML} says {camera.width_px}x{camera.height_px}"
        )
    tlog = read_tlog(f / TELEMETRY, system_id=system_id)
    unreadable = tlog.unreadable_reason()  # empty, garbage or a raw stream: not "no attitude"
    if unreadable is not None:
        raise UserError(f"{TELEMETRY}: {unreadable}")
    if system_id is not None:
        _check_system(tlog, system_id)
    if not tlog.events:
        raise UserError(f"{TELEMETRY}: no telemetry messages could be read ({tlog.stats.records} records)")
    _check_telemetry(tlog, TELEMETRY)
    # the vehicle's telemetry, not every record: a ground station logging on after the vehicle
    # went quiet (its own HEARTBEATs) let frames 50 s past the last attitude through
    lo, hi = tlog.events[0].recv_us, tlog.events[-1].recv_us
    shifted = f" + {time_offset_us / 1e6:+.6f} s (--time-offset-s)" if time_offset_us else ""
    if times[-1] < lo - TIME_OVERLAP_SLACK_US or times[0] > hi + TIME_OVERLAP_SLACK_US:
        raise UserError(
            f"{FRAMES_CSV} times{shifted} {times[0]}..{times[-1]} do not overlap the vehicle's "
            f"{TELEMETRY} times {lo}..{hi} (both must be companion Unix microseconds){_zone_hint(times, lo, hi)}"
        )
    if times[0] > hi or times[-1] < lo:
        # within the slack but not one frame inside the telemetry: frames 50 s after the tlog's end
        # replayed as 54 "stale attitude (50028 ms)" frames, 24.6 px off, and no line said why
        gap_us = times[0] - hi if times[0] > hi else lo - times[-1]
        where = "after its last" if times[0] > hi else "before its first"
        raise UserError(
            f"{FRAMES_CSV} times{shifted} {times[0]}..{times[-1]} lie wholly outside the vehicle's "
            f"{TELEMETRY} times {lo}..{hi}: every frame is {gap_us / 1e6:.1f} s or more {where} record, so none "
            f"has telemetry (a tlog of another session, or cut short? a camera clock off the tlog's: "
            f"--time-offset-s S adds S to the frame times)"
        )
    return Recording(folder=f, camera=camera, frame_times_us=times, telemetry=tlog, video=source,
                     first_frame=first, time_offset_us=time_offset_us)


def iter_frames(recording: Recording) -> Iterator[Frame | CorruptFrame]:
    """Decoded frames in order, each with its frames.csv time; undecodable ones as CorruptFrame."""
    if recording.video.kind == "frames":
        yield from _iter_pngs(recording)
    else:
        yield from _iter_video(recording)


def _iter_pngs(rec: Recording) -> Iterator[Frame | CorruptFrame]:
    for k, t_us in enumerate(rec.frame_times_us):
        idx = rec.first_frame + k
        path = _png_path(rec.folder, idx)
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            yield CorruptFrame(idx, t_us, f"cannot decode {FRAMES_DIR}/{path.name}")
        elif (img.shape[1], img.shape[0]) != (rec.camera.width_px, rec.camera.height_px):
            yield CorruptFrame(idx, t_us, f"{FRAMES_DIR}/{path.name} is {img.shape[1]}x{img.shape[0]}")
        else:
            yield Frame(idx, t_us, img)


def _iter_video(rec: Recording) -> Iterator[Frame | CorruptFrame]:
    cap = cv2.VideoCapture(str(rec.video.path))
    if not cap.isOpened():
        raise UserError(f"cannot open video {rec.video.path.name}")
    times = rec.frame_times_us
    n = len(times)
    try:
        k = 0
        pending: list[int] = []  # positions that failed to decode; corrupt if a later one decodes
        while True:
            ok, img = cap.read()
            if not ok or img is None:
                pending.append(k)
                k += 1
                # within frames.csv's rows (the container's count: load_recording matched them) a
                # failure is a damaged frame and reading goes on; only past them may it be the end
                if k >= n and (len(pending) >= _MAX_CONSECUTIVE_FAILURES or k >= n + _MAX_CONSECUTIVE_FAILURES):
                    break
                continue
            if k >= n:
                raise UserError(
                    f"{rec.video.path.name} holds more frames than {FRAMES_CSV} lists ({n}):"
                    f" frame {rec.first_frame + k} and later have no time"
                )
            for j in pending:
                yield CorruptFrame(rec.first_frame + j, times[j], f"cannot decode video frame {j}")
            pending.clear()
            if (img.shape[1], img.shape[0]) != (rec.camera.width_px, rec.camera.height_px):
                yield CorruptFrame(rec.first_frame + k, times[k], f"video frame {k} is {img.shape[1]}x{img.shape[0]}")
            else:
                yield Frame(rec.first_frame + k, times[k], np.ascontiguousarray(img))
            k += 1
        # Rows whose frame never decoded (the end of a damaged file): reported, never dropped.
        for j in range(pending[0] if pending else k, n):
            yield CorruptFrame(rec.first_frame + j, times[j], f"cannot decode video frame {j} (video ended early)")
    finally:
        cap.release()
