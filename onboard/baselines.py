"""The classical workflow Method 2 is compared with (thesis Sec. 4.4.3), and the measurements.

Theory of operation
-------------------
Classical moving-object detection from a moving camera: match feature points between consecutive
frames (ORB or SIFT), fit a homography with RANSAC, warp every frame onto a reference frame
(full-frame warp, the expensive part), run a fixed-camera background subtractor (OpenCV MOG2) on the
stabilised frames and warp its mask back.  When the current frame leaves the reference frame the
reference is re-anchored and MOG2 restarts (that frame, which only starts it, detects nothing).

`synthetic_sequence` renders a nadir camera moving over an image with a few walking "pedestrians"
(dark ellipses ~25×15 px) and returns frames, true `prev_from_cur` and label masks; `measure()` runs
the timing, MSSIM and F1 figures reported for issue 3 (``python -m onboard.baselines``).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

FeatureMethod = Literal["orb", "sift"]


def _gray_u8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def feature_homography(
    prev: np.ndarray, cur: np.ndarray, method: FeatureMethod = "orb", *, n_features: int = 1000
) -> np.ndarray | None:
    """prev_from_cur by feature matching (ratio test) + RANSAC, or None with < 8 inliers."""
    if method == "orb":
        det = cv2.ORB_create(nfeatures=n_features)
        norm = cv2.NORM_HAMMING
    elif method == "sift":
        det = cv2.SIFT_create(nfeatures=n_features)
        norm = cv2.NORM_L2
    else:
        raise ValueError(f"method must be 'orb' or 'sift', got {method!r}")
    kp_p, des_p = det.detectAndCompute(_gray_u8(prev), None)
    kp_c, des_c = det.detectAndCompute(_gray_u8(cur), None)
    if des_p is None or des_c is None or len(kp_p) < 8 or len(kp_c) < 8:
        return None
    pairs = cv2.BFMatcher(norm).knnMatch(des_c, des_p, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance]
    if len(good) < 8:
        return None
    src = np.float32([kp_c[m.queryIdx].pt for m in good])
    dst = np.float32([kp_p[m.trainIdx].pt for m in good])
    h, inliers = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    if h is None or inliers is None or int(inliers.sum()) < 8:
        return None
    return h / h[2, 2]


class ClassicalWorkflow:
    """Feature registration -> full-frame warp onto a reference -> MOG2 -> mask back."""

    def __init__(self, method: FeatureMethod = "orb", *, min_overlap: float = 0.6) -> None:
        self.method = method
        self.min_overlap = min_overlap
        self._prev: np.ndarray | None = None
        self._ref_from_cur = np.eye(3)
        self._mog: cv2.BackgroundSubtractorMOG2 | None = None
        self.last_prev_from_cur: np.ndarray | None = None

    def _restart(self) -> None:
        self._ref_from_cur = np.eye(3)
        self._mog = cv2.createBackgroundSubtractorMOG2(history=20, varThreshold=16, detectShadows=False)

    def step(self, image: np.ndarray) -> np.ndarray:
        h_img, w_img = image.shape[:2]
        restarted = self._prev is None
        if restarted:
            self._restart()
        else:
            h = feature_homography(self._prev, image, self.method)
            self.last_prev_from_cur = h
            if h is None:
                self._restart()
                restarted = True
            else:
                self._ref_from_cur = self._ref_from_cur @ h
                corners = np.array([[0, 0], [w_img, 0], [w_img, h_img], [0, h_img]], np.float32)
                warped = cv2.perspectiveTransform(corners[None], self._ref_from_cur)[0]
                overlap = cv2.contourArea(warped) / float(w_img * h_img)
                if not self.min_overlap <= overlap <= 1.0 / self.min_overlap or not (
                    np.all(warped.min(axis=0) > -0.5 * w_img) and np.all(warped.max(axis=0) < 1.5 * w_img)
                ):
                    self._restart()
                    restarted = True
        self._prev = image
        cur_from_ref = np.linalg.inv(self._ref_from_cur)
        stab = cv2.warpPerspective(image, cur_from_ref, (w_img, h_img), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        assert self._mog is not None
        mask_ref = self._mog.apply(stab)
        if restarted:
            # MOG2 flags every pixel of the frame that starts it: the model has seen nothing
            # else yet, so that frame detects nothing.  Scored as MOG2 gives it, each re-anchor
            # of a transit (every 11-21 frames on a 6 s 512×512 one) was a full-frame false
            # alarm: the classical workflow's pooled F1 was 0.02-0.05 on 6 s transits over the
            # Seneca and Caliterra photos (0.36-0.75 since).
            return np.zeros((h_img, w_img), np.uint8)
        mask = cv2.warpPerspective(mask_ref, self._ref_from_cur, (w_img, h_img), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
        return np.where(mask > 127, np.uint8(255), np.uint8(0))


# --------------------------------------------------------------------------------------------
# Synthetic sequences (ground truth for tests and measurements)


@dataclass(frozen=True, slots=True, eq=False)
class SyntheticSequence:
    frames: tuple[np.ndarray, ...]
    prev_from_cur: tuple[np.ndarray | None, ...]   # true ego-motion (None for frame 0)
    labels: tuple[np.ndarray, ...]                  # uint8 label masks, 0 = background


def texture(height_px: int, width_px: int, *, seed: int = 0, rich: bool = True) -> np.ndarray:
    """A cv2-generated ground texture: multi-scale blurred noise (rich) or one soft scale (poor)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height_px, width_px, 3), np.float32)
    scales = (2.0, 6.0, 18.0) if rich else (25.0,)
    for s in scales:
        noise = rng.normal(0.0, 1.0, (height_px, width_px, 3)).astype(np.float32)
        blur = cv2.GaussianBlur(noise, (0, 0), s)
        img += blur / (blur.std() + 1e-6) * (40.0 if rich else 12.0)
    img += np.array([90.0, 120.0, 110.0], np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_sequence(
    world: np.ndarray,
    *,
    n_frames: int,
    size_px: tuple[int, int] = (256, 256),
    velocity_px: tuple[float, float] = (1.0, 0.5),
    yaw_rate_rad: float = 0.004,
    scale_rate: float = 0.0,
    n_walkers: int = 3,
    walker_speed_px: float = 1.5,
    noise_std: float = 2.0,
    seed: int = 1,
) -> SyntheticSequence:
    """Render frames of a camera over `world` (BGR); walkers move in world coordinates.

    Camera k maps its pixel u to world as world_from_cur_k = T(c_k)·R(ψ_k)·s_k·T(−u0).
    """
    rng = np.random.default_rng(seed)
    w_px, h_px = size_px
    wh, ww = world.shape[:2]
    u0 = np.array([(w_px - 1) / 2.0, (h_px - 1) / 2.0])
    start = np.array([ww / 2.0, wh / 2.0]) - np.array(velocity_px) * n_frames / 2.0
    walkers = [
        (np.array(start) + rng.uniform(-0.3, 0.3, 2) * np.array([w_px, h_px]),
         rng.uniform(0, 2 * math.pi), rng.uniform(0, math.pi))
        for _ in range(n_walkers)
    ]
    frames, egos, labels = [], [], []
    prev_world_from = None
    for k in range(n_frames):
        c = start + np.array(velocity_px) * k
        psi = yaw_rate_rad * k
        s = 1.0 + scale_rate * k
        rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]]) * s
        m = np.eye(3)
        m[:2, :2] = rot
        m[:2, 2] = c - rot @ u0
        canvas = world.copy()
        lab = np.zeros(world.shape[:2], np.uint8)
        for i, (p0, heading, axis) in enumerate(walkers):
            # Walk along a heading plus the camera's drift, so they stay in view.
            p = p0 + np.array(velocity_px) * k + walker_speed_px * k * np.array([math.cos(heading), math.sin(heading)])
            centre = (int(round(p[0])), int(round(p[1])))
            ang = math.degrees(axis)
            cv2.ellipse(canvas, centre, (12, 7), ang, 0, 360, (30, 25, 160 + 20 * i), -1)
            cv2.ellipse(lab, centre, (12, 7), ang, 0, 360, i + 1, -1)
        frame = cv2.warpPerspective(canvas, m, size_px, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_REFLECT)
        if noise_std > 0:
            frame = np.clip(frame + rng.normal(0, noise_std, frame.shape), 0, 255).astype(np.uint8)
        labels.append(cv2.warpPerspective(lab, m, size_px, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP))
        frames.append(frame)
        egos.append(None if prev_world_from is None else np.linalg.inv(prev_world_from) @ m)
        prev_world_from = m
    return SyntheticSequence(tuple(frames), tuple(egos), tuple(labels))


# --------------------------------------------------------------------------------------------
# Measurements (issue 3): python -m onboard.baselines [--shared ../shared]


def _load_world(path: Path, target_px: int = 1400) -> np.ndarray | None:
    img = cv2.imread(str(path))
    if img is None:
        return None
    scale = target_px / max(img.shape[:2])
    if scale < 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return img


def _median_ms(fn, n: int) -> float:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def measure(shared: Path | None = None, *, n_frames: int = 40, gps_error_px: float = 3.0) -> dict:
    """Timing (one core), MSSIM table and F1 — the figures of issue 3.  Returns a dict and prints."""
    from onboard.core.background import BackgroundConfig, BackgroundModel
    from onboard.core.registration import refine_translation, translation
    from onboard.core.similarity import registration_mssim, segmentation_scores

    cv2.setNumThreads(1)
    shared = shared or Path(__file__).resolve().parents[1] / ".." / "shared"
    imagery = shared / "data" / "imagery"
    out: dict = {"timing_ms": {}, "mssim": {}, "f1": {}}
    rng = np.random.default_rng(7)

    # --- timing at 512x512 and 752x480
    world = _load_world(imagery / "odm-seneca-IMG_0474.jpg") if imagery.exists() else None
    if world is None:
        world = texture(1400, 1400)
    for size in ((512, 512), (752, 480)):
        seq = synthetic_sequence(world, n_frames=12, size_px=size, velocity_px=(2.0, 1.0))
        res = {}
        for interp in ("nearest", "linear"):
            model = BackgroundModel(size[1], size[0], BackgroundConfig(interpolation=interp))
            model.update(seq.frames[0], None)
            i = [1]

            def bg_step() -> None:
                k = i[0] % (len(seq.frames) - 1) + 1
                model.update(seq.frames[k], seq.prev_from_cur[k])
                i[0] += 1
            res[f"background_{interp}"] = _median_ms(bg_step, 30)
        for crop in (128, 256, None):
            res[f"refine_crop{crop}"] = _median_ms(
                lambda: refine_translation(seq.frames[3], seq.frames[4],
                                           seq.prev_from_cur[4] @ translation(3.0, -2.0),
                                           bound_px=30.0, crop_px=crop), 20)
        for method in ("orb", "sift"):
            wf = ClassicalWorkflow(method)
            wf.step(seq.frames[0])
            j = [1]

            def cl_step() -> None:
                wf.step(seq.frames[j[0] % len(seq.frames)])
                j[0] += 1
            res[f"classical_{method}"] = _median_ms(cl_step, 15)
        res["method2_total_nearest_crop256"] = res["background_nearest"] + res["refine_crop256"]
        out["timing_ms"][f"{size[0]}x{size[1]}"] = res

    # --- MSSIM table (Table 4.3 style) on the real imagery
    names = {"seneca": "odm-seneca-IMG_0474.jpg", "caliterra": "odm-caliterra-IMG_9354.jpg",
             "aukerman": "odm-aukerman-mosaic.png"}
    for label, fname in names.items():
        w = _load_world(imagery / fname, 1200) if imagery.exists() else None
        if w is None:
            continue
        seq = synthetic_sequence(w, n_frames=n_frames // 2, size_px=(512, 512), velocity_px=(4.0, 2.0),
                                 yaw_rate_rad=0.01, n_walkers=2, noise_std=2.0)
        rows: dict[str, list[float]] = {k: [] for k in (
            "truth", "telemetry", "tel+dft_colour", "tel+dft_gradient", "orb", "orb+dft_gradient",
            "sift", "sift+dft_gradient")}
        for k in range(1, len(seq.frames)):
            prev, cur, true = seq.frames[k - 1], seq.frames[k], seq.prev_from_cur[k]
            err = rng.normal(0.0, gps_error_px, 2)
            tel = true @ translation(*err)
            cands = {"truth": true, "telemetry": tel}
            cands["tel+dft_colour"] = refine_translation(prev, cur, tel, bound_px=25, on="colour").prev_from_cur
            cands["tel+dft_gradient"] = refine_translation(prev, cur, tel, bound_px=25).prev_from_cur
            for method in ("orb", "sift"):
                h = feature_homography(prev, cur, method)
                cands[method] = h
                cands[f"{method}+dft_gradient"] = None if h is None else refine_translation(
                    prev, cur, h, bound_px=25).prev_from_cur
            for key, h in cands.items():
                rows[key].append(float("nan") if h is None else registration_mssim(prev, cur, h))
        out["mssim"][label] = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
                               for k, v in rows.items()}
        out["mssim"][label]["feature_failures"] = {m: int(np.isnan(rows[m]).sum()) for m in ("orb", "sift")}

    # --- F1 after a 30-frame warm-up: hover and slow transit
    for label, vel, yaw in (("hover", (0.0, 0.0), 0.0), ("slow_transit", (1.5, 0.8), 0.004)):
        seq = synthetic_sequence(world, n_frames=30 + n_frames, size_px=(512, 512), velocity_px=vel,
                                 yaw_rate_rad=yaw, n_walkers=4)
        model = BackgroundModel(512, 512)
        wf = ClassicalWorkflow("orb")
        f_m2, f_cl = [], []
        for k, frame in enumerate(seq.frames):
            h = seq.prev_from_cur[k]
            if h is not None:
                tel = h @ translation(*rng.normal(0.0, gps_error_px, 2))
                h = refine_translation(seq.frames[k - 1], frame, tel, bound_px=25).prev_from_cur
            mask = model.update(frame, h)
            mask_cl = wf.step(frame)
            if k >= 30:
                f_m2.append(segmentation_scores(mask, seq.labels[k]))
                f_cl.append(segmentation_scores(mask_cl, seq.labels[k]))
        out["f1"][label] = {
            "method2_prf": _nanmean_rows(f_m2),
            "classical_orb_prf": _nanmean_rows(f_cl),
        }
    return out


if __name__ == "__main__":  # pragma: no cover - manual measurement entry point
    import json
    import sys

    arg = Path(sys.argv[1]) if len(sys.argv) > 1 else None
    print(json.dumps(measure(arg), indent=2))


# --------------------------------------------------------------------------------------------
# Segmentation timing on a recording (called by `onboard bench`)


def floor_ms(height_px: int, width_px: int, n_components: int = 3, *, copy_gb_s: float | None = None) -> float:
    """Memory-traffic floor of one model update: read + write every parameter once (float32).

    This is issue 3's yardstick (a K = 3 float32 colour model, ~1.4 ms at 512x512); our model
    stores its parameters in half precision (`background`), so it moves half these bytes.
    Measured with a plain array copy of the model's size on this machine when `copy_gb_s` is None.
    """
    n_bytes = (n_components * 5) * height_px * width_px * 4
    if copy_gb_s is None:
        src = np.ones(n_bytes // 4, np.float32)
        dst = np.empty_like(src)
        t = _median_ms(lambda: np.copyto(dst, src), 9)
        return t
    return 2.0 * n_bytes / (copy_gb_s * 1e9) * 1e3


def measure_segmentation(recording: Path, *, warmup: int = 30, max_frames: int | None = None,
                         repeats: int = 1) -> dict:
    """Per-frame cost (one core) of Method 2 vs the classical ORB workflow on a recording's frames.

    The telemetry ego-motion is the engine's own (segment-off run, see
    ``segmentation_eval.telemetry_sequence``); then, per frame, `refine_translation` (gradient DFT
    within the GPS bound, its tiles clear of the previous frame's objects) and
    `BackgroundModel.update` (warp + classify + learn, hold on a suspect refinement) are timed
    exactly as the engine calls them, then `ghosts.foreground_objects` (speck removal, ghosts
    dropped and absorbed, object boxes; timed apart: it is the blob stage, not the model), and
    `ClassicalWorkflow("orb")` is timed on the same frames in a pass of its own.  Both masks get
    the same speck removal (`segment_mask`) before they are scored; the ghost test needs our
    model, which MOG2 does not expose.  F1 figures are pixel F1 against gt/masks.npz after `warmup`
    frames, averaged over frames (`f1`) and over all pixels of those frames (`f1_pooled`: a frame
    with nobody in it and a speck of false alarm scores 0 in the first, next to nothing in the
    second).

    `repeats` > 1 runs both passes that many times, alternating, and keeps each figure's lowest
    median: on a shared or virtualised machine a neighbour's load only ever adds time, and the
    alternation lets both sides see the same spells of it.  The masks are the same every time.
    """
    from onboard.segmentation_eval import load_frame_labels

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    cv2.setNumThreads(1)
    first, labels = load_frame_labels(Path(recording))  # refused before the frames are decoded
    with labels:
        return _bench_passes(recording, first, labels, warmup, max_frames, repeats)


def _bench_passes(recording: Path, first: int, labels, warmup: int, max_frames: int | None,
                  repeats: int) -> dict:
    from onboard.core.background import BackgroundConfig
    from onboard.core.similarity import pooled_f1
    from onboard.segmentation_eval import telemetry_sequence

    seq = telemetry_sequence(Path(recording), max_frames=max_frames)
    h_px, w_px = seq.frames[0].shape[:2]
    runs, classical = [], []
    # Separate passes, not interleaved frame by frame: run between our frames, ORB would evict
    # the model (8 MB per buffer at 512x512) from the caches and charge us its memory traffic.
    for _ in range(repeats):
        runs.append(_method2_pass(seq, labels, warmup, first))
        classical.append(_classical_pass(
            zip(seq.indices, seq.frames, _speck_floors(seq.gsd_m)), labels, warmup, first))
    best = {key: min(float(np.median(r[key])) for r in runs) for key in ("bg", "ref", "tot", "blob")}
    orb = min(float(np.median(c["orb"])) for c in classical)
    m2, cl = runs[0], classical[0]
    # NaN-aware: a frame's undefined ratios are NaN (`similarity.scores_from_counts`)
    mean_m2 = _nanmean_rows(m2["scores"])
    mean_cl = _nanmean_rows(cl["scores"])
    return {
        "size": f"{w_px}x{h_px}",
        "frames": len(m2["tot"]),
        "repeats": repeats,
        "background_median_ms": best["bg"],
        "background_p95_ms": float(np.percentile(m2["bg"], 95)),
        "refine_median_ms": best["ref"],
        "total_median_ms": best["tot"],
        "blobs_median_ms": best["blob"],
        "classical_orb_median_ms": orb,
        "ratio_vs_orb": best["tot"] / orb,
        "floor_ms": floor_ms(h_px, w_px, BackgroundConfig().n_components),
        "precision": float(mean_m2[0]), "recall": float(mean_m2[1]), "f1": float(mean_m2[2]),
        "f1_pooled": pooled_f1(m2["counts"]),
        "classical_precision": float(mean_cl[0]), "classical_recall": float(mean_cl[1]),
        "classical_f1": float(mean_cl[2]),
        "classical_f1_pooled": pooled_f1(cl["counts"]),
        "scored_frames": len(m2["scores"]),
    }


def _nanmean_rows(scores: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    """Per-column means of (precision, recall, F1) rows over the frames where each is defined."""
    arr = np.asarray(scores, dtype=float).reshape(-1, 3)
    return tuple(float(c[np.isfinite(c)].mean()) if np.isfinite(c).any() else float("nan")
                 for c in arr.T)


def classical_figures(recording: Path, *, warmup: int = 30) -> dict:
    """The classical workflow (`ClassicalWorkflow("orb")`: ORB + RANSAC registration, full-frame
    warp, OpenCV MOG2) on a recording's frames, scored against gt/masks.npz after `warmup` like
    ``segmentation_eval.segmentation_figures`` scores our masks, and timed per frame on one core.

    The frames stream through (a long flight is not held in memory).  Its masks get the speck
    removal ours get, at the engine's floor for each frame (`_speck_floors`).  -> the
    `_prf_summary` figures plus ``ms_median`` / ``ms_p95`` (the workflow's step; the first frame,
    which only starts MOG2, is not timed).
    """
    from onboard.segmentation_eval import _prf_summary, load_frame_labels, telemetry_frames

    first, labels = load_frame_labels(Path(recording))
    # one stream read twice in lockstep (zip takes a row, then its floor): tee holds one row
    rows, for_floors = itertools.tee(telemetry_frames(Path(recording)))
    floors = _speck_floors(row[4] for row in for_floors)
    frames = ((row[0], row[1], floor) for row, floor in zip(rows, floors))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        out = _classical_pass(frames, labels, warmup, first)
    finally:
        cv2.setNumThreads(threads)
        labels.close()
    figures = _prf_summary(out["scores"], out["counts"])
    figures.update({
        "warmup": warmup,
        "ms_median": float(np.median(out["orb"])) if out["orb"] else None,
        "ms_p95": float(np.percentile(out["orb"], 95)) if out["orb"] else None,
    })
    return figures


def _score(out: dict, mask: np.ndarray, labels: np.ndarray, position: int, warmup: int) -> None:
    """Add one frame's per-frame scores and pixel counts to a pass's `out` (after the warm-up).

    `position` is the frame's row in frames.csv, not its frame number: ``labels[k]`` is the k-th
    frame's truth (`segmentation_eval.load_frame_labels`), and a recording numbered from 10 was
    scored against the labels of the frame ten later, as `segmentation_figures` pairs them."""
    from onboard.core.similarity import pixel_counts, scores_from_counts

    if warmup <= position < labels.shape[0]:
        counts = pixel_counts(mask, labels[position])
        out["scores"].append(scores_from_counts(counts))
        out["counts"] += counts


def _speck_floors(gsds_m: Iterable[float | None]) -> Iterator[int]:
    """The engine's speck floor at each frame, from each frame's r_c (None where the telemetry
    has none): at the last known r_c, as the engine keeps it."""
    from onboard.core.background import BackgroundConfig
    from onboard.core.blobs import speck_area_px

    min_object_m2 = BackgroundConfig().min_object_m2
    gsd = None
    for g in gsds_m:
        gsd = gsd if g is None else g
        yield speck_area_px(gsd, min_object_m2)


def _method2_pass(seq, labels: np.ndarray, warmup: int, first_frame: int = 0) -> dict:
    """One timed pass of refinement + background model (+ blobs) over the frames, scored;
    `first_frame` is frames.csv's first frame number (`labels[0]` is its truth)."""
    from onboard.core.background import BackgroundModel
    from onboard.core.ghosts import foreground_objects
    from onboard.core.registration import boxes_in_current, refine_translation

    h_px, w_px = seq.frames[0].shape[:2]
    model = BackgroundModel(h_px, w_px, fps=seq.fps)  # as the engine builds it
    out: dict = {"bg": [], "ref": [], "tot": [], "blob": [], "scores": [], "counts": np.zeros(3)}
    floors = list(_speck_floors(seq.gsd_m))
    objects: tuple = ()
    for k, frame in enumerate(seq.frames):
        ego, hold = seq.prev_from_cur[k], False
        t0 = time.perf_counter()
        if ego is not None and k > 0 and seq.bound_px[k] is not None:
            ref = refine_translation(seq.frames[k - 1], frame, ego, bound_px=seq.bound_px[k],
                                     avoid=boxes_in_current(ego, objects))
            ego, hold = ref.prev_from_cur, ref.suspect
        t1 = time.perf_counter()
        if k > 0 and ego is None:
            model.reset()
        raw = model.update(frame, ego, hold=hold)
        t2 = time.perf_counter()
        mask, objects = foreground_objects(model, frame, raw, min_area_px=floors[k])
        t3 = time.perf_counter()
        if k > 0:
            out["ref"].append((t1 - t0) * 1e3)
            out["bg"].append((t2 - t1) * 1e3)
            out["tot"].append((t2 - t0) * 1e3)
            out["blob"].append((t3 - t2) * 1e3)
        _score(out, mask, labels, seq.indices[k] - first_frame, warmup)
    return out


def _classical_pass(frames, labels: np.ndarray, warmup: int, first_frame: int = 0) -> dict:
    """One timed pass of the classical ORB workflow over `frames`, scored like ours.

    `frames`: (frame number, image, speck floor in pixels) in order; an iterable, so a long
    recording can stream through.  `first_frame` is frames.csv's first frame number: frame k's
    truth is ``labels[k - first_frame]``.
    """
    from onboard.core.blobs import segment_mask

    wf = ClassicalWorkflow("orb")
    out: dict = {"orb": [], "scores": [], "counts": np.zeros(3)}
    for n, (k, frame, floor) in enumerate(frames):
        t0 = time.perf_counter()
        mask = wf.step(frame)
        t1 = time.perf_counter()
        if n > 0:
            out["orb"].append((t1 - t0) * 1e3)
        mask, _ = segment_mask(mask, min_area_px=floor)
        _score(out, mask, labels, k - first_frame, warmup)
    return out
