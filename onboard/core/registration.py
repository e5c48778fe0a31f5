"""Translation refinement of the telemetry ego-motion by DFT registration (thesis Sec. 4.3.2).

Theory of operation
-------------------
GPS is the weak part of the telemetry: a 2.5 m accurate receiver puts the translation of eq. 4.12 off
by up to 2.5 m / r_c pixels, while attitude and altitude are good.  So the thesis refines only a
translation; we refine it too, plus the small rotation, scale and tilt residual that one attitude
sample's noise leaves (a few tenths of a pixel at the corners):

1. the previous frame is warped onto the current one with the telemetry `prev_from_cur` — only
   the regions that are registered are warped, in grey: five `tile_px` tiles (the four corners and
   the centre) and, when they do not settle it, a central crop (`crop_px`, default 256); of a
   colour frame only the pixels these read are converted to grey;
2. both sides become gradient-magnitude images (Sobel), which are nearly invariant to brightness
   changes (Table 4.3: DFT on gradients beats DFT on colour under a brightness change), or the
   luminance for ``on="colour"`` (the thesis's comparison); a uint8 crop's gradient and window
   are one numba pass (`gradient.windowed_gradient`, the same bits as `gradient_magnitude`);
3. Guizar-Sicairos DFT registration (`dft.py`: [85]'s upsampled matrix-multiply DFT around the
   FFT peak, applied to the phase correlation, i.e. the whitened cross-power spectrum, where [85]
   correlates the plain one; our own batched implementation, held equal to
   `skimage.registration.phase_cross_correlation` by a test) gives each region's residual shift
   (dx, dy), its sub-pixel step weighted towards the frequencies that move with the scene
   (`band_cpp`), for the tiles half-whitened (checked against the whitened step, which a tile
   holding two motions keeps), and read between the 1/`upsample` px samples by a parabola; each
   previous-frame region is read at whole pixels at its centre, and each tile's shift belongs to
   its texture's centroid (`_register_crops`); the tile shifts give a small similarity plus
   keystone (the yaw, altitude-ratio and tilt residual as well as the translation), and when all
   five tiles agree, the full homography (`tile_fit.py`);
4. the shift is accepted only when |dx| and |dy| are within the GPS error bound (2.5 m / r_c,
   computed by the caller) and the correlation peak stands out of the noise; otherwise the telemetry
   alone is kept (thesis: "the translation correction will solely rely on the GPS").

Sign: the correlation says the warped previous crop W(u) = prev(H·u) matches the current crop at
cur(u) = W(u + d); hence prev(H·T(d)·u) = cur(u) and the refined transform is H·T(d) (eq. 4.12's
Δx − dx with the sign carried by T).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np

from .dft import dft_register_stack
from .gradient import MIN_SIDE_PX, SOBEL_KSIZE, windowed_gradient
from .geometry import apply_homography, translation
from .tile_fit import (WITHOUT_TILE, at_centroids, fit_homography, fit_similarity, odd_tile, subsets,
                       three_tiles, turn_and_stretch, weighted_change)

RegisterOn = Literal["gradient", "colour"]
Fit = Literal["translation", "similarity"]

#: Sobel aperture of `gradient_magnitude`.
GRADIENT_KSIZE = 5
#: One tile of five whose two estimates differ by more than this (a walker too small for the
#: fit to notice) is left out when the other four agree within `FOUR_TILES_AGREE_PX`, which
#: real frames' parallax never lets them; see `_similarity_step`.
SUSPECT_WEIGHTING_DISAGREEMENT_PX = 0.1
FOUR_TILES_AGREE_PX = 0.1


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
    """|∇I| by 5×5 Sobel in float32 (the thesis's gradient image).

    5×5, not 3×3: the wider kernel smooths across the gradient as well, so the magnitude (a
    non-linear image, whose square doubles the bandwidth) holds less of the content near Nyquist
    that follows each frame's own pixel grid rather than the scene.  Measured with the tiles'
    half-whitened sub-pixel step (`dft_register_stack`) on the 30 synthetic transits of
    `_register_crops`: see `refine_translation`'s `band_cpp`.

    The square root is numpy's, not cv2.magnitude: with IPP (the opencv-python wheels' default)
    cv2.magnitude gives the same inputs results that differ in the last bit from call to call
    (measured: 250 of 500 calls on one 96² tile), and the sub-pixel peak fit
    (`_vertex_offsets`) carries that into the transform, so a replay would not reproduce the
    flight's results to the bit.  ~4 µs more per 96² tile.
    """
    # float32 in: OpenCV's Sobel from float32 is faster than from uint8 (96², 5×5, both axes:
    # 10.6 µs against 18.7, the conversion ~2 µs), and exact either way (integer taps and pixels)
    src = np.asarray(gray, np.float32)
    gx = cv2.Sobel(src, cv2.CV_32F, 1, 0, ksize=GRADIENT_KSIZE)
    gy = cv2.Sobel(src, cv2.CV_32F, 0, 1, ksize=GRADIENT_KSIZE)
    np.multiply(gx, gx, out=gx)
    gx += np.square(gy, out=gy)
    return np.sqrt(gx, out=gx)


def _luma(image: np.ndarray) -> np.ndarray:
    """Grey image in the input's own dtype (uint8 stays uint8: cheaper warps, no float copy)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img


def _gray(image: np.ndarray) -> np.ndarray:
    return _luma(image).astype(np.float32, copy=False)


def _crop_origin(size_px: int, crop_px: int) -> int:
    return max(0, (size_px - crop_px) // 2)


def _through(hn: list[list[float]], x: float, y: float) -> tuple[float, float]:
    """The pixel (x, y) through the 3×3 `hn` (nested lists), in plain floats (see below)."""
    (a, b, c), (d, e, f), (g, h, i) = hn
    w = g * x + h * y + i
    return (a * x + b * y + c) / w, (d * x + e * y + f) / w


def _projected_corners(hn: list[list[float]], width_px: int, height_px: int
                       ) -> list[tuple[float, float, float]]:
    """(x, y, w) of the w×h region's four corner pixels under the 3×3 `hn` (nested lists).

    Plain floats: four 3-vectors cost less in Python than the call overhead of a numpy product.
    """
    (a, b, c), (d, e, f), (g, h, i) = hn
    w, hh = width_px - 1, height_px - 1
    return [(a * x + b * y + c, d * x + e * y + f, g * x + h * y + i)
            for x, y in ((0, 0), (w, 0), (0, hh), (w, hh))]


def _affine_part(hn: np.ndarray, corners: list[tuple[float, float, float]], tol_px: float = 0.05
                 ) -> np.ndarray | None:
    """2×3 affine equal to the homography `hn` (normalised, hn[2,2] = 1) within `tol_px` at the
    region's `corners` (`_projected_corners` of `hn`), else None.

    warpAffine is several times cheaper than warpPerspective; the attitude-mode homography has
    tiny projective terms between consecutive frames, so the affine is usually exact enough.
    """
    if hn[2, 0] == 0.0 and hn[2, 1] == 0.0:
        return hn[:2]
    for x, y, z in corners:
        # written as "not below" so that a NaN (or z = 0, an infinite corner) rejects the affine
        if z == 0.0 or not (abs(x / z - x) < tol_px and abs(y / z - y) < tol_px):
            return None
    return hn[:2]


def _source_box(corners: list[tuple[float, float, float]], width_px: int, height_px: int
                ) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), end-exclusive: the source pixels a bilinear BORDER_REPLICATE warp of
    the region reads, from its `corners` (`_projected_corners`); the whole image when in doubt.

    The image of a rectangle under a homography that keeps it in front (w > 0 at the corners,
    hence over all of it: w is affine) is the convex quad of its corners, and the affine part's
    image the parallelogram of theirs, so the bounding box of both sets bounds every sample.
    Bilinear reads floor(x) and floor(x) + 1 of a coordinate rounded to 1/32 px: 2 px of padding
    covers that with room to spare.  Replicated reads land on the clamped coordinate, so the box
    is clamped into the image, never emptied (a quad wholly outside reads the edge row/column).
    """
    xs: list[float] = []
    ys: list[float] = []
    for x, y, z in corners:
        if not z > 0.0:
            return 0, 0, width_px, height_px
        xs += (x, x / z)
        ys += (y, y / z)
    lo_x, hi_x, lo_y, hi_y = min(xs), max(xs), min(ys), max(ys)
    if not all(map(math.isfinite, (lo_x, hi_x, lo_y, hi_y))):
        return 0, 0, width_px, height_px
    x0 = min(max(math.floor(lo_x) - 2, 0), width_px - 1)
    y0 = min(max(math.floor(lo_y) - 2, 0), height_px - 1)
    x1 = max(min(math.floor(hi_x) + 3, width_px), x0 + 1)
    y1 = max(min(math.floor(hi_y) + 3, height_px), y0 + 1)
    return x0, y0, x1, y1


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


def _warped_crop(image: np.ndarray, m: np.ndarray, cw: int, ch: int,
                 grey: np.ndarray | None = None) -> np.ndarray:
    """Grey crop: crop pixel u = grey(image)(m·u), bilinear; only the crop is warped.

    A colour `image` is converted to grey only over the source box the warp reads
    (`_source_box`), written into `grey` — an uninitialised buffer of the image's height, width
    and dtype, shared by the crops of one frame — which is then warped with `m` itself: the same
    matrix, the same image size (the BORDER_REPLICATE edges are the image's), the same pixel
    values where it reads (cvtColor is per pixel), so the crop is identical to one warped from the
    whole grey frame.  At 512×512 the five tiles read a fifth of each frame: converting both full
    frames was ~0.3 ms of the 2.2 ms per call; the tiles and boxes take ~0.1 ms (measured; memory
    bound on a frame not yet in cache).  A grey `image` is warped as it is.
    """
    hn = m / m[2, 2]
    corners = _projected_corners(hn.tolist(), cw, ch)
    affine = _affine_part(hn, corners)
    if image.ndim == 3:
        assert grey is not None, "a colour image needs the grey buffer"
        x0, y0, x1, y1 = _source_box(corners, image.shape[1], image.shape[0])
        box = grey[y0:y1, x0:x1]
        done = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY, dst=box)
        if done is not box:  # written elsewhere (a binding that copied): put it in place
            box[...] = done
        image = grey
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    if affine is not None:
        out = cv2.warpAffine(image, affine, (cw, ch), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    else:
        out = cv2.warpPerspective(image, m, (cw, ch), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return out


def _prepare(a: np.ndarray, on: RegisterOn) -> np.ndarray:
    if on == "gradient":
        return gradient_magnitude(a)
    a = a.astype(np.float32)
    return a - np.float32(a.mean())


def _register_crops(prev_image, cur_image, m, origins, cw, ch, on, upsample, band_cpp=None,
                    half_whiten=False):
    """Register the cw×ch crops of `cur_image` at `origins` against prev(m·T(o)·u), all at once.

    The images are the frames as given, colour (BGR) or grey: only the crops of the current one
    and the source boxes of the warped ones are converted to grey (`_warped_crop`), which is
    pixel for pixel the whole frames' conversion.
    -> (shifts (n, 2) as (dx, dy) in crop pixels, with cur(u) = W(u + d) for the warped crop W
    (see the module docstring's sign note), peak ratios (n,), flat (n,) bool, and where each
    shift is measured (n, 2): the offset from the crop centre of the current crop's windowed
    energy), and the two weightings' disagreement (n,) (`dft_register_stack`; zeros without
    `half_whiten`).  `half_whiten`: the half-whitened sub-pixel step, see `dft_register_stack`.
    One batched DFT registration serves every crop: the Python overhead is paid once.

    Whole-pixel sampling: each previous crop is read at whole source pixels at its centre
    (`m` shifted by the fraction δ the centre would land on), and δ is put back through `m`
    after the registration, exactly.  Why: bilinear interpolation at a fraction g of a pixel is a
    low-pass whose phase is linear in frequency only at g = 0 or ½, so a crop warped to a fraction
    holds its content slightly off where the warp put it, by an amount that depends on g and on
    the texture.  Read at whole pixels the crop is a copy at its centre (and off by the residual
    rotation × distance from it elsewhere).  Measured over 30 synthetic 4 s transits (the five
    photos of ../shared/data/imagery, 512² and 752×480, seeds 2-4): median ego error −10 % on
    average (Seneca 0474 512² seed 2: 0.0185 -> 0.0153 px), mean MSSIM up on all 30.

    Where a shift is measured: a crop pair that differs by a small rotation or scale (the residual
    the tile fit is there to remove) has its correlation peak at the shift of the crop's strong
    texture, not of its geometric centre.  The energy centroid of the windowed current crop,
    Σ w²·u / Σ w², is the point the shift belongs to (`at_centroids`; measured on the same 30
    transits: median ego error −12 % on average, up to −40 %: Aukerman 752×480 seed 3, 0.0344 ->
    0.0206 px; mean MSSIM up on 29).
    """
    n = len(origins)
    pairs = np.empty((2, n, ch, cw), np.float32)  # references, then moving: one FFT call
    flat = np.zeros(n, bool)
    # A raised-cosine window keeps the crop edges (and the replicated border) from correlating.
    win = _window(ch, cw)
    grey = None if prev_image.ndim == 2 else np.empty(prev_image.shape[:2], prev_image.dtype)
    mx, my = (cw - 1) / 2.0, (ch - 1) / 2.0
    m_list = m.tolist()
    fractions = []
    # the one-pass gradient (`gradient.windowed_gradient`) is bit for bit the lines below only
    # for uint8 crops of its own aperture and size; both crops take the dtype of their frame
    one_pass = (on == "gradient" and GRADIENT_KSIZE == SOBEL_KSIZE and min(cw, ch) >= MIN_SIDE_PX
                and cur_image.dtype == np.uint8 and prev_image.dtype == np.uint8)
    for i, (ox, oy) in enumerate(origins):
        a = _luma(cur_image[oy : oy + ch, ox : ox + cw])
        # where the crop centre lands in the previous frame, and its fraction of a pixel
        sx, sy = _through(m_list, ox + mx, oy + my)
        fx, fy = sx - round(sx), sy - round(sy)
        fractions.append((fx, fy))
        whole = translation(-fx, -fy) @ m @ translation(ox, oy)
        b = _warped_crop(prev_image, whole, cw, ch, grey)
        if one_pass:
            # a grey frame's crop is a strided view, copied so that one compilation serves all
            a_varied = windowed_gradient(np.ascontiguousarray(a), win, pairs[0, i])
            b_varied = windowed_gradient(b, win, pairs[1, i])  # both: no buffer left unset
            flat[i] = not (a_varied and b_varied)
            continue
        a, b = _prepare(a, on), _prepare(b, on)
        flat[i] = _std(a) < 1e-3 or _std(b) < 1e-3
        np.multiply(a, win, out=pairs[0, i])
        np.multiply(b, win, out=pairs[1, i])
    shifts, ratios, disagreement = dft_register_stack(pairs, upsample, band_cpp, half_whiten)
    at = np.zeros((n, 2))
    for i in range(n):
        # cv2.moments sums in double, row by row: the same centroid whatever the buffer's
        # alignment (numpy's float32 sums are not, and a replay must reproduce the flight's
        # transforms to the bit)
        mo = cv2.moments(cv2.multiply(pairs[0, i], pairs[0, i]))
        if mo["m00"] > 0.0:
            at[i] = mo["m10"] / mo["m00"] - mx, mo["m01"] / mo["m00"] - my
    # moving (warped prev) shifted by `shift` matches reference (cur): cur(u) = W(u - shift),
    # W read at whole pixels: prev(T(−δ)·m·(p + d')) for the crop centre p, so the shift through
    # m itself is d = m⁻¹(m(p + d') − δ) − p
    m_inv = np.linalg.inv(m).tolist()
    out = []
    for (dx, dy), (ox, oy), (fx, fy) in zip((-shifts[:, ::-1]).tolist(), origins, fractions):
        sx, sy = _through(m_list, ox + mx + dx, oy + my + dy)
        bx, by = _through(m_inv, sx - fx, sy - fy)
        out.append((bx - ox - mx, by - oy - my))
    out = np.array(out)
    out[flat] = 0.0
    ratios[flat] = 0.0
    at[flat] = 0.0
    disagreement[flat] = 0.0
    return out, ratios, flat, at, disagreement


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


def refine_translation(
    prev_image: np.ndarray,
    cur_image: np.ndarray,
    prev_from_cur: np.ndarray,
    *,
    bound_px: float,
    on: RegisterOn = "gradient",
    crop_px: int | None = 256,
    upsample: int = 10,
    min_peak_ratio: float = 3.0,
    fit: Fit = "similarity",
    tile_px: int = 96,
    max_rotation_rad: float = 0.02,
    max_tile_residual_px: float = 0.75,
    level: int = 0,
    passes: int = 1,
    band_cpp: float | None = 0.3,
    avoid: Sequence[tuple[float, float, float, float]] = (),
) -> Refinement:
    """Refine the translation of `prev_from_cur` by DFT registration (Guizar-Sicairos, thesis [85]).

    `bound_px` is the GPS error bound 2.5 m / r_c (or the configured accuracy over r_c).  `crop_px`
    None registers the whole frame.  `min_peak_ratio`: the phase-correlation peak must exceed this
    many times the RMS of the correlation surface (a flat or non-overlapping pair has no peak).

    ``fit="similarity"`` (default) then registers five `tile_px` tiles (corners and centre) against
    the translation-refined warp and fits a small rotation + scale + translation + keystone to their
    shifts (eq. 4.12's Δφ and r_h refined, and the tilt error the thesis's similarity leaves
    out; see `fit_similarity`).  Measured on synthetic 512×512 flights, the translation-only
    refinement leaves ~1 px mean (2.5 px at the corners) of yaw (≈2.5 mrad) and altitude-ratio
    (≈3e-3) error; rotation + scale alone bring it to 0.32 / 0.40 px median (transit / hover),
    with the keystone 0.07 px at 128-px tiles and 0.06 px at the default 96 (nearer the corners,
    they see more of the rotation and keystone, for 0.56× the pixels: refinement 3.1 -> 2.3 ms,
    the same Table 4.3 MSSIM; 1.7 ms since, with only the tiles' pixels converted to grey and the
    per-call glue trimmed; 64-px tiles lose the peak on NEON's trees).  The fit is kept only
    when every tile has a clear peak, it explains each tile within `max_tile_residual_px` and its
    change is within `max_rotation_rad` as `weighted_change` weighs it (rotation and shear as they are,
    aspect and keystone twice, the isotropic scale of an altitude error 0.4×; a quarter of the
    telemetry's own yaw between the frames allowed on top of the rotation); otherwise the
    translation alone is used.  ``fit="translation"`` is the thesis's refinement.  A frame
    narrower than three `tile_px` tiles (a 160×128 or 320×256 thermal core, a downscaled stream)
    gets tiles of a third of its short side, down to 32 px: measured on a 512² transit resized to
    256² (`tests/test_registration.py` has the synthetic case), median ego error 0.48 px with the
    translation alone -> 0.033 px, segmentation F1 0.84 -> 0.92.

    With ``fit="similarity"`` and `level` 0 the tiles are tried first, straight against the
    telemetry: when they agree (the same tests) and the translation they give at the image centre
    is within the bound, that is the result and the central crop is never registered — half the
    cost for the same ego error.  Otherwise the central-crop step runs as described above.
    `passes` > 1 registers the tiles again against the corrected warp (each pass about 1.7 ms at
    512×512 on one core, as much as the first): measured 0.07 -> 0.04 px median ego error with 2
    (128-px tiles); on the Seneca 0474 transit 0.023 -> 0.0175 px, MSSIM 0.97085 -> 0.97094
    (a third pass: 0.0174 px, the same MSSIM; SIFT + RANSAC 0.009 px, 0.97099).  With the
    whole-pixel reads, the parabola and the centroids (one pass: 0.018 px, 0.97093), a second
    pass gives −20 % median ego error on average over the 30 transits of `_register_crops`
    and closes most of the MSSIM gap to SIFT on the twelve Seneca ones (then above SIFT on 4,
    level on 2, 1-3e-5 below on 6), for ~1.7 ms per frame: not the default.  With the default 1 a
    second pass still runs where the first one's correction turns or stretches a tile's edge by
    over half a pixel (`turn_and_stretch`).

    `band_cpp`: the spectral weight of the sub-pixel step, exp(−|f|²/band²) with f in cycles per
    pixel (see `dft_register_stack`); None is the plain Guizar-Sicairos estimate.  Measured on the
    synthetic fly-overs, median ego error before this weight and the five-tile homography -> with
    both: Seneca 0474 0.046 -> 0.023 px, Seneca 0478 0.068 -> 0.036, NEON 0.080 -> 0.039,
    Aukerman 0.048 -> 0.035, Caliterra 0.043 -> 0.040.  0.2 was as good on Seneca, 0.3 slightly
    worse; a smaller band broadens the correlation peak, so that a walker's peak pulls the
    ground's further (see `odd_tile`).  Since then the gradient is a 5×5 Sobel and the tiles'
    sub-pixel step half-whitened, with the whitened one as a check (`dft_register_stack`);
    with both, 0.3 does better than 0.25 on NEON, Aukerman and Caliterra and as well on
    Seneca.  Over the 30 transits of `_register_crops` (4 s, five grounds, 512² and 752×480,
    seeds 2-4), against the 3×3 whitened step at 0.25: median ego error −15 % on average (−30 %
    to +1.4 %, lower on 29), mean MSSIM up on 19, within 5e-6 on 6 and 1-6e-5 lower on 5, for
    ~0.1 ms more per call (median 1.84-1.96 -> 1.95-2.01 ms on a 512² Seneca transit, run
    alternately; the Sobel now reads float32, which pays for most of the second product).

    `avoid`: boxes (x, y, w, h, current-frame pixels) where something moved — the previous
    frame's objects, brought over by the telemetry; a tile that overlaps one is slid clear of it
    where it can be (`_clear_of`).  Why: two walkers in two of the five tiles leave three, which
    determine the similarity + keystone without a spare equation, and a four-tile fit with one
    walker in it still explains its tiles within 0.75 px; measured on a 640×480 transit at 30 fps
    (seed 4, two walkers in the top-left and centre tiles for a few seconds), 14 frames over
    0.3 px ego error (up to 3.4 px at a corner) came from that.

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
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    h_tel = np.asarray(prev_from_cur, dtype=np.float64).reshape(3, 3)
    # A capture-time error of ε makes a yaw rate ω a yaw error ω·ε: at the start of a fast-yaw
    # hover (0.13-0.19 rad per frame at 15 fps, before the clock sync settles) the five tiles
    # agreed to 0.1 px on corrections of 0.021-0.029 rad, 11-19 % of the frame's yaw, beyond the
    # 0.02 cap, and the central crop's translation left 6-9 px.  A quarter of the telemetry's own
    # yaw is allowed on top; on a slow flight (0.01 rad per frame) that is 0.0025.
    yaw_allowance = 0.25 * abs(math.atan2(h_tel[1, 0] - h_tel[0, 1], h_tel[0, 0] + h_tel[1, 1]))
    # The frames as given: each crop and tile converts only the pixels it reads to grey (warping
    # one channel instead of three; uint8 stays uint8), see `_register_crops`.
    prev_full, cur_full = np.asarray(prev_image), np.asarray(cur_image)
    full_h, full_w = cur_full.shape[:2]
    tile_px = min(tile_px, min(full_w, full_h) // 3)
    tiles_fit = fit == "similarity" and tile_px >= 32
    if tiles_fit and level == 0:
        # Tiles first: the five tiles registered against the telemetry measure the translation
        # as well as the rotation/scale/keystone residual, so when they agree the central crop
        # adds nothing (measured: same ego error) and is skipped.  Any doubt (fewer than four
        # tiles with a clear peak within a quarter tile, no fit that explains them, a
        # translation beyond the bound) falls through to the thesis's central-crop step below.
        fast = _similarity_step(prev_full, cur_full, h_tel, full_w, full_h, on, upsample,
                                tile_px, min_peak_ratio, max_rotation_rad, max_tile_residual_px,
                                band_cpp, avoid, yaw_allowance)
        if fast is not None:
            corr, ratio = fast
            extra = passes - 1
            if extra == 0 and turn_and_stretch(corr) * tile_px > 1.0:
                # a correction that turns or stretches a tile's edge by over half a pixel against
                # its centre smears the tile pair's peak; against the corrected warp the tiles
                # differ by a shift only (measured on the fast-yaw frames above: 0.08-0.23 px
                # -> 0.011-0.016 px mean ego error).  On 6 s synthetic flights it runs on 4-17 %
                # of the frames, mostly for a 1-1.5 % altitude-ratio error (hover 752×480
                # seed 1: median ego error 0.023 -> 0.017 px), ~1.7 ms each at 512².
                extra = 1
            for _ in range(extra):
                # again against the corrected warp: the tiles now differ by a shift only, not by
                # the small rotation and keystone they were fitted for
                again = _similarity_step(prev_full, cur_full, h_tel @ corr, full_w, full_h, on,
                                         upsample, tile_px, min_peak_ratio, max_rotation_rad,
                                         max_tile_residual_px, band_cpp, avoid, yaw_allowance)
                if again is None:
                    break
                corr = corr @ again[0]
            centre = np.array([(full_w - 1) / 2.0, (full_h - 1) / 2.0, 1.0])
            dx, dy = (corr @ centre)[:2] - centre[:2]
            if abs(dx) <= bound_px and abs(dy) <= bound_px:
                return Refinement(h_tel @ corr, (float(dx), float(dy)), True, "refined",
                                  ratio, True)
    f = 2**level
    prev_lvl, cur_lvl = prev_full, cur_full
    if level:
        prev_lvl, cur_lvl = _downsampled(prev_full, level), _downsampled(cur_full, level)
    d = _to_level(level)
    d_inv = np.linalg.inv(d)
    h_lvl = d @ h_tel @ d_inv                  # the same map between the downsampled frames
    height, width = cur_lvl.shape[:2]
    cw = width if crop_px is None else min(int(crop_px) // f, width)
    ch = height if crop_px is None else min(int(crop_px) // f, height)
    ox, oy = _crop_origin(width, cw), _crop_origin(height, ch)
    # Crop pixel u is current pixel u + o, i.e. prev(H·T(o)·u).
    if _valid_fraction(h_lvl @ translation(ox, oy), prev_lvl.shape[:2], cw, ch) < 0.5:
        return Refinement(h_tel, (0.0, 0.0), False, "no-overlap")
    shifts, ratios, flats, _, _ = _register_crops(prev_lvl, cur_lvl, h_lvl, [(ox, oy)], cw, ch,
                                                  on, upsample, band_cpp)
    dx, dy, peak_ratio = shifts[0, 0] * f, shifts[0, 1] * f, float(ratios[0])
    if flats[0]:
        return Refinement(h_tel, (0.0, 0.0), False, "flat")
    if peak_ratio < min_peak_ratio:
        return Refinement(h_tel, (dx, dy), False, "weak-peak", peak_ratio)
    if abs(dx) > bound_px or abs(dy) > bound_px:
        return Refinement(h_tel, (dx, dy), False, "beyond-bound", peak_ratio)
    refined = h_tel @ translation(dx, dy)
    if tiles_fit:
        # full resolution: the tiles set the final accuracy (their fit re-estimates the
        # translation too); measured, downsampled tiles cost F1 0.997 -> 0.962 on the hover flight
        step = _similarity_step(prev_full, cur_full, refined, full_w, full_h, on, upsample,
                                tile_px, min_peak_ratio, max_rotation_rad, max_tile_residual_px,
                                band_cpp, avoid, yaw_allowance)
        if step is not None:
            return Refinement(refined @ step[0], (dx, dy), True, "refined", peak_ratio, True)
    return Refinement(refined, (dx, dy), True, "refined", peak_ratio)


def _similarity_step(prev_image, cur_image, base, width, height, on, upsample, tile_px,
                     min_peak_ratio, max_rotation_rad, max_tile_residual_px, band_cpp=None,
                     avoid=(), yaw_allowance_rad=0.0) -> tuple[np.ndarray, float] | None:
    """Near-identity similarity + keystone (or homography) C (current -> current) so that
    prev(base·C·u) = cur(u), with the weakest used tile's peak ratio; None when the tiles do not
    agree on one.

    Five tiles: the four corners and the centre (a corner moved in where fast flight leaves its
    ground out of the previous frame, `_inside_previous`).  A walker or a car crossing a tile moves its
    correlation peak (measured: one corner off by 4 px on an Aukerman transit), and four tiles
    leave only two equations to spare, too few to tell which one is wrong.  With five, a tile with
    no clear peak is left out, and when all five do not agree the fit is tried without each one in
    turn; the best that explains its tiles is kept.  When all five do, the result is their
    homography (`fit_homography`), the similarity having vouched for them.  When no four agree,
    three tiles that a plain similarity explains (two equations to spare) are enough, provided no
    other three contradict them: measured on a Caliterra transit, two frames with walkers in two
    of the five tiles fell back to the central crop, which a walker also pulled, to 4 px median
    ego error (the telemetry alone was 3.3-3.8 px off); the three tiles leave 0.065 and 0.062 px
    (`three_tiles`), and the flight's mean MSSIM goes from 0.9488 to 0.9547 (truth 0.9548).

    Before all that, a walker too small for the geometry to catch: seen from 30 m a walker is ~70
    px, 0.8 % of a tile, and pulls that tile by 0.25-0.66 px (Seneca IMG_0474, 512x512, seed 1,
    frames 15, 18, 19), which the five tiles' homography spreads to 0.07-0.11 px median ego
    error (MSSIM −2e-3 to −4e-3 on those frames) and `odd_tile` does not see (0.26-0.57 px from
    the other four's prediction).  Its two weightings differ by 0.12-0.29 px there, a ground
    tile's by at most 0.04.  So when exactly one of five tiles differs by more than
    `SUSPECT_WEIGHTING_DISAGREEMENT_PX` and the other four's similarity + keystone explains them
    within `FOUR_TILES_AGREE_PX`, that fit is the result.  Both conditions matter: on real frames
    (parallax, lens distortion, JPEG) the other four agree only to 0.26-1.3 px, and leaving the
    tile out regardless cost cuav-2018-08-05 0.5510 -> 0.5471 MSSIM; with the agreement test both
    real sets are unchanged.  Measured over 20 transits from 30 m (the five photos, 512x512 and
    752x480, seeds 1-2, 6 s): mean MSSIM up on 9 (+1e-5 to +1.4e-4), equal on 11, frames over
    0.05 px 99 -> 78; over the 30 transits at 12 m of `_register_crops`: up on 2, equal on 28.  At
    0.06 px instead of 0.1 the 30 m flights gain more but 8 of the 12 m ones lose 1-2e-5.
    """
    t = tile_px
    margin = max(4, t // 8)
    origins = [(ox, oy) for oy in (margin, height - margin - t) for ox in (margin, width - margin - t)]
    origins.append(((width - t) // 2, (height - t) // 2))
    if avoid:
        origins = [_clear_of(o, t, width, height, avoid, margin) for o in origins]
    prev_h, prev_w = prev_image.shape[:2]
    origins = [_inside_previous(base, o, t, width, height, prev_w, prev_h) for o in origins]
    shifts, ratios, flats, at, disagreement = _register_crops(
        prev_image, cur_image, base, origins, t, t, on, upsample, band_cpp, half_whiten=True)
    good = ~flats & (ratios >= min_peak_ratio) & (np.abs(shifts).max(axis=1) <= t / 4)
    points = np.array([(ox + (t - 1) / 2.0, oy + (t - 1) / 2.0) for ox, oy in origins])
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    used = np.flatnonzero(good)
    if len(used) < 3:
        return None

    def explains(fit: tuple[np.ndarray, np.ndarray]) -> bool:
        c, resid = fit
        # numpy's max: a NaN residual stays NaN and fails the test
        return (float(np.max(resid)) <= max_tile_residual_px
                and weighted_change(c, centre, yaw_allowance_rad) <= max_rotation_rad)

    def without(tile: int, agree_px: float) -> tuple[np.ndarray, float] | None:
        """The other four tiles' similarity + keystone (at their centroids) when it explains
        them within `agree_px` and passes `explains`; five good tiles only."""
        four = WITHOUT_TILE[tile]
        fit4 = fit_similarity(points[four], shifts[four], centre)
        if float(np.max(fit4[1])) <= agree_px and explains(fit4):
            return (at_centroids(fit4[0], points, shifts, at, four, centre, "similarity"),
                    float(ratios[four].min()))
        return None

    suspect = disagreement > SUSPECT_WEIGHTING_DISAGREEMENT_PX
    if len(used) == 5 and int(suspect.sum()) == 1:
        # A small walker in one tile (a few tenths of a per cent of it) pulls that tile's
        # estimate by a few tenths of a pixel, which five tiles' fit spreads over all; its two
        # weightings tell it apart before the geometry can (see the module constants).
        found = without(int(np.flatnonzero(suspect)[0]), FOUR_TILES_AGREE_PX)
        if found is not None:
            return found

    best = None
    if len(used) >= 4:
        # the leave-one-out subsets only when all five do not agree (built on demand: usually not)
        for sub in subsets(used):
            fit = fit_similarity(points[sub], shifts[sub], centre)
            if not explains(fit):
                continue
            if sub is used:  # all the good tiles agree
                model = "similarity"
                if len(sub) == 5:
                    # five agreeing tiles pin the two affine terms the similarity lacks too
                    fit8 = fit_homography(points, shifts, centre)
                    odd = odd_tile(points, shifts, centre, fit8[1], agree_px=FOUR_TILES_AGREE_PX)
                    if odd is not None:
                        found = without(odd, max_tile_residual_px)
                        if found is not None:
                            return found
                    if explains(fit8):
                        fit, model = fit8, "homography"
                return (at_centroids(fit[0], points, shifts, at, sub, centre, model),
                        float(ratios[sub].min()))
            worst = float(np.max(fit[1]))
            if best is None or worst < best[0]:
                best = (worst, fit[0], float(ratios[sub].min()), sub, "similarity")
    if best is None:
        best = three_tiles(points, shifts, ratios, used, centre, explains, max_tile_residual_px)
    if best is None:
        return None
    _, c, ratio, sub, model = best
    return at_centroids(c, points, shifts, at, sub, centre, model), ratio


def boxes_in_current(prev_from_cur: np.ndarray, boxes: Sequence) -> list[tuple[float, float, float, float]]:
    """Previous-frame boxes (anything with x_px, y_px, w_px, h_px) as (x, y, w, h) boxes of the
    current frame: the bounding box of each one's corners through prev_from_cur⁻¹ (the
    telemetry's few pixels of error are inside `_clear_of`'s pad)."""
    if not boxes:
        return []
    try:
        cur_from_prev = np.linalg.inv(np.asarray(prev_from_cur, dtype=np.float64))
    except np.linalg.LinAlgError:  # a degenerate map: nowhere to bring them (the tiles stay put)
        return []
    corners = [((b.x_px, b.y_px), (b.x_px + b.w_px, b.y_px), (b.x_px, b.y_px + b.h_px),
                (b.x_px + b.w_px, b.y_px + b.h_px)) for b in list(boxes)[:_MAX_AVOIDED]]
    # one mapping for all the corners: a numpy call per box costs more than its four points
    q = apply_homography(cur_from_prev, np.array(corners, dtype=np.float64)).reshape(-1, 4, 2)
    out = []
    for box_q in q:
        if np.all(np.isfinite(box_q)):
            (ax, ay), (bx, by) = box_q.min(axis=0).tolist(), box_q.max(axis=0).tolist()
            out.append((ax, ay, bx - ax, by - ay))
    return out


_MAX_AVOIDED = 16  # the largest objects only: a flooded mask's many boxes leave no tile clear


def _clear_of(origin: tuple[int, int], t: int, width: int, height: int,
              avoid: Sequence[tuple[float, float, float, float]], pad_px: int) -> tuple[int, int]:
    """`origin` of a t×t tile, slid (by quarter tiles, up to one tile each way, nearest first;
    a corner tile only inwards) until it keeps `pad_px` clear of every box in `avoid`; unchanged
    when it already does or when no such place is found.

    The pad covers a walker's step between the frame whose mask gave the box and this one.
    """
    boxes = [(x - pad_px, y - pad_px, x + w + pad_px, y + h + pad_px)
             for x, y, w, h in list(avoid)[:_MAX_AVOIDED]]

    def clear(ox: int, oy: int) -> bool:
        return all(ox >= x1 or ox + t <= x0 or oy >= y1 or oy + t <= y0 for x0, y0, x1, y1 in boxes)

    ox, oy = origin
    if clear(ox, oy):
        return origin
    step = max(1, t // 4)
    centre_x, centre_y = (width - t) / 2.0, (height - t) / 2.0
    # inwards for a corner (towards the frame centre), either way for the centre tile
    sx = 0 if abs(ox - centre_x) < step else (1 if ox < centre_x else -1)
    sy = 0 if abs(oy - centre_y) < step else (1 if oy < centre_y else -1)
    span = range(-4, 5)
    moves = sorted(((i, j) for i in (span if sx == 0 else range(5))
                    for j in (span if sy == 0 else range(5)) if (i, j) != (0, 0)),
                   key=lambda m: (m[0] * m[0] + m[1] * m[1], m))
    for i, j in moves:
        nx = ox + (i if sx == 0 else i * sx) * step
        ny = oy + (j if sy == 0 else j * sy) * step
        if 0 <= nx <= width - t and 0 <= ny <= height - t and clear(nx, ny):
            return nx, ny
    return origin


def _inside_previous(base: np.ndarray, origin: tuple[int, int], t: int, width: int, height: int,
                     prev_w: int, prev_h: int) -> tuple[int, int]:
    """`origin` of a t×t tile of the current frame, moved (whole pixels, towards the inside of the
    frame, as far as the current frame allows) so that `base` puts its source inside the previous
    frame, when more than an eighth of the tile would lie beyond it.

    Why: in fast flight the ground a corner tile shows was not yet in the previous frame, and a
    tile read from beyond its edge (replicated) has no true peak.  On a transit replaying a real
    ArduCopter log (752×480, ~100 px per frame), both bottom tiles of five frames in a row had
    peak ratios of 4-5 and shifts of 10-40 px, no three of the others fitted a plain similarity
    within 0.75 px, and the central crop gave 0.5-4.6 px of ego error (the telemetry 3-14 px).
    The overlap is known from the telemetry before anything is registered.  A few replicated
    pixels under the window's fall-off do no harm, and a tile moved in has less lever arm for the
    rotation and keystone, hence the eighth and "just inside".  Measured over 86 synthetic flights
    (transits, hover-yaw, climbs and real-log replays, five grounds, two rigs): mean MSSIM up on
    36 of the 50 where a tile moved, down by at most 3e-5, and by +0.002 to +0.009 on the four
    real-log replays with fast frames (Seneca 0474 0.9547 -> 0.9619); mean ego error −4 %.
    """
    ox, oy = origin
    for step in range(2):  # near-identity maps: the second step takes up what the first left
        corners = _projected_corners((base @ translation(ox, oy)).tolist(), t, t)
        if not all(w > 0.0 for _, _, w in corners):
            return origin
        xs = [x / w for x, _, w in corners]
        ys = [y / w for _, y, w in corners]
        below_x, above_x = -min(xs), max(xs) - (prev_w - 1)
        below_y, above_y = -min(ys), max(ys) - (prev_h - 1)
        if not all(map(math.isfinite, (below_x, above_x, below_y, above_y))):
            return origin
        if step == 0 and max(below_x, above_x, below_y, above_y) <= t / 8:
            return origin
        dx = max(0.0, below_x) - max(0.0, above_x)
        dy = max(0.0, below_y) - max(0.0, above_y)
        if dx == 0.0 and dy == 0.0:
            break
        ox = min(max(ox + (math.ceil(dx) if dx > 0 else math.floor(dx)), 0), width - t)
        oy = min(max(oy + (math.ceil(dy) if dy > 0 else math.floor(dy)), 0), height - t)
    return ox, oy


_WINDOWS: dict[tuple[int, int], np.ndarray] = {}


def _window(h: int, w: int) -> np.ndarray:
    # Pure cache of a deterministic array (no state that changes results).
    key = (h, w)
    if key not in _WINDOWS:
        _WINDOWS[key] = cv2.createHanningWindow((w, h), cv2.CV_32F)
    return _WINDOWS[key]
