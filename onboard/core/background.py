"""Warped Gaussian-mixture background model (thesis Sec. 4.3.2, Method 2).

Theory of operation
-------------------
Each pixel of the *current* frame holds a Stauffer–Grimson mixture of K isotropic colour Gaussians
(mean μ_k ∈ R³, variance σ²_k, weight w_k).  The camera moves, so before each update the whole model
is carried into the current frame's coordinates: the parameter planes are resampled at
``prev_from_cur · (x, y, 1)`` (eq. 4.13), nearest neighbour as in the thesis (bilinear selectable).

Pixels of the current frame whose source lies outside the previous frame are *newly exposed*.  As the
thesis prescribes, they take the variance and weight of the nearest existing model (the resampling
uses replicated borders, which is exactly the nearest model along the border) and the mean of their
dominant component is set to the current pixel — so they start out as background and are not flagged.

Then the ordinary mixture update runs with a high learning rate α (the model follows the moving
background and absorbs residual misalignment quickly, thesis p. 119):

* match: component k matches when |x − μ_k|²/C < λ² σ²_k;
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

Memory is K-major float32 planes: means (K, 3, H, W), variances (K, H, W), weights (K, H, W), so every
numpy operation runs over contiguous planes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

Interpolation = Literal["auto", "nearest", "linear"]


def translation_matrix(offset_px: np.ndarray) -> np.ndarray:
    return np.array([[1.0, 0.0, offset_px[0]], [0.0, 1.0, offset_px[1]], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, slots=True)
class BackgroundConfig:
    """Parameters of the warped mixture (defaults tuned on synthetic flights at 15 fps)."""

    n_components: int = 3
    learning_rate: float = 0.03          # α: high, as the thesis recommends for a moving camera
    match_sigma: float = 2.5             # λ: match within λσ (per-channel RMS distance)
    background_ratio: float = 0.5        # T: weight mass that counts as background
    initial_variance: float = 15.0**2    # σ²_init of a new component ("high variance")
    min_variance: float = 4.0**2         # floor: keeps sensor noise and warp error from flagging
    max_variance: float = 40.0**2
    initial_weight: float = 0.05         # weight of a component created by a non-matching pixel
    # "auto": nearest when the (snapped) map is an integer translation — an exact copy — else
    # bilinear; nearest under a slow yaw rounds sub-pixel rotation away every frame and the model
    # drifts (measured F1 0.29 vs 0.88 at 0.004 rad/frame); "nearest" is the thesis's choice.
    interpolation: Interpolation = "auto"
    compensate_gain: bool = True         # global brightness step -> rescale the means
    gain_tolerance: float = 0.03         # relative gain change that triggers a rescale
    gain_grid_px: int = 8                # spacing of the sparse grid the gain is measured on
    open_px: int = 3                     # morphological opening of the mask (0: raw mask)

    def __post_init__(self) -> None:
        if self.n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {self.n_components}")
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
        # One block so a warp is a loop over contiguous planes: [means K*3 | var K | weight K].
        self._params = np.zeros((k * 5, h, w), np.float32)
        self._scratch = np.empty_like(self._params)
        self._held: np.ndarray | None = None  # composed prev_from_cur while frames are held
        self._offset = np.zeros(2)  # stored grid -> current grid sub-pixel offset (see _snap)
        self.frames_seen = 0
        kernel = config.open_px
        self._open_kernel = (
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel)) if kernel > 1 else None
        )

    # ---------------------------------------------------------------- views on the parameter block
    @staticmethod
    def _views(block: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        means = block[: 3 * k].reshape(k, 3, *block.shape[1:])
        return means, block[3 * k : 4 * k], block[4 * k : 5 * k]

    @property
    def means(self) -> np.ndarray:
        """(K, 3, H, W) float32 BGR means (a view; do not modify)."""
        return self._views(self._params, self.config.n_components)[0]

    @property
    def variances(self) -> np.ndarray:
        return self._views(self._params, self.config.n_components)[1]

    @property
    def weights(self) -> np.ndarray:
        return self._views(self._params, self.config.n_components)[2]

    def background_image(self) -> np.ndarray:
        """BGR uint8 image of each pixel's dominant mean (for display and tests)."""
        means = self._views(self._params, self.config.n_components)[0]
        return np.clip(means[0].transpose(1, 2, 0), 0, 255).astype(np.uint8)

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
        x = self._planes(image_bgr)
        if prev_from_cur is None or self.frames_seen == 0:
            self._initialise(x)
            self.frames_seen = 1
            return np.zeros((self.height_px, self.width_px), np.uint8)
        h = np.asarray(prev_from_cur, dtype=np.float64).reshape(3, 3)
        if self._held is not None:
            h = self._held @ h  # model is still in the last trusted frame's coordinates
        g, offset = self._snap(h)
        if hold:
            self._warp_into(self._scratch, self._params, g, x)
            mask = self._step(x, self._scratch, learn=False)
            self._held = h
            self.frames_seen += 1
            return self._clean(mask)
        self._held = None
        self._offset = offset
        self._warp_into(self._scratch, self._params, g, x)
        self._params, self._scratch = self._scratch, self._params
        mask = self._step(x, self._params, learn=True)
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

    def _planes(self, image_bgr: np.ndarray) -> np.ndarray:
        img = np.asarray(image_bgr)
        if img.shape[:2] != (self.height_px, self.width_px):
            raise ValueError(
                f"frame is {img.shape[1]}x{img.shape[0]}, model is {self.width_px}x{self.height_px}"
            )
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)

    def _initialise(self, x: np.ndarray) -> None:
        cfg = self.config
        k = cfg.n_components
        means, var, weights = self._views(self._params, k)
        means[:] = x[None]
        var[:] = cfg.initial_variance
        weights[:] = 0.0
        weights[0] = 1.0
        self._held = None
        self._offset = np.zeros(2)

    def _warp_into(self, dst: np.ndarray, src: np.ndarray, h: np.ndarray, x: np.ndarray) -> None:
        """dst(p) = src(h·p) per plane; newly exposed pixels follow the thesis's initialisation."""
        cfg = self.config
        size = (self.width_px, self.height_px)
        if cfg.interpolation == "auto":
            # Largest departure from a pure translation over the frame, in pixels.
            dev = np.abs(h[:2, :2] / h[2, 2] - np.eye(2)).sum(axis=1).max() * max(size)
            dev += np.abs(h[2, :2]).sum() * max(size) ** 2
            pure = dev < 0.05 and np.allclose(h[:2, 2] / h[2, 2], np.round(h[:2, 2] / h[2, 2]), atol=0.05)
            interp = cv2.INTER_NEAREST if pure else cv2.INTER_LINEAR
        else:
            interp = cv2.INTER_NEAREST if cfg.interpolation == "nearest" else cv2.INTER_LINEAR
        flags = interp | cv2.WARP_INVERSE_MAP
        affine = abs(h[2, 0]) < 1e-12 and abs(h[2, 1]) < 1e-12
        m = (h / h[2, 2])[:2] if affine else h
        warp = cv2.warpAffine if affine else cv2.warpPerspective
        for plane in range(src.shape[0]):
            # Replicated border = parameters of the nearest existing model (thesis Sec. 4.3.2).
            warp(src[plane], m, size, dst=dst[plane], flags=flags, borderMode=cv2.BORDER_REPLICATE)
        fresh = self._newly_exposed(m, warp, size)
        if fresh is None:
            return
        k = cfg.n_components
        means, var, weights = self._views(dst, k)
        rows, cols = fresh
        # The dominant component (0, sorted) takes the pixel value and the largest variance and
        # keeps the largest weight: a new pixel starts as background, not as a flood of foreground.
        means[0][:, rows, cols] = x[:, rows, cols]
        var[0][rows, cols] = np.max(var[:, rows, cols], axis=0)

    def _newly_exposed(self, m: np.ndarray, warp, size) -> tuple[np.ndarray, np.ndarray] | None:
        w, h = self.width_px, self.height_px
        corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)
        mat = m if m.shape == (3, 3) else np.vstack((m, [0.0, 0.0, 1.0]))
        src = corners @ mat.T
        src = src[:, :2] / src[:, 2:3]
        inside = (src[:, 0] >= -0.5) & (src[:, 0] <= w - 0.5) & (src[:, 1] >= -0.5) & (src[:, 1] <= h - 0.5)
        if inside.all():
            return None  # the previous frame covers the whole current frame (convex quad)
        ones = np.ones((h, w), np.uint8)
        valid = warp(ones, m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        rows, cols = np.nonzero(valid == 0)
        return (rows, cols) if len(rows) else None

    def _gain(self, x: np.ndarray, means: np.ndarray) -> np.ndarray | None:
        """Per-channel brightness gain of the frame over the dominant background, or None."""
        g = self.config.gain_grid_px
        xs = x[:, ::g, ::g].reshape(3, -1)
        dom = means[0][:, ::g, ::g].reshape(3, -1)  # component 0 is the heaviest (sorted)
        ok = dom.min(axis=0) > 8.0  # ratios of near-black pixels are noise
        if ok.sum() < 32:
            return None
        gain = np.median(xs[:, ok], axis=1) / np.median(dom[:, ok], axis=1)
        if np.all(np.abs(gain - 1.0) <= self.config.gain_tolerance):
            return None
        return gain.astype(np.float32)

    def _step(self, x: np.ndarray, block: np.ndarray, *, learn: bool) -> np.ndarray:
        """Classify (and learn from) one frame against `block`, which is in its coordinates.

        Components are kept sorted by weight per pixel, so component 0 is the dominant one and
        always background.  Most pixels match it; they are handled on full planes with a few
        contiguous operations.  The rest (foreground, edges, noise — typically a few percent) are
        gathered into compact arrays and run through the full mixture logic there.
        """
        cfg = self.config
        k = cfg.n_components
        means, var, weights = self._views(block, k)
        if learn and cfg.compensate_gain:
            gain = self._gain(x, means)
            if gain is not None:
                means *= gain[None, :, None, None]
        lam2 = np.float32(3.0 * cfg.match_sigma**2)  # |x-μ|²/3 < λ²σ²
        diff0 = np.subtract(x, means[0])
        sq = diff0 * diff0
        d2 = sq[0] + sq[1]
        d2 += sq[2]
        m0 = d2 < lam2 * var[0]
        mask = np.where(m0, np.uint8(0), np.uint8(255))
        others = np.flatnonzero(~m0)
        if learn:
            alpha = np.float32(cfg.learning_rate)
            weights *= np.float32(1.0) - alpha
            np.add(weights[0], alpha, out=weights[0], where=m0)
            # ρ = α / w (MOG2's choice): fast for young components, α for settled ones.
            rho = np.divide(alpha, weights[0])
            np.minimum(rho, 1.0, out=rho)
            diff0 *= rho
            np.add(means[0], diff0, out=means[0], where=m0)
            d2 *= np.float32(1.0 / 3.0)
            d2 -= var[0]
            d2 *= rho
            np.add(var[0], d2, out=var[0], where=m0)
            np.clip(var[0], cfg.min_variance, cfg.max_variance, out=var[0])
        if len(others):
            flat = block.reshape(block.shape[0], -1)
            sub = flat[:, others]                       # (5K, n) gather
            xs = x.reshape(3, -1)[:, others]
            fg = self._mixture_compact(xs, sub, learn=learn)
            mask.reshape(-1)[others] = np.where(fg, np.uint8(255), np.uint8(0))
            if learn:
                flat[:, others] = sub                   # scatter back
        return mask

    def _mixture_compact(self, xs: np.ndarray, sub: np.ndarray, *, learn: bool) -> np.ndarray:
        """Full Stauffer–Grimson step on n gathered pixels (updates `sub` in place); -> fg flags."""
        cfg = self.config
        k = cfg.n_components
        n = xs.shape[1]
        mu = sub[: 3 * k].reshape(k, 3, n)
        var = sub[3 * k : 4 * k]
        w = sub[4 * k : 5 * k]
        diff = xs[None] - mu
        d2 = np.einsum("kcn,kcn->kn", diff, diff)
        match = d2 < np.float32(3.0 * cfg.match_sigma**2) * var
        before = np.cumsum(w, axis=0) - w            # weight of the heavier siblings (sorted)
        is_bg = before < cfg.background_ratio
        fg = ~np.any(match & is_bg, axis=0)
        if not learn:
            return fg
        alpha = np.float32(cfg.learning_rate)
        any_match = np.any(match, axis=0)
        sel = np.argmax(match, axis=0)               # first match = heaviest matching component
        cols = np.arange(n)
        w *= np.float32(1.0) - alpha
        w[sel[any_match], cols[any_match]] += alpha
        idx_k, idx_n = sel[any_match], cols[any_match]
        rho = np.minimum(1.0, alpha / np.maximum(w[idx_k, idx_n], 1e-6)).astype(np.float32)
        mu[idx_k, :, idx_n] += rho[:, None] * diff[idx_k, :, idx_n]
        var[idx_k, idx_n] += rho * (d2[idx_k, idx_n] / np.float32(3.0) - var[idx_k, idx_n])
        np.clip(var, cfg.min_variance, cfg.max_variance, out=var)
        none = ~any_match
        if none.any():
            # No match: the lightest component (last, sorted) becomes this pixel.
            mu[k - 1][:, none] = xs[:, none]
            var[k - 1][none] = cfg.initial_variance
            w[k - 1][none] = cfg.initial_weight
            w[:, none] /= w[:, none].sum(axis=0)
        order = np.argsort(-w, axis=0, kind="stable")
        w[:] = np.take_along_axis(w, order, axis=0)
        var[:] = np.take_along_axis(var, order, axis=0)
        mu[:] = np.take_along_axis(mu, order[:, None, :], axis=0)
        return fg

    def _clean(self, mask: np.ndarray) -> np.ndarray:
        if self._open_kernel is None:
            return mask
        return cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open_kernel)
