"""Guizar-Sicairos sub-pixel DFT registration, batched over equal pairs (thesis [85], Sec. 4.3.2).

The thesis refines the telemetry's translation by registering the warped previous frame onto the
current one with "Efficient subpixel image registration algorithms" (Guizar-Sicairos et al.):
the FFT peak of the cross-correlation, then a matrix-multiply DFT upsampled around it.  We apply
that upsampled-DFT refinement to the phase correlation (the whitened cross-power spectrum), as
skimage's default ``normalization="phase"`` does; [85] itself correlates the plain spectra.
`dft_register` is that for one pair and gives skimage's result on images without energy at
the Nyquist frequency of an even side (a test holds them equal on a ground texture; see there);
`dft_register_stack` registers all of a frame's tiles in one call and adds what the tiles need:
a spectral weight for the sub-pixel step, the half-whitened step checked against the whitened
one, and a parabola between the upsampled samples.  Pure: arrays in, arrays out; the caches
below hold deterministic kernels only.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import fft as sp_fft

#: A tile whose half-whitened and whitened sub-pixel estimates differ by more than this (px, on
#: either axis) holds more than one motion (a walker on the ground, parallax) and keeps its
#: whitened estimate; see `dft_register_stack`.
MAX_WEIGHTING_DISAGREEMENT_PX = 0.2


def dft_register(reference: np.ndarray, moving: np.ndarray, *, upsample: int = 20) -> tuple[np.ndarray, float]:
    """Guizar-Sicairos sub-pixel refinement (thesis [85]) applied to the phase correlation.

    Same algorithm as ``skimage.registration.phase_cross_correlation(reference, moving,
    upsample_factor=upsample, normalization="phase")``: FFT peak, then a matrix-multiply DFT
    upsampled ×`upsample` in a 1.5-pixel neighbourhood; also returns the peak-to-RMS ratio of the
    correlation surface as a confidence figure.  The same result on ground textures (a test holds
    them equal); on white noise with an even side it picks a neighbour of skimage's upsampled peak
    (one 1/`upsample` step) for 1-9 of 10 seeds, more at a finer `upsample` (64×64, 48×80 and
    64×63, upsample 10-100, measured 2026-12-25).  This takes the real part of the upsampled sum,
    skimage its magnitude; at a sub-pixel offset the Nyquist terms of an even side make the sum
    complex, and the two can peak one step apart.
    Returns ((row, col) shift that registers `moving` onto `reference`, peak ratio).
    """
    pairs = np.stack([np.asarray(reference, np.float32), np.asarray(moving, np.float32)])
    shifts, ratios, _ = dft_register_stack(pairs[:, None], upsample)
    return shifts[0], float(ratios[0])


def dft_register_stack(pairs: np.ndarray, upsample: int, band_cpp: float | None = None,
                        half_whiten: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`dft_register` over n equal-sized pairs, (2, n, H, W): references then moving images.

    The images are real, so the cross-power spectrum is Hermitian: real FFTs (half the spectrum)
    give the same correlation, and the upsampled DFT over the full spectrum equals the real part
    of the half-spectrum sum with the non-self-conjugate columns counted twice.  complex64,
    batched matmul kernels and one FFT call for both sides: the per-call overhead is paid once
    for all tiles.

    `band_cpp` (cycles per pixel) weights the whitened cross-power spectrum by the Gaussian
    exp(−|f|²/band²) in the upsampled (sub-pixel) step only; the integer peak and the peak ratio
    stay those of the plain phase correlation.  Why: whitening gives every frequency the same say,
    and near Nyquist a frame's content is tied to its own pixel grid (the sensor's sampling, the
    warp's interpolation) rather than to the scene, so it pulls the sub-pixel peak towards a whole
    pixel.  Measured on the five tiles of a 6 s Seneca IMG_0474 transit (512², 47 pairs, upsample
    100), warping the previous frame by the true motion plus a known fraction of a pixel: the
    plain estimate is off by +0.05 / +0.07 / 0 / −0.07 px on average at 0.15 / 0.3 / 0.5 / 0.7 px
    (a pull to the integer, with bilinear and Lanczos warps alike); weighted at 0.25 cycles/px by
    +0.011 / +0.014 / 0 / −0.013 px (at 0.2: within 0.005 px), for a spread of 0.013-0.018 px per
    tile instead of 0.011-0.028.  The Gaussian is separable, so it is folded into the two cached
    DFT kernels: no cost.  None: skimage's estimate (`dft_register`).

    `half_whiten` (with `band_cpp`): the sub-pixel step divides the cross-power spectrum by the
    square root of its magnitude instead of the magnitude, so a frequency weighs by √(|A||B|): the
    frequencies the tile's texture fills count more than those that hold mostly noise, and no
    single strong one takes over.  Measured per tile at the true motion (the five tiles of 4 s
    fly-overs, RMS per axis, band 0.25), 3×3 Sobel whitened -> 5×5 half-whitened: Seneca 0474
    0.0139 -> 0.0103 px, NEON 0.0214 -> 0.0124, Aukerman 0.0182 -> 0.0165, Caliterra 0.0324 ->
    0.0300 (5×5 whitened alone: 0.0148, 0.0189, 0.0155, 0.0289).  But it weighs a walker's contrast
    more, so a tile holding a walker and the ground blends the two motions otherwise than the
    whitened step does, and that blend can sit close enough to the ground's for the tile fit to
    take it: on one frame of a Seneca IMG_0478 752×480 transit (seed 3, frame 45), 0.35 px median
    ego error (`tests/test_registration.py`).  So the whitened estimate is computed too (one more
    small matrix product), and a tile whose two estimates differ by more than
    `MAX_WEIGHTING_DISAGREEMENT_PX` keeps the whitened one: a tile with one motion gives both alike
    (median 0.015-0.027 px apart, 90 % within 0.03-0.05 px on the 30 transits of
    `registration._register_crops`), the walker's tile of that frame does not (0.78 px).  Leaving
    such tiles out of the fit instead did as well on the synthetic flights but cost the real
    frames: with 0.1 px, cuav-2018-08-05 MSSIM 0.5533 -> 0.5470 and cuav-2018-08-24 0.2458 ->
    0.2398 (parallax and JPEG make real tiles disagree more); keeping the whitened estimate at
    0.2 px gives 0.5510 and 0.2472.
    -> ((n, 2) (row, col) shifts, (n,) peak ratios, (n,) the larger per-axis difference between
    the half-whitened and the whitened sub-pixel estimates, px (zeros without `half_whiten`)).
    """
    _, n, rows, cols = pairs.shape
    spectra = sp_fft.rfft2(pairs, axes=(-2, -1), workers=1)
    # this very expression, not an in-place product: numpy's complex multiply rounds a·b and
    # b·a differently (FMA), and above 256 KiB it writes into the conj() temporary
    prod = spectra[0] * spectra[1].conj()
    # phase normalisation by a real reciprocal: a complex division costs several times more
    mag = np.abs(prod)
    np.maximum(mag, np.float32(1e-12), out=mag)
    half_whiten = half_whiten and band_cpp is not None and upsample > 1
    root = np.sqrt(mag) if half_whiten else None
    np.reciprocal(mag, out=mag)
    prod *= mag
    corr = sp_fft.irfft2(prod, s=(rows, cols), axes=(-2, -1), workers=1).reshape(n, -1)
    flat_peak = np.argmax(corr, axis=1)
    peak_val = corr[np.arange(n), flat_peak]
    rms = np.sqrt(np.einsum("ij,ij->i", corr, corr) / corr.shape[1])
    ratios = (peak_val / np.maximum(rms, 1e-12)).astype(np.float64)
    # integer peak, wrapped to a signed shift past the half size (skimage's `shifts > fix(N/2)`);
    # five tiles: plain ints beat a handful of numpy calls on 5-element arrays
    half_r, half_c = rows // 2, cols // 2
    peaks = []
    for p in flat_peak.tolist():
        r, c = divmod(p, cols)
        peaks.append((r - rows if r > half_r else r, c - cols if c > half_c else c))
    shifts = np.array(peaks, np.float64)
    disagreement = np.zeros(n)
    if upsample <= 1:
        return shifts, ratios, disagreement
    region = math.ceil(upsample * 1.5)
    dftshift = float(region // 2)  # np.fix(region / 2), region > 0
    shifts = np.round(shifts * upsample) / upsample
    offsets = dftshift - shifts * upsample                                   # (n, 2)
    half = cols // 2 + 1
    # skimage: conj(K_r · conj(P) · K_cᵀ) over the full spectrum, which is real for Hermitian P,
    # i.e. conj(K_r) · P · conj(K_c)ᵀ: conjugating (and weighting) the small kernels instead of P.
    rows_k = _conj_dft_kernels(rows, region, upsample, offsets[:, 0], rows, band_cpp)  # (n, U, N)
    cols_k = _conj_dft_kernels(cols, region, upsample, offsets[:, 1], half, band_cpp)  # (n, U, M/2+1)
    cols_t = cols_k.transpose(0, 2, 1)

    def sub_pixel(spectrum: np.ndarray) -> np.ndarray:
        up = np.abs((rows_k @ spectrum @ cols_t).real)
        best = np.argmax(up.reshape(n, -1), axis=1)
        best_rc = np.array([divmod(b, region) for b in best.tolist()], np.float64)
        if band_cpp is not None:
            best_rc += _vertex_offsets(up, best_rc.astype(np.intp))
        return (best_rc - dftshift) / upsample

    whitened = sub_pixel(prod)
    if half_whiten:
        prod *= root
        step = sub_pixel(prod)
        disagreement = np.abs(step - whitened).max(axis=1)
        mixed = disagreement > MAX_WEIGHTING_DISAGREEMENT_PX
        step[mixed] = whitened[mixed]
    else:
        step = whitened
    shifts += step
    return shifts, ratios, disagreement


def _vertex_offsets(up: np.ndarray, best_rc: np.ndarray) -> np.ndarray:
    """(n, 2) sub-sample offsets of the upsampled peaks: the vertex of the parabola through
    each peak sample and its two neighbours, per axis (0 on the region's edge).

    Why: the upsampled grid is 1/`upsample` px, and the peak sample alone quantises every tile's
    estimate to it (±0.025 px per axis at upsample 20), alike for the five tiles of a frame (their
    shifts are nearly equal), so the fit does not average it out.  Measured over 30 synthetic
    transits (those of `registration._register_crops`), at upsample 20: median ego error −11 % on
    average (Seneca 0474 512² seed 3: 0.0278 -> 0.0236 px), mean MSSIM up on all 30.  The
    correlation peak is about a pixel wide, so a parabola fits it over ±0.1 px as well: with it,
    upsample 10 instead of 20 changes the median ego error by 0.0 % on average (−4 to +3 %) and the
    mean MSSIM by −2e-7, for 0.17 ms less per frame (15 instead of 30 samples per axis).
    """
    out = np.zeros((len(up), 2))
    last_r, last_c = up.shape[1] - 1, up.shape[2] - 1
    for i, (r, c) in enumerate(best_rc.tolist()):  # five tiles: scalars beat fancy indexing
        peak = float(up[i, r, c])
        if 0 < r < last_r:
            left, right = float(up[i, r - 1, c]), float(up[i, r + 1, c])
            if left + right < 2.0 * peak:
                out[i, 0] = 0.5 * (left - right) / (left - 2.0 * peak + right)
        if 0 < c < last_c:
            left, right = float(up[i, r, c - 1]), float(up[i, r, c + 1])
            if left + right < 2.0 * peak:
                out[i, 1] = 0.5 * (left - right) / (left - 2.0 * peak + right)
    return out


_KERNELS: dict[tuple[int, int, int, int, float | None], tuple[np.ndarray, np.ndarray]] = {}
_PHASES: dict[tuple[int, int, int, int, float], np.ndarray] = {}


def _conj_dft_kernels(n: int, region: int, upsample: int, offsets: np.ndarray, width: int,
                      band_cpp: float | None = None) -> np.ndarray:
    """conj(exp(−2πi (k − offset) f)) per offset over the first `width` frequencies, weighted 2
    for the half spectrum's non-self-conjugate columns when `width` < n (and by
    exp(−f²/band_cpp²) when `band_cpp` is set: one axis's factor of the separable spectral
    weight, see `dft_register_stack`): the cached offset-free part times a phase vector.

    Bit for bit the conjugate of (offset-free part × phase) over all n frequencies, cut and
    weighted after: conjugation is exact and commutes with the complex64 product and rounding,
    a weight of 1 or 2 scales exactly, and the phase is computed elementwise, so one offset's
    phase is the same alone as in a batch and can be cached: the offsets are integers (the FFT
    peak's), a few per flight, and their complex exps were ~10 µs of each kernel.
    """
    # Pure cache of deterministic arrays per shape (no state that changes results).
    key = (n, region, upsample, width, band_cpp)
    if key not in _KERNELS:
        freqs = np.fft.fftfreq(n, upsample)
        base = np.exp(-2j * np.pi * np.arange(region)[:, None] * freqs[None, :])
        conj_base = base.astype(np.complex64).conj()[:, :width]
        if band_cpp is not None:
            cycles_per_px = np.fft.fftfreq(n)[:width]
            conj_base = conj_base * np.exp(-(cycles_per_px / band_cpp) ** 2).astype(np.float32)
        if width < n:
            # Columns 1..ceil(n/2)-1 stand for themselves and their conjugate mirror: twice.
            weights = np.full(width, 2.0, np.float32)
            weights[0] = 1.0
            if n % 2 == 0:
                weights[-1] = 1.0
            conj_base = conj_base * weights
        _KERNELS[key] = (freqs[:width].copy(), np.ascontiguousarray(conj_base))
    freqs, conj_base = _KERNELS[key]
    phases = []
    geometry = key[:4]  # the phase does not depend on the spectral weight: one entry for all bands
    for offset in np.asarray(offsets, np.float64).tolist():
        phase = _PHASES.get((*geometry, offset))
        if phase is None:
            phase = np.exp(2j * np.pi * np.array([[offset]]) * freqs[None, :])
            phase = phase.astype(np.complex64)[0].conj()
            if len(_PHASES) >= 4096:  # bounded: 4096 × n complex64 (3 MiB at 96 px)
                _PHASES.clear()
            _PHASES[(*geometry, offset)] = phase
        phases.append(phase)
    return conj_base[None] * np.stack(phases)[:, None, :]
