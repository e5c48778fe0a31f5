"""The core's settings: the frozen dataclasses that `[sync]`, `[tracker]`, `[background]` and
`[engine]` in a service config become.

Why a module of their own: the service checks its config and says hello on the MAVLink link
before it loads the numeric code (filterpy and scipy, numba's kernels, OpenCV: about 2 s of
imports on the 2-core dev VM), so these classes import nothing heavy.  Each module that
uses one re-exports it (``from onboard.core.sync import SyncConfig`` works as before); the
reasons for the numbers are given here, next to them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from .geometry import EgoMode
from .timebase import TimebaseConfig


#: The position sources tried, in order, for each `SyncConfig.position_source` (DESIGN.md: the
#: fused estimate, GLOBAL_POSITION_INT, before the raw GPS_RAW_INT).
POSITION_SOURCES = {"auto": ("fused", "gps"), "fused": ("fused",), "gps": ("gps",)}


@dataclass(frozen=True, slots=True)
class SyncConfig:
    # A frame is processed once telemetry received up to capture + lookahead is in (live: the
    # service waits that long; replay: the merge orders it so), so the attitude around the capture
    # time is interpolated, not extrapolated.
    lookahead_us: int = 10_000  # telemetry-only ego: 2.7 px median vs 2.4 at 15-20 ms; refined: 0.34 vs 0.26 px
    attitude: Literal["fit", "slerp", "latest"] = "fit"
    attitude_fit_us: int = 150_000
    attitude_fit_order: int = 1
    # Where the window holds samples on both sides of t (post-flight), the fit interpolates and a
    # quadratic follows a yaw sweep without the line's bias (telemetry-only ego on a 512x512
    # hover-yaw replayed with --smooth: 3.4 -> 1.4 px median).  Live the window ends 10 ms after t
    # and the fit extrapolates, where the line is better (3.1 px against 3.4 for a quadratic).
    attitude_fit_order_two_sided: int = 2
    # Use ATTITUDE's body rates where every sample in the window has them: the turn between the
    # samples is the gyro's (`TelemetrySync._gyro_fit`), and between sparse samples a cubic that
    # keeps each sample's rate (`_rate_hermite`).  False: the polynomial / slerp alone.
    attitude_rates: bool = True
    # The gyro fit's window, ±: the rates carry each sample to t, so a wider window averages more
    # angle noise without a polynomial's bias.  Measured on a 6 s Seneca IMG_0474 512x512 transit
    # at 8 fps (seed 41), the yaw error of the frame-to-frame ego-motion at the frame's corner:
    # 0.90 px by the polynomial over ±150 ms; by the rates 0.41 px over ±150 ms, 0.22 over ±300,
    # 0.13 over ±500, 0.10 over ±1000 (twice the samples to carry per look-up).
    attitude_gyro_fit_us: int = 500_000
    # Height: a constant-velocity Kalman filter per source, predicted to the frame time (the
    # sample after it has rarely arrived: relative altitude comes at 3-10 Hz), helped by the
    # vertical velocity GLOBAL_POSITION_INT carries; or "latest": interpolated, the latest held.
    height: Literal["kalman", "latest"] = "kalman"
    height_sigma_m: float = 0.05  # relative altitude, rangefinder, baro; GPS altitude: gps_sigma_m
    vertical_velocity_sigma_m_s: float = 0.1
    height_gate_sigma: float = 5.0
    climb_check_us: int = 2_000_000  # a reported climb rate is used once it matches the heights over ≥ half this
    velocity_check_us: int = 2_000_000  # the same for vn/ve against the fused positions
    position_source: Literal["auto", "fused", "gps"] = "auto"
    smooth: bool = False
    stale_attitude_us: int = 100_000
    stale_position_us: int = 1_000_000
    stale_height_us: int = 1_000_000
    fused_sigma_m: float = 0.3
    gps_sigma_m: float = 1.5
    velocity_sigma_m_s: float = 0.3
    accel_sigma_m_s2: float = 2.0
    min_fix_type: int = 3
    # A fix whose innovation is beyond this many standard deviations (chi-square on 2 dof:
    # 5 sigma ~ p 4e-6) is a glitch, not motion: it is rejected and counted.  After
    # `gate_reset_fixes` rejections in a row spanning at least `gate_reset_us` the filter restarts
    # on the new fixes (a real jump, e.g. a new GPS reference); shorter excursions are glitches.
    gate_sigma: float = 5.0
    gate_reset_fixes: int = 5
    gate_reset_us: int = 3_000_000
    history_s: float = 120.0  # each buffer keeps this much before the latest telemetry (live)
    # A sample stamped more than this ahead of all the telemetry before it is refused as a corrupt
    # time unless the next one confirms the jump (a link back after a gap, a companion clock
    # stepped forward): taken, one stamped an hour ahead froze the position (every later fix out
    # of order), one at 2**62 µs made the smoother's matrices singular.
    max_ahead_us: int = 10_000_000
    # An altitude (relative, baro, GPS) jump faster than max_climb_m_s (a multirotor climbs or
    # sinks at well under it) plus height_jump_margin_m is a glitch until the next sample confirms
    # it (a real step, e.g. an EKF altitude reset); the rangefinder may step (a roof), it is exempt.
    max_climb_m_s: float = 30.0
    height_jump_margin_m: float = 2.0
    max_height_m: float = 20_000.0  # a height or altitude beyond ±this is corrupt (refused)
    timebase: TimebaseConfig = TimebaseConfig()


Interpolation = Literal["auto", "nearest", "linear"]

#: The frame rate the background model's other defaults were tuned at (the thesis's 752x480
#: camera); `BackgroundConfig.alpha` assumes it where the rate is unknown.
REFERENCE_FPS = 15.0


@dataclass(frozen=True, slots=True)
class BackgroundConfig:
    """Parameters of the warped mixture (defaults tuned on synthetic flights at 15 fps)."""

    n_components: int = 3                # K, 1..4
    # α, the learning rate per frame: high, as the thesis recommends for a moving camera.  Set as
    # a time constant τ, α = 1/(τ·fps) at the camera's frame rate (`alpha`), so that the model
    # forgets at the same pace in seconds at 8 fps as at 30; `learning_rate` sets α per frame
    # instead.  τ = 1.8 s: α 0.037 at 15 fps, 0.069 at 8, 0.019 at 30 (the former fixed 0.03 was
    # 2.2 s at 15 fps but 4.2 s at 8 and 1.1 s at 30; measured, docs/method2.md "Learning time").
    learning_time_s: float = 1.8
    learning_rate: float | None = None
    match_sigma: float = 2.5             # λ: match within λσ (per-channel RMS distance)
    background_ratio: float = 0.5        # T: weight mass that counts as background (0.6, 0.7: no gain, docs/method2.md "Ghosts")
    initial_variance: float = 15.0**2    # σ²_init of a new component ("high variance")
    min_variance: float = 4.0**2         # floor: keeps sensor noise and warp error from flagging
    max_variance: float = 40.0**2
    initial_weight: float = 0.05         # weight of a component created by a non-matching pixel
    # A pixel's first updates after its initialisation (the first frame, its exposure by the
    # moving camera, a ghost re-learned) learn the dominant component at 1/(n+1) at the n-th
    # when that is faster than α/w: the running mean and variance of the frames seen so far
    # (KaewTraKulPong and Bowden's start-up), so σ² is the ground's own within a few frames
    # instead of still relaxing from its initial value for ~3/α.
    fast_start: bool = True
    # "auto": nearest when the (snapped) map is an integer translation — an exact copy — else
    # bilinear for the dominant component (nearest for the rest: measured F1 0.904 vs 0.905 with
    # everything bilinear, for 40 % less warp time; the weights nearest too since 2026-12-18:
    # F1 the same at 12 m, higher from 25-70 m, the pass 0.3-0.7 ms faster); nearest under a
    # slow yaw rounds sub-pixel rotation away every frame and the model drifts (measured F1 0.29 vs
    # 0.88 at 0.004 rad/frame); "nearest" is the thesis's choice, "linear" resamples everything.
    interpolation: Interpolation = "auto"
    compensate_gain: bool = True         # global brightness step -> rescale the means
    gain_tolerance: float = 0.03         # relative gain change that triggers a rescale
    gain_grid_px: int = 16               # spacing of the sparse grid the gain is measured on (1024 px at 512²)
    open_px: int = 3                     # morphological opening of the mask (0: raw mask)
    # components smaller than this on the ground are specks (blobs.speck_area_px: 4..30 px)
    min_object_m2: float = 0.06
    # a blob is a ghost (something that left, see ghosts.py) when the model's colour under it
    # differs from the ground around it this many times more than the frame's does; 0: off
    ghost_ratio: float = 3.0

    def alpha(self, fps: float | None, *, elapsed_s: float | None = None) -> float:
        """α of one update: `learning_rate` when set (per frame, whatever the time), else
        elapsed_s/learning_time_s when the time since the model's previous update is known and
        positive (a frame the budget or the camera dropped counts), else 1/(learning_time_s·fps);
        at most 1.  An unknown frame rate counts as REFERENCE_FPS."""
        if self.learning_rate is not None:
            return float(self.learning_rate)
        if elapsed_s is not None and elapsed_s > 0.0 and math.isfinite(elapsed_s):
            return min(1.0, elapsed_s / self.learning_time_s)
        rate = REFERENCE_FPS if fps is None or not fps > 0.0 else float(fps)
        return min(1.0, 1.0 / (self.learning_time_s * rate))

    def __post_init__(self) -> None:
        if not 1 <= self.n_components <= 4:
            raise ValueError(f"n_components must be in 1..4, got {self.n_components}")
        if self.learning_rate is not None and not 0.0 < self.learning_rate <= 1.0:
            raise ValueError(f"learning_rate must be in (0, 1], got {self.learning_rate}")
        if not self.learning_time_s > 0.0:
            raise ValueError(f"learning_time_s must be positive, got {self.learning_time_s}")
        if not 0.0 < self.background_ratio <= 1.0:
            raise ValueError(f"background_ratio must be in (0, 1], got {self.background_ratio}")
        if not 0.0 < self.min_variance <= self.initial_variance <= self.max_variance:
            raise ValueError("need 0 < min_variance <= initial_variance <= max_variance")
        if self.match_sigma <= 0.0:
            raise ValueError(f"match_sigma must be positive, got {self.match_sigma}")
        if self.interpolation not in ("auto", "nearest", "linear"):
            raise ValueError(
                f"interpolation must be 'auto', 'nearest' or 'linear', got {self.interpolation!r}"
            )
        if not self.ghost_ratio >= 0.0:
            raise ValueError(f"ghost_ratio must be >= 0 (0: off), got {self.ghost_ratio}")
        if not self.min_object_m2 >= 0.0:
            raise ValueError(f"min_object_m2 must be >= 0, got {self.min_object_m2}")
        if self.gain_grid_px < 1 or self.open_px < 0:
            raise ValueError("gain_grid_px must be >= 1 and open_px >= 0")


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Tuning of :class:`TargetTracker` (defaults measured on synthetic flights, see tests)."""

    window_factor: float = 2.0  # search window sides / target sides (Sec. 4.4.2)
    # Relative target sizes tried when the ego-motion is unknown or unused (baseline).  With the
    # ego-motion the scale comes from the altitude ratio (eq. 4.10) and a scale search only adds a
    # shrinking bias (measured: mean IoU 0.80 -> 0.97 on the 90° yaw flight without it).
    scales: tuple[float, ...] = (0.95, 1.0, 1.05)
    scales_with_ego: tuple[float, ...] = (1.0,)
    scale_gain: float = 0.3  # smoothing of the size estimate (scale search alone is noisy)
    stride_px: int = 2  # coarse search stride, refined to 1 px around the best
    rho0: float = 3.0  # score = exp(-rho / rho0)
    min_score: float = 0.25  # below it: "low-score", coast on the prediction
    lost_after_frames: int = 30  # consecutive low-score frames before the track is dropped
    model_history: int = 10  # T recent models in the Riemannian mean
    anchor_weight: float = 0.3  # weight of the first (operator-selected) model in that mean
    eps: float = 1e-4  # regularisation ε·I of the covariances
    motion_prior: bool = True  # Kalman prediction of the target's own walk
    motion_weight: float = 0.05  # penalty per unit squared Mahalanobis distance to the prediction
    max_target_speed_m_s: float = 2.5  # bound on the walk (DESIGN.md)
    nominal_height_m: float = 10.0  # height used for that bound when the step gives none
    accel_var_px2: float = 0.5  # process noise of the constant-velocity model, px²/frame⁴
    # longest gap (in camera frames) the walk is extrapolated over: after a longer one (a stalled
    # camera) a constant velocity says little, so the prediction goes this far and no further
    max_predict_frames: int = 15
    meas_sigma_px: float = 1.5  # measurement noise of a good covariance match
    foreground_weight: float = 1.5  # bonus per unit foreground fraction in a candidate
    # Shape assumed for the reported axis-aligned box of the turned footprint: "ellipse" (the box's
    # inscribed ellipse, fits people seen from above) or "rectangle" (exact for box-like targets).
    footprint: str = "ellipse"
    # People seen from above carry their long axis (the shoulders) across their walking direction:
    # once the ground-compensated walk is clear, turn the footprint to match it (the yaw alone only
    # explains the vehicle's turns, not the target's own).
    heading_from_walk: bool = True
    heading_min_speed_m_s: float = 0.5
    heading_min_aspect: float = 1.25
    heading_gain: float = 0.25
    heading_after_frames: int = 5

    def __post_init__(self) -> None:
        if not self.window_factor > 1.0:
            raise ValueError(f"window_factor must exceed 1, got {self.window_factor}")
        for scales in (self.scales, self.scales_with_ego):
            if not scales or any(not s > 0 for s in scales):
                raise ValueError(f"scales must be non-empty and positive, got {scales}")
        if (self.stride_px < 1 or self.model_history < 1 or self.lost_after_frames < 1
                or self.max_predict_frames < 1):
            raise ValueError("stride_px, model_history, lost_after_frames and max_predict_frames must be >= 1")
        if not (0.0 <= self.anchor_weight < 1.0):
            raise ValueError(f"anchor_weight must be in [0, 1), got {self.anchor_weight}")
        if self.footprint not in ("ellipse", "rectangle"):
            raise ValueError(f"footprint must be 'ellipse' or 'rectangle', got {self.footprint!r}")


@dataclass(frozen=True, slots=True)
class EngineConfig:
    ego_mode: EgoMode = "attitude"
    correction: bool = True
    segment: bool = True
    refine: bool = True
    gps_error_m: float = 2.5
    # Frames kept so a target picked on an older frame (the operator's preview lags the camera)
    # can be started there and carried forward to the current frame.
    select_history_frames: int = 30  # 2 s at 15 fps; each frame held costs ~1.4 MB at 752x480
    sync: SyncConfig = field(default_factory=SyncConfig)
    tracker: TrackerConfig | None = None  # None = its defaults
    background: BackgroundConfig | None = None  # None = its defaults
