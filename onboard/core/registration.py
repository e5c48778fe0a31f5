"""Translation refinement of the telemetry ego-motion by DFT registration (thesis Sec. 4.3.2).

Theory of operation
-------------------
GPS is the weak part of the telemetry: a 2.5 m accurate receiver puts the translation of eq. 4.12 off
by up to 2.5 m / r_c pixels, while attitude and altitude are good.  So only a translation is refined:

1. the previous frame is warped onto the current one with the telemetry `prev_from_cur` — only a
   central crop is warped (`crop_px`, default 256), which keeps sub-pixel accuracy at a quarter of
   the cost of the full frame;
2. both crops become gradient-magnitude images (Sobel), which are nearly invariant to brightness
   changes (Table 4.3: DFT on gradients beats DFT on colour under a brightness change), or the
   luminance for ``on="colour"`` (the thesis's comparison);
3. Guizar-Sicairos DFT registration (`skimage.registration.phase_cross_correlation`, upsampled
   matrix-multiply DFT around the FFT peak) gives the residual shift (dx, dy) to 1/`upsample` px;
4. the shift is accepted only when |dx| and |dy| are within the GPS error bound (2.5 m / r_c,
   computed by the caller) and the correlation peak stands out of the noise; otherwise the telemetry
   alone is kept (thesis: "the translation correction will solely rely on the GPS").

Sign: the correlation says the warped previous crop W(u) = prev(H·u) matches the current crop at
cur(u) = W(u + d); hence prev(H·T(d)·u) = cur(u) and the refined transform is H·T(d) (eq. 4.12's
Δx − dx with the sign carried by T).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from scipy import fft as sp_fft

RegisterOn = Literal["gradient", "colour"]


@dataclass(frozen=True, slots=True, eq=False)
class Refinement:
    """Outcome of one refinement.

    `prev_from_cur` is the refined transform when `accepted`, else the telemetry one unchanged.
    `shift_px` is the measured residual (dx, dy) in current-frame pixels (reported even when
    rejected).  `reason`: "refined", "beyond-bound", "weak-peak", "no-overlap", "flat".
    `suspect` is True when the images contradict the telemetry (beyond-bound, no-overlap): the
    caller should not learn the background from this frame (`BackgroundModel.update(hold=True)`).
    """

    prev_from_cur: np.ndarray
    shift_px: tuple[float, float]
    accepted: bool
    reason: str
    peak_ratio: float = 0.0

    @property
    def suspect(self) -> bool:
        return self.reason in ("beyond-bound", "no-overlap")


def gradient_magnitude(gray: np.ndarray) -> np.ndarray:
    """|∇I| by 3×3 Sobel in float32 (the thesis's gradient image)."""
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img.astype(np.float32, copy=False)


def translation(dx_px: float, dy_px: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx_px], [0.0, 1.0, dy_px], [0.0, 0.0, 1.0]])


def _crop_origin(size_px: int, crop_px: int) -> int:
    return max(0, (size_px - crop_px) // 2)


def refine_translation(
    prev_image: np.ndarray,
    cur_image: np.ndarray,
    prev_from_cur: np.ndarray,
    *,
    bound_px: float,
    on: RegisterOn = "gradient",
    crop_px: int | None = 256,
    upsample: int = 20,
    min_peak_ratio: float = 3.0,
) -> Refinement:
    """Refine the translation of `prev_from_cur` by DFT registration (Guizar-Sicairos, thesis [85]).

    `bound_px` is the GPS error bound 2.5 m / r_c (or the configured accuracy over r_c).  `crop_px`
    None registers the whole frame.  `min_peak_ratio`: the phase-correlation peak must exceed this
    many times the RMS of the correlation surface (a flat or non-overlapping pair has no peak).
    """
    if on not in ("gradient", "colour"):
        raise ValueError(f"on must be 'gradient' or 'colour', got {on!r}")
    if not bound_px >= 0.0:
        raise ValueError(f"bound_px must be non-negative, got {bound_px}")
    h_tel = np.asarray(prev_from_cur, dtype=np.float64).reshape(3, 3)
    prev_g, cur_g = _gray(prev_image), _gray(cur_image)
    height, width = cur_g.shape
    cw = width if crop_px is None else min(int(crop_px), width)
    ch = height if crop_px is None else min(int(crop_px), height)
    ox, oy = _crop_origin(width, cw), _crop_origin(height, ch)
    # Warp only the crop: crop pixel u is current pixel u + o, i.e. prev(H·T(o)·u).
    m = h_tel @ translation(ox, oy)
    valid = cv2.warpPerspective(
        np.ones(prev_g.shape, np.uint8), m, (cw, ch),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
    )
    if valid.mean() < 0.5:
        return Refinement(h_tel, (0.0, 0.0), False, "no-overlap")
    warped = cv2.warpPerspective(
        prev_g, m, (cw, ch), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    cur_c = cur_g[oy : oy + ch, ox : ox + cw]
    if on == "gradient":
        a, b = gradient_magnitude(cur_c), gradient_magnitude(warped)
    else:
        a, b = cur_c - cur_c.mean(), warped - warped.mean()
    if float(a.std()) < 1e-3 or float(b.std()) < 1e-3:
        return Refinement(h_tel, (0.0, 0.0), False, "flat")
    # A raised-cosine window keeps the crop edges (and the replicated border) from correlating.
    win = _window(ch, cw)
    shift, peak_ratio = dft_register(a * win, b * win, upsample=upsample)
    # skimage: moving (warped prev) shifted by `shift` matches reference (cur): cur(u) = W(u - shift).
    dx, dy = -float(shift[1]), -float(shift[0])
    if peak_ratio < min_peak_ratio:
        return Refinement(h_tel, (dx, dy), False, "weak-peak", peak_ratio)
    if abs(dx) > bound_px or abs(dy) > bound_px:
        return Refinement(h_tel, (dx, dy), False, "beyond-bound", peak_ratio)
    return Refinement(h_tel @ translation(dx, dy), (dx, dy), True, "refined", peak_ratio)


_WINDOWS: dict[tuple[int, int], np.ndarray] = {}


def _window(h: int, w: int) -> np.ndarray:
    # Pure cache of a deterministic array (no state that changes results).
    key = (h, w)
    if key not in _WINDOWS:
        _WINDOWS[key] = cv2.createHanningWindow((w, h), cv2.CV_32F)
    return _WINDOWS[key]


def dft_register(reference: np.ndarray, moving: np.ndarray, *, upsample: int = 20) -> tuple[np.ndarray, float]:
    """Guizar-Sicairos sub-pixel registration with phase normalisation (thesis [85]).

    Same algorithm and result as ``skimage.registration.phase_cross_correlation(reference, moving,
    upsample_factor=upsample, normalization="phase")`` (a test holds them equal): FFT peak, then a
    matrix-multiply DFT upsampled ×`upsample` in a 1.5-pixel neighbourhood.  It runs in complex64
    with the two DFT matrices applied by matmul, ~10× faster than skimage's tensordot here, and it
    also returns the peak-to-RMS ratio of the correlation surface as a confidence figure.
    Returns ((row, col) shift that registers `moving` onto `reference`, peak ratio).
    """
    fa = sp_fft.fft2(np.asarray(reference, np.float32), workers=1)
    fb = sp_fft.fft2(np.asarray(moving, np.float32), workers=1)
    prod = fa * fb.conj()
    prod /= np.maximum(np.abs(prod), np.float32(1e-12))
    corr = sp_fft.ifft2(prod, workers=1).real
    peak = np.unravel_index(int(np.argmax(corr)), corr.shape)
    rms = float(np.sqrt(np.mean(corr * corr)))
    peak_ratio = float(corr[peak]) / max(rms, 1e-12)
    shape = np.array(corr.shape, dtype=np.float64)
    shifts = np.array(peak, dtype=np.float64)
    shifts[shifts > np.fix(shape / 2)] -= shape[shifts > np.fix(shape / 2)]
    if upsample <= 1:
        return shifts, peak_ratio
    region = int(np.ceil(upsample * 1.5))
    dftshift = np.fix(region / 2.0)
    shifts = np.round(shifts * upsample) / upsample
    offsets = dftshift - shifts * upsample
    rows_k = _dft_kernel(corr.shape[0], region, upsample, offsets[0])   # (U, N)
    cols_k = _dft_kernel(corr.shape[1], region, upsample, offsets[1])   # (U, M)
    # conj(K_r · conj(P) · K_cᵀ): skimage's upsampled DFT of the conjugated product.
    up = (rows_k @ prod.conj() @ cols_k.T).conj()
    best = np.unravel_index(int(np.argmax(np.abs(up))), up.shape)
    shifts += (np.array(best, dtype=np.float64) - dftshift) / upsample
    return shifts, peak_ratio


def _dft_kernel(n: int, region: int, upsample: int, offset: float) -> np.ndarray:
    freqs = np.fft.fftfreq(n, upsample)
    arg = (np.arange(region) - offset)[:, None] * freqs[None, :]
    return np.exp(-2j * np.pi * arg).astype(np.complex64)
