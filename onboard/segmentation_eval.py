"""Method 2 figures on recordings: segmentation F1, Table 4.3-style registration MSSIM, real frames.

Theory of operation
-------------------
All three functions read a recording in the DESIGN.md layout (or a real dataset folder) and return
plain dicts for ``onboard eval`` / ``onboard bench`` to print.

* :func:`telemetry_sequence` runs the engine with segmentation off, so every frame's
  ``prev_from_cur`` is the telemetry-only ego-motion exactly as the on-board engine computes it
  (sync, Kalman-filtered GPS, attitude), together with the height for the GPS error bound.
* :func:`segmentation_figures` scores the masks written by ``onboard replay --masks DIR`` against
  ``gt/masks.npz`` (pixel precision / recall / F1, averaged over the frames after the warm-up).
* :func:`registration_figures` scores registrations of each consecutive pair by the MSSIM of the
  previous frame warped onto the current one (thesis Sec. 4.4.3, Table 4.3): telemetry alone,
  telemetry + DFT (colour and gradient), ORB / SIFT + RANSAC with and without the same gradient
  refinement, identity, and the ground truth when ``gt/ego.csv`` exists.
* :func:`real_figures` runs the refinement and the background model on real nadir frames.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from onboard.errors import UserError


@dataclass(frozen=True, slots=True, eq=False)
class TelemetrySequence:
    """Decoded frames of a recording with the engine's telemetry ego-motion per frame."""

    frames: tuple[np.ndarray, ...]
    indices: tuple[int, ...]
    prev_from_cur: tuple[np.ndarray | None, ...]
    height_m: tuple[float | None, ...]
    bound_px: tuple[float | None, ...]   # GPS error bound 2.5 m / r_c at each frame


def telemetry_sequence(recording: Path, *, gps_error_m: float = 2.5,
                       max_frames: int | None = None) -> TelemetrySequence:
    """Frames and telemetry-only `prev_from_cur` of a recording (segment-off engine run)."""
    from onboard.adapters.recording import CorruptFrame, iter_frames, load_recording
    from onboard.core.engine import Engine, EngineConfig
    from onboard.core.geometry import ground_sampling_distance_m
    from onboard.core.types import Frame
    from onboard.replay import DEFAULT_LOOKAHEAD_US, merged_events

    rec = load_recording(recording)
    engine = Engine(rec.camera, EngineConfig(segment=False, refine=False))
    frames, idx, egos, heights, bounds = [], [], [], [], []
    for ev in merged_events(rec.telemetry.events, iter_frames(rec), lookahead_us=DEFAULT_LOOKAHEAD_US):
        if isinstance(ev, CorruptFrame):
            engine.report_corrupt_frame(ev.index, ev.t_us, ev.reason)
            continue
        out = engine.feed(ev)
        if not isinstance(ev, Frame):
            continue
        r = out[0]
        frames.append(ev.image)
        idx.append(ev.index)
        egos.append(None if r.prev_from_cur is None else np.array(r.prev_from_cur).reshape(3, 3))
        h = None if r.pose is None else r.pose.height_m
        heights.append(h)
        bounds.append(None if h is None else gps_error_m / ground_sampling_distance_m(rec.camera, h))
        if max_frames is not None and len(frames) >= max_frames:
            break
    return TelemetrySequence(tuple(frames), tuple(idx), tuple(egos), tuple(heights), tuple(bounds))


def load_labels(recording: Path) -> np.ndarray:
    path = recording / "gt" / "masks.npz"
    if not path.is_file():
        raise UserError(f"{recording} has no ground-truth masks ({path} is missing)")
    with np.load(path) as data:
        if "labels" not in data:
            raise UserError(f"{path} has no 'labels' array")
        return data["labels"]


def load_gt_ego(recording: Path) -> dict[int, np.ndarray]:
    path = recording / "gt" / "ego.csv"
    ego: dict[int, np.ndarray] = {}
    if path.is_file():
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                ego[int(row["frame"])] = np.array([float(row[f"h{i}"]) for i in range(9)]).reshape(3, 3)
    return ego


def _prf_summary(scores: list[tuple[float, float, float]], frames: int) -> dict:
    if not scores:
        return {"precision": None, "recall": None, "f1": None, "frames": 0}
    p, r, f = (float(v) for v in np.mean(scores, axis=0))
    return {"precision": p, "recall": r, "f1": f, "frames": frames}


def segmentation_figures(recording: Path, masks_dir: Path, *, warmup: int = 30) -> dict:
    """Pixel precision/recall/F1 of ``DIR/{k:06d}.png`` masks against gt/masks.npz after `warmup`.

    A frame after the warm-up without a mask file counts as missing (reported, not scored).
    """
    from onboard.core.similarity import segmentation_scores

    labels = load_labels(Path(recording))
    masks_dir = Path(masks_dir)
    if not masks_dir.is_dir():
        raise UserError(f"masks folder {masks_dir} does not exist")
    scores, missing = [], 0
    for k in range(warmup, labels.shape[0]):
        path = masks_dir / f"{k:06d}.png"
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
        if mask is None:
            missing += 1
            continue
        if mask.shape != labels.shape[1:]:
            raise UserError(f"{path} is {mask.shape[1]}x{mask.shape[0]}, labels are "
                            f"{labels.shape[2]}x{labels.shape[1]}")
        scores.append(segmentation_scores(mask, labels[k]))
    out = _prf_summary(scores, len(scores))
    out.update({"warmup": warmup, "missing_masks": missing})
    return out


REGISTRATION_ROWS = (
    "identity", "truth", "telemetry", "tel+dft_colour", "tel+dft_gradient",
    "orb", "orb+dft_gradient", "sift", "sift+dft_gradient",
)


def _results_egos(results_path: Path) -> dict[int, np.ndarray | None]:
    from onboard.replay import read_results

    out: dict[int, np.ndarray | None] = {}
    for row in read_results(Path(results_path)):
        h = row.get("prev_from_cur")
        out[int(row["frame"])] = None if h is None else np.array(h, float).reshape(3, 3)
    return out


def registration_table(
    frames, egos, bounds, *, truth: dict[int, np.ndarray] | None = None,
    indices=None, pairs: int | None = None,
) -> dict:
    """Mean MSSIM per registration method over consecutive pairs (nan-free means; failures counted).

    `egos[k]` is the telemetry prev_from_cur of frame k (None: no telemetry for that pair),
    `bounds[k]` the refinement bound in pixels.
    """
    from onboard.baselines import feature_homography
    from onboard.core.registration import refine_translation
    from onboard.core.similarity import registration_mssim

    rows: dict[str, list[float]] = {k: [] for k in REGISTRATION_ROWS}
    failures = {k: 0 for k in REGISTRATION_ROWS}
    n = len(frames)
    ks = list(range(1, n))
    if pairs is not None and len(ks) > pairs:
        ks = [ks[int(i)] for i in np.linspace(0, len(ks) - 1, pairs)]
    for k in ks:
        prev, cur = frames[k - 1], frames[k]
        bound = bounds[k] if bounds[k] is not None else 0.05 * max(cur.shape[:2])
        cands: dict[str, np.ndarray | None] = {"identity": np.eye(3)}
        frame_id = k if indices is None else indices[k]
        cands["truth"] = None if truth is None else truth.get(frame_id)
        tel = egos[k]
        cands["telemetry"] = tel
        for on, key in (("colour", "tel+dft_colour"), ("gradient", "tel+dft_gradient")):
            cands[key] = None if tel is None else refine_translation(
                prev, cur, tel, bound_px=bound, on=on).prev_from_cur
        for method in ("orb", "sift"):
            h = feature_homography(prev, cur, method)
            cands[method] = h
            cands[f"{method}+dft_gradient"] = None if h is None else refine_translation(
                prev, cur, h, bound_px=bound).prev_from_cur
        for key, h in cands.items():
            if h is None:
                if not (key == "truth" and truth is None):
                    failures[key] += 1
                continue
            v = registration_mssim(prev, cur, h)
            if math.isfinite(v):
                rows[key].append(v)
            else:
                failures[key] += 1
    mean = {k: (float(np.mean(v)) if v else None) for k, v in rows.items()}
    if truth is None:
        mean.pop("truth")
    return {"mean_mssim": mean, "failures": failures, "pairs": len(ks)}


def registration_figures(recording: Path, results_path: Path | None = None, *,
                         pairs: int | None = None) -> dict:
    """Table 4.3-style mean MSSIM of the registrations of a recording's consecutive frames.

    The telemetry transform comes from `results_path` (results.jsonl of a replay) when given,
    else from a segment-off engine run; `pairs` subsamples the pairs evenly (None: all).
    """
    recording = Path(recording)
    seq = telemetry_sequence(recording)
    egos = list(seq.prev_from_cur)
    if results_path is not None:
        by_frame = _results_egos(Path(results_path))
        egos = [by_frame.get(i) for i in seq.indices]
    truth = load_gt_ego(recording) or None
    out = registration_table(seq.frames, egos, seq.bound_px, truth=truth, indices=seq.indices,
                             pairs=pairs)
    # a results file of a refining replay carries the *refined* transform in prev_from_cur
    out["telemetry_source"] = "results" if results_path is not None else "engine (segment off)"
    return out
