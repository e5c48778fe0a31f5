"""Values that cross module borders: frozen, slotted, units in the field names.

Theory of operation
-------------------
Adapters (MAVLink reader, camera, tlog/MCAP readers) turn foreign objects into the events below and
stamp each one *once* with the companion clock (`recv_us`, integer microseconds).  Where the autopilot
gives its own time (`time_boot_ms` / `time_usec`) it is kept beside as `boot_us`; mapping the two is
the job of :mod:`onboard.core.timebase`.  The core never reads a clock.

Frames carry their *capture* time `t_us` on the companion clock.

Conventions (DESIGN.md): world frame NED in metres about an origin fix; body frame FRD; angles in
radians inside the core; pixel (x right, y down) with the origin at the top-left pixel's centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Union

import numpy as np

# --------------------------------------------------------------------------------------------
# Camera

#: The smallest camera side the pipeline can work with.  The smallest target the tracker takes
#: (`tracking.MIN_TARGET_PX`, 4 px a side) must fit within the largest share of the image it
#: takes (`tracking.MAX_TARGET_FRACTION`, half of it either way): below 8 px every operator's
#: box is refused.  It also keeps clear of the registration's limits below it: its raised-cosine
#: window (`cv2.createHanningWindow`) needs 2 px a side, the 5x5 Sobel pass 3 px
#: (`gradient.MIN_SIDE_PX`).  A 1 px wide or high camera used to be taken, and every frame after
#: the first was then an engine error (OpenCV's assertion on the window size).
MIN_CAMERA_SIDE_PX = 8


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Pinhole camera, nadir-mounted.

    `mount_yaw_rad` is the direction of image-up, clockwise from vehicle forward seen from above
    (0: image-up is forward; pi: image-up is backward).
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    mount_yaw_rad: float = 0.0
    fps: float = 15.0

    def __post_init__(self) -> None:
        # whole sizes and finite numbers: a 160.5 px width made every frame "corrupt", an
        # infinite focal length or a NaN principal point every frame an engine error
        if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                   for v in (self.width_px, self.height_px)):
            raise ValueError(f"camera size must be whole pixels, got {self.width_px}x{self.height_px}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"camera size must be positive, got {self.width_px}x{self.height_px}")
        if self.width_px < MIN_CAMERA_SIDE_PX or self.height_px < MIN_CAMERA_SIDE_PX:
            raise ValueError(f"camera size must be at least {MIN_CAMERA_SIDE_PX}x{MIN_CAMERA_SIDE_PX} px "
                             f"(no target fits in a smaller image), got {self.width_px}x{self.height_px}")
        if not (0 < self.fx_px < math.inf and 0 < self.fy_px < math.inf):
            raise ValueError(f"focal lengths must be positive and finite, got fx={self.fx_px} fy={self.fy_px}")
        if not (math.isfinite(self.cx_px) and math.isfinite(self.cy_px) and math.isfinite(self.mount_yaw_rad)):
            raise ValueError(f"principal point and mount must be finite, got cx={self.cx_px} cy={self.cy_px} "
                             f"mount={self.mount_yaw_rad}")
        if not (0 < self.fps < math.inf):
            raise ValueError(f"fps must be positive and finite, got {self.fps}")

    @classmethod
    def from_sensor(
        cls,
        *,
        width_px: int,
        height_px: int,
        focal_length_mm: float,
        sensor_width_mm: float,
        sensor_height_mm: float,
        mount_yaw_deg: float = 0.0,
        fps: float = 15.0,
    ) -> "CameraModel":
        """Intrinsics from lens and sensor size (thesis eq. 4.3: FOV_W = atan(W_sensor / 2f))."""
        if not (sensor_width_mm > 0 and sensor_height_mm > 0):
            raise ValueError(f"sensor size must be positive, got {sensor_width_mm}x{sensor_height_mm} mm")
        fx = focal_length_mm * width_px / sensor_width_mm
        fy = focal_length_mm * height_px / sensor_height_mm
        return cls(
            width_px=int(width_px),
            height_px=int(height_px),
            fx_px=float(fx),
            fy_px=float(fy),
            cx_px=(width_px - 1) / 2.0,
            cy_px=(height_px - 1) / 2.0,
            mount_yaw_rad=math.radians(mount_yaw_deg),
            fps=float(fps),
        )

    @property
    def K(self) -> np.ndarray:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @property
    def frame_period_us(self) -> int:
        return int(round(1e6 / self.fps))


# --------------------------------------------------------------------------------------------
# Telemetry events (as the adapters produce them)


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """MAVLink ATTITUDE (or ATTITUDE_QUATERNION converted to Euler ZYX).

    `body_rates_rad_s`: the body angular rates (p, q, r) about the forward, right and down axes,
    ATTITUDE's rollspeed / pitchspeed / yawspeed (through MAVSDK: its angular-velocity stream,
    paired by receipt); None where the source has none (an old log, a corrupt rate).
    """

    recv_us: int
    boot_us: int | None
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    body_rates_rad_s: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class PositionSample:
    """A position fix.

    `source` is "fused" for GLOBAL_POSITION_INT (the autopilot's EKF output) and "gps" for
    GPS_RAW_INT.  `alt_m` is altitude above mean sea level; `relative_alt_m` is height above home
    when the message carries it.  `h_acc_m` is the horizontal accuracy when reported; `vd_m_s` is
    the downward velocity (NED) where the message has one (GLOBAL_POSITION_INT.vz).
    """

    recv_us: int
    boot_us: int | None
    lat_deg: float
    lon_deg: float
    alt_m: float
    relative_alt_m: float | None
    source: Literal["fused", "gps"]
    fix_type: int = 3
    h_acc_m: float | None = None
    vn_m_s: float | None = None
    ve_m_s: float | None = None
    vd_m_s: float | None = None

    def is_fix(self, min_fix_type: int) -> bool:
        """Whether it says where the vehicle is: a fix of at least `min_fix_type`, latitude and
        longitude in range (NaN fails too), and not 0/0 (a receiver without a fix)."""
        return (self.fix_type >= min_fix_type and abs(self.lat_deg) <= 90.0
                and abs(self.lon_deg) <= 180.0 and not (self.lat_deg == 0.0 and self.lon_deg == 0.0))


@dataclass(frozen=True, slots=True)
class RangeSample:
    """Downward DISTANCE_SENSOR reading (height above the ground directly below)."""

    recv_us: int
    boot_us: int | None
    distance_m: float


@dataclass(frozen=True, slots=True)
class AltitudeSample:
    """Barometric/AMSL altitude without a position (VFR_HUD.alt)."""

    recv_us: int
    boot_us: int | None
    alt_m: float


@dataclass(frozen=True, slots=True)
class HomeSample:
    """HOME_POSITION: the take-off reference."""

    recv_us: int
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, slots=True)
class ClockSample:
    """A pair of clocks seen together: SYSTEM_TIME or TIMESYNC (boot_us on the autopilot's clock
    observed at companion time recv_us)."""

    recv_us: int
    boot_us: int


TelemetryEvent = Union[
    AttitudeSample, PositionSample, RangeSample, AltitudeSample, HomeSample, ClockSample
]


# --------------------------------------------------------------------------------------------
# Frames and commands


@dataclass(frozen=True, slots=True, eq=False)
class Frame:
    """One camera frame; `image` is HxWx3 uint8 BGR (or HxW gray), never modified by the core.

    `index` and `t_us` are stored as Python ints: a numpy int64 stamp went into the results,
    which then could not be written as JSON, and a NaN stamp into a published result."""

    index: int
    t_us: int
    image: np.ndarray

    def __post_init__(self) -> None:
        for name in ("index", "t_us"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise TypeError(f"frame {name} must be a number, got {type(value).__name__}")
            if isinstance(value, (float, np.floating)) and not math.isfinite(value):
                raise ValueError(f"frame {name} must be finite, got {value}")
            object.__setattr__(self, name, int(value))


@dataclass(frozen=True, slots=True)
class Box:
    """Axis-aligned box in pixels: top-left corner (x_px, y_px) and size."""

    x_px: float
    y_px: float
    w_px: float
    h_px: float

    @property
    def cx_px(self) -> float:
        return self.x_px + self.w_px / 2.0

    @property
    def cy_px(self) -> float:
        return self.y_px + self.h_px / 2.0

    @property
    def area_px2(self) -> float:
        return max(self.w_px, 0.0) * max(self.h_px, 0.0)

    def as_list(self) -> list[float]:
        return [round(self.x_px, 2), round(self.y_px, 2), round(self.w_px, 2), round(self.h_px, 2)]

    @classmethod
    def centred(cls, cx_px: float, cy_px: float, w_px: float, h_px: float) -> "Box":
        return cls(cx_px - w_px / 2.0, cy_px - h_px / 2.0, w_px, h_px)

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.x_px, self.y_px, self.w_px, self.h_px))


@dataclass(frozen=True, slots=True)
class SelectTarget:
    """Operator picks a target: box in pixels of the frame with `frame_index` (or the next one)."""

    box: Box
    frame_index: int | None = None


@dataclass(frozen=True, slots=True)
class StopTracking:
    pass


Command = Union[SelectTarget, StopTracking]


# --------------------------------------------------------------------------------------------
# Pose and results


@dataclass(frozen=True, slots=True)
class Pose:
    """Vehicle pose at one companion time.

    `north_m`, `east_m` in the local NED frame about the origin; `height_m` above the ground
    (take-off level).  `issues` lists why this pose is degraded (empty when all inputs were fresh).
    """

    t_us: int
    north_m: float
    east_m: float
    height_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    issues: tuple[str, ...] = ()


# The statuses of a frame the engine reported and skipped (Engine.report_corrupt_frame, a frame whose
# work raised): its result holds no motion, and the next frame's motion spans it.
SKIPPED_FRAME_STATUSES = ("corrupt frame: ", "engine error (")


def frame_was_skipped(status: str) -> bool:
    """True for the result of a frame the engine skipped (see `SKIPPED_FRAME_STATUSES`)."""
    return status.startswith(SKIPPED_FRAME_STATUSES)


@dataclass(frozen=True, slots=True)
class FrameResult:
    """One line of results.jsonl (DESIGN.md contract)."""

    frame: int
    t_us: int
    prev_from_cur: tuple[float, ...] | None
    track: Box | None
    score: float | None
    window: Box | None
    objects: tuple[Box, ...]
    ms: float
    status: str
    pose: Pose | None = None
    mask: np.ndarray | None = field(default=None, compare=False, repr=False)

    def to_json_dict(self) -> dict:
        return {
            "frame": self.frame,
            "t_us": self.t_us,
            "prev_from_cur": None
            if self.prev_from_cur is None
            else [float(f"{v:.9g}") for v in self.prev_from_cur],
            "track": None if self.track is None else self.track.as_list(),
            "score": None if self.score is None else round(float(self.score), 4),
            "window": None if self.window is None else self.window.as_list(),
            "objects": [b.as_list() for b in self.objects],
            "ms": round(float(self.ms), 3),
            "status": self.status,
        }


@dataclass(frozen=True, slots=True)
class WorkPlan:
    """What the frame budget allows for one frame."""

    segment: bool = True
    refine: bool = True
