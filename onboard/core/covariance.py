"""Region covariance descriptor and its search (Tuzel, Porikli & Meer, ECCV 2006; Porikli, Tuzel &
Meer, CVPR 2006) — the tracker of thesis Sec. 4.3.1.

Theory of operation
-------------------
Each pixel of a small patch (the search window only, never the whole frame) gets a feature vector

    F = [x, y, R, G, B, |Ix|, |Iy|, |Ixx|, |Iyy|]            (d = 9, the Porikli tracker's choice)

with colour and derivatives of the gray image scaled to about [0, 1].  A rectangle is described by
the d×d covariance of F over its pixels.  With the integral images of F and of F Fᵀ (upper triangle,
d(d+1)/2 channels) the covariance of *any* rectangle costs O(d²):

    C = (Q - p pᵀ / n) / (n - 1),     p = Σ F,  Q = Σ F Fᵀ  over the rectangle (4 look-ups each).

The x, y rows are divided by the rectangle's width and height so a candidate at another scale is
compared in its own normalised coordinates (scale search, Porikli Sec. 3).

Dissimilarity of two covariances: ρ(C1, C2) = sqrt(Σ ln² λ_i) with λ the generalised eigenvalues of
(C2, C1) (Förstner's metric, the affine-invariant Riemannian distance).  Batched: whiten by the
Cholesky factor of the model, C' = L⁻¹ C L⁻ᵀ, then ``np.linalg.eigvalsh`` on the (N, d, d) stack;
both are regularised by ε·I so flat regions stay positive definite.

The model update is the affine-invariant (Karcher) mean of the recent models (Porikli Sec. 4),
a few fixed-point iterations on SPD matrices of size 9 — microseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

N_FEATURES = 9
_IU = np.triu_indices(N_FEATURES)
# For each (i, j) of the full matrix, the index of its upper-triangle channel.
_TRI_INDEX = np.zeros((N_FEATURES, N_FEATURES), dtype=np.intp)
_TRI_INDEX[_IU] = np.arange(len(_IU[0]))
_TRI_INDEX[(_IU[1], _IU[0])] = np.arange(len(_IU[0]))


def feature_image(patch: np.ndarray) -> np.ndarray:
    """Per-pixel features (h, w, 9) float64 of a BGR uint8 (or gray) patch.

    Derivatives come from 3×3 Sobel kernels on the gray patch, so the caller should pass a patch
    one or two pixels larger than the region it will search and crop, to keep border effects out.
    """
    if patch.ndim == 2:
        bgr = np.repeat(patch[:, :, None], 3, axis=2)
    else:
        bgr = patch[:, :, :3]
    h, w = bgr.shape[:2]
    rgb = bgr[:, :, ::-1].astype(np.float32) * np.float32(1.0 / 255.0)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) * np.float32(1.0 / 255.0)
    ix = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    iy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    ixx = cv2.Sobel(gray, cv2.CV_32F, 2, 0, ksize=3, scale=0.25, borderType=cv2.BORDER_REPLICATE)
    iyy = cv2.Sobel(gray, cv2.CV_32F, 0, 2, ksize=3, scale=0.25, borderType=cv2.BORDER_REPLICATE)
    out = np.empty((h, w, N_FEATURES), dtype=np.float64)
    out[:, :, 0] = np.arange(w, dtype=np.float64)[None, :]
    out[:, :, 1] = np.arange(h, dtype=np.float64)[:, None]
    out[:, :, 2:5] = rgb
    out[:, :, 5] = np.abs(ix)
    out[:, :, 6] = np.abs(iy)
    out[:, :, 7] = np.abs(ixx)
    out[:, :, 8] = np.abs(iyy)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class IntegralStats:
    """Zero-padded integral images of F (h+1, w+1, d) and of the upper triangle of F Fᵀ."""

    first: np.ndarray
    second: np.ndarray

    @property
    def height_px(self) -> int:
        return self.first.shape[0] - 1

    @property
    def width_px(self) -> int:
        return self.first.shape[1] - 1


def integral_stats(features: np.ndarray) -> IntegralStats:
    """Integral images of F and F Fᵀ over a feature patch (h, w, d)."""
    h, w, d = features.shape
    if d != N_FEATURES:
        raise ValueError(f"expected {N_FEATURES} features, got {d}")
    prods = features[:, :, _IU[0]] * features[:, :, _IU[1]]
    first = np.zeros((h + 1, w + 1, d))
    second = np.zeros((h + 1, w + 1, prods.shape[2]))
    np.cumsum(np.cumsum(features, axis=0), axis=1, out=first[1:, 1:])
    np.cumsum(np.cumsum(prods, axis=0), axis=1, out=second[1:, 1:])
    return IntegralStats(first=first, second=second)


def _box_sums(table: np.ndarray, x0: np.ndarray, y0: np.ndarray, w: np.ndarray, h: np.ndarray) -> np.ndarray:
    x1, y1 = x0 + w, y0 + h
    return table[y1, x1] - table[y0, x1] - table[y1, x0] + table[y0, x0]


def rect_covariances(
    stats: IntegralStats,
    x0: np.ndarray,
    y0: np.ndarray,
    w: np.ndarray | int,
    h: np.ndarray | int,
) -> np.ndarray:
    """Covariances (N, d, d) of the integer rectangles [x0, x0+w) × [y0, y0+h), O(d²) each.

    The x, y rows/columns are divided by w and h (scale-normalised spatial features).
    """
    x0 = np.asarray(x0, dtype=np.intp).ravel()
    y0 = np.asarray(y0, dtype=np.intp).ravel()
    w = np.broadcast_to(np.asarray(w, dtype=np.intp), x0.shape)
    h = np.broadcast_to(np.asarray(h, dtype=np.intp), x0.shape)
    n = (w * h).astype(np.float64)
    p = _box_sums(stats.first, x0, y0, w, h)
    q = _box_sums(stats.second, x0, y0, w, h)[:, _TRI_INDEX]
    cov = (q - p[:, :, None] * p[:, None, :] / n[:, None, None]) / (n - 1.0)[:, None, None]
    scale = np.ones((len(x0), N_FEATURES))
    scale[:, 0] = 1.0 / w
    scale[:, 1] = 1.0 / h
    return cov * scale[:, :, None] * scale[:, None, :]


def region_covariance(features: np.ndarray) -> np.ndarray:
    """Covariance (d, d) of a whole feature patch, x/y normalised like :func:`rect_covariances`."""
    stats = integral_stats(features)
    h, w = features.shape[:2]
    return rect_covariances(stats, np.array([0]), np.array([0]), w, h)[0]


def dissimilarity(model: np.ndarray, covs: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """ρ = sqrt(Σ ln² λ_i(C, model)) for a stack (N, d, d) against one model, batched.

    Generalised eigenvalues by whitening: with model + εI = L Lᵀ, λ(C, model) = λ(L⁻¹ C L⁻ᵀ).
    """
    d = model.shape[0]
    reg = eps * np.eye(d)
    chol = np.linalg.cholesky(model + reg)
    inv_l = np.linalg.inv(chol)
    whitened = inv_l @ (np.asarray(covs) + reg) @ inv_l.T
    lam = np.linalg.eigvalsh(whitened)
    lam = np.maximum(lam, 1e-12)
    return np.sqrt(np.sum(np.log(lam) ** 2, axis=-1))


def _spd_fn(c: np.ndarray, fn: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    vals, vecs = np.linalg.eigh(c)
    return (vecs * fn(vals)[..., None, :]) @ np.swapaxes(vecs, -1, -2)


def riemannian_mean(
    covs: np.ndarray, weights: np.ndarray | None = None, *, eps: float = 1e-4, iterations: int = 5,
    init: np.ndarray | None = None,
) -> np.ndarray:
    """Affine-invariant (Karcher) weighted mean of SPD matrices (T, d, d).

    Fixed point X ← X^½ exp(Σ w_t log(X^-½ C_t X^-½)) X^½, started at the arithmetic mean; for the
    close-together models of a tracker 3–5 iterations reach 1e-10 (1–2 when warm-started at the
    previous mean through `init`).
    """
    covs = np.asarray(covs, dtype=float) + eps * np.eye(covs.shape[-1])
    t = covs.shape[0]
    wts = np.full(t, 1.0 / t) if weights is None else np.asarray(weights, float) / np.sum(weights)
    mean = np.einsum("t,tij->ij", wts, covs)
    if init is not None:
        mean = np.asarray(init, dtype=float) + eps * np.eye(covs.shape[-1])
    for _ in range(iterations):
        vals, vecs = np.linalg.eigh(mean)
        root = np.sqrt(vals)
        half = (vecs * root) @ vecs.T
        inv_half = (vecs / root) @ vecs.T
        logs = _spd_fn(inv_half @ covs @ inv_half, np.log)
        step = np.einsum("t,tij->ij", wts, logs)
        mean = half @ _spd_fn(0.5 * (step + step.T), np.exp) @ half
        if np.linalg.norm(step) < 1e-10:
            break
    return 0.5 * (mean + mean.T) - eps * np.eye(covs.shape[-1])


@dataclass(frozen=True, slots=True)
class SearchResult:
    """Best rectangle in patch coordinates (integer corner, size) with its ρ and total cost."""

    x_px: int
    y_px: int
    w_px: int
    h_px: int
    rho: float
    cost: float
    scale: float


Penalty = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def search(
    stats: IntegralStats,
    model: np.ndarray,
    size_px: tuple[float, float],
    *,
    scales: tuple[float, ...] = (1.0,),
    stride: int = 2,
    penalty: Penalty | None = None,
    eps: float = 1e-4,
) -> SearchResult | None:
    """Best match of `model` among all rectangles of the patch (coarse grid, then ±stride refine).

    `size_px` is the nominal (w, h) in patch pixels; each scale s tries round(s·w) × round(s·h).
    `penalty(x0, y0, w, h)` adds a cost per candidate (motion prior, foreground) to ρ.
    Returns None when no candidate fits in the patch.
    """
    pw, ph = stats.width_px, stats.height_px
    cands = []
    for s in scales:
        w = int(round(size_px[0] * s))
        h = int(round(size_px[1] * s))
        if w < 3 or h < 3 or w > pw or h > ph:
            continue
        xs = np.arange(0, pw - w + 1, stride)
        ys = np.arange(0, ph - h + 1, stride)
        gx, gy = np.meshgrid(xs, ys)
        cands.append((s, w, h, gx.ravel(), gy.ravel()))
    if not cands:
        return None

    def score(w: int, h: int, x0: np.ndarray, y0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rho = dissimilarity(model, rect_covariances(stats, x0, y0, w, h), eps)
        cost = rho if penalty is None else rho + penalty(x0, y0, np.full(x0.shape, w), np.full(x0.shape, h))
        return rho, cost

    best: tuple[float, float, float, int, int, int, int] | None = None
    for s, w, h, x0, y0 in cands:
        rho, cost = score(w, h, x0, y0)
        i = int(np.argmin(cost))
        if best is None or cost[i] < best[0]:
            best = (float(cost[i]), float(rho[i]), s, w, h, int(x0[i]), int(y0[i]))
    assert best is not None
    _, _, s, w, h, bx, by = best
    if stride > 1:
        r = np.arange(-(stride - 1), stride)
        gx, gy = np.meshgrid(bx + r, by + r)
        gx, gy = gx.ravel(), gy.ravel()
        ok = (gx >= 0) & (gy >= 0) & (gx + w <= pw) & (gy + h <= ph)
        gx, gy = gx[ok], gy[ok]
        rho, cost = score(w, h, gx, gy)
        i = int(np.argmin(cost))
        best = (float(cost[i]), float(rho[i]), s, w, h, int(gx[i]), int(gy[i]))
    cost_v, rho_v, s, w, h, bx, by = best
    return SearchResult(x_px=bx, y_px=by, w_px=w, h_px=h, rho=rho_v, cost=cost_v, scale=s)
