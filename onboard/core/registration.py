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
Fit = Literal["translation", "similarity"]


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
    similarity: bool = False  # rotation/scale refined too (fit="similarity" and the tiles agreed)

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


def _affine_part(m: np.ndarray, width_px: int, height_px: int, tol_px: float = 0.05) -> np.ndarray | None:
    """2×3 affine equal to the homography `m` within `tol_px` over a w×h region, else None.

    warpAffine is several times cheaper than warpPerspective; the attitude-mode homography has
    tiny projective terms between consecutive frames, so the affine is usually exact enough.
    """
    hn = m / m[2, 2]
    if hn[2, 0] == 0.0 and hn[2, 1] == 0.0:
        return hn[:2]
    w, h = width_px - 1, height_px - 1
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], float) @ hn.T
    exact = corners[:, :2] / corners[:, 2:3]
    return hn[:2] if np.max(np.abs(exact - corners[:, :2])) < tol_px else None


def _valid_fraction(m: np.ndarray, src_shape: tuple[int, int], cw: int, ch: int) -> float:
    """Fraction of the cw×ch crop whose source pixel under `m` lies inside the source image."""
    hs, ws = src_shape
    corners = np.array([[0, 0, 1], [cw - 1, 0, 1], [0, ch - 1, 1], [cw - 1, ch - 1, 1]], float) @ m.T
    src = corners[:, :2] / corners[:, 2:3]
    if np.all((src >= -0.5) & (src <= np.array([ws - 0.5, hs - 0.5]))):
        return 1.0  # a convex quad with all corners inside is inside
    valid = cv2.warpPerspective(
        np.ones((hs, ws), np.uint8), m, (cw, ch),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
    )
    return float(valid.mean())


def _warped_crop(image: np.ndarray, m: np.ndarray, cw: int, ch: int) -> np.ndarray:
    """Grey float32 crop: crop pixel u = image(m·u), bilinear; only the crop is warped/converted."""
    affine = _affine_part(m, cw, ch)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    if affine is not None:
        out = cv2.warpAffine(image, affine, (cw, ch), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    else:
        out = cv2.warpPerspective(image, m, (cw, ch), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return _gray(out)


def _prepare(a: np.ndarray, on: RegisterOn) -> np.ndarray:
    if on == "gradient":
        return gradient_magnitude(a)
    return a - np.float32(a.mean())


def _register_crop(prev_image, cur_image, m, ox, oy, cw, ch, on, upsample):
    """(dx, dy, peak ratio, flat) of the crop at (ox, oy) of `cur_image` against prev(m·T(o)·u)."""
    cur = np.asarray(cur_image)[oy : oy + ch, ox : ox + cw]
    a = _prepare(_gray(cur), on)
    b = _prepare(_warped_crop(np.asarray(prev_image), m @ translation(ox, oy), cw, ch), on)
    if _std(a) < 1e-3 or _std(b) < 1e-3:
        return 0.0, 0.0, 0.0, True
    # A raised-cosine window keeps the crop edges (and the replicated border) from correlating.
    win = _window(ch, cw)
    shift, peak_ratio = dft_register(a * win, b * win, upsample=upsample)
    # moving (warped prev) shifted by `shift` matches reference (cur): cur(u) = W(u - shift).
    return -float(shift[1]), -float(shift[0]), peak_ratio, False


def _std(a: np.ndarray) -> float:
    # cv2.meanStdDev: one pass, ~10x cheaper than ndarray.std on a 256² float32 crop
    return float(cv2.meanStdDev(a)[1][0, 0])


def _downsampled(image: np.ndarray, level: int) -> np.ndarray:
    """Grey float32 image area-averaged by 2**level (level 0: the grey image itself)."""
    g = _gray(image)
    for _ in range(level):
        hh, ww = g.shape[0] // 2, g.shape[1] // 2
        g = cv2.resize(g[: 2 * hh, : 2 * ww], (ww, hh), interpolation=cv2.INTER_AREA)
    return g


def _to_level(level: int) -> np.ndarray:
    """D: full-resolution pixel -> pixel of the 2**level area-downsampled image (centres)."""
    f = 2.0**level
    return np.array([[1.0 / f, 0.0, 0.5 / f - 0.5], [0.0, 1.0 / f, 0.5 / f - 0.5], [0.0, 0.0, 1.0]])


def _fit_similarity(points: np.ndarray, shifts: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares similarity C with C(p_i) ≈ p_i + d_i about `centre`; -> (3×3 C, residuals px)."""
    u = points - centre
    n = len(u)
    a = np.zeros((2 * n, 4))
    a[0::2] = np.c_[u[:, 0], -u[:, 1], np.ones(n), np.zeros(n)]
    a[1::2] = np.c_[u[:, 1], u[:, 0], np.zeros(n), np.ones(n)]
    sol, *_ = np.linalg.lstsq(a, shifts.reshape(-1), rcond=None)
    resid = np.hypot(*(shifts.reshape(-1) - a @ sol).reshape(-1, 2).T)
    s, r, tx, ty = sol
    lin = np.array([[1.0 + s, -r], [r, 1.0 + s]])
    c = np.eye(3)
    c[:2, :2] = lin
    c[:2, 2] = centre + np.array([tx, ty]) - lin @ centre
    return c, resid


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
    fit: Fit = "similarity",
    tile_px: int = 128,
    max_rotation_rad: float = 0.02,
    max_tile_residual_px: float = 0.75,
    level: int = 0,
) -> Refinement:
    """Refine the translation of `prev_from_cur` by DFT registration (Guizar-Sicairos, thesis [85]).

    `bound_px` is the GPS error bound 2.5 m / r_c (or the configured accuracy over r_c).  `crop_px`
    None registers the whole frame.  `min_peak_ratio`: the phase-correlation peak must exceed this
    many times the RMS of the correlation surface (a flat or non-overlapping pair has no peak).

    ``fit="similarity"`` (default) then registers four `tile_px` tiles near the corners against the
    translation-refined warp and fits a small rotation + scale + translation to their four shifts
    (eq. 4.12's Δφ and r_h, refined).  Measured on synthetic 8 fps transits, the translation-only
    refinement leaves ~1 px mean (2.5 px at the corners) of yaw (≈2.5 mrad) and altitude-ratio
    (≈3e-3) error that the similarity step reduces to ~0.3 px.  The similarity is kept only when
    every tile has a clear peak, the fit explains each tile within `max_tile_residual_px` and the
    rotation/scale change is below `max_rotation_rad`; otherwise the translation alone is used.
    ``fit="translation"`` is the thesis's refinement.

    `level`: the central translation step registers both frames area-downsampled by 2**level
    (grey); `crop_px` stays in full-resolution pixels (the same image area at a quarter of the cost
    per level) and the shift is mapped back.  The similarity tiles stay at full resolution.
    """
    if on not in ("gradient", "colour"):
        raise ValueError(f"on must be 'gradient' or 'colour', got {on!r}")
    if fit not in ("translation", "similarity"):
        raise ValueError(f"fit must be 'translation' or 'similarity', got {fit!r}")
    if not bound_px >= 0.0:
        raise ValueError(f"bound_px must be non-negative, got {bound_px}")
    if level < 0:
        raise ValueError(f"level must be >= 0, got {level}")
    h_tel = np.asarray(prev_from_cur, dtype=np.float64).reshape(3, 3)
    prev_image, cur_image = np.asarray(prev_image), np.asarray(cur_image)
    full_h, full_w = cur_image.shape[:2]
    f = 2**level
    prev_full, cur_full = prev_image, cur_image
    if level:
        prev_image, cur_image = _downsampled(prev_image, level), _downsampled(cur_image, level)
    d = _to_level(level)
    d_inv = np.linalg.inv(d)
    h_lvl = d @ h_tel @ d_inv                  # the same map between the downsampled frames
    height, width = cur_image.shape[:2]
    cw = width if crop_px is None else min(int(crop_px) // f, width)
    ch = height if crop_px is None else min(int(crop_px) // f, height)
    ox, oy = _crop_origin(width, cw), _crop_origin(height, ch)
    # Crop pixel u is current pixel u + o, i.e. prev(H·T(o)·u).
    if _valid_fraction(h_lvl @ translation(ox, oy), prev_image.shape[:2], cw, ch) < 0.5:
        return Refinement(h_tel, (0.0, 0.0), False, "no-overlap")
    dx, dy, peak_ratio, flat = _register_crop(prev_image, cur_image, h_lvl, ox, oy, cw, ch, on, upsample)
    dx, dy = dx * f, dy * f                    # D⁻¹·T(d)·D = T(2^level · d)
    if flat:
        return Refinement(h_tel, (0.0, 0.0), False, "flat")
    if peak_ratio < min_peak_ratio:
        return Refinement(h_tel, (dx, dy), False, "weak-peak", peak_ratio)
    if abs(dx) > bound_px or abs(dy) > bound_px:
        return Refinement(h_tel, (dx, dy), False, "beyond-bound", peak_ratio)
    refined = h_tel @ translation(dx, dy)
    if fit == "similarity" and min(full_w, full_h) >= 3 * tile_px:
        # full resolution: the tiles set the final accuracy (their fit re-estimates the
        # translation too); measured, downsampled tiles cost F1 0.997 -> 0.962 on the hover flight
        corr = _similarity_step(prev_full, cur_full, refined, full_w, full_h, on, upsample,
                                tile_px, min_peak_ratio, max_rotation_rad, max_tile_residual_px)
        if corr is not None:
            return Refinement(refined @ corr, (dx, dy), True, "refined", peak_ratio, True)
    return Refinement(refined, (dx, dy), True, "refined", peak_ratio)


def _similarity_step(prev_image, cur_image, refined, width, height, on, upsample, tile_px,
                     min_peak_ratio, max_rotation_rad, max_tile_residual_px) -> np.ndarray | None:
    """Near-identity similarity C (current -> current) so that prev(refined·C·u) = cur(u), or None."""
    t = tile_px
    margin = max(4, t // 8)
    xs = (margin, width - margin - t)
    ys = (margin, height - margin - t)
    points, shifts = [], []
    for oy in ys:
        for ox in xs:
            dx, dy, ratio, flat = _register_crop(prev_image, cur_image, refined, ox, oy, t, t, on, upsample)
            if flat or ratio < min_peak_ratio or max(abs(dx), abs(dy)) > t / 4:
                return None
            points.append((ox + (t - 1) / 2.0, oy + (t - 1) / 2.0))
            shifts.append((dx, dy))
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    c, resid = _fit_similarity(np.array(points), np.array(shifts), centre)
    lin = c[:2, :2] - np.eye(2)
    if np.max(resid) > max_tile_residual_px or np.max(np.abs(lin)) > max_rotation_rad:
        return None
    return c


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
    matrix-multiply DFT upsampled ×`upsample` in a 1.5-pixel neighbourhood.  The images are real, so
    the cross-power spectrum is Hermitian: real FFTs (half the spectrum) give the same correlation,
    and the upsampled DFT over the full spectrum equals the real part of the half-spectrum sum with
    the non-self-conjugate columns counted twice.  complex64, matmul kernels; also returns the
    peak-to-RMS ratio of the correlation surface as a confidence figure.
    Returns ((row, col) shift that registers `moving` onto `reference`, peak ratio).
    """
    ref = np.asarray(reference, np.float32)
    mov = np.asarray(moving, np.float32)
    fa = sp_fft.rfft2(ref, workers=1)
    fb = sp_fft.rfft2(mov, workers=1)
    prod = fa * fb.conj()
    prod /= np.maximum(np.abs(prod), np.float32(1e-12))
    corr = sp_fft.irfft2(prod, s=ref.shape, workers=1)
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
    n_cols = ref.shape[1]
    rows_k = _dft_kernel(corr.shape[0], region, upsample, offsets[0])            # (U, N)
    cols_k = _dft_kernel(n_cols, region, upsample, offsets[1])[:, : prod.shape[1]]  # (U, M/2+1)
    # Columns 1..ceil(M/2)-1 stand for themselves and their conjugate mirror: count them twice.
    weights = np.full(prod.shape[1], 2.0, np.float32)
    weights[0] = 1.0
    if n_cols % 2 == 0:
        weights[-1] = 1.0
    # skimage: conj(K_r · conj(P) · K_cᵀ) over the full spectrum, which is real for Hermitian P.
    up = (rows_k @ (prod.conj() * weights) @ cols_k.T).real
    best = np.unravel_index(int(np.argmax(np.abs(up))), up.shape)
    shifts += (np.array(best, dtype=np.float64) - dftshift) / upsample
    return shifts, peak_ratio


_KERNELS: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}


def _dft_kernel(n: int, region: int, upsample: int, offset: float) -> np.ndarray:
    """exp(−2πi (k − offset) f): the cached offset-free part times a per-call phase vector."""
    # Pure cache of deterministic arrays per shape (no state that changes results).
    key = (n, region, upsample)
    if key not in _KERNELS:
        freqs = np.fft.fftfreq(n, upsample)
        base = np.exp(-2j * np.pi * np.arange(region)[:, None] * freqs[None, :])
        _KERNELS[key] = (freqs, base.astype(np.complex64))
    freqs, base = _KERNELS[key]
    return base * np.exp(2j * np.pi * offset * freqs).astype(np.complex64)
