"""The registration's gradient image of a tile, windowed, in one numba pass (thesis Sec. 4.3.2).

`registration._register_crops` turns each of a frame's ten tiles (five current, five warped
previous) into |∇I|·window before the DFT.  With OpenCV and numpy that is seven calls per tile
(two Sobels, four elementwise products and sums, the square root) plus the window's product and a
standard deviation for the flat-tile test: ~35 µs per 96² tile, most of it per-call overhead.
Here it is one pass, ~10 µs.

Bit for bit `registration.gradient_magnitude(tile) * window` (tests/test_gradient.py holds them
equal): the 5×5 Sobel's taps and a uint8 tile's pixels are integers, and every partial sum stays
below 2**24, so each derivative is exact in float32 whatever the order of the sums; the
magnitude is then the same float32 products, sum and square root as numpy's, and the window's
product the same float32 multiply.  No fastmath: no fused multiply-add, no reordering.  The
border is OpenCV's default for Sobel, BORDER_REFLECT_101.
"""

from __future__ import annotations

import numba
import numpy as np

# Like the background kernels: cached machine code, no GIL, and no fastmath (bit-exact results).
_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)

#: The Sobel aperture this pass implements (`registration.GRADIENT_KSIZE` must equal it for the
#: registration to use the pass).
SOBEL_KSIZE = 5
#: The smallest side the kernel takes: reflecting two pixels past an edge needs three inside.
MIN_SIDE_PX = 3


@numba.njit(inline="always", **_JIT)
def _reflect_101(i, n):
    """OpenCV's BORDER_REFLECT_101 index for i in [-2, n + 1] (n >= 3)."""
    if i < 0:
        return -i
    if i >= n:
        return 2 * n - 2 - i
    return i


@numba.njit(**_JIT)
def windowed_gradient(tile, window, out):
    """out = |∇tile| · window, |∇| by the 5×5 Sobel (`SOBEL_KSIZE`).

    `tile` (h, w) uint8, `window` and `out` (h, w) float32, h and w >= `MIN_SIDE_PX`.
    -> True when any gradient is non-zero.  That is the flat-tile test of
    `registration._register_crops` (a standard deviation below 1e-3), exactly: the corner
    pixel's gradient is always 0 (its reflected neighbours cancel both derivatives) and any
    non-zero one is at least 1 (integer derivatives), so the standard deviation is 0 or over
    0.01.

    Separable: per row, the vertical smoothing [1 4 6 4 1] and derivative [-1 -2 0 2 1] of the
    five source rows, then the horizontal derivative of the first and smoothing of the second
    (the sign of a derivative does not matter: it is squared): two plain loops per row, ~10 µs
    for a 96² tile here.
    """
    h, w = tile.shape
    four = np.float32(4.0)
    six = np.float32(6.0)
    two = np.float32(2.0)
    # the row's vertical passes, reflected two pixels past each end
    smooth = np.empty(w + 4, np.float32)
    deriv = np.empty(w + 4, np.float32)
    magnitude = np.empty(w, np.float32)
    varied = False
    for y in range(h):
        t0 = tile[_reflect_101(y - 2, h)]
        t1 = tile[_reflect_101(y - 1, h)]
        t2 = tile[y]
        t3 = tile[_reflect_101(y + 1, h)]
        t4 = tile[_reflect_101(y + 2, h)]
        for x in range(w):
            p0 = np.float32(t0[x])
            p1 = np.float32(t1[x])
            p3 = np.float32(t3[x])
            p4 = np.float32(t4[x])
            smooth[x + 2] = p0 + four * p1 + six * np.float32(t2[x]) + four * p3 + p4
            deriv[x + 2] = (p4 - p0) + two * (p3 - p1)
        smooth[0], smooth[1] = smooth[4], smooth[3]
        smooth[w + 2], smooth[w + 3] = smooth[w], smooth[w - 1]
        deriv[0], deriv[1] = deriv[4], deriv[3]
        deriv[w + 2], deriv[w + 3] = deriv[w], deriv[w - 1]
        row_out = out[y]
        row_window = window[y]
        for x in range(w):
            gx = (smooth[x + 4] - smooth[x]) + two * (smooth[x + 3] - smooth[x + 1])
            gy = deriv[x] + four * deriv[x + 1] + six * deriv[x + 2] + four * deriv[x + 3] + deriv[x + 4]
            m = np.sqrt(gx * gx + gy * gy)
            magnitude[x] = m
            row_out[x] = m * row_window[x]
        if not varied:
            for x in range(w):
                if magnitude[x] != 0.0:
                    varied = True
                    break
    return varied
