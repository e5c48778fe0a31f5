"""Warped Gaussian-mixture background model (thesis Sec. 4.3.2, Method 2).

Theory of operation
-------------------
Each pixel of the *current* frame holds a Stauffer–Grimson mixture of K isotropic colour Gaussians
(mean μ_k ∈ R³, variance σ²_k, weight w_k).  The camera moves, so before each update the whole model
is carried into the current frame's coordinates: the parameters are resampled at
``prev_from_cur · (x, y, 1)`` (eq. 4.13), nearest neighbour as in the thesis (bilinear selectable).

Pixels of the current frame whose source lies outside the previous frame are *newly exposed*.  As the
thesis prescribes, they take the variance and weight of the nearest existing model (the source
position clamped to the previous frame, i.e. the nearest model along the border) and the mean of
their dominant component is set to the current pixel — so they start out as background and are not
flagged.  (The thesis's sentence opens "It is assumed that the newly introduced pixels belong to the
foreground" and ends that they "most probably belong to the portion of distributions that represent
the background"; the model follows the initialisation it describes and that stated effect.)

Then the ordinary mixture update runs with a high learning rate α (the model follows the moving
background and absorbs residual misalignment quickly, thesis Sec. 4.3.2 and 4.5), set per frame
from a time constant at the camera's frame rate (`BackgroundConfig.alpha`: α = 1/(τ·fps), τ = 1.8 s):

* match: component k matches when |x − μ_k|²/3 < λ² σ²_k (per-channel RMS distance within λσ);
* ordering by weight (as in Zivkovic's MOG2; Stauffer–Grimson's w/σ gives the same order almost
  everywhere at a high learning rate and costs a square root per component);
* background components: those whose heavier siblings weigh less than T in total;
* foreground: the pixel matches no background component;
* the heaviest matching component moves towards x with ρ = min(1, α / w_k), Zivkovic's MOG2 rate,
  in place of Stauffer–Grimson's ρ = α·η(x | μ_k, σ_k) (the thesis gives no ρ); weights decay
  by (1 − α);
* start-up (`BackgroundConfig.fast_start`): each pixel counts its updates since it was
  initialised (its *age*: the first frame, a newly exposed pixel, a ghost re-learned), and its
  dominant component learns at ρ = max(min(1, α / w_0), 1/(n+1)) at its n-th update, i.e. its mean
  and variance are the running mean and variance of the frames so far until α/w is the faster
  rate (KaewTraKulPong and Bowden's start-up for the Stauffer–Grimson mixture).  At α/w alone σ²
  relaxes from its initial value with a time constant of 1/α frames, so for the first ~3/α
  frames after a start, a reset or a pixel's exposure the model is more tolerant than the
  ground's own variance and misses walkers of low contrast (docs/method2.md "Fast start": σ0 ~10 grey
  levels at frame 40 on snow whose residual is ~4).  A newly exposed pixel takes the largest
  variance of its nearest neighbour (the thesis's rule), often σ²_init; counted per pixel, the
  strip a moving camera uncovers settles as fast as the first frame does;
* a pixel that matches nothing replaces its lightest component (μ = x, σ² = σ²_init, w = w_init).

A global brightness step (auto-exposure, cloud) would flag the whole frame for ~1/α frames; the model
therefore estimates a per-channel gain from a sparse grid of pixels (median of the frame over median
of the warped dominant means) and rescales its means when the gain is off by more than a tolerance.

`update(..., hold=True)` is for a frame whose ego-motion is suspect (a GPS glitch caught by the
refinement bound): the frame is classified against the warped model, nothing is learned and the
stored model stays in the last trusted frame's coordinates; the next transform is composed with the
held one, so a glitch and its return cancel out instead of smearing the model twice.

Implementation (one fused pass per frame)
-----------------------------------------
The warp, the exposed-pixel initialisation, the classification and the learning are one
single-threaded numba kernel (`_fused_step`) that visits each current pixel once: it computes the
source position through the 3×3 map (exact projective, float64), gathers the K components there,
updates them and writes them into the other of two preallocated model buffers (ping-pong: no
allocation, no intermediate warped copy), plus the mask byte.  The model is pixel-interleaved,
``(H, W, 4K+4)`` = K × (b, g, r, σ²), then w_0..w_{K-1} and the pixel's age (channel 5K), padded to
4 (K = 4 needs a fifth block for the age, ``(H, W, 24)``) — for K = 3 sixteen values —
so the gather touches no other memory; a separate image per parameter (what OpenCV's warps want)
made the old path read and write the model ~4 times per frame.  It is *stored* in IEEE half
precision and computed in float32: 32 bytes per pixel (half a 64-byte line; the buffers are
64-byte aligned), 16 MB for both buffers at 512x512 instead of 32 MB.  Measured in the bench's
own loop (refinement between the updates) the pass is ~0.4 ms faster at 512x512 for the same
masks; alone, with the model hot in the cache, the conversions cost ~0.3 ms more; on a board
with a small cache and slow memory the halved traffic is what counts.  Half precision holds a
mean to 1/16–1/8 grey level (an update smaller than that rounds away: the mean settles within
~2 grey levels of the pixel, well inside the λσ ≥ 10 match), a weight to ~5e-4: F1 on the 19
synthetic flights of the issue-3 table is unchanged to the third digit.  Per row the kernel first
computes every pixel's source taps (a loop LLVM vectorises; one int32 offset per pixel for the
four bilinear taps, plus the nearest one), then gathers and updates; a pixel's channels move as
4-lane vectors (`vec4`'s `bilinear4h`, `load4h`, `store4h`, `copy4h`: numba would not vectorise
them itself).  The kernel is compiled once per K; the every-frame mode once more per dominant interpolation with its flags as constants
(`_specialise`: as runtime flags they cost ~12 % of the pass), the rare modes (a brightness step,
a held frame) share one generic compilation.

The gain is measured before the pass on the sparse grid only, gathering the dominant mean at the
grid's source positions exactly as the kernel will (`_grid_gain`, exact medians by selection); the
kernel rescales the gathered means before it initialises newly exposed pixels, so the new strip
of a brightness-step frame starts as background too.

Resampling: the source position is clamped to the stored grid (the replicated border = the
nearest existing model); nearest is the nearer of the bilinear taps (round half up).  The dominant
component (component 0, kept heaviest by sorting) is bilinear unless the map is an exact integer
translation ("auto", see BackgroundConfig); the other components, the weights and the age
nearest.  A pixel that
matches component 0 takes a short branch on registers (no sort: its order cannot change); the rest
run the full mixture logic.  No threads, no fastmath, no fused multiply-add: the same frames and
transforms give the same masks bit for bit.  With the gain off and float32 storage, the masks
equalled those of the OpenCV-warp implementation this replaced (checked on translating and yawing
sequences); the test suite holds the kernel to a cv2.warpPerspective reference frame by frame,
to one half-precision step.
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np

from .geometry import translation
from .settings import BackgroundConfig
from .vec4 import bilinear4h, copy4h, load1h, load4h, store4h

#: A pixel's age (updates since its initialisation) stops counting here: the start-up rate
#: 1/(n+1) is long below any α by then, and half precision still counts in ones.
AGE_CAP = 1024.0

# ------------------------------------------------------------------------------------ kernels
# Compiled on first call (cache=True keeps the machine code in __pycache__ next to this file, so
# later processes load it instead of compiling); `warm_up()` triggers it off the hot path.  nogil: the
# live service runs this in its compute thread while asyncio keeps reading telemetry.  No threads and
# no fastmath: the same inputs give the same masks bit for bit.
_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)


# The per-pixel helpers take scalars and tuples only: an array argument costs an atomic reference
# count increment and decrement per call (measured: the fused pass at 14 ms instead of ~3 ms).
@numba.njit(inline="always", **_JIT)
def _source_px(g, x, y, projective):
    """Source position g·(x, y, 1) of current pixel (x, y) in the stored grid (eq. 4.13), float64.

    `g` is the normalised map (g[2, 2] = 1) as a 9-tuple, row-major; `projective` False skips the
    division of an affine map.
    """
    u = g[0] * x + g[1] * y + g[2]
    v = g[3] * x + g[4] * y + g[5]
    if projective:
        inv = 1.0 / (g[6] * x + g[7] * y + g[8])
        u *= inv
        v *= inv
    return u, v


@numba.njit(inline="always", **_JIT)
def _with_age(k_n, age, w1, w2, w3):
    """Weight lanes 1..3 with `age` in lane K (K < 4: the padding lane after w_{K-1})."""
    if k_n == 1:
        return age, w2, w3
    if k_n == 2:
        return w1, age, w3
    return w1, w2, age


@numba.njit(inline="always", **_JIT)
def _taps(sx, sy, ww, hh):
    """Stored-grid taps of the source position (sx, sy): nearest, then the bilinear 2×2.

    -> (ix, iy, x0, y0, x1, y1, a00, a01, a10, a11): the bilinear neighbours and float32
    weights, and the nearest of them (round half up).  The position is clamped to the grid first,
    which is OpenCV's replicated border: an outside pixel gets the nearest existing model (thesis
    Sec. 4.3.2).  A non-finite position (degenerate map) clamps to the origin.

    x0 is clamped to ww - 2 (y0 to hh - 2), so x1 = x0 + 1 always (for ww >= 2) and the kernel
    derives all four taps from one offset: on the last column the fraction is then 1 instead of
    0 with x1 = x0, which gives the same blend bit for bit (the zero-weight taps add exact zeros;
    the model is finite).

    The indices are whole numbers in float64, and the caller converts the offset it builds from
    them once: AVX2 has no packed conversion between float64 and int64, so the kernel's row loop
    (`_fused_body`), vectorised by LLVM, converted every index lane by lane when they were ints
    (measured on a 512×512 transit: the row loop 1.57 -> 1.06 ms, the same masks and model).
    """
    cx = sx if sx > 0.0 else 0.0
    cy = sy if sy > 0.0 else 0.0
    cx = min(cx, ww - 1.0)
    cy = min(cy, hh - 1.0)
    x0 = min(np.floor(cx), max(ww - 2.0, 0.0))
    y0 = min(np.floor(cy), max(hh - 2.0, 0.0))
    fx = cx - x0
    fy = cy - y0
    x1 = min(x0 + 1.0, ww - 1.0)
    y1 = min(y0 + 1.0, hh - 1.0)
    ix = x1 if fx >= 0.5 else x0
    iy = y1 if fy >= 0.5 else y0
    one = np.float32(1.0)
    fx32 = np.float32(fx)
    fy32 = np.float32(fy)
    return (ix, iy, x0, y0, x1, y1, (one - fx32) * (one - fy32), fx32 * (one - fy32),
            (one - fx32) * fy32, fx32 * fy32)


@numba.njit(**_JIT)
def _median(a):
    """Exact median of the 1-D float32 array `a` (mean of the middle two when even), by selection."""
    n = a.shape[0]
    part = np.partition(a, n // 2)
    hi = np.float64(part[n // 2])
    if n % 2:
        return hi
    return 0.5 * (np.float64(part[: n // 2].max()) + hi)


@numba.njit(**_JIT)
def _grid_gain(src, img, g, projective, lin0, step, gain):
    """Per-channel median(frame) / median(warped dominant mean) on a `step`-px grid; -> samples used.

    The dominant mean is resampled exactly as `_fused_step` will (same taps, a newly exposed pixel
    counts as its own value), so no full warped copy is needed first.  Pixels whose dominant mean
    is near black (any channel <= 8) are skipped: their ratios are noise.  `g` (3, 3) normalised
    map; `gain` (3,) float64 out (untouched when no sample qualifies).  The medians are exact
    (np.median's even-count rule), by selection.
    """
    hh, ww, _ = img.shape
    n_ch = src.shape[2]
    sf = src.reshape(-1)
    gt = (g[0, 0], g[0, 1], g[0, 2], g[1, 0], g[1, 1], g[1, 2], g[2, 0], g[2, 1], g[2, 2])
    n_max = ((hh + step - 1) // step) * ((ww + step - 1) // step)
    xs = np.empty((3, n_max), np.float32)
    dom = np.empty((3, n_max), np.float32)
    m = np.empty(3, np.float32)
    n = 0
    for y in range(0, hh, step):
        for x in range(0, ww, step):
            sx, sy = _source_px(gt, x, y, projective)
            if sx >= -0.5 and sx < ww - 0.5 and sy >= -0.5 and sy < hh - 0.5:
                fix, fiy, fx0, fy0, fx1, fy1, a00, a01, a10, a11 = _taps(sx, sy, ww, hh)
                ix, iy, x0, y0, x1, y1 = int(fix), int(fiy), int(fx0), int(fy0), int(fx1), int(fy1)
                for c in range(3):
                    if lin0:
                        m[c] = (a00 * load1h(sf, (y0 * ww + x0) * n_ch + c)
                                + a01 * load1h(sf, (y0 * ww + x1) * n_ch + c)
                                + a10 * load1h(sf, (y1 * ww + x0) * n_ch + c)
                                + a11 * load1h(sf, (y1 * ww + x1) * n_ch + c))
                    else:
                        m[c] = load1h(sf, (iy * ww + ix) * n_ch + c)
            else:
                for c in range(3):
                    m[c] = np.float32(img[y, x, c])
            if min(m[0], min(m[1], m[2])) > np.float32(8.0):
                for c in range(3):
                    dom[c, n] = m[c]
                    xs[c, n] = np.float32(img[y, x, c])
                n += 1
    if n == 0:
        return 0
    for c in range(3):
        gain[c] = _median(xs[c, :n]) / _median(dom[c, :n])
    return n


@numba.njit(inline="always", **_JIT)
def _fused_body(src, dst, img, mask, g, projective, lin0, lin_rest, k_tag, gain, use_gain, learn,
                alpha, lam2, ratio_t, var_min, var_max, var_init, w_init, fast_start):
    """One frame: warp `src` by `g`, initialise exposed pixels, classify `img`, learn into `dst`.

    `src`, `dst` (H, W, `_channels(K)`) pixel-interleaved mixtures (K × (b, g, r, σ²), then
    w_0..w_{K-1}, the age, padding) as uint16 views of float16 arrays, C-contiguous; `dst` is
    overwritten
    everywhere.  `g` (3, 3) float64 maps a current pixel to its stored-grid source (eq. 4.13), normalised; `img` (H, W, 3) uint8
    BGR; `mask` (H, W) uint8 out, 255 = foreground (before the opening).  `learn` False
    classifies only (dst then holds the warped, gain-corrected model).  -> foreground count.
    """
    hh, ww, n_ch = dst.shape
    # K arrives as the length of the tuple `k_tag` (K zeros): a tuple's length is part of its
    # type, so numba compiles one kernel per K with K a constant, and LLVM unrolls the loops over
    # the components and drops the `k_n > 1` tests of the common case.
    k_n = len(k_tag)
    nw = 4 * k_n  # first weight channel
    sf = src.reshape(-1)
    df = dst.reshape(-1)
    decay = np.float32(1.0 - alpha)
    a32 = np.float32(alpha)
    third = np.float32(1.0 / 3.0)  # a multiply, not a division: ~1 ulp, half the cost
    # The thresholds in float32, like the model values they meet: as float64 every comparison
    # and clamp converted its float32 operand per pixel (measured: the pass 8 % faster, the
    # same masks on a 512x512 transit).
    lam2_32 = np.float32(lam2)
    ratio_t_32 = np.float32(ratio_t)
    var_min_32 = np.float32(var_min)
    var_max_32 = np.float32(var_max)
    var_init_32 = np.float32(var_init)
    w_init_32 = np.float32(w_init)
    one = np.float32(1.0)
    no_floor = np.float32(0.0)
    age_cap = np.float32(AGE_CAP)
    young = np.float32(1.0 / alpha - 1.0)
    g0 = np.float32(gain[0])
    g1 = np.float32(gain[1])
    g2 = np.float32(gain[2])
    hi_x = ww - 0.5
    hi_y = hh - 0.5
    gt = (g[0, 0], g[0, 1], g[0, 2], g[1, 0], g[1, 1], g[1, 2], g[2, 0], g[2, 1], g[2, 2])
    u = np.empty(4, np.float32)
    px = np.empty(n_ch, np.float32)  # the slow path's pixel, widened
    # per-row taps (see below): flat offset of the top-left bilinear tap and of the nearest one
    # (int32: LLVM's vector int64 multiply is slow), the bilinear weights, newly exposed or not.
    # The other three taps are p00 + dx, + dy, + dx + dy (_taps keeps x1 = x0 + 1).
    dx = n_ch if ww > 1 else 0
    dy = ww * n_ch if hh > 1 else 0
    t_00 = np.empty(ww, np.int32)
    t_nn = np.empty(ww, np.int32)
    t_a00 = np.empty(ww, np.float32)
    t_a01 = np.empty(ww, np.float32)
    t_a10 = np.empty(ww, np.float32)
    t_a11 = np.empty(ww, np.float32)
    t_new = np.empty(ww, np.bool_)
    n_fg = 0
    for y in range(hh):
        # The source positions and taps of a whole row first: a loop with no loads from the
        # model, which LLVM vectorises (scalar, per pixel, they cost as much as the gather).
        for x in range(ww):
            # x through int32: int32 -> float64 is one packed conversion, int64 -> float64 one
            # per lane (as for `_taps`' indices: the row loop 1.06 -> 0.82 ms at 512×512)
            sx, sy = _source_px(gt, np.float64(np.int32(x)), y, projective)
            ix, iy, x0, y0, _, _, a00, a01, a10, a11 = _taps(sx, sy, ww, hh)
            t_00[x] = np.int32((y0 * ww + x0) * n_ch)
            t_nn[x] = np.int32((iy * ww + ix) * n_ch)
            t_a00[x] = a00
            t_a01[x] = a01
            t_a10[x] = a10
            t_a11[x] = a11
            t_new[x] = not (sx >= -0.5 and sx < hi_x and sy >= -0.5 and sy < hi_y)
        for x in range(ww):
            p00 = np.int64(t_00[x])
            p01 = p00 + dx
            p10 = p00 + dy
            p11 = p10 + dx
            pn = np.int64(t_nn[x])
            a00 = t_a00[x]
            a01 = t_a01[x]
            a10 = t_a10[x]
            a11 = t_a11[x]
            d = (y * ww + x) * n_ch
            # Component 0 and the 4 weight slots (padded, so always 4) into registers; the
            # common case below (component 0 explains the pixel) updates them there and stores
            # each value once.  Components 1..K-1 go straight to dst.
            if lin0:
                m0, m1, m2, v0 = bilinear4h(sf, p00, p01, p10, p11, a00, a01, a10, a11)
            else:
                m0, m1, m2, v0 = load4h(sf, pn)
            # The weights nearest, like components 1..K-1 (bilinear only in the "linear" mode):
            # blending them gained nothing at 12 m (57 flights: mean F1 0.9593 bilinear, 0.9592
            # nearest, none by more than 0.0025), lost precision on sharp ground edges from
            # 25-70 m at 30 fps (docs/method2.md "Weights resampled nearest"), and cost 0.3-0.7 ms of the
            # pass at 512² in the bench (four taps of a second 4-lane block per pixel).
            if lin_rest:
                w0, w1, w2, w3 = bilinear4h(sf, p00 + nw, p01 + nw, p10 + nw, p11 + nw,
                                             a00, a01, a10, a11)
            else:
                w0, w1, w2, w3 = load4h(sf, pn + nw)
            # the pixel's age (updates since it was initialised) rides in the weight block's
            # padding lane, w_K (K < 4), or in a block of its own (K = 4), resampled like the
            # weights
            if k_n < 4:
                age = (w1, w2, w3)[k_n - 1]
            elif lin_rest:
                age, _, _, _ = bilinear4h(sf, p00 + nw + 4, p01 + nw + 4, p10 + nw + 4,
                                          p11 + nw + 4, a00, a01, a10, a11)
            else:
                age = load1h(sf, pn + nw + 4)
            for o in range(4, nw, 4):
                if lin_rest:
                    q0, q1, q2, q3 = bilinear4h(sf, p00 + o, p01 + o, p10 + o, p11 + o,
                                                 a00, a01, a10, a11)
                    if use_gain:
                        q0 *= g0
                        q1 *= g1
                        q2 *= g2
                    store4h(df, d + o, q0, q1, q2, q3)
                elif use_gain:
                    q0, q1, q2, q3 = load4h(sf, pn + o)
                    store4h(df, d + o, q0 * g0, q1 * g1, q2 * g2, q3)
                else:
                    copy4h(df, d + o, sf, pn + o)
            b = np.float32(img[y, x, 0])
            gr = np.float32(img[y, x, 1])
            r = np.float32(img[y, x, 2])
            if use_gain:
                m0 *= g0
                m1 *= g1
                m2 *= g2
            if t_new[x]:
                # newly exposed (thesis Sec. 4.3.2): the nearest model's largest variance and
                # weights, the dominant mean := the pixel, so it starts out as background.  After
                # the gain, so a brightness step does not flag the new strip.
                for o in range(7, nw, 4):
                    v0 = max(v0, load1h(df, d + o))
                m0, m1, m2 = b, gr, r
                # initialised now: this update is its first (the whole model's first frame
                # is not an update at all), so no start-up rate yet
                floor = no_floor
                age = one
            else:
                # start-up (KaewTraKulPong–Bowden): the n-th update after the pixel's
                # initialisation learns at least 1/(n+1); from n = 1/α − 1 on α/w0 ≥ α is the
                # larger, so an old pixel skips the division
                floor = one / (age + one) if fast_start and age < young else no_floor
                age = min(age + one, age_cap)
            if k_n < 4:
                w1, w2, w3 = _with_age(k_n, age, w1, w2, w3)
            d0 = b - m0
            d1 = gr - m1
            d2 = r - m2
            u0 = (d0 * d0 + d1 * d1 + d2 * d2) * third
            if u0 < lam2_32 * v0:
                # the dominant component (heaviest, always background) explains the pixel; its
                # weight grows and the others decay, so the order is unchanged
                mask[y, x] = 0
                if learn:
                    w0 = decay * w0 + a32
                    if k_n > 1:
                        w1 *= decay
                    if k_n > 2:
                        w2 *= decay
                    if k_n > 3:
                        w3 *= decay
                    rho = max(min(np.float32(1.0), a32 / w0), floor)
                    m0 += rho * d0
                    m1 += rho * d1
                    m2 += rho * d2
                    v0 = v0 + rho * (min(max(u0, var_min_32), var_max_32) - v0)
                store4h(df, d, m0, m1, m2, v0)
                store4h(df, d + nw, w0, w1, w2, w3)
                if k_n == 4:
                    store4h(df, d + nw + 4, age, no_floor, no_floor, no_floor)
                continue
            # The full mixture logic, in float32 on the scratch pixel `px` (component 0 and the
            # weights as gathered, unrounded), stored back as halves once at the end.
            px[0] = m0
            px[1] = m1
            px[2] = m2
            px[3] = v0
            for o in range(4, nw, 4):
                px[o], px[o + 1], px[o + 2], px[o + 3] = load4h(df, d + o)
            px[nw] = w0
            px[nw + 1] = w1
            px[nw + 2] = w2
            px[nw + 3] = w3
            if k_n == 4:
                px[nw + 4] = age
                px[nw + 5] = no_floor
                px[nw + 6] = no_floor
                px[nw + 7] = no_floor
            if learn:
                for k in range(k_n):
                    px[nw + k] *= decay
            fg = True
            before = np.float32(0.0)
            first = -1
            for k in range(k_n):
                e0 = b - px[4 * k]
                e1 = gr - px[4 * k + 1]
                e2 = r - px[4 * k + 2]
                u[k] = (e0 * e0 + e1 * e1 + e2 * e2) * third
                hit = k > 0 and u[k] < lam2_32 * px[4 * k + 3]
                if hit and before < ratio_t_32:
                    fg = False
                if hit and first < 0:
                    first = k
                before += px[nw + k]
            if fg:
                mask[y, x] = 255
                n_fg += 1
            else:
                mask[y, x] = 0
            if learn:
                # A pixel the dominant component does not explain decays once more ((1 − α)²
                # this frame): it re-learns at about twice the rate, which absorbs a misaligned
                # edge or a walker's trail sooner (measured F1 0.90 vs 0.87 on a translating +
                # yawing sequence).
                for k in range(k_n):
                    px[nw + k] *= decay
                if first >= 0:
                    w = px[nw + first] + a32
                    px[nw + first] = w
                    rho = min(np.float32(1.0), a32 / max(w, np.float32(1e-6)))
                    o = 4 * first
                    px[o] += rho * (b - px[o])
                    px[o + 1] += rho * (gr - px[o + 1])
                    px[o + 2] += rho * (r - px[o + 2])
                    v = px[o + 3]
                    px[o + 3] = min(max(v + rho * (u[first] - v), var_min_32), var_max_32)
                else:
                    # no match: the lightest component (last, sorted) becomes this pixel
                    o = 4 * (k_n - 1)
                    px[o] = b
                    px[o + 1] = gr
                    px[o + 2] = r
                    px[o + 3] = var_init_32
                    px[nw + k_n - 1] = w_init_32
                    total = np.float32(0.0)
                    for k in range(k_n):
                        total += px[nw + k]
                    for k in range(k_n):
                        px[nw + k] /= total
                # stable insertion sort by weight, heaviest first (K <= 4)
                for i in range(1, k_n):
                    j = i
                    while j > 0 and px[nw + j - 1] < px[nw + j]:
                        t = px[nw + j - 1]
                        px[nw + j - 1] = px[nw + j]
                        px[nw + j] = t
                        for c in range(4 * (j - 1), 4 * j):
                            t = px[c]
                            px[c] = px[c + 4]
                            px[c + 4] = t
                        j -= 1
            for o in range(0, n_ch, 4):
                store4h(df, d + o, px[o], px[o + 1], px[o + 2], px[o + 3])
    return n_fg



# The every-frame mode (auto interpolation: lin_rest False; no brightness step: use_gain False;
# learning: learn True) is compiled once per value of lin0 with the flags as constants: as runtime
# values LLVM keeps them on the stack and tests them per pixel, and the loop's register allocation
# suffers (measured on a 512x512 yawing sequence: kernel 3.55 -> 3.14 ms with lin0, lin_rest,
# use_gain and learn constant; any one of them alone gains at most 0.2 ms, making `projective`
# constant too made it slower).  The rare frames (a brightness step, a held frame, the "linear"
# mode) take one generic compilation with runtime flags, ~12 % slower: compiling all eight
# combinations would cost ~25 s on a first run (a fresh install, an empty numba cache) for frames
# that come once a minute.
def _specialise(lin0: bool, lin_rest: bool, use_gain: bool, learn: bool):
    @numba.njit(**_JIT)
    def step(src, dst, img, mask, g, projective, k_tag, gain, alpha, lam2, ratio_t, var_min,
             var_max, var_init, w_init, fast_start):
        return _fused_body(src, dst, img, mask, g, projective, lin0, lin_rest, k_tag, gain,
                           use_gain, learn, alpha, lam2, ratio_t, var_min, var_max, var_init,
                           w_init, fast_start)

    return step


_EVERY_FRAME = {lin0: _specialise(lin0, False, False, True) for lin0 in (False, True)}


@numba.njit(**_JIT)
def _fused_generic(src, dst, img, mask, g, projective, lin0, lin_rest, k_tag, gain, use_gain,
                   learn, alpha, lam2, ratio_t, var_min, var_max, var_init, w_init, fast_start):
    return _fused_body(src, dst, img, mask, g, projective, lin0, lin_rest, k_tag, gain, use_gain,
                       learn, alpha, lam2, ratio_t, var_min, var_max, var_init, w_init, fast_start)


def _fused_step(src, dst, img, mask, g, projective, lin0, lin_rest, k_tag, gain, use_gain, learn,
                alpha, lam2, ratio_t, var_min, var_max, var_init, w_init, fast_start):
    """`_fused_body` through its every-frame specialisation, or the generic one (same arguments)."""
    if learn and not use_gain and not lin_rest:
        return _EVERY_FRAME[bool(lin0)](src, dst, img, mask, g, projective, k_tag, gain, alpha,
                                        lam2, ratio_t, var_min, var_max, var_init, w_init,
                                        fast_start)
    return _fused_generic(src, dst, img, mask, g, projective, bool(lin0), bool(lin_rest), k_tag,
                          gain, bool(use_gain), bool(learn), alpha, lam2, ratio_t, var_min,
                          var_max, var_init, w_init, fast_start)


def warm_up(config: BackgroundConfig = BackgroundConfig()) -> None:
    """Compile (or load from the cache) the kernels for `config` on a tiny model, off the hot path.

    The updates below take every path `update` can take with that config — a translation
    (nearest: `_snap` makes any translation an integer one), a small rotation with a perspective
    term (bilinear), a held frame (the generic kernel) — with the argument types of a real frame,
    so the first real frame pays nothing.
    """
    model = BackgroundModel(8, 8, config)
    img = np.zeros((8, 8, 3), np.uint8)
    model.update(img, None)
    model.update(img, translation(2.3, 0.0))
    model.update(img, np.array([[1.0, -0.01, 0.3], [0.01, 1.0, 0.0], [1e-4, 0.0, 1.0]]))
    model.update(img, np.eye(3), hold=True)


def _round_even(v: float) -> float:
    """np.round of one float: half to even, a non-finite value as it is."""
    return float(round(v)) if math.isfinite(v) else v


def _near_whole(v: float) -> bool:
    """np.allclose(v, np.round(v), atol=0.05) for one float (its rtol 1e-5, an infinity equal to
    itself, NaN never close)."""
    if not math.isfinite(v):
        return not math.isnan(v)
    whole = float(round(v))
    return abs(v - whole) <= 0.05 + 1e-5 * abs(whole)


def _channels(n_components: int) -> int:
    """Halves per pixel: K × (b, g, r, σ²), then w_0..w_{K-1} and the pixel's age (channel 5K),
    padded to a multiple of 4 (16 for K = 3; K = 4 needs a fifth block for the age)."""
    return 4 * n_components + (4 if n_components < 4 else 8)


def _initialised_weights(pixels: np.ndarray, n_components: int) -> None:
    """Set the weight block of `pixels` (..., channels) as a pixel initialised from a frame has
    it: all the weight on the dominant component, none on the others, and an age of 1 (one frame
    seen, so its next update is its first and learns at 1/2: the start-up, see the module doc)."""
    k = n_components
    pixels[..., 4 * k :] = 0.0
    pixels[..., 4 * k] = 1.0
    pixels[..., 5 * k] = 1.0


def _aligned_zeros(shape: tuple[int, ...], dtype=np.float16, align_bytes: int = 64) -> np.ndarray:
    """C-contiguous zeros whose first element sits on an `align_bytes` boundary.

    With K = 3 a pixel's mixture is 16 halves = 32 bytes: aligned, two pixels share exactly one
    cache line and no pixel straddles two.
    """
    item = np.dtype(dtype).itemsize
    n_bytes = int(np.prod(shape)) * item
    raw = np.zeros(n_bytes + align_bytes, np.uint8)
    skip = (-raw.ctypes.data) % align_bytes
    return raw[skip:skip + n_bytes].view(dtype).reshape(shape)


class BackgroundModel:
    """Stauffer–Grimson mixture whose parameters follow the camera (eqs. 4.12–4.13).

    `update(image_bgr, prev_from_cur)` returns the uint8 foreground mask (0/255) of this frame;
    `prev_from_cur` None means first frame or reset (the model is initialised from the frame).
    """

    def __init__(
        self, height_px: int, width_px: int, config: BackgroundConfig = BackgroundConfig(),
        fps: float | None = None,
    ) -> None:
        if height_px <= 0 or width_px <= 0:
            raise ValueError(f"image size must be positive, got {width_px}x{height_px}")
        self.height_px = int(height_px)
        self.width_px = int(width_px)
        self.config = config
        self.fps = fps  # the camera's nominal frame rate (None: the reference rate)
        k, h, w = config.n_components, self.height_px, self.width_px
        # (H, W, _channels(K)) float16: K × (b, g, r, σ²), then w_0..w_{K-1}, the age and
        # padding (see the module doc); the kernels see them as uint16 bit patterns
        self._model = _aligned_zeros((h, w, _channels(k)))   # the stored (last trusted) model
        self._spare = _aligned_zeros((h, w, _channels(k)))   # the kernel's output (ping-pong)
        self._gain_out = np.ones(3, np.float64)
        self._mask = np.zeros((h, w), np.uint8)
        self._bgr = np.empty((h, w, 3), np.uint8)             # grey frames are expanded here
        self._no_gain = np.ones(3, np.float64)
        self._held: np.ndarray | None = None  # composed prev_from_cur while frames are held
        self._offset = np.zeros(2)  # stored grid -> current grid sub-pixel offset (see _snap)
        self.frames_seen = 0
        self._learned_t_us: int | None = None  # capture time of the last frame learned
        kernel = config.open_px
        self._open_kernel = (
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel)) if kernel > 1 else None
        )

    # ---------------------------------------------------------------- read-only views (copies)
    @property
    def means(self) -> np.ndarray:
        """(K, 3, H, W) float32 BGR means (a copy, in grey levels)."""
        k = self.config.n_components
        comp = self._model[..., : 4 * k].reshape(self.height_px, self.width_px, k, 4)
        return comp[..., :3].transpose(2, 3, 0, 1).astype(np.float32)

    @property
    def variances(self) -> np.ndarray:
        """(K, H, W) float32 σ² (a copy)."""
        k = self.config.n_components
        return self._model[..., 3 : 4 * k : 4].transpose(2, 0, 1).astype(np.float32)

    @property
    def weights(self) -> np.ndarray:
        """(K, H, W) float32 weights, sorted heaviest first (a copy)."""
        k = self.config.n_components
        return self._model[..., 4 * k : 5 * k].transpose(2, 0, 1).astype(np.float32)

    def background_image(self) -> np.ndarray:
        """BGR uint8 image of each pixel's dominant mean (for display and tests)."""
        return np.clip(self._model[..., :3], 0, 255).astype(np.uint8)

    @property
    def alpha(self) -> float:
        """α per frame at the camera's nominal rate (`BackgroundConfig.alpha`); an update told
        the elapsed time learns for that instead."""
        return self.config.alpha(self.fps)

    @property
    def learned(self) -> bool:
        """Whether the last update taught the model (then it is on that frame's grid); False after
        a held frame or a reset."""
        # a held update leaves `_held` set; a reset leaves no frame seen
        return self.frames_seen > 0 and self._held is None

    def dominant_bgr(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """(y1-y0, x1-x0, 3) float32 dominant means of a window of the current frame (a copy)."""
        return self._model[y0:y1, x0:x1, :3].astype(np.float32)

    def absorb(self, y0: int, x0: int, region: np.ndarray, image_bgr: np.ndarray) -> None:
        """Re-initialise the pixels `region` (bool, a window at row y0, column x0 of the current
        frame) from `image_bgr` (the same window of the frame just learned): the dominant
        component takes the pixel's colour, the initial variance and all the weight, the others no
        weight (their means and variances stay; `_initialise` also sets them to the pixel's).

        For a ghost (see `ghosts.drop_ghosts`): the model there has learned something that has
        left, and the ground it uncovered is what the frame shows.  Only after an update that
        learned: a held frame's model is still on an earlier frame's grid.
        """
        if not self.learned:
            raise RuntimeError("absorb() needs the model on the current frame's grid "
                               "(after an update that learned)")
        region = np.asarray(region, dtype=bool)
        h, w = region.shape
        if not (0 <= y0 and 0 <= x0 and y0 + h <= self.height_px and x0 + w <= self.width_px):
            raise ValueError(f"window {w}x{h} at ({x0}, {y0}) is outside the model")
        k = self.config.n_components
        window = self._model[y0 : y0 + h, x0 : x0 + w]
        pixels = window[region]  # (n, channels) copy
        pixels[:, :3] = np.asarray(image_bgr)[..., :3][region]
        pixels[:, 3] = np.float32(self.config.initial_variance)
        _initialised_weights(pixels, k)
        window[region] = pixels

    def reset(self) -> None:
        """Forget everything; the next update initialises from its frame."""
        self.frames_seen = 0
        self._held = None
        self._offset = np.zeros(2)
        self._learned_t_us = None

    # ---------------------------------------------------------------- the per-frame step
    def update(
        self, image_bgr: np.ndarray, prev_from_cur: np.ndarray | None, *, hold: bool = False,
        t_us: int | None = None,
    ) -> np.ndarray:
        """Warp the model by `prev_from_cur` (current pixel -> previous pixel), classify, learn.

        `hold=True`: classify only; keep the model where it was and compose the next transform
        with this one (for frames whose ego-motion failed the GPS error bound).  `t_us`: the
        frame's capture time, when known; the time since the last frame the model learned sets
        this update's α (`BackgroundConfig.alpha`), so that a frame the budget skipped or the
        camera dropped does not slow the model's forgetting in seconds.

        All or nothing: an update that raises before it lands leaves the model as it was, and
        `frames_seen` as it was (the engine then keeps the model over the skipped frame).
        """
        img = self._frame(image_bgr)
        if prev_from_cur is None or self.frames_seen == 0:
            self.frames_seen = 0  # until the model is whole again (a raise in between leaves 0)
            self._initialise(img)
            self.frames_seen = 1
            self._learned_t_us = t_us
            return np.zeros((self.height_px, self.width_px), np.uint8)
        h = np.asarray(prev_from_cur, dtype=np.float64).reshape(3, 3)
        if self._held is not None:
            h = self._held @ h  # model is still in the last trusted frame's coordinates
        g, offset = self._snap(h)
        g = np.ascontiguousarray(g / g[2, 2])
        # an affine map (the similarity mode, and any product of affine maps) skips the division
        projective = bool(g[2, 0] != 0.0 or g[2, 1] != 0.0)
        lin0, lin_rest = self._interpolations(g)
        cfg = self.config
        learn = not hold
        # a held frame taught nothing: the time runs from the last frame that did
        elapsed_s = (None if t_us is None or self._learned_t_us is None
                     else (t_us - self._learned_t_us) * 1e-6)
        alpha = cfg.alpha(self.fps, elapsed_s=elapsed_s)
        gain = self._gain(img, g, projective, lin0) if learn and cfg.compensate_gain else None
        _fused_step(
            self._model.view(np.uint16), self._spare.view(np.uint16), img, self._mask, g,
            projective, lin0, lin_rest,
            (0,) * cfg.n_components, self._no_gain if gain is None else gain, gain is not None, learn,
            alpha, float(cfg.match_sigma) ** 2, float(cfg.background_ratio),
            float(cfg.min_variance), float(cfg.max_variance), float(cfg.initial_variance),
            float(cfg.initial_weight), bool(cfg.fast_start),
        )
        mask = self._clean(self._mask)
        # Nothing above changed the model (the kernel wrote the spare buffer), so a raise there
        # leaves it whole; the update lands here, where nothing can raise.
        if hold:
            self._held = h  # the stored model stays; the spare buffer is scratch
        else:
            self._held = None
            self._offset = offset
            self._learned_t_us = t_us
            self._model, self._spare = self._spare, self._model
        self.frames_seen += 1
        return mask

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
        # the 2-vectors in plain floats: the same IEEE operations as numpy's, elementwise, for a
        # fraction of the calls' cost (each numpy call ~10-25 µs here, run cold after the kernel)
        (ex, ey), (tx, ty) = e.tolist(), (h[:2, 2] / h[2, 2]).tolist()
        rhs = [_round_even(tx - ex) - tx + ex, _round_even(ty - ey) - ty + ey]
        e_new = np.linalg.solve(a, rhs)
        nx, ny = e_new.tolist()
        if not (abs(nx) < 2.0 and abs(ny) < 2.0):  # degenerate (huge scale change): do not snap
            return h, np.zeros(2)
        g = translation(-e[0], -e[1]) @ h @ translation(e_new[0], e_new[1])
        return g, e_new

    def _frame(self, image_bgr: np.ndarray) -> np.ndarray:
        """The frame as C-contiguous (H, W, 3) uint8 BGR."""
        img = np.asarray(image_bgr)
        if img.shape[:2] != (self.height_px, self.width_px):
            raise ValueError(
                f"frame is {img.shape[1]}x{img.shape[0]}, model is {self.width_px}x{self.height_px}"
            )
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        if img.ndim == 2:
            return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR, dst=self._bgr)
        return np.ascontiguousarray(img[..., :3])

    def _initialise(self, img: np.ndarray) -> None:
        cfg = self.config
        k = cfg.n_components
        comp = self._model[..., : 4 * k].reshape(self.height_px, self.width_px, k, 4)
        comp[..., :3] = img[:, :, None, :]
        comp[..., 3] = np.float32(cfg.initial_variance)
        _initialised_weights(self._model, k)
        self._held = None
        self._offset = np.zeros(2)

    def _interpolations(self, g: np.ndarray) -> tuple[bool, bool]:
        """(bilinear for component 0, bilinear for the rest: the other components, the weights
        and the age) for the map `g`."""
        cfg = self.config
        if cfg.interpolation == "nearest":
            return False, False
        if cfg.interpolation == "linear":
            return True, True
        size = max(self.width_px, self.height_px)
        # Largest departure from a pure translation over the frame, in pixels (plain floats, as
        # in `_snap`).
        (a, b, tx), (c, d, ty), _ = (g / g[2, 2]).tolist()
        g20, g21 = g[2, 0].item(), g[2, 1].item()
        rows = (abs(a - 1.0) + abs(b), abs(c) + abs(d - 1.0))
        if math.isnan(rows[0]) or math.isnan(rows[1]):
            return True, False  # numpy's max is NaN, and NaN is not below the tolerance
        dev = max(rows) * size + (abs(g20) + abs(g21)) * size**2
        pure = dev < 0.05 and _near_whole(tx) and _near_whole(ty)
        return not pure, False

    def _gain(self, img: np.ndarray, g: np.ndarray, projective: bool, lin0: bool) -> np.ndarray | None:
        """Per-channel brightness gain of the frame over the warped dominant background, or None."""
        n = _grid_gain(self._model.view(np.uint16), img, g, projective, lin0, self.config.gain_grid_px,
                       self._gain_out)
        if n < 32:
            return None
        if np.all(np.abs(self._gain_out - 1.0) <= self.config.gain_tolerance):
            return None
        return self._gain_out

    def _clean(self, mask: np.ndarray) -> np.ndarray:
        if self._open_kernel is None:
            return mask.copy()
        return cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open_kernel)
