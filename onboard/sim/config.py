"""Configuration and summary of a synthetic flight (frozen values crossing into `generate`).

Two camera rigs follow the thesis's experiments: a 752x480 camera at 15 fps and a 512x512 one at
8 fps.  Lens and sensor are chosen so that a pedestrian seen from 10–15 m is about 25x15 px, the
target size the source method was built for (DESIGN.md, "hard parts").  Three more (640x480 at
30 fps, 1280x720 at 25 fps, 320x256 at 9 fps) check that the pipeline is not tuned to those two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral
from pathlib import Path
from typing import Literal

from onboard.core.types import CameraModel

Scenario = Literal["hover", "hover-yaw", "transit", "climb", "log"]
RigName = Literal["752x480", "512x512", "640x480", "1280x720", "320x256"]

# FFV1 is lossless and round-trips exactly through opencv-python-headless (~0.5 MB per noisy
# 752x480 frame); MJPG at quality 95 is ~10x smaller but lossy.
VIDEO_CODECS: tuple[str, ...] = ("FFV1", "MJPG")
SCENARIOS: tuple[str, ...] = ("hover", "hover-yaw", "transit", "climb", "log")
DEFAULT_IMAGERY = Path(__file__).resolve().parents[1] / "data" / "aukerman-crop.jpg"
DEFAULT_TEXTURE_M_PER_PX = 0.05
DEFAULT_LOG = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "flights" / "arducopter-log171.bin"
#: gt/masks.npz labels are uint8, label = id + 1 (0 background): the target and at most 254 others
MAX_DISTRACTORS = 254


@dataclass(frozen=True, slots=True)
class Rig:
    """A camera as written to camera.toml (lens + sensor, DESIGN.md recording contract)."""

    name: str
    width_px: int
    height_px: int
    focal_length_mm: float
    sensor_width_mm: float
    sensor_height_mm: float
    fps: float

    def camera(self, mount_yaw_deg: float) -> CameraModel:
        return CameraModel.from_sensor(
            width_px=self.width_px,
            height_px=self.height_px,
            focal_length_mm=self.focal_length_mm,
            sensor_width_mm=self.sensor_width_mm,
            sensor_height_mm=self.sensor_height_mm,
            mount_yaw_deg=mount_yaw_deg,
            fps=self.fps,
        )


RIGS: dict[str, Rig] = {
    # 3.5 mm lens on a 1/3" 752x480 sensor (6 µm pixels): fx ≈ 584 px, 0.5 m at 12 m ≈ 24 px.
    "752x480": Rig("752x480", 752, 480, 3.5, 4.512, 2.88, 15.0),
    # 4 mm lens on a 512x512 sensor with 7.4 µm pixels: fx ≈ 540 px.
    "512x512": Rig("512x512", 512, 512, 4.0, 3.7888, 3.7888, 8.0),
    # Cameras beyond the thesis's, to check the pipeline is not tuned to its two frame sizes:
    # a VGA board camera (3.6 mm on 6 µm pixels: fx = 600 px) at 30 fps, an HD one (4 mm on 4 µm:
    # fx = 1000 px) at 25 fps, and a frame the size of a small thermal core (4.9 mm on 12 µm:
    # fx ≈ 408 px; rendered in colour all the same) at 9 fps.
    "640x480": Rig("640x480", 640, 480, 3.6, 3.84, 2.88, 30.0),
    "1280x720": Rig("1280x720", 1280, 720, 4.0, 5.12, 2.88, 25.0),
    "320x256": Rig("320x256", 320, 256, 4.9, 3.84, 3.072, 9.0),
}


def frame_count(seconds: float, fps: float) -> int:
    """Frames in a flight of `seconds` at `fps` (at least one): what `generate` writes."""
    return max(1, int(math.floor(seconds * fps)))


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Everything that decides a synthetic flight; the same config and seed give the same bytes.

    `imagery` None selects the bundled CC0 crop (onboard/data/ATTRIBUTION.md) at
    `texture_m_per_px` metres of ground per texture pixel.  `gps_only` omits GLOBAL_POSITION_INT so
    readers must fall back to GPS_RAW_INT (+ VFR_HUD/HOME_POSITION for height).  `brightness_change`
    is the relative gain change over the flight (0.2: the scene ends 20 % brighter).
    """

    scenario: str = "hover-yaw"
    rig: str = "752x480"
    seconds: float = 4.0
    seed: int = 0
    imagery: Path | None = None
    texture_m_per_px: float = DEFAULT_TEXTURE_M_PER_PX
    mount_yaw_deg: float = 0.0
    png: bool = False
    video_codec: str = "FFV1"
    gps_only: bool = False
    brightness_change: float = 0.0
    n_distractors: int = 3
    height_m: float = 12.0
    noise_grey: float = 2.0
    attitude_noise_deg: float = 0.25
    gps_error_m: float = 1.5
    fused_error_m: float = 0.3
    clock_drift_ppm: float = 20.0
    log_path: Path | None = None
    log_start_s: float = 18.0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r} (one of {', '.join(SCENARIOS)})")
        if self.rig not in RIGS:
            raise ValueError(f"unknown rig {self.rig!r} (one of {', '.join(RIGS)})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, Integral) or self.seed < 0:
            # numpy's SeedSequence said "expected non-negative integer", naming no flag
            raise ValueError(f"seed must be a whole number >= 0, got {self.seed}")
        if not (0.0 < self.seconds <= 600.0):
            raise ValueError(f"seconds must be in (0, 600], got {self.seconds}")
        if self.video_codec not in VIDEO_CODECS:
            raise ValueError(f"unknown video codec {self.video_codec!r} (one of {', '.join(VIDEO_CODECS)})")
        if not self.texture_m_per_px > 0.0:
            raise ValueError(f"texture_m_per_px must be positive, got {self.texture_m_per_px}")
        if not (2.0 <= self.height_m <= 200.0):
            raise ValueError(f"height_m must be in [2, 200], got {self.height_m}")
        if not 0 <= self.n_distractors <= MAX_DISTRACTORS:
            raise ValueError(f"n_distractors must be in [0, {MAX_DISTRACTORS}] (gt/masks.npz labels "
                             f"are uint8: the target and {MAX_DISTRACTORS} others), "
                             f"got {self.n_distractors}")
        if not (-0.9 < self.brightness_change < 2.0):
            raise ValueError(f"brightness_change must be in (-0.9, 2), got {self.brightness_change}")
        if not (math.isfinite(self.log_start_s) and self.log_start_s >= 0.0):
            # counted from take-off; the log's own span is checked where it is read (from_dataflash)
            raise ValueError(f"log_start_s must be a finite number of seconds >= 0 (after take-off), "
                             f"got {self.log_start_s}")


@dataclass(frozen=True, slots=True)
class SimSummary:
    """What `generate` wrote (one line of it is what the CLI prints)."""

    out_dir: Path
    scenario: str
    rig: str
    n_frames: int
    seconds: float
    n_packets: int
    n_objects: int
    target_visible_frames: int
    clock_offset_us: int
    imagery: str

    def line(self) -> str:
        return (
            f"sim {self.scenario} {self.rig}: {self.n_frames} frames over {self.seconds:.1f} s, "
            f"{self.n_packets} MAVLink packets, {self.n_objects} pedestrians (target visible in "
            f"{self.target_visible_frames} frames), clock offset {self.clock_offset_us} us -> {self.out_dir}"
        )
