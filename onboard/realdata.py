"""Telemetry ego-motion checked on real frames (the cuav sets in ../shared/data/real).

Theory of operation
-------------------
The public CanberraUAV sets give nadir frames of a real QuadPlane together with its MAVLink telemetry
log, but two things needed to predict the ego-motion are not published:

* the *time offset* between the camera clock (frame time = UTC in the file name) and the tlog's
  receive times (the ground station's clock) — a few tenths of a second, which at 10–20 m/s is
  tens of pixels;
* the *camera mount* (which way image-up points on the airframe).

Both are estimated **from the images**: for a candidate (offset, mount yaw, height source) every
frame gets the pose ``TelemetrySync.pose_at(t_frame + offset)``, each consecutive pair gets the
telemetry ego-motion ``prev_from_cur`` (geometry.py, attitude mode: the plane-induced homography with
roll and pitch; similarity mode: the thesis's eq. 4.12) and the previous frame warped onto the current
one is scored by MSSIM (similarity.py, thesis Sec. 4.4.3).  The candidate with the highest mean
attitude-mode MSSIM wins: a coarse grid over offset × the four right-angle mounts, then a coordinate
refinement of offset (±0.2 s) and mount yaw (±10°).  Because the parameters are fitted on the very
pairs that are scored, :func:`realcheck` also does a two-fold *hold-out*: fit on the first half of
the pairs, score the second half, and the other way round.  The baseline is identity (no motion
model).

A fit needs telemetry *at* the frames: past the log's ends the sync holds the last pose (stale), the
score no longer depends on the offset, and the search stops wherever its grid starts or ends.  So
:func:`realcheck` first measures how much of the frames' span the telemetry covers (both on Unix
UTC: the tlog's receive times, the camera's file names; they differ by the offset) and refuses a set
where no scored pair can be brought inside it by any offset searched; it warns when the coverage is
partial, and when the fitted offset lies at or beyond an end of the search grid (a fit at the bound
is no fit).

Frames are loaded once: grey, contrast-stretched (1–99 %), downscaled (``scale``, INTER_AREA) and
undistorted with the published 5-coefficient model through a cached ``cv2.initUndistortRectifyMap``
at the working size (the coefficients act on normalised coordinates, so they hold at any scale), so
the pinhole model of geometry.py applies.  Optional flat-fielding (``flatten=True``) divides out a
heavy blur of each frame: the Pi camera's vignetting is fixed in the image and otherwise rewards the
identity.

This is an offline tool (it reads files), so it lives outside ``onboard/core``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import functools
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal, Sequence

import cv2
import numpy as np

from onboard.adapters.tlog import damage_note, read_tlog
from onboard.core.geometry import prev_from_cur
from onboard.core.similarity import registration_mssim
from onboard.core.sync import SyncConfig, TelemetrySync, post_flight_clock
from onboard.core.timebase import OfflineClockMap
from onboard.core.types import (
    AltitudeSample,
    AttitudeSample,
    CameraModel,
    ClockSample,
    Pose,
    PositionSample,
    RangeSample,
    TelemetryEvent,
)
from onboard.errors import UserError
from onboard.replay import merged_events

HeightSource = Literal["relative", "range", "altitude"]
HEIGHT_SOURCES: tuple[HeightSource, ...] = ("relative", "range", "altitude")

_FRAME_NAME = re.compile(r"(\d{14})(\d{2})Z\.(?:jpe?g|png)$", re.IGNORECASE)
# Which published intrinsics fit which frame size (cuav/data/).
_PARAMS_BY_SIZE = {
    (1640, 1232): "PiCamV2_params_half.json",
    (3280, 2464): "PiCamV2_params.json",
    (1280, 960): "ChameleonArecort_params.json",
}


# ------------------------------------------------------------------------------------- values


@dataclass(frozen=True, slots=True)
class EgoParams:
    """What the images have to tell us: t_tlog = t_camera + offset_s; the mount; the height source."""

    offset_s: float
    mount_yaw_deg: float
    height_source: HeightSource = "relative"
    clock: Literal["boot", "recv"] = "boot"


@dataclass(frozen=True, slots=True)
class PairScore:
    """MSSIM of frame `index - 1` warped onto frame `index` by each motion model (nan: no pose)."""

    index: int
    dt_s: float
    identity: float
    similarity: float
    attitude: float
    issues: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True, eq=False)
class RealDataset:
    """Frames of one cuav set, ready to score, and its telemetry events.

    `images` are grey float32 in [0, 255], undistorted, at `camera`'s size (the working scale);
    `t_us` the frame times from the file names (camera clock, Unix µs).
    """

    name: str
    paths: tuple[Path, ...]
    t_us: tuple[int, ...]
    images: tuple[np.ndarray, ...]
    camera: CameraModel
    scale: float
    events: tuple[TelemetryEvent, ...]
    distortion: tuple[float, ...]
    # what a damaged flight.tlog lost (`tlog.damage_note`); None when it framed cleanly
    telemetry_damage: str | None = None


@dataclass(frozen=True, slots=True)
class RealCheckReport:
    """Everything :func:`realcheck` found on one dataset."""

    dataset: str
    params: EgoParams
    pairs: tuple[PairScore, ...]
    height_sources: dict[str, float]
    holdout: tuple[dict, ...]
    scale: float
    flatten: bool
    skipped_pairs: tuple[int, ...] = ()
    live_height: dict | None = None  # `streamed_height_figures`
    coverage: dict | None = None  # `telemetry_coverage`
    warnings: tuple[str, ...] = ()

    def mean(self, model: str) -> float:
        vals = [getattr(p, model) for p in self.pairs]
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.mean(vals)) if vals else float("nan")

    def wins(self, model: str) -> int:
        """Pairs where `model` beats identity."""
        return sum(1 for p in self.pairs if getattr(p, model) > p.identity)

    def to_json_dict(self) -> dict:
        return {
            "dataset": self.dataset,
            "params": dataclasses.asdict(self.params),
            "scale": self.scale,
            "flatten": self.flatten,
            "mean": {m: round(self.mean(m), 4) for m in ("identity", "similarity", "attitude")},
            "wins_over_identity": {m: self.wins(m) for m in ("similarity", "attitude")},
            "pairs": [
                {"index": p.index, "dt_s": round(p.dt_s, 3), "identity": round(p.identity, 4),
                 "similarity": round(p.similarity, 4), "attitude": round(p.attitude, 4),
                 "issues": list(p.issues)}
                for p in self.pairs
            ],
            "height_sources": {k: (round(v, 4) if math.isfinite(v) else "absent from the log")
                               for k, v in self.height_sources.items()},
            "holdout": list(self.holdout),
            "live_height": self.live_height,
            "coverage": self.coverage,
            "warnings": list(self.warnings),
            "skipped_pairs": {"pairs": list(self.skipped_pairs),
                              "why": f"frames more than {MAX_PAIR_GAP_S} s apart"},
            "note": "offset and mount are estimated from the same images that are scored; "
                    "see 'holdout' for a fit on one half scored on the other",
        }


# ------------------------------------------------------------------------------------ loading


def frame_time_us(name: str) -> int:
    """Capture time from a cuav file name: UTC ``YYYYMMDDhhmmss`` + hundredths, then ``Z``."""
    m = _FRAME_NAME.search(name)
    if m is None:
        raise UserError(f"frame name {name!r} has no YYYYMMDDhhmmssccZ time stamp")
    try:
        t = dt.datetime.strptime(m.group(1), "%Y%m%d%H%M%S").replace(tzinfo=dt.timezone.utc)
    except ValueError:  # a month 13, a 30 February, a second 60: the name is not a capture time
        raise UserError(f"frame name {name!r}: {m.group(1)} is not a date and time "
                        f"(YYYYMMDDhhmmss, UTC)") from None
    return int(round(t.timestamp())) * 1_000_000 + int(m.group(2)) * 10_000


# How many distortion coefficients OpenCV's model takes (none: no distortion; then k1 k2 p1 p2,
# k3, k4..k6, s1..s4, tx ty); any other count is refused by cv2.initUndistortRectifyMap.
_DISTORTION_COUNTS = (0, 4, 5, 8, 12, 14)


def _camera_params_problem(k: np.ndarray, d: np.ndarray) -> str | None:
    """Why K, D cannot undistort a frame (None: they can).  Checked here rather than left to OpenCV
    and CameraModel, whose errors ("newCameraMatrix*R is singular", an assertion on
    distCoeffs.size()) came out as tracebacks far from the file that caused them."""
    if not np.all(np.isfinite(k)):
        return f"K must be finite numbers, got {k.tolist()}"
    # [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0: invertible (det = fx·fy)
    if not (k[0, 0] > 0 and k[1, 1] > 0) or k[1, 0] != 0 or k[2].tolist() != [0.0, 0.0, 1.0]:
        return f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {k.tolist()}"
    if d.size not in _DISTORTION_COUNTS:
        *most, last = map(str, _DISTORTION_COUNTS[1:])
        return f"D must hold {', '.join(most)} or {last} distortion coefficients (or none), got {d.size}"
    if not np.all(np.isfinite(d)):
        return f"D must be finite numbers, got {d.tolist()}"
    return None


def load_camera_params(path: Path) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(K, D, width, height) from a cuav camera-params JSON (UserError unless K is a camera matrix
    and D a distortion vector OpenCV takes)."""
    try:
        doc = json.loads(Path(path).read_text())
        k = np.array(doc["K"], dtype=np.float64).reshape(3, 3)
        d = np.array(doc["D"], dtype=np.float64).ravel()
        width_px, height_px = int(doc["xresolution"]), int(doc["yresolution"])
    except FileNotFoundError:
        raise UserError(f"camera parameters not found: {path}") from None
    except (OSError, ValueError, KeyError, TypeError, OverflowError) as exc:  # Overflow: an inf size
        raise UserError(f"camera parameters {path} are not a cuav params file: {exc}") from None
    problem = _camera_params_problem(k, d)
    if problem is not None:
        raise UserError(f"camera parameters {path} are not a cuav params file: {problem}")
    return k, d, width_px, height_px


_UNDISTORT_MAPS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _undistort_maps(k: np.ndarray, d: np.ndarray, size: tuple[int, int]):
    key = (k.tobytes(), d.tobytes(), size)
    if key not in _UNDISTORT_MAPS:
        _UNDISTORT_MAPS[key] = cv2.initUndistortRectifyMap(k, d, None, k, size, cv2.CV_16SC2)
    return _UNDISTORT_MAPS[key]


def _scaled_k(k: np.ndarray, scale: float) -> np.ndarray:
    # Pixel centres: x_small = (x + 0.5)·s − 0.5.
    ks = k.copy()
    ks[0, 0] *= scale
    ks[1, 1] *= scale
    ks[0, 2] = (k[0, 2] + 0.5) * scale - 0.5
    ks[1, 2] = (k[1, 2] + 0.5) * scale - 0.5
    return ks


def _stretch(grey: np.ndarray) -> np.ndarray:
    """Linear stretch of the 1–99 % range to 0–255: the frames are dark (mean ≈ 30 of 255), and SSIM
    with data_range 255 would otherwise score everything as 'similar' through its constants."""
    lo, hi = np.percentile(grey, (1.0, 99.0))
    return np.clip((grey - lo) * (255.0 / max(hi - lo, 1.0)), 0.0, 255.0).astype(np.float32)


def _flatten(grey: np.ndarray) -> np.ndarray:
    """Divide out a heavy blur (vignetting and exposure fall-off, fixed in the image)."""
    sigma = max(grey.shape) / 12.0
    low = cv2.GaussianBlur(grey, (0, 0), sigma)
    return grey / np.maximum(low, 1.0) * float(np.mean(low))


def _find_params(root: Path, width: int, height: int) -> Path:
    name = _PARAMS_BY_SIZE.get((width, height))
    if name is None:
        raise UserError(f"no published camera parameters for {width}x{height} frames in {root}; "
                        "pass --camera-params")
    return root.resolve().parent / "camera-params" / name


def load_dataset(
    root: Path | str,
    *,
    camera_params: Path | str | None = None,
    scale: float = 0.25,
    flatten: bool = False,
    tlog: bool = True,
) -> RealDataset:
    """Frames (sorted by time), intrinsics at the working `scale` and the tlog events of a cuav set.

    `camera_params` defaults to ``<root>/../camera-params/<by frame size>.json``.
    """
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{root} is not a folder (a dataset is a folder of frames and its tlog)"
                        if root.exists() else f"dataset folder not found: {root}")
    if not 0.05 <= scale <= 1.0:
        raise UserError(f"scale must be in [0.05, 1], got {scale}")
    found = sorted(
        (frame_time_us(p.name), p) for p in root.iterdir() if _FRAME_NAME.search(p.name)
    )
    if len(found) < 2:
        raise UserError(f"{root}: fewer than two frames named YYYYMMDDhhmmssccZ.jpg/png")
    first = cv2.imread(str(found[0][1]), cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise UserError(f"cannot read frame {found[0][1]}")
    h_full, w_full = first.shape
    params_path = Path(camera_params) if camera_params else _find_params(root, w_full, h_full)
    k, d, w_cal, h_cal = load_camera_params(params_path)
    if (w_cal, h_cal) != (w_full, h_full):
        raise UserError(f"camera parameters {params_path} are for {w_cal}x{h_cal}, "
                        f"frames are {w_full}x{h_full}")
    size = (int(round(w_full * scale)), int(round(h_full * scale)))
    ks = _scaled_k(k, scale)
    map1, map2 = _undistort_maps(ks, d, size)
    images = []
    for _, p in found:
        grey = first if p == found[0][1] else cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if grey is None or grey.shape != (h_full, w_full):
            raise UserError(f"cannot read frame {p} (or its size differs from the first frame)")
        small = cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        small = cv2.remap(small, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if flatten:
            small = _flatten(small)
        images.append(_stretch(small))
    camera = CameraModel(width_px=size[0], height_px=size[1], fx_px=float(ks[0, 0]),
                         fy_px=float(ks[1, 1]), cx_px=float(ks[0, 2]), cy_px=float(ks[1, 2]))
    events: tuple[TelemetryEvent, ...] = ()
    damage = None
    if tlog:
        log = root / "flight.tlog"
        if not log.is_file():
            raise UserError(f"{root} has no flight.tlog (telemetry); frames-only sets cannot be "
                            "checked against telemetry")
        contents = read_tlog(log)
        unreadable = contents.unreadable_reason()  # before any "no height source": a file problem
        if unreadable is not None:
            raise UserError(f"{log}: {unreadable}")
        events = contents.events
        damage = damage_note(contents.stats, log.name)
    return RealDataset(
        name=root.name, paths=tuple(p for _, p in found), t_us=tuple(t for t, _ in found),
        images=tuple(images), camera=camera, scale=scale, events=events,
        distortion=tuple(float(v) for v in d), telemetry_damage=damage,
    )


# ---------------------------------------------------------------------------------- telemetry


def _events_for(events: Sequence[TelemetryEvent], source: HeightSource) -> list[TelemetryEvent]:
    """The events with the other height sources removed, so the sync's fallback order picks `source`."""
    out: list[TelemetryEvent] = []
    for e in events:
        if isinstance(e, PositionSample) and source != "relative" and e.relative_alt_m is not None:
            out.append(dataclasses.replace(e, relative_alt_m=None))
        elif isinstance(e, RangeSample) and source != "range":
            continue
        elif isinstance(e, AltitudeSample) and source != "altitude":
            continue
        else:
            out.append(e)
    return out


def available_height_sources(events: Sequence[TelemetryEvent]) -> tuple[HeightSource, ...]:
    """The height sources the log actually has (the sync would otherwise fall back silently)."""
    have: list[HeightSource] = []
    if any(isinstance(e, PositionSample) and e.relative_alt_m is not None for e in events):
        have.append("relative")
    if any(isinstance(e, RangeSample) for e in events):
        have.append("range")
    if any(isinstance(e, AltitudeSample) for e in events):
        have.append("altitude")
    return tuple(have)


class PoseSource:
    """One TelemetrySync per height source over a dataset's events; poses at camera time + offset."""

    def __init__(self, events: Sequence[TelemetryEvent], config: SyncConfig | None = None, *,
                 clock: Literal["boot", "recv"] = "boot") -> None:
        # clock="recv" drops the autopilot times so the sync stamps samples by receive time: a check
        # of the boot->receive clock mapping (in cuav-2016-11-12 it lands ~3.5 s before receipt).
        if clock == "recv":
            events = [dataclasses.replace(e, boot_us=None) if getattr(e, "boot_us", None) is not None
                      and not isinstance(e, ClockSample) else e for e in events
                      if not isinstance(e, ClockSample)]
        self._events = tuple(events)
        self._config = config if config is not None else SyncConfig(smooth=True)
        self._syncs: dict[str, TelemetrySync] = {}
        self._cache: dict[tuple[str, int], tuple[Pose | None, tuple[str, ...]]] = {}

    @functools.cached_property
    def _whole_log_clock(self) -> OfflineClockMap | None:
        """The whole log's clock mapping, fitted once on every pair it has (post_flight_clock;
        0.27 s on cuav-2016-11-12's log) for all the height sources' syncs."""
        return post_flight_clock(self._events, self._config)

    def _sync(self, source: HeightSource) -> TelemetrySync:
        if source not in self._syncs:
            clock = None
            if self._config.smooth and self._whole_log_clock is not None:
                # a mapping follows the pairs it is fed: each sync gets its own, on the same lines
                clock = OfflineClockMap(self._whole_log_clock.segments, self._config.timebase)
            sync = TelemetrySync(self._config, clock=clock)
            for e in _events_for(self._events, source):
                sync.add(e)
            self._syncs[source] = sync
        return self._syncs[source]

    def pose(self, t_camera_us: int, offset_s: float, source: HeightSource):
        t = int(t_camera_us + round(offset_s * 1e6))
        key = (source, t)
        if key not in self._cache:
            est = self._sync(source).pose_at(t)
            self._cache[key] = (est.pose, est.issues)
        return self._cache[key]


@dataclass(frozen=True, slots=True)
class _HeightAsk:
    """A frame time at which `streamed_height_figures` asks the height (a frame without pixels)."""

    t_us: int


def streamed_height_figures(events: Sequence[TelemetryEvent], *, fps: float = 8.0,
                            lookahead_us: int = 10_000, latency_us: int = 2_000,
                            min_height_m: float = 5.0) -> dict | None:
    """How well the sync's height keeps the ego-motion's scale h_cur/h_prev (eq. 4.12) live.

    The log is replayed as a companion on the autopilot's serial port receives it (each message
    `latency_us` after its autopilot time — a radio tlog's receive times are bursty), and the
    height is asked at `fps` frame times once the telemetry up to t + `lookahead_us` is in, as the
    service does; the reference is the whole log interpolated, what a post-flight look-up has.
    Returns the RMS frame-to-frame ratio error per ``SyncConfig.height`` mode over the frame pairs
    flown above `min_height_m` (on the ground the ratio means nothing), or None where the log has
    no relative altitude on autopilot time or fewer than 20 such pairs.
    """
    # the autopilot-to-companion clock as the whole log gives it (a sync fed it all, as it ends)
    mapper = TelemetrySync(SyncConfig())
    for e in events:
        mapper.add(e)
    timed = sorted((dataclasses.replace(e, recv_us=mapper.clock.to_companion(e.boot_us) + latency_us)
                    for e in events if getattr(e, "boot_us", None) is not None),
                   key=lambda e: e.recv_us)
    rel = [(e.recv_us, e.relative_alt_m) for e in timed
           if isinstance(e, PositionSample) and e.relative_alt_m is not None
           and math.isfinite(e.relative_alt_m)]
    if len(rel) < 10 or rel[-1][0] - rel[0][0] < 5_000_000:
        return None
    rel_t = np.array([t for t, _ in rel], dtype=float)
    rel_h = np.array([h for _, h in rel], dtype=float)
    step_us = int(round(1e6 / fps))
    # after the filter's first seconds, before the log's last; off the samples' own times
    times = range(rel[0][0] + 2_000_000 + 3_000, rel[-1][0] - 1_000_000, step_us)
    truth = np.interp(np.array(times, dtype=float), rel_t, rel_h)
    flown = (truth[1:] > min_height_m) & (truth[:-1] > min_height_m)
    if flown.sum() < 20:
        return None
    out: dict = {"frames": int(flown.sum()) + 1, "fps": fps, "min_height_m": min_height_m,
                 "relative_fixes": len(rel)}
    cur, prev = np.flatnonzero(flown) + 1, np.flatnonzero(flown)
    asks = [_HeightAsk(t) for t in times]
    for mode in ("kalman", "latest"):
        sync = TelemetrySync(SyncConfig(height=mode))
        got = []
        for item in merged_events(timed, asks, lookahead_us=lookahead_us):  # the service's order
            if isinstance(item, _HeightAsk):
                got.append(sync.height_at(item.t_us)[0])
                if len(got) == len(asks):
                    break  # the telemetry after the last frame is never fed
            else:
                sync.add(item)
        g = np.array(got, dtype=float)
        err = g[cur] / g[prev] - truth[cur] / truth[prev]
        out[f"ratio_rms_{mode}"] = float(np.sqrt(np.nanmean(err**2)))
        if mode == "kalman":
            out["climb_rejected"] = sync.counts["climb_rejected"]
            out["velocity_rejected"] = sync.counts["velocity_rejected"]
    return out


def format_streamed_height(h: dict | None) -> str:
    if h is None:
        return ("  live height: the log has no relative altitude on autopilot time over a flight to "
                "replay")
    return (f"  live height ({h['frames']} frames at {h['fps']:g} fps above {h['min_height_m']:g} m, "
            f"as received on the "
            f"autopilot's serial port): frame-to-frame ratio error {100 * h['ratio_rms_kalman']:.2f} % "
            f"RMS through the filter, {100 * h['ratio_rms_latest']:.2f} % with the latest sample held "
            f"(climb rate set aside on {h['climb_rejected']} of {h['relative_fixes']} fixes, "
            f"horizontal velocity on {h['velocity_rejected']})")


# ------------------------------------------------------------------------------------ coverage


def _utc(t_us: int, *, date: bool = True) -> str:
    t = dt.datetime.fromtimestamp(t_us * 1e-6, tz=dt.timezone.utc)
    return t.strftime("%Y-%m-%d %H:%M:%S.%f" if date else "%H:%M:%S.%f")[:-4]


def _utc_span(a_us: int, b_us: int) -> str:
    same_day = _utc(a_us)[:10] == _utc(b_us)[:10]
    return f"{_utc(a_us)}–{_utc(b_us, date=not same_day)} UTC"


def telemetry_coverage(ds: RealDataset, max_offset_s: float) -> dict | None:
    """How much of the frames' span the telemetry's poses cover, on Unix UTC (tlog receive time vs
    camera time), and which scored pairs some offset within ±`max_offset_s` brings wholly inside.

    The telemetry span is where attitude *and* position exist (a pose needs both); None when the
    log has no such stretch.  `fraction` is at offset 0: the clocks differ by tenths of a second.
    """
    att = [e.recv_us for e in ds.events if isinstance(e, AttitudeSample)]
    pos = [e.recv_us for e in ds.events if isinstance(e, PositionSample)]
    if not att or not pos or max(min(att), min(pos)) > min(max(att), max(pos)):
        return None
    lo, hi = max(min(att), min(pos)), min(max(att), max(pos))
    f0, f1 = ds.t_us[0], ds.t_us[-1]
    span_s = (f1 - f0) * 1e-6
    covered_s = max(0.0, (min(f1, hi) - max(f0, lo)) * 1e-6)
    reach_us = int(round(max_offset_s * 1e6))
    scored = usable_pairs(ds)
    # pair (a, b) fits inside [lo, hi] at offset o when lo - a <= o <= hi - b, with |o| <= reach
    reachable = [k for k in scored
                 if max(lo - ds.t_us[k - 1], -reach_us) <= min(hi - ds.t_us[k], reach_us)]
    return {
        "telemetry_utc_us": [lo, hi], "frames_utc_us": [f0, f1],
        "telemetry_utc": _utc_span(lo, hi), "frames_utc": _utc_span(f0, f1),
        "frames_span_s": round(span_s, 3), "covered_s": round(covered_s, 3),
        "fraction": round(covered_s / span_s, 4) if span_s > 0 else (1.0 if lo <= f0 <= hi else 0.0),
        "max_offset_s": max_offset_s, "reachable_pairs": reachable,
        "scored_pairs": len(scored),
    }


def _coverage_error(root: Path | str, cov: dict) -> str:
    """The one line for a set whose telemetry no offset searched brings over a scored pair."""
    lo, hi = cov["telemetry_utc_us"]
    f0, f1 = cov["frames_utc_us"]
    if cov["covered_s"] <= 0:
        where = (f"they start {(f0 - hi) * 1e-6:.1f} s after its end" if f0 > hi
                 else f"they end {(lo - f1) * 1e-6:.1f} s before its start")
        how = f"covers none of the frames ({where})"
    else:
        how = (f"covers {100 * cov['fraction']:.0f} % of the frames' {cov['frames_span_s']:.1f} s "
               f"but no pair of frames to score")
    return (f"{root}: the telemetry {how}: flight.tlog has attitude and position "
            f"{cov['telemetry_utc']} (receive time), the frames span {cov['frames_utc']} (camera "
            f"time); the offset search reaches only ±{cov['max_offset_s']:g} s")


def format_coverage(cov: dict | None) -> str:
    if cov is None:
        return "  telemetry coverage: the log has no stretch with both attitude and position"
    return (f"  telemetry covers {100 * cov['fraction']:.0f} % of the frames' "
            f"{cov['frames_span_s']:.1f} s at offset 0 (telemetry {cov['telemetry_utc']} receive "
            f"time, frames {cov['frames_utc']} camera time); {len(cov['reachable_pairs'])}/"
            f"{cov['scored_pairs']} scored pairs within it at some offset of ±{cov['max_offset_s']:g} s")


def offset_at_edge(offset_s: float, offsets_s: Sequence[float]) -> bool:
    """Whether a fitted offset lies at or beyond an end of the coarse grid: the refinement may step
    past it, but a maximum there was not bracketed by the search, so it says nothing of the clocks."""
    lo, hi = min(offsets_s), max(offsets_s)
    return offset_s <= lo + 1e-9 or offset_s >= hi - 1e-9


# -------------------------------------------------------------------------------------- scores


def _with_mount(camera: CameraModel, mount_yaw_deg: float) -> CameraModel:
    return dataclasses.replace(camera, mount_yaw_rad=math.radians(mount_yaw_deg))


def score_pair(
    ds: RealDataset, poses: PoseSource, k: int, params: EgoParams,
    modes: Sequence[str] = ("identity", "similarity", "attitude"),
) -> PairScore:
    """MSSIM of frame k-1 warped onto frame k by each model in `modes` (others nan)."""
    prev_img, cur_img = ds.images[k - 1], ds.images[k]
    cam = _with_mount(ds.camera, params.mount_yaw_deg)
    prev, i_prev = poses.pose(ds.t_us[k - 1], params.offset_s, params.height_source)
    cur, i_cur = poses.pose(ds.t_us[k], params.offset_s, params.height_source)
    scores = {"identity": math.nan, "similarity": math.nan, "attitude": math.nan}
    issues = tuple(sorted(set(i_prev) | set(i_cur)))
    for mode in modes:
        if mode == "identity":
            scores[mode] = registration_mssim(prev_img, cur_img, np.eye(3))
        elif prev is not None and cur is not None:
            h = prev_from_cur(cam, prev, cur, mode)  # type: ignore[arg-type]
            scores[mode] = registration_mssim(prev_img, cur_img, h)
    return PairScore(k, (ds.t_us[k] - ds.t_us[k - 1]) * 1e-6, scores["identity"],
                     scores["similarity"], scores["attitude"], issues)


#: Pairs further apart than this are not scored: at climb-out speeds the frames no longer overlap
#: (cuav-2016-11-12 has a 2.4 s gap), and a fit would then reward any wrong warp that keeps overlap.
MAX_PAIR_GAP_S = 1.5


def usable_pairs(ds: RealDataset, max_gap_s: float = MAX_PAIR_GAP_S) -> list[int]:
    """Indices k of the pairs (k-1, k) close enough in time to be scored."""
    return [k for k in range(1, len(ds.t_us)) if (ds.t_us[k] - ds.t_us[k - 1]) * 1e-6 <= max_gap_s]


def _mean_attitude(ds: RealDataset, poses: PoseSource, pairs: Sequence[int], p: EgoParams) -> float:
    vals = [score_pair(ds, poses, k, p, modes=("attitude",)).attitude for k in pairs]
    vals = [v if math.isfinite(v) else 0.0 for v in vals]  # a missing pose scores as no overlap
    return float(np.mean(vals))


def downscaled(ds: RealDataset, levels: int) -> RealDataset:
    """The dataset `levels` pyramid steps (×0.5 each, cv2.pyrDown) smaller: a wider basin and a
    cheaper MSSIM for the coarse stages of the fit."""
    if levels <= 0:
        return ds
    images = list(ds.images)
    cam = ds.camera
    for _ in range(levels):
        images = [cv2.pyrDown(im) for im in images]
        h, w = images[0].shape
        cam = dataclasses.replace(cam, width_px=w, height_px=h, fx_px=cam.fx_px / 2,
                                  fy_px=cam.fy_px / 2, cx_px=(cam.cx_px + 0.5) / 2 - 0.5,
                                  cy_px=(cam.cy_px + 0.5) / 2 - 0.5)
    return dataclasses.replace(ds, images=tuple(images), camera=cam, scale=ds.scale / 2**levels)


def _refine(objective: Callable[[EgoParams], float], best: EgoParams, best_val: float, *,
            offset_half_s: float, offset_step_s: float, mount_half_deg: float,
            mount_step_deg: float, rounds: int) -> tuple[EgoParams, float]:
    """Coordinate search: offset on a fine grid around the best, then the mount, `rounds` times."""
    for _ in range(rounds):
        start = best
        n = int(round(offset_half_s / offset_step_s))
        centre = best.offset_s
        for i in range(-n, n + 1):
            p = dataclasses.replace(best, offset_s=round(centre + i * offset_step_s, 4))
            v = objective(p)
            if v > best_val:
                best, best_val = p, v
        n = int(round(mount_half_deg / mount_step_deg))
        centre = best.mount_yaw_deg
        for i in range(-n, n + 1):
            p = dataclasses.replace(best, mount_yaw_deg=round((centre + i * mount_step_deg) % 360.0, 3))
            v = objective(p)
            if v > best_val:
                best, best_val = p, v
        if best == start:
            break
    return best, best_val


#: The coarse grid of clock offsets (s) that `fit_ego_params` searches by default.
OFFSETS_S: tuple[float, ...] = tuple(np.round(np.arange(-1.5, 1.5001, 0.1), 3))


def fit_ego_params(
    ds: RealDataset,
    poses: PoseSource,
    pairs: Sequence[int] | None = None,
    *,
    height_source: HeightSource = "relative",
    offsets_s: Sequence[float] = OFFSETS_S,
    mounts_deg: Sequence[float] = (0.0, 90.0, 180.0, 270.0),
    coarse_levels: int = 2,
    refine_levels: int = 1,
    final: bool = False,
    rounds: int = 2,
) -> tuple[EgoParams, float]:
    """Offset and mount yaw maximising the mean attitude-mode MSSIM over `pairs` (default all).

    Coarse to fine, because MSSIM only rewards an alignment within a few pixels: a grid of
    `offsets_s` × `mounts_deg` on the dataset `coarse_levels` pyramid steps down, then a coordinate
    refinement (offset ±0.2 s by 0.02 s, mount ±10° by 1°) `refine_levels` down, and with `final` a
    last one (±0.04 s by 0.01 s, ±2° by 0.5°) at the working scale.  Returns the parameters and their
    mean MSSIM at the last stage's scale.
    """
    pairs = usable_pairs(ds) if pairs is None else list(pairs)

    def objective_at(level_ds: RealDataset) -> Callable[[EgoParams], float]:
        return lambda p: _mean_attitude(level_ds, poses, pairs, p)

    coarse = objective_at(downscaled(ds, coarse_levels))
    best, best_val = EgoParams(0.0, 0.0, height_source), -math.inf
    for m in mounts_deg:
        for o in offsets_s:
            p = EgoParams(float(o), float(m), height_source)
            v = coarse(p)
            if v > best_val:
                best, best_val = p, v
    refine = objective_at(downscaled(ds, refine_levels))
    best, best_val = _refine(refine, best, refine(best), offset_half_s=0.2, offset_step_s=0.02,
                             mount_half_deg=10.0, mount_step_deg=1.0, rounds=rounds)
    if final:
        full = objective_at(ds)
        best, best_val = _refine(full, best, full(best), offset_half_s=0.04, offset_step_s=0.01,
                                 mount_half_deg=2.0, mount_step_deg=0.5, rounds=1)
    return best, best_val


def realcheck(
    root: Path | str,
    *,
    camera_params: Path | str | None = None,
    scale: float = 0.25,
    flatten: bool = False,
    holdout: bool = True,
    height_sources: Sequence[HeightSource] = HEIGHT_SOURCES,
    clocks: Sequence[Literal["boot", "recv"]] = ("boot", "recv"),
    fit_kwargs: dict | None = None,
) -> RealCheckReport:
    """Fit offset + mount per (height source, telemetry clock), keep the best, score every pair;
    two-fold hold-out.  Clock "boot": samples on the autopilot time mapped by the sync's
    ClockMapper; "recv": on the ground station's receive time (jittery, but immune to a mapping
    error).  Refuses (UserError) a set whose telemetry no searched offset brings over a scored
    pair of frames; warns on partial coverage and on an offset at an end of the search."""
    ds = load_dataset(root, camera_params=camera_params, scale=scale, flatten=flatten)
    fit_kwargs = dict(fit_kwargs or {})
    grid = tuple(fit_kwargs.get("offsets_s", OFFSETS_S))
    coverage = telemetry_coverage(ds, max(abs(o) for o in grid))
    if coverage is None:
        raise UserError(f"{root}: flight.tlog has no stretch with both attitude and position "
                        "(a pose needs both)")
    if not coverage["reachable_pairs"]:
        raise UserError(_coverage_error(root, coverage))
    usable = usable_pairs(ds)
    warnings: list[str] = []
    if ds.telemetry_damage is not None:
        # the fit and the scores change with what a damaged log lost (on a cut of cuav-2018-08-05
        # with 2000 flipped bytes: "beats on 1" pair instead of 3), and nothing said why
        warnings.append(ds.telemetry_damage.removeprefix("note: "))
    if coverage["fraction"] < 1.0:
        beyond = [k for k in usable if k not in coverage["reachable_pairs"]]
        warnings.append(f"the telemetry covers only {100 * coverage['fraction']:.0f} % of the "
                        f"frames' {coverage['frames_span_s']:.1f} s: outside it the poses are held "
                        "stale and those pairs' scores mean little"
                        + (" (pairs " + ", ".join(f"{k - 1}-{k}" for k in beyond)
                           + " beyond it at any offset searched)" if beyond else ""))
    sources = {c: PoseSource(ds.events, clock=c) for c in clocks}
    fits: dict[str, tuple[EgoParams, float]] = {}
    have = available_height_sources(ds.events)
    for clock in clocks:
        for source in height_sources:
            if source in have:
                p, v = fit_ego_params(ds, sources[clock], height_source=source, **fit_kwargs)
                fits[f"{source}/{clock}"] = (dataclasses.replace(p, clock=clock), v)
    if not fits:
        raise UserError(f"{root}: the telemetry has none of the height sources {list(height_sources)}")
    params = fits[max(fits, key=lambda s: fits[s][1])][0]
    if offset_at_edge(params.offset_s, grid):
        warnings.append(f"offset {params.offset_s:+.2f} s is at an end of its search "
                        f"({min(grid):+.2f}..{max(grid):+.2f} s): a fit at the bound is no fit; the "
                        "clocks differ by more, or the telemetry does not cover the frames")
    poses = sources[params.clock]
    skipped = tuple(k for k in range(1, len(ds.images)) if k not in usable)
    pairs = tuple(score_pair(ds, poses, k, params) for k in usable)
    folds: list[dict] = []
    n = len(usable)
    if holdout and n >= 4:
        halves = (usable[: n // 2], usable[n // 2 :])
        for fit_on, test_on in (halves, halves[::-1]):
            p, _ = fit_ego_params(ds, poses, fit_on, height_source=params.height_source, **fit_kwargs)
            p = dataclasses.replace(p, clock=params.clock)
            if offset_at_edge(p.offset_s, grid):
                warnings.append(f"hold-out fit on pairs {fit_on[0]}..{fit_on[-1]}: offset "
                                f"{p.offset_s:+.2f} s is at an end of its search: no fit")
            scored = [score_pair(ds, poses, k, p) for k in test_on]
            folds.append({
                "fit_pairs": fit_on, "test_pairs": test_on,
                "params": dataclasses.asdict(p),
                "test_mean": {m: round(float(np.nanmean([getattr(s, m) for s in scored])), 4)
                              for m in ("identity", "similarity", "attitude")},
                "test_wins_attitude": sum(1 for s in scored if s.attitude > s.identity),
            })
    return RealCheckReport(
        dataset=ds.name, params=params, pairs=pairs,
        height_sources={f"{s}/{c}": (fits[f"{s}/{c}"][1] if f"{s}/{c}" in fits else math.nan)
                        for c in clocks for s in height_sources},
        holdout=tuple(folds),
        scale=scale, flatten=flatten, skipped_pairs=skipped,
        live_height=streamed_height_figures(ds.events),
        coverage=coverage, warnings=tuple(warnings),
    )


# ------------------------------------------------------------------------------------------ CLI


def format_report(r: RealCheckReport) -> str:
    lines = [
        f"{r.dataset}: offset {r.params.offset_s:+.2f} s (tlog = camera + offset), mount yaw "
        f"{r.params.mount_yaw_deg:.1f}°, height from {r.params.height_source}, telemetry clock "
        f"{r.params.clock} "
        f"(scale {r.scale}, flatten {r.flatten})",
    ]
    lines += [f"  WARNING: {w}" for w in r.warnings]
    lines += [format_coverage(r.coverage), "  pair   dt_s  identity  similarity  attitude"]
    for p in r.pairs:
        lines.append(f"  {p.index - 1:2d}-{p.index:<2d} {p.dt_s:5.2f}   {p.identity:7.4f}   "
                     f"{p.similarity:9.4f}  {p.attitude:8.4f}")
    lines.append(f"  mean          {r.mean('identity'):7.4f}   {r.mean('similarity'):9.4f}  "
                 f"{r.mean('attitude'):8.4f}   (attitude beats identity on {r.wins('attitude')}/"
                 f"{len(r.pairs)} pairs, similarity on {r.wins('similarity')})")
    if r.skipped_pairs:
        lines.append(f"  not scored (frames > {MAX_PAIR_GAP_S} s apart): pairs "
                     + ", ".join(f"{k - 1}-{k}" for k in r.skipped_pairs))
    lines.append("  fit mean MSSIM (coarse-to-fine, at scale/2) by height source/clock: " + ", ".join(
        f"{k} {v:.4f}" if math.isfinite(v) else f"{k} absent" for k, v in r.height_sources.items()))
    for f in r.holdout:
        tm = f["test_mean"]
        lines.append(
            f"  hold-out: fit on pairs {f['fit_pairs'][0]}..{f['fit_pairs'][-1]} -> offset "
            f"{f['params']['offset_s']:+.2f} s mount {f['params']['mount_yaw_deg']:.1f}°; on pairs "
            f"{f['test_pairs'][0]}..{f['test_pairs'][-1]}: identity {tm['identity']:.4f} "
            f"similarity {tm['similarity']:.4f} attitude {tm['attitude']:.4f} "
            f"(attitude wins {f['test_wins_attitude']}/{len(f['test_pairs'])})")
    lines.append("  note: offset and mount are estimated from these same images"
                 + (" (see hold-out)" if r.holdout else
                    f" (no hold-out: {len(r.pairs)} pairs, it needs 4)" if len(r.pairs) < 4 else
                    " (no hold-out: --no-holdout)"))
    lines.append(format_streamed_height(r.live_height))
    return "\n".join(lines)


def format_method2(m: dict) -> str:
    """The Method 2 lines of the report (`segmentation_eval.real_figures`'s dict)."""
    def f(v):
        return "—" if v is None else f"{v:.4f}"

    reasons = ", ".join(f"{k} {v}" for k, v in sorted(m["refinement"].items())) or "none"
    return "\n".join([
        f"  Method 2 on {m['frames']} frames ({m['size']}), ego-motion from {m['ego']}:",
        f"    DFT refinement: mean MSSIM of the warped previous frame {f(m['mssim_before'])} -> "
        f"{f(m['mssim_after'])} over {m['pairs']} pairs ({reasons})",
        f"    background model: mean foreground fraction {f(m['foreground_fraction'])} over "
        f"{m['foreground_frames']} frames (after its first 3)",
    ])


def _run(args: argparse.Namespace) -> int:
    from onboard.segmentation_eval import real_figures

    root = Path(args.dataset_dir)
    if not (root / "flight.tlog").is_file():
        if args.no_method2 and root.is_dir():  # (a missing folder: real_figures names it)
            # Method 2 is all a frames-only set supports: without it this printed Method 2 anyway
            raise UserError(f"{root} has no flight.tlog, so Method 2 is all realcheck can run on "
                            f"it, and --no-method2 turns that off: nothing to check")
        # frames only: nothing to check the telemetry against, but the refinement (from the
        # identity, within a quarter of the frame) and the background model still run
        m2 = real_figures(root, scale=args.scale, camera_params=args.camera_params)
        if args.json:
            print(json.dumps({"dataset": m2["dataset"], "telemetry": None, "method2": m2}, indent=1))
        else:
            print(f"{m2['dataset']}: no flight.tlog, so no telemetry ego-motion to check; "
                  f"registered from the identity")
            print(format_method2(m2))
        return 0
    report = realcheck(root, camera_params=args.camera_params, scale=args.scale,
                       flatten=args.flatten, holdout=not args.no_holdout)
    m2 = None if args.no_method2 else real_figures(root, scale=args.scale,
                                                    camera_params=args.camera_params)
    if args.json:
        doc = report.to_json_dict()
        doc["method2"] = m2
        print(json.dumps(doc, indent=1))
        for w in report.warnings:  # on the terminal too: a script may keep only the figures
            print(f"warning: {w}", file=sys.stderr)
    else:
        print(format_report(report))
        if m2 is not None:
            print(format_method2(m2))
    return 0


def add_parser(subparsers) -> None:
    """Register ``onboard realcheck DATASET_DIR [--camera-params JSON] [--json]``."""
    p = subparsers.add_parser(
        "realcheck",
        help="score the telemetry ego-motion on a real cuav set (MSSIM vs no motion model)",
        description="Estimate the camera-telemetry time offset and the camera mount from the "
                    "images, then report per-pair MSSIM of the previous frame warped onto the current "
                    "one: identity, similarity (thesis eq. 4.12) and full attitude; then Method 2 "
                    "(DFT refinement + background model) on the same frames.  A set without "
                    "flight.tlog gets Method 2 only, registered from the identity.",
    )
    p.add_argument("dataset_dir", type=Path,
                   help="folder with YYYYMMDDhhmmssccZ frames (and flight.tlog)")
    p.add_argument("--camera-params", type=Path, default=None,
                   help="cuav camera params JSON (default: ../camera-params/ by frame size)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--scale", type=float, default=0.25, help="working scale of the frames (0.25)")
    p.add_argument("--flatten", action="store_true", help="divide out vignetting before scoring")
    p.add_argument("--no-holdout", action="store_true", help="skip the two-fold hold-out fit")
    p.add_argument("--no-method2", action="store_true",
                   help="skip Method 2 (DFT refinement + background model) on the frames")
    p.set_defaults(func=_run)
