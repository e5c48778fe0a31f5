"""Telemetry-corrected region-covariance target tracker (thesis Sec. 4.3.1 and 4.4.2).

Theory of operation
-------------------
State, all in the current frame's pixels: the target centre and its own velocity (a constant
velocity Kalman filter, filterpy's pure ``predict``/``update``), the footprint's unrotated size
(w, h) and orientation θ relative to the operator's selection, and the recent covariance models.

Each ``step``:

1. **Ego-motion** (corrected mode): the centre is carried by ``inv(prev_from_cur)`` and the velocity,
   size and orientation by its local Jacobian (:mod:`onboard.core.window`, eqs. 4.9–4.11 done
   right).  The Kalman state thereby lives in *ground-compensated* coordinates: the ego-motion tells
   where the ground went, the filter only has to model the target's own walk.
2. **Prediction** of the walk (constant velocity, speed bounded by ``max_target_speed_m_s``).
3. **Search window**: sides ``window_factor`` (2, Sec. 4.4.2) times the footprint, centred on the
   prediction and turned by θ.  Only that patch is resampled (``cv2.warpAffine``) into the target's
   own upright frame, so the template and the search share one orientation whatever the yaw did.
4. **Covariance search** (:mod:`onboard.core.covariance`) over positions and scales in the patch,
   with two priors added to ρ: a Mahalanobis penalty from the Kalman innovation covariance (the
   plain search drifts onto ground texture, DESIGN.md) and, when the background model supplies a
   foreground mask, a bonus for the fraction of moving pixels in the candidate.
5. **Report** the axis-aligned box of the rotated footprint (24×14 becomes 14×24 after 90° yaw;
   in between, the extent of the box's inscribed ellipse — people seen from above — by default),
   the window's axis-aligned extent, and score = exp(-ρ/ρ0).  Good matches update the filter and
   the model (affine-invariant mean of the last T models with the first one kept as an anchor);
   poor ones coast on the prediction and leave the model alone.

``corrected=False`` is the thesis baseline: the same tracker with the window centred on the last
box, no ego-motion, no rotation and no prediction.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update

from .covariance import (
    feature_image,
    integral_stats,
    rect_covariances,
    region_covariance,
    riemannian_mean,
    search,
)
from .settings import TrackerConfig
from .types import Box, CameraModel
from .window import local_similarity, rotated_aabb, rotated_ellipse_aabb

_MARGIN_PX = 2  # extra patch border so the Sobel derivatives of the window are not border-made
# the target's size limits, for the operator's box (`engine.validate_roi`) and for the target the
# ego-motion carries (`TargetTracker._size_problem`): at least this many pixels a side, and at
# most this fraction of the image either way
MIN_TARGET_PX = 4.0
MAX_TARGET_FRACTION = 0.5


@dataclass(frozen=True, slots=True)
class TrackStep:
    """What one frame gave: box and window are axis-aligned, score in [0, 1] (higher is better)."""

    box: Box | None
    score: float | None
    window: Box | None
    status: str


def _rotation(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


class TargetTracker:
    """One operator-selected target; see the module docstring for the algorithm."""

    def __init__(self, camera: CameraModel, config: TrackerConfig | None = None) -> None:
        self.camera = camera
        self.config = config or TrackerConfig()
        self._active = False

    @property
    def active(self) -> bool:
        return self._active

    @property
    def centre_px(self) -> tuple[float, float] | None:
        """Where the target is in the last frame tracked (None when inactive)."""
        return (float(self._x[0]), float(self._x[2])) if self._active else None

    # ----------------------------------------------------------------------------------------
    def start(self, image: np.ndarray, box: Box) -> None:
        """Take the operator's box in `image` as the target (its model is the box's covariance)."""
        if not box.is_finite() or box.w_px < MIN_TARGET_PX or box.h_px < MIN_TARGET_PX:
            raise ValueError(f"target box too small or not finite: {box}")
        self._size = np.array([box.w_px, box.h_px], dtype=float)
        self._theta = 0.0  # footprint orientation in the image (yaw turns and the target's own)
        self._good = 0
        patch = self._patch(image, np.array([box.cx_px, box.cy_px]), self._size)
        feats = feature_image(patch)[_MARGIN_PX:-_MARGIN_PX, _MARGIN_PX:-_MARGIN_PX]
        model = region_covariance(feats)
        self._anchor = model
        self._models: deque[np.ndarray] = deque([model], maxlen=self.config.model_history)
        self._model = model
        self._x = np.array([box.cx_px, 0.0, box.cy_px, 0.0])
        self._p = np.diag([1.0, 4.0, 1.0, 4.0])
        self._low = 0
        self._out = 0  # frames in a row the target's centre has been beyond the image's edge
        self._active = True

    def stop(self) -> None:
        self._active = False

    # ----------------------------------------------------------------------------------------
    def step(
        self,
        image: np.ndarray,
        prev_from_cur: np.ndarray | None,
        *,
        foreground: np.ndarray | None = None,
        corrected: bool = True,
        height_m: float | None = None,
        frames_elapsed: int = 1,
    ) -> TrackStep:
        """Track into `image` given the frame's ego-motion (current pixel -> previous pixel).

        `prev_from_cur=None`: ego-motion unknown, the window is not corrected (said in status).
        `foreground`: uint8 0/255 mask of the background model, same size as the image.
        `height_m`: height above ground, only for the bound on the target's speed in pixels.
        `frames_elapsed`: camera frames since the last step (more than 1 after dropped or corrupt
        frames): the walk is predicted over that time, its uncertainty grown with it, up to
        `max_predict_frames`.  Measured through the engine (tracker only, as the budget runs it
        on a loaded board) on 16 synthetic flights with every other frame dropped: PASCAL 0.83
        on average, against 0.48 with every step predicted over one frame interval, which leaves
        a brisk walker a whole step from the window's centre (better on 14 flights, 0.52 -> 0.48
        on one; both lose the two 8 fps 512² transits, 4 fps once halved).
        """
        if not self._active:
            return TrackStep(box=None, score=None, window=None, status="inactive")
        cfg = self.config
        notes: list[str] = []
        scales = cfg.scales
        if corrected and prev_from_cur is not None:
            self._apply_ego_motion(np.asarray(prev_from_cur, dtype=float))
            scales = cfg.scales_with_ego
            why = self._size_problem()
            if why is not None:
                self._active = False
                return TrackStep(box=None, score=None, window=None, status=f"lost: {why}")
        elif corrected:
            notes.append("no ego-motion: window not corrected")

        predicted = corrected and cfg.motion_prior
        if predicted:
            dt = float(min(max(int(frames_elapsed), 1), cfg.max_predict_frames))
            q = Q_discrete_white_noise(dim=2, dt=dt, var=cfg.accel_var_px2, block_size=2)
            f = np.array([[1.0, dt, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, dt], [0, 0, 0, 1.0]])
            self._x, self._p = kf_predict(self._x, self._p, F=f, Q=q)
        centre = self._x[[0, 2]].copy()
        win_size = self._size * cfg.window_factor
        window = Box.centred(centre[0], centre[1], *rotated_aabb(win_size[0], win_size[1], self._theta))
        if not self._overlaps_image(window):
            self._active = False
            return TrackStep(box=None, score=None, window=window, status="lost: window left the image")

        patch = self._patch(image, centre, win_size)
        feats = feature_image(patch)[_MARGIN_PX:-_MARGIN_PX, _MARGIN_PX:-_MARGIN_PX]
        stats = integral_stats(feats)
        ph, pw = feats.shape[:2]
        uc = np.array([(pw - 1) / 2.0, (ph - 1) / 2.0])
        rot = _rotation(self._theta)
        penalty = self._penalty(
            rot, uc, centre, pw, ph, foreground if foreground is not None else None, predicted
        )
        found = search(
            stats,
            self._model,
            (self._size[0], self._size[1]),
            scales=scales,
            stride=cfg.stride_px,
            penalty=penalty,
            eps=cfg.eps,
        )
        if found is None:
            self._active = False
            return TrackStep(box=None, score=None, window=window, status="lost: no candidate fits")

        score = math.exp(-found.rho / cfg.rho0)
        u_best = np.array([found.x_px + (found.w_px - 1) / 2.0, found.y_px + (found.h_px - 1) / 2.0])
        z = centre + rot @ (u_best - uc)
        if not self._inside_image(z):
            # the best candidate is centred beyond the edge, on the border rows the patch
            # replicates: no measurement, the state and the model stay as predicted
            return self._out_of_view(window, frames_elapsed)
        if score >= cfg.min_score:
            self._low = 0
            self._good += 1
            status = "ok"
            r = np.eye(2) * cfg.meas_sigma_px**2
            if predicted:
                self._x, self._p = kf_update(self._x, self._p, z, r, H=_H)
            else:
                self._x = np.array([z[0], 0.0, z[1], 0.0])
            self._size = self._size * (1.0 + cfg.scale_gain * (found.scale - 1.0))
            cov = rect_covariances(stats, found.x_px, found.y_px, found.w_px, found.h_px)[0]
            self._update_model(cov)
        else:
            self._low += 1
            status = "low-score"
            if not predicted:
                self._x = np.array([z[0], 0.0, z[1], 0.0])
            if self._low >= cfg.lost_after_frames:
                self._active = False
                status = "lost: low score for too long"
        if self._active and (why := self._size_problem()) is not None:  # grown or shrunk by the search
            self._active = False
            return TrackStep(box=None, score=score, window=window, status=f"lost: {why}")
        self._bound_speed(height_m)
        if predicted and cfg.heading_from_walk:
            self._turn_with_walk(height_m)
        extent = rotated_ellipse_aabb if cfg.footprint == "ellipse" else rotated_aabb
        w, h = extent(self._size[0], self._size[1], self._theta)
        box = Box.centred(float(self._x[0]), float(self._x[2]), w, h)
        if not self._inside_image(np.array([box.cx_px, box.cy_px])):
            return self._out_of_view(window, frames_elapsed)
        self._out = 0
        return TrackStep(box=box, score=score, window=window, status="; ".join([status, *notes]))

    def _out_of_view(self, window: Box, frames_elapsed: int) -> TrackStep:
        """The target's centre is beyond the image's edge (the search's best candidate's, or the
        track's): no box (more than half of the target is out, and the search there matched the
        border pixels the patch replicates: a box wholly above a 512² image came back "ok" at 0.9,
        frame after frame); its position is carried by the ego-motion (and its walk) for up to
        `max_predict_frames`, so a target the vehicle's motion takes out and brings back is found
        again; then it is lost.  Measured over the sixteen 8 s transits (512² and 752×480, seeds
        1-8): mean PASCAL 0.826 searching the border (26 tracks reported with the target out of
        view), 0.836 lost at the first frame out, 0.839 carried (none reported out of view; the
        512² seed 3, whose target walks back in, 0.956 / 0.886 / 0.932)."""
        self._out += max(int(frames_elapsed), 1)
        if self._out > self.config.max_predict_frames:
            self._active = False
            return TrackStep(box=None, score=None, window=window, status="lost: target left the image")
        return TrackStep(box=None, score=None, window=window,
                         status=f"target out of view ({self._out} frame{'s' if self._out != 1 else ''})")

    def _size_problem(self) -> str | None:
        """Why the target, carried by the ego-motion's scale, can no longer be tracked: the
        operator's limits (at least 4x4 px, at most half the image, `validate_roi`).  A height
        sample 1000 m off made a 16 px target 1333 px on a 160 px image: 8.6 GB and 7 s a frame
        of search, every frame "ok"."""
        w_px, h_px = float(self._size[0]), float(self._size[1])
        if not (math.isfinite(w_px) and math.isfinite(h_px)):
            return "the ego-motion made the target's size non-finite"
        if (w_px > self.camera.width_px * MAX_TARGET_FRACTION
                or h_px > self.camera.height_px * MAX_TARGET_FRACTION):
            return f"target grew to {w_px:.0f}x{h_px:.0f} px, larger than half the image"
        if w_px < MIN_TARGET_PX or h_px < MIN_TARGET_PX:
            return f"target shrank to {w_px:.1f}x{h_px:.1f} px, smaller than 4x4"
        return None

    # ----------------------------------------------------------------------------------------
    def _apply_ego_motion(self, prev_from_cur: np.ndarray) -> None:
        """Carry centre, velocity, size and orientation into the current frame (window.py)."""
        cur_from_prev = np.linalg.inv(prev_from_cur)
        cx, cy = float(self._x[0]), float(self._x[2])
        p = cur_from_prev @ np.array([cx, cy, 1.0])
        angle, scale = local_similarity(cur_from_prev, cx, cy)
        jac = scale * _rotation(angle)
        t = np.zeros((4, 4))
        t[np.ix_([0, 2], [0, 2])] = jac
        t[np.ix_([1, 3], [1, 3])] = jac
        self._x = t @ self._x
        self._x[0], self._x[2] = p[0] / p[2], p[1] / p[2]
        self._p = t @ self._p @ t.T
        self._size = self._size * scale
        self._theta += angle

    def _penalty(self, rot, uc, centre, pw, ph, foreground, predicted):  # type: ignore[no-untyped-def]
        """Cost added to ρ per candidate: motion prior and foreground bonus (module docstring)."""
        cfg = self.config
        terms = []
        if predicted and cfg.motion_weight > 0.0:
            # Innovation covariance of the position, seen in the patch's (rotated) axes.
            s_img = self._p[np.ix_([0, 2], [0, 2])] + np.eye(2) * cfg.meas_sigma_px**2
            s_inv = np.linalg.inv(rot.T @ s_img @ rot)
            u_pred = uc  # the patch is centred on the prediction

            def motion(x0, y0, w, h):  # type: ignore[no-untyped-def]
                dx = x0 + (w - 1) / 2.0 - u_pred[0]
                dy = y0 + (h - 1) / 2.0 - u_pred[1]
                m2 = s_inv[0, 0] * dx * dx + 2 * s_inv[0, 1] * dx * dy + s_inv[1, 1] * dy * dy
                return cfg.motion_weight * m2

            terms.append(motion)
        if foreground is not None and cfg.foreground_weight > 0.0:
            if foreground.shape[:2] != (self.camera.height_px, self.camera.width_px):
                raise ValueError(
                    f"foreground mask is {foreground.shape[:2]}, image is "
                    f"{self.camera.height_px}x{self.camera.width_px}"
                )
            m = self._patch(foreground, centre, self._size * cfg.window_factor, nearest=True)
            m = m[_MARGIN_PX:-_MARGIN_PX, _MARGIN_PX:-_MARGIN_PX].astype(np.float64) / 255.0
            table = np.zeros((ph + 1, pw + 1))
            table[1:, 1:] = m.cumsum(0).cumsum(1)

            def fg(x0, y0, w, h):  # type: ignore[no-untyped-def]
                s = table[y0 + h, x0 + w] - table[y0, x0 + w] - table[y0 + h, x0] + table[y0, x0]
                return -cfg.foreground_weight * s / (w * h)

            terms.append(fg)
        if not terms:
            return None
        return lambda x0, y0, w, h: sum(t(x0, y0, w, h) for t in terms)

    def _patch(self, image: np.ndarray, centre: np.ndarray, size: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Resample the window around `centre`, turned by θ, into the target's upright frame."""
        pw = int(round(size[0])) + 2 * _MARGIN_PX
        ph = int(round(size[1])) + 2 * _MARGIN_PX
        rot = _rotation(self._theta)
        uc = np.array([(pw - 1) / 2.0, (ph - 1) / 2.0])
        # image = centre + R·(u - uc): the dst->src map warpAffine takes with WARP_INVERSE_MAP.
        m = np.hstack((rot, (centre - rot @ uc)[:, None]))
        flags = (cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP
        return cv2.warpAffine(image, m, (pw, ph), flags=flags, borderMode=cv2.BORDER_REPLICATE)

    def _update_model(self, cov: np.ndarray) -> None:
        """Affine-invariant mean of the last T models, the operator's model kept as an anchor."""
        cfg = self.config
        self._models.append(cov)
        stack = np.concatenate((self._anchor[None], np.array(self._models)))
        n = len(self._models)
        weights = np.concatenate(([cfg.anchor_weight], np.full(n, (1.0 - cfg.anchor_weight) / n)))
        self._model = riemannian_mean(stack, weights, eps=cfg.eps, iterations=2, init=self._model)

    def _turn_with_walk(self, height_m: float | None) -> None:
        """Align the footprint's long axis across the walking direction (see TrackerConfig)."""
        cfg = self.config
        w, h = self._size
        if max(w, h) < cfg.heading_min_aspect * min(w, h) or self._good < cfg.heading_after_frames:
            return
        hgt = height_m if height_m is not None and height_m > 0 else cfg.nominal_height_m
        v_min = cfg.heading_min_speed_m_s * self.camera.fy_px / (hgt * self.camera.fps)
        vx, vy = float(self._x[1]), float(self._x[3])
        if math.hypot(vx, vy) < v_min:
            return
        walk = math.atan2(vy, vx)
        # the template's x axis lies at θ in the image; the walk runs along its short axis
        target = walk - math.pi / 2 if w >= h else walk
        delta = (target - self._theta + math.pi / 2) % math.pi - math.pi / 2  # footprint is symmetric
        self._theta += cfg.heading_gain * delta

    def _bound_speed(self, height_m: float | None) -> None:
        cfg = self.config
        h = height_m if height_m is not None and height_m > 0 else cfg.nominal_height_m
        vmax = cfg.max_target_speed_m_s * self.camera.fy_px / (h * self.camera.fps)
        v = self._x[[1, 3]]
        speed = float(np.hypot(*v))
        if speed > vmax:
            self._x[[1, 3]] = v * (vmax / speed)

    def _inside_image(self, point: np.ndarray) -> bool:
        # pixel centres run 0..W-1: the image covers -0.5..W-0.5
        return (-0.5 <= float(point[0]) <= self.camera.width_px - 0.5
                and -0.5 <= float(point[1]) <= self.camera.height_px - 0.5)

    def _overlaps_image(self, box: Box) -> bool:
        return (
            box.x_px + box.w_px > 0
            and box.y_px + box.h_px > 0
            and box.x_px < self.camera.width_px
            and box.y_px < self.camera.height_px
        )


_H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
