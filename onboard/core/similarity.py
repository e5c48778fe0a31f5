"""Figures of merit for registration and segmentation (thesis Sec. 4.4.3, Table 4.3).

Theory of operation
-------------------
Registration quality is the mean structural similarity (MSSIM, Wang et al. 2004) between the current
frame and the previous frame warped onto it by `prev_from_cur` — the thesis chose MSSIM for its
sensitivity to small translations, rotations and scalings.  The thesis cites Wang et al. [258] but
states none of the parameters, so these are Wang et al.'s standard ones: an 11×11 Gaussian window of
σ = 1.5 px, population statistics (not sample ones), K1 = 0.01, K2 = 0.03, and only windows that
lie wholly inside the image.  A colour frame is scored on its luma (the thesis does not say how it
scored colour either).  Only the overlap is scored: pixels of the current frame whose window
reaches outside the previous frame's footprint are excluded, so a large motion is not rewarded
or punished for the empty border.

Segmentation is scored per pixel against a ground-truth label image (0 = background, i > 0 = object
i): precision, recall and F1 of the foreground, NaN where a ratio is undefined (nothing predicted,
no foreground in the truth).
"""

from __future__ import annotations

import cv2
import numpy as np
from skimage.metrics import structural_similarity

#: Wang et al.'s window: a Gaussian of σ = 1.5 px cut at 3.5 σ, 11×11 pixels.
SSIM_SIGMA_PX = 1.5
SSIM_WINDOW_PX = 11


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img.astype(np.float64)


def registration_mssim(
    prev_image: np.ndarray, cur_image: np.ndarray, prev_from_cur: np.ndarray
) -> float:
    """Mean SSIM of `prev_image` warped onto `cur_image` over the valid overlap (luminance).

    Returns nan when the overlap is empty.
    """
    prev_g, cur_g = _gray(prev_image), _gray(cur_image)
    h, w = cur_g.shape
    m = np.asarray(prev_from_cur, dtype=np.float64).reshape(3, 3)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    warped = cv2.warpPerspective(prev_g, m, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    valid = cv2.warpPerspective(
        np.ones(prev_g.shape, np.uint8), m, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
    )
    # Drop the band where a window straddles the overlap's border or the image's own (Wang et
    # al. filter 'valid': skimage would reflect the image there).
    valid = cv2.erode(valid, np.ones((SSIM_WINDOW_PX, SSIM_WINDOW_PX), np.uint8),
                      borderType=cv2.BORDER_CONSTANT, borderValue=0)
    if not valid.any():
        return float("nan")
    _, ssim_map = structural_similarity(
        cur_g, warped, win_size=SSIM_WINDOW_PX, gaussian_weights=True, sigma=SSIM_SIGMA_PX,
        use_sample_covariance=False, data_range=255.0, full=True,
    )
    return float(ssim_map[valid > 0].mean())


def segmentation_scores(pred_mask: np.ndarray, gt_labels: np.ndarray) -> tuple[float, float, float]:
    """Pixel precision, recall and F1 of a foreground mask against ground-truth labels.

    An undefined ratio is NaN: precision when nothing is predicted, recall when there is no
    ground-truth foreground, and F1 = 2TP / (2TP + FP + FN) when there is neither (a frame
    with nobody in it and nothing predicted has nothing to score; average with a NaN-aware
    mean).
    """
    return scores_from_counts(pixel_counts(pred_mask, gt_labels))


def pixel_counts(pred_mask: np.ndarray, gt_labels: np.ndarray) -> np.ndarray:
    """(true positive, false positive, false negative) pixel counts of one frame, as floats."""
    pred = np.asarray(pred_mask) > 0
    gt = np.asarray(gt_labels) > 0
    if pred.shape != gt.shape:
        raise ValueError(f"mask {pred.shape} and labels {gt.shape} differ in shape")
    return np.array([np.count_nonzero(pred & gt), np.count_nonzero(pred & ~gt),
                     np.count_nonzero(~pred & gt)], float)


def scores_from_counts(counts: np.ndarray) -> tuple[float, float, float]:
    """`segmentation_scores` of (TP, FP, FN) `pixel_counts` (NaN where a ratio is undefined)."""
    tp, fp, fn = (float(v) for v in counts)
    nan = float("nan")
    precision = tp / (tp + fp) if tp + fp else nan
    recall = tp / (tp + fn) if tp + fn else nan
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else nan
    return precision, recall, f1


def pooled_f1(counts: np.ndarray) -> float:
    """F1 of (TP, FP, FN) counts summed over a sequence (CDnet's "overall" F-measure).

    Unlike the mean of per-frame F1, a frame with nobody in it weighs by its pixels: a speck of
    false alarm there costs a few pixels, not a whole frame (and an empty prediction there does
    not earn a perfect frame).  NaN when there is nothing to score.  (`scores_from_counts` of the
    summed counts gives the pooled precision and recall beside it.)
    """
    return scores_from_counts(counts)[2]
