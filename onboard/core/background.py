"""Warped Gaussian-mixture background model (thesis Sec. 4.3.2, Method 2).

Theory of operation
-------------------
Each pixel of the *current* frame holds a Stauffer–Grimson mixture of K isotropic colour Gaussians
(mean μ_k ∈ R³, variance σ²_k, weight w_k).  The camera moves, so before each update the whole model
is carried into the current frame's coordinates: the parameters are resampled at
``prev_from_cur · (x, y, 1)`` (eq. 4.13), nearest neighbour as in the thesis (bilinear selectable).

Pixels of the current frame whose source lies outside the previous frame are *newly exposed*.  As the
thesis prescribes, they take the variance and weight of the nearest existing model (the resampling
uses replicated borders, which is exactly the nearest model along the border) and the mean of their
dominant component is set to the current pixel — so they start out as background and are not flagged.

Then the ordinary mixture update runs with a high learning rate α (the model follows the moving
background and absorbs residual misalignment quickly, thesis p. 119):

* match: component k matches when |x − μ_k|²/3 < λ² σ²_k (per-channel RMS distance within λσ);
* ordering by weight (as in Zivkovic's MOG2; Stauffer–Grimson's w/σ gives the same order almost
  everywhere at a high learning rate and costs a square root per component);
* background components: those whose heavier siblings weigh less than T in total;
* foreground: the pixel matches no background component;
* the heaviest matching component moves towards x with ρ = min(1, α / w_k); weights decay by (1 − α);
* a pixel that matches nothing replaces its lightest component (μ = x, σ² = σ²_init, w = w_init).

A global brightness step (auto-exposure, cloud) would flag the whole frame for ~1/α frames; the model
therefore estimates a per-channel gain from a sparse grid of pixels (median ratio of the frame to the
dominant means) and rescales its means when the gain is off by more than a tolerance.

`update(..., hold=True)` is for a frame whose ego-motion is suspect (a GPS glitch caught by the
refinement bound): the frame is classified against a temporarily warped copy, nothing is learned and
the stored model stays in the last trusted frame's coordinates; the next transform is composed with
the held one, so a glitch and its return cancel out instead of smearing the model twice.

Memory layout (chosen for speed on one core; measured in the module's bench, see baselines.py)
---------------------------------------------------------------------------------------------
Each component k is one interleaved float32 image ``(H, W, 4)`` = (b', g', r', v): OpenCV warps four
channels in one call for ~1.6× the cost of one plane, so the whole model moves in K + 1 calls
instead of 5K.  The weights are K contiguous planes (warped nearest, one cheap call each).  The
components are kept sorted by weight, so component 0 is the dominant one and always background:
most pixels match it, and they are updated with a fixed, branch-free sequence of whole-image
OpenCV calls; the few others (foreground, edges — typically a few percent) are gathered into compact
arrays and run through the full mixture logic.

The stored units make the dominant test a handful of calls: means are scaled per channel by
``s_c = 1 / (λ √(3 g_c))`` (g = OpenCV's BGR→grey coefficients) so that ``cvtColor(d∘d, BGRA2GRAY)``
of the scaled difference d is u/λ² with u = |x − μ|²/3; the variance channel holds σ², so the match
test is ``gray < σ²`` and the variance update target is u = λ²·gray.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

Interpolation = Literal["auto", "nearest", "linear"]

# OpenCV's float BGR(A)->grey coefficients, read off the library rather than assumed.
_GREY = np.array(
    [float(cv2.cvtColor(np.eye(4, dtype=np.float32)[c].reshape(1, 1, 4), cv2.COLOR_BGRA2GRAY)[0, 0])
     for c in range(3)]
)
_AFFINE_TOL_LINEAR = 0.02   # px: warpAffine for the bilinear dominant component only when exact
_AFFINE_TOL_NEAREST = 0.3   # px: nearest-neighbour planes round to the pixel anyway
_BLEND_SCALE = np.float32(1.0e4)  # blendLinear divides by (w1 + w2 + 1e-5): keep that 1e-9 relative


def translation_matrix(offset_px: np.ndarray) -> np.ndarray:
    return np.array([[1.0, 0.0, offset_px[0]], [0.0, 1.0, offset_px[1]], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, slots=True)
class BackgroundConfig:
    """Parameters of the warped mixture (defaults tuned on synthetic flights at 15 fps)."""

    n_components: int = 3                # K, 1..4
    learning_rate: float = 0.03          # α: high, as the thesis recommends for a moving camera
    match_sigma: float = 2.5             # λ: match within λσ (per-channel RMS distance)
    background_ratio: float = 0.5        # T: weight mass that counts as background
    initial_variance: float = 15.0**2    # σ²_init of a new component ("high variance")
    min_variance: float = 4.0**2         # floor: keeps sensor noise and warp error from flagging
    max_variance: float = 40.0**2
    initial_weight: float = 0.05         # weight of a component created by a non-matching pixel
    # "auto": nearest when the (snapped) map is an integer translation — an exact copy — else
    # bilinear for the dominant component and its weight (nearest for the rest: measured F1 0.904
    # vs 0.905 with everything bilinear, for 40 % less warp time); nearest under a
    # slow yaw rounds sub-pixel rotation away every frame and the model drifts (measured F1 0.29 vs
    # 0.88 at 0.004 rad/frame); "nearest" is the thesis's choice, "linear" resamples everything.
    interpolation: Interpolation = "auto"
    compensate_gain: bool = True         # global brightness step -> rescale the means
    gain_tolerance: float = 0.03         # relative gain change that triggers a rescale
    gain_grid_px: int = 16               # spacing of the sparse grid the gain is measured on (1024 px at 512²)
    open_px: int = 3                     # morphological opening of the mask (0: raw mask)

    def __post_init__(self) -> None:
        if not 1 <= self.n_components <= 4:
            raise ValueError(f"n_components must be in 1..4, got {self.n_components}")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ValueError(f"learning_rate must be in (0, 1], got {self.learning_rate}")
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
        if self.gain_grid_px < 1 or self.open_px < 0:
            raise ValueError("gain_grid_px must be >= 1 and open_px >= 0")


class BackgroundModel:
    """Stauffer–Grimson mixture whose parameters follow the camera (eqs. 4.12–4.13).

    `update(image_bgr, prev_from_cur)` returns the uint8 foreground mask (0/255) of this frame;
    `prev_from_cur` None means first frame or reset (the model is initialised from the frame).
    """

    def __init__(
        self, height_px: int, width_px: int, config: BackgroundConfig = BackgroundConfig()
    ) -> None:
        if height_px <= 0 or width_px <= 0:
            raise ValueError(f"image size must be positive, got {width_px}x{height_px}")
        self.height_px = int(height_px)
        self.width_px = int(width_px)
        self.config = config
        k, h, w = config.n_components, self.height_px, self.width_px
        lam = config.match_sigma
        self._scale = (1.0 / (lam * np.sqrt(3.0 * _GREY))).astype(np.float32)  # stored means s·μ
        self._lam2 = np.float32(lam**2)
        lut = np.arange(256, dtype=np.float32)[:, None] * np.append(self._scale, 0.0)[None, :]
        self._lut = np.ascontiguousarray(lut.reshape(1, 256, 4), dtype=np.float32)
        self._comp = np.zeros((k, h, w, 4), np.float32)      # (b', g', r', v) per component
        self._weight = np.zeros((k, h, w), np.float32)
        self._comp_b = np.empty_like(self._comp)              # warp targets (double buffer)
        self._weight_b = np.empty_like(self._weight)
        # per-frame scratch, allocated once
        self._bgra = np.empty((h, w, 4), np.uint8)
        self._x = np.empty((h, w, 4), np.float32)
        self._diff = np.empty((h, w, 4), np.float32)
        self._d2 = np.empty((h, w), np.float32)
        self._v0 = np.empty((h, w), np.float32)
        self._w_new = np.empty((h, w), np.float32)
        self._w_old = np.empty((h, w), np.float32)
        self._matched = np.empty((h, w), np.uint8)
        self._held: np.ndarray | None = None  # composed prev_from_cur while frames are held
        self._offset = np.zeros(2)  # stored grid -> current grid sub-pixel offset (see _snap)
        self.frames_seen = 0
        kernel = config.open_px
        self._open_kernel = (
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel)) if kernel > 1 else None
        )

    # ---------------------------------------------------------------- read-only views (copies)
    @property
    def means(self) -> np.ndarray:
        """(K, 3, H, W) float32 BGR means (a copy, in grey levels)."""
        return (self._comp[..., :3] / self._scale).transpose(0, 3, 1, 2).astype(np.float32)

    @property
    def variances(self) -> np.ndarray:
        """(K, H, W) float32 σ² (a copy)."""
        return self._comp[..., 3].copy()

    @property
    def weights(self) -> np.ndarray:
        """(K, H, W) float32 weights, sorted heaviest first (a copy)."""
        return self._weight.copy()

    def background_image(self) -> np.ndarray:
        """BGR uint8 image of each pixel's dominant mean (for display and tests)."""
        return np.clip(self._comp[0, ..., :3] / self._scale, 0, 255).astype(np.uint8)

    def reset(self) -> None:
        """Forget everything; the next update initialises from its frame."""
        self.frames_seen = 0
        self._held = None
        self._offset = np.zeros(2)

    # ---------------------------------------------------------------- the per-frame step
    def update(
        self, image_bgr: np.ndarray, prev_from_cur: np.ndarray | None, *, hold: bool = False
    ) -> np.ndarray:
        """Warp the model by `prev_from_cur` (current pixel -> previous pixel), classify, learn.

        `hold=True`: classify only; keep the model where it was and compose the next transform
        with this one (for frames whose ego-motion failed the GPS error bound).
        """
        x = self._scaled_frame(image_bgr)
        if prev_from_cur is None or self.frames_seen == 0:
            self._initialise(x)
            self.frames_seen = 1
            return np.zeros((self.height_px, self.width_px), np.uint8)
        h = np.asarray(prev_from_cur, dtype=np.float64).reshape(3, 3)
        if self._held is not None:
            h = self._held @ h  # model is still in the last trusted frame's coordinates
        g, offset = self._snap(h)
        self._warp_into(self._comp_b, self._weight_b, g, x)
        if hold:
            mask = self._step(x, self._comp_b, self._weight_b, learn=False)
            self._held = h
        else:
            self._held = None
            self._offset = offset
            self._comp, self._comp_b = self._comp_b, self._comp
            self._weight, self._weight_b = self._weight_b, self._weight
            mask = self._step(x, self._comp, self._weight, learn=True)
        self.frames_seen += 1
        return self._clean(mask)

    # ---------------------------------------------------------------- internals
    def _snap(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Resampling map with an integer translation, and the sub-pixel offset it leaves.

        Nearest-neighbour resampling rounds the translation every frame; at 1.5 px/frame that is
        0.5 px/frame of drift that accumulates into a misaligned model.  Instead the stored grid
        is allowed to sit `offset` (|offset| <= ~0.5 px) from the true current-frame grid: stored
        pixel p holds the model at current position p + offset.  With the previous offset e and
        H = [A | t]:  G = T(−e)·H·T(e'), e' = A⁻¹(n − t + e), n = round(t − e), so G translates by
        the integer n (an exact copy for pure translation) and nothing accumulates.
        """
        e = self._offset
        a = h[:2, :2] / h[2, 2]
        t = h[:2, 2] / h[2, 2]
        n = np.round(t - e)
        e_new = np.linalg.solve(a, n - t + e)
        if not np.all(np.abs(e_new) < 2.0):  # degenerate (huge scale change): do not snap
            return h, np.zeros(2)
        g = translation_matrix(-e) @ h @ translation_matrix(e_new)
        return g, e_new

    def _scaled_frame(self, image_bgr: np.ndarray) -> np.ndarray:
        """The frame as (H, W, 4) float32 in stored units (b', g', r', 0), one LUT pass."""
        img = np.asarray(image_bgr)
        if img.shape[:2] != (self.height_px, self.width_px):
            raise ValueError(
                f"frame is {img.shape[1]}x{img.shape[0]}, model is {self.width_px}x{self.height_px}"
            )
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        code = cv2.COLOR_GRAY2BGRA if img.ndim == 2 else cv2.COLOR_BGR2BGRA
        cv2.cvtColor(img, code, dst=self._bgra)
        return cv2.LUT(self._bgra, self._lut, dst=self._x)

    def _initialise(self, x: np.ndarray) -> None:
        cfg = self.config
        self._comp[:] = x[None]
        self._comp[..., 3] = np.float32(cfg.initial_variance)
        self._weight[:] = 0.0
        self._weight[0] = 1.0
        self._held = None
        self._offset = np.zeros(2)

    def _interpolations(self, h: np.ndarray) -> tuple[int, int]:
        """(dominant component, the rest) OpenCV interpolation flags for the map `h`."""
        cfg = self.config
        if cfg.interpolation == "nearest":
            return cv2.INTER_NEAREST, cv2.INTER_NEAREST
        if cfg.interpolation == "linear":
            return cv2.INTER_LINEAR, cv2.INTER_LINEAR
        size = max(self.width_px, self.height_px)
        # Largest departure from a pure translation over the frame, in pixels.
        dev = np.abs(h[:2, :2] / h[2, 2] - np.eye(2)).sum(axis=1).max() * size
        dev += np.abs(h[2, :2]).sum() * size**2
        t = h[:2, 2] / h[2, 2]
        pure = dev < 0.05 and np.allclose(t, np.round(t), atol=0.05)
        return (cv2.INTER_NEAREST if pure else cv2.INTER_LINEAR), cv2.INTER_NEAREST

    def _affine_fit(self, h: np.ndarray) -> tuple[np.ndarray, float]:
        """Least-squares 2×3 affine of the homography `h` over the frame, and its worst error (px).

        The attitude-mode homography between consecutive frames is projective only through the
        small tilt change; its departure from the best affine is largest at the corners and the
        centre, where it is measured.
        """
        hn = h / h[2, 2]
        if hn[2, 0] == 0.0 and hn[2, 1] == 0.0:
            return hn[:2].copy(), 0.0
        w, hh = self.width_px - 1, self.height_px - 1
        pts = np.array([[0, 0], [w, 0], [0, hh], [w, hh], [w / 2, hh / 2]], float)
        proj = np.c_[pts, np.ones(5)] @ hn.T
        exact = proj[:, :2] / proj[:, 2:3]
        design = np.c_[pts, np.ones(5)]
        sol, *_ = np.linalg.lstsq(design, exact, rcond=None)       # (3, 2)
        dev = float(np.max(np.hypot(*(design @ sol - exact).T)))
        return np.ascontiguousarray(sol.T), dev

    def _warp_into(self, comp: np.ndarray, weight: np.ndarray, h: np.ndarray, x: np.ndarray) -> None:
        """comp/weight(p) = stored(h·p); newly exposed pixels follow the thesis's initialisation.

        warpAffine is used wherever the best affine is within `_AFFINE_TOL_*` of `h`: for the
        bilinear dominant component 0.02 px (an exact warp), for the nearest-neighbour planes 0.3 px
        (they round to the pixel anyway); warpAffine costs about half of warpPerspective on a plane.
        """
        size = (self.width_px, self.height_px)
        first, rest = self._interpolations(h)
        affine, dev = self._affine_fit(h)

        def warp(src, dst, interp):
            tol = _AFFINE_TOL_LINEAR if interp == cv2.INTER_LINEAR else _AFFINE_TOL_NEAREST
            if dev <= tol:
                cv2.warpAffine(src, affine, size, dst=dst, flags=interp | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
            else:
                cv2.warpPerspective(src, h, size, dst=dst, flags=interp | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_REPLICATE)
        # Replicated border = parameters of the nearest existing model (thesis Sec. 4.3.2).
        for k in range(self.config.n_components):
            warp(self._comp[k], comp[k], first if k == 0 else rest)
            warp(self._weight[k], weight[k], first if k == 0 else rest)
        for y0, y1, x0, x1 in self._exposed_strips(h):
            fresh = self._invalid_in(h, y0, y1, x0, x1)
            if not fresh.any():
                continue
            # The dominant component (0, sorted) takes the pixel value and the largest variance
            # and keeps the largest weight: a new pixel starts as background, not as foreground.
            c0 = comp[0, y0:y1, x0:x1]
            c0[..., :3][fresh] = x[y0:y1, x0:x1, :3][fresh]
            c0[..., 3][fresh] = np.max(comp[:, y0:y1, x0:x1, 3], axis=0)[fresh]

    def _exposed_strips(self, h: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Border strips (y0, y1, x0, x1) of the current frame that hold every newly exposed pixel.

        The previous frame's outline seen in the current frame is the quad inv(h)·corners; the
        part of the current frame outside it is a thin band along the borders whose depth from
        each border is bounded by how far that quad's edge comes in (+1 px for rounding).  The
        previous frame's outline is convex and its edges are nearly axis-aligned between
        consecutive frames; a large rotation makes the strips wide and the scan falls back to
        the whole frame, as it should.
        """
        w, hh = self.width_px, self.height_px
        try:
            inv = np.linalg.inv(h)
        except np.linalg.LinAlgError:
            return [(0, hh, 0, w)]
        corners = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [-0.5, hh - 0.5, 1],
                            [w - 0.5, hh - 0.5, 1]], float) @ inv.T
        if np.any(corners[:, 2] <= 0):
            return [(0, hh, 0, w)]
        q = corners[:, :2] / corners[:, 2:3]          # TL, TR, BL, BR of the previous frame
        top = int(np.ceil(max(q[0, 1], q[1, 1]))) + 1
        bottom = int(np.floor(min(q[2, 1], q[3, 1]))) - 1
        left = int(np.ceil(max(q[0, 0], q[2, 0]))) + 1
        right = int(np.floor(min(q[1, 0], q[3, 0]))) - 1
        top, left = max(top, 0), max(left, 0)
        bottom, right = min(bottom, hh), min(right, w)
        if top >= bottom or left >= right:
            return [(0, hh, 0, w)]
        strips = []
        if top > 0:
            strips.append((0, top, 0, w))
        if bottom < hh:
            strips.append((bottom, hh, 0, w))
        if left > 0:
            strips.append((top, bottom, 0, left))
        if right < w:
            strips.append((top, bottom, right, w))
        return strips

    def _invalid_in(self, h: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Boolean (y1−y0, x1−x0): current pixels of the strip whose source lies outside prev."""
        ys, xs = np.mgrid[y0:y1, x0:x1]
        pts = np.stack((xs.ravel(), ys.ravel(), np.ones(xs.size)), axis=1) @ h.T
        src = pts[:, :2] / pts[:, 2:3]
        w, hh = self.width_px, self.height_px
        # nearest-neighbour source index outside 0..size-1 (what BORDER_CONSTANT would leave empty)
        out = (src[:, 0] < -0.5) | (src[:, 0] >= w - 0.5) | (src[:, 1] < -0.5) | (src[:, 1] >= hh - 0.5)
        return out.reshape(ys.shape)

    def _gain(self, x: np.ndarray, comp: np.ndarray) -> np.ndarray | None:
        """Per-channel brightness gain of the frame over the dominant background, or None."""
        g = self.config.gain_grid_px
        xs = x[::g, ::g, :3].reshape(-1, 3) / self._scale
        dom = comp[0, ::g, ::g, :3].reshape(-1, 3) / self._scale  # component 0: heaviest (sorted)
        ok = dom.min(axis=1) > 8.0  # ratios of near-black pixels are noise
        if ok.sum() < 32:
            return None
        gain = np.median(xs[ok], axis=0) / np.median(dom[ok], axis=0)
        if np.all(np.abs(gain - 1.0) <= self.config.gain_tolerance):
            return None
        return gain.astype(np.float32)

    def _step(self, x: np.ndarray, comp: np.ndarray, weight: np.ndarray, *, learn: bool) -> np.ndarray:
        """Classify (and learn from) one frame against `comp`/`weight`, in its coordinates.

        Component 0 (the heaviest, always background) is tested and updated on whole images;
        the pixels it does not explain go through `_mixture_compact`.
        """
        cfg = self.config
        alpha = cfg.learning_rate
        if learn and cfg.compensate_gain:
            gain = self._gain(x, comp)
            if gain is not None:
                comp[..., :3] *= gain
        c0 = comp[0]
        cv2.subtract(x, c0, dst=self._diff)
        cv2.multiply(self._diff, self._diff, dst=self._diff)
        d2 = cv2.cvtColor(self._diff, cv2.COLOR_BGRA2GRAY, dst=self._d2)   # |x − μ0|²/(3λ²)
        v0 = cv2.extractChannel(c0, 3, dst=self._v0)
        matched = cv2.compare(d2, v0, cv2.CMP_LT, dst=self._matched)        # 255 where matched
        mask = cv2.bitwise_not(matched)
        if learn:
            # w0 ← (1−α)w0 + α·m0;  the others decay (1−α)
            w0 = weight[0]
            cv2.addWeighted(w0, 1.0 - alpha, matched, alpha / 255.0, 0.0, dst=w0, dtype=cv2.CV_32F)
            if cfg.n_components > 1:
                weight[1:] *= np.float32(1.0 - alpha)
            # ρ = min(1, α / w0) on matched pixels, 0 elsewhere (MOG2's ρ), as blend weights
            rho = cv2.divide(matched, w0, dst=self._w_new, scale=alpha * float(_BLEND_SCALE) / 255.0,
                             dtype=cv2.CV_32F)
            np.minimum(rho, _BLEND_SCALE, out=rho)
            keep = np.subtract(_BLEND_SCALE, rho, out=self._w_old)
            # target (b', g', r', σ²) = (x, |x−μ0|²/3), the variance clipped at the target (the
            # blend is convex, so the result stays within [min_variance, max_variance])
            np.multiply(d2, self._lam2, out=d2)
            np.clip(d2, np.float32(cfg.min_variance), np.float32(cfg.max_variance), out=d2)
            cv2.insertChannel(d2, x, 3)
            cv2.blendLinear(c0, x, keep, rho, dst=c0)
        others = np.flatnonzero(mask)
        if len(others):
            k = cfg.n_components
            flat_c = comp.reshape(k, -1, 4)
            flat_w = weight.reshape(k, -1)
            sub_c = np.take(flat_c, others, axis=1)           # (K, n, 4) gather
            sub_w = np.take(flat_w, others, axis=1)           # (K, n)
            xs = np.take(x.reshape(-1, 4), others, axis=0)[:, :3]
            fg = self._mixture_compact(xs, sub_c, sub_w, learn=learn)
            mask.reshape(-1)[others] = np.where(fg, np.uint8(255), np.uint8(0))
            if learn:
                flat_c[:, others] = sub_c                     # scatter back
                flat_w[:, others] = sub_w
        return mask

    def _mixture_compact(
        self, xs: np.ndarray, sub_c: np.ndarray, sub_w: np.ndarray, *, learn: bool
    ) -> np.ndarray:
        """Full Stauffer–Grimson step on n gathered pixels (updates in place); -> fg flags.

        `sub_w` has already decayed by (1 − α) this frame (whole-image pass) when learning.
        """
        cfg = self.config
        k = cfg.n_components
        n = xs.shape[0]
        mu = sub_c[..., :3]                                  # (K, n, 3) stored units
        var = sub_c[..., 3]                                  # (K, n)
        w = sub_w
        diff = xs[None] - mu
        d2 = (diff * diff) @ _GREY.astype(np.float32)        # |x − μ|²/(3λ²)
        match = d2 < var
        before = np.cumsum(w, axis=0) - w                    # weight of the heavier siblings (sorted)
        is_bg = before < cfg.background_ratio
        fg = ~np.any(match & is_bg, axis=0)
        if not learn:
            return fg
        alpha = np.float32(cfg.learning_rate)
        # A pixel the dominant component does not explain decays once more (weights (1 − α)² this
        # frame): it re-learns at about twice the rate, which absorbs a misaligned edge or a
        # walker's trail sooner (measured F1 0.90 vs 0.87 on a translating + yawing sequence).
        w *= np.float32(1.0) - alpha
        any_match = np.any(match, axis=0)
        sel = np.argmax(match, axis=0)                       # first match = heaviest matching
        idx_k, idx_n = sel[any_match], np.arange(n)[any_match]
        w[idx_k, idx_n] += alpha
        rho = np.minimum(1.0, alpha / np.maximum(w[idx_k, idx_n], 1e-6)).astype(np.float32)
        mu[idx_k, idx_n] += rho[:, None] * diff[idx_k, idx_n]
        var[idx_k, idx_n] += rho * (self._lam2 * d2[idx_k, idx_n] - var[idx_k, idx_n])
        np.clip(var, np.float32(cfg.min_variance), np.float32(cfg.max_variance), out=var)
        none = ~any_match
        if none.any():
            # No match: the lightest component (last, sorted) becomes this pixel.
            mu[k - 1, none] = xs[none]
            var[k - 1, none] = np.float32(cfg.initial_variance)
            w[k - 1, none] = cfg.initial_weight
            w[:, none] /= w[:, none].sum(axis=0)
        if k > 1:
            order = np.argsort(-w, axis=0, kind="stable")
            w[:] = np.take_along_axis(w, order, axis=0)
            sub_c[:] = np.take_along_axis(sub_c, order[:, :, None], axis=0)
        return fg

    def _clean(self, mask: np.ndarray) -> np.ndarray:
        if self._open_kernel is None:
            return mask
        return cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open_kernel)
