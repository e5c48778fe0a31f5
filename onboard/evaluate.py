"""`onboard eval`: the thesis's figures (Tables 4.1, 4.2; Sec. 2.4.1.8) against ground truth.

* Perfect-tracker window (Table 4.1): the ground-truth box of the last frame processed before t
  (t-1, unless the engine skipped frames) gives a search window twice its size; the window is
  carried to frame t by the *system's* ego-motion (the results' ``prev_from_cur``) and compared
  with frame t's ground truth: overlap J (eq. 4.14) with the window the ground truth implies,
  containment C (eq. 4.15) of the ground-truth box.  The same without correction (the window
  stays put) is reported beside it.
* Tracker (Table 4.2): overlap O_k (eq. 2.1) of the tracked box, clipped to the image as the
  ground truth is, with the ground truth and PASCAL (eq. 2.2, O_k > 0.5), over the frames after
  the target's selection where it is visible or a track is reported (a false track: O_k = 0);
  the selection frame, which reports the operator's box back, is not scored.  The Δ-factor is
  PASCAL over the baseline's PASCAL.
* Ego reprojection error: per frame, the mean distance in pixels between a grid of current-frame
  pixels mapped by the estimated and by the true ``prev_from_cur``; median and p95 over frames.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .core.geometry import apply_homography
from .core.types import Box, CameraModel, frame_was_skipped
from .core.window import containment, correct_box, overlap, search_window
from .errors import UserError
from .replay import read_results


@dataclass(frozen=True, slots=True)
class GroundTruth:
    boxes: dict[int, Box]  # target (id 0) per frame where visible
    ego: dict[int, np.ndarray]
    frames: int


BOX_COLUMNS = ("frame", "id", "x", "y", "w", "h", "visible")
EGO_COLUMNS = ("frame",) + tuple(f"h{i}" for i in range(9))


def _gt_rows(path: Path, columns: tuple[str, ...]) -> Iterator[tuple[int, str, list[str]]]:
    """(line number, the line as read, its `columns` values) per row of a ground-truth CSV.

    A UserError names the file (and the line) where the text cannot be these rows: not UTF-8, a
    header without `columns` (in any order, others beside them), a row short of the header's
    fields, or a quoted field running on over lines: a stray quote takes the lines after it into
    one field (in a long file, the csv module's ``field larger than field limit``).  A UTF-8 BOM
    (Excel's "CSV UTF-8") is read past, and blank lines are skipped, as load_frame_times does."""
    done = 0  # the last line read whole: a record the csv module cannot split starts after it
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            names = [c.strip() for c in header or ()]
            missing = [c for c in columns if c not in names]
            if not header:
                raise UserError(f"{path} is empty: its header must hold {','.join(columns)}")
            if missing:
                raise UserError(f"{path}: header must hold {','.join(columns)} ("
                                f"{','.join(missing)} missing), got {','.join(header)!r}")
            at = [names.index(c) for c in columns]
            done = reader.line_num
            for row in reader:
                start, done = done + 1, reader.line_num
                if not any(c.strip() for c in row):
                    continue
                text = ",".join(row)
                if done > start:  # a quoted field ran over the line's end, into the next lines
                    raise UserError(f"{path} line {start}: a quote opens a field that runs on to "
                                    f"line {done}: a stray quote?")
                if len(row) < len(names):
                    raise UserError(f"{path} line {start}: {len(row)} fields where the header "
                                    f"has {len(names)} ({','.join(names)}), got {text!r}")
                yield start, text, [row[i] for i in at]
    except csv.Error as exc:
        raise UserError(f"{path} line {done + 1}: not CSV ({exc}): a stray quote?") from None
    except UnicodeDecodeError:
        raise UserError(f"{path} is not UTF-8 text") from None
    except OSError as exc:
        raise UserError(f"cannot read {path}: {exc.strerror}") from None


def load_boxes(path: Path, *, target_id: int = 0) -> tuple[dict[int, Box], int]:
    """gt/boxes.csv -> (the target's box per frame where it is visible, frames: 1 + the last frame
    number listed).  A row that is not a box (a word, a blank field, visible 1.0 or 2, NaN or inf,
    a negative width or height) or a second row for one object in one frame is a UserError
    naming its line: scored, a NaN box changed J and C without a word."""
    boxes: dict[int, Box] = {}
    seen: set[tuple[int, int]] = set()
    frames = 0
    for line, text, (frame, oid, *xywh, visible) in _gt_rows(path, BOX_COLUMNS):
        try:
            k, i, vis = int(frame), int(oid), int(visible)
            x, y, w, h = (float(v) for v in xywh)
        except ValueError:
            raise UserError(f"{path} line {line}: frame, id and visible must be integers and "
                            f"x, y, w, h numbers (pixels), got {text!r}") from None
        if not all(map(math.isfinite, (x, y, w, h))) or w < 0 or h < 0:
            raise UserError(f"{path} line {line}: x, y, w, h must be finite pixels with w, h >= 0, "
                            f"got {text!r}")
        if vis not in (0, 1):
            raise UserError(f"{path} line {line}: visible must be 0 or 1, got {text!r}")
        if (k, i) in seen:
            raise UserError(f"{path} line {line}: a second row for object {i} in frame {k}")
        seen.add((k, i))
        frames = max(frames, k + 1)
        if i == target_id and vis:
            boxes[k] = Box(x, y, w, h)
    ids = sorted({i for _, i in seen})
    if ids and target_id not in ids:
        # ids counted from 1 (masks.npz's labels are id + 1): scored as "no target in view", every
        # track a false one, PASCAL 0 % with exit 0
        raise UserError(f"{path}: no rows for object {target_id}, the target (ids {ids[0]}..{ids[-1]} "
                        f"listed): the target is id {target_id}, the others 1, 2, ...")
    return boxes, frames


def load_gt_ego(recording: Path) -> dict[int, np.ndarray]:
    """gt/ego.csv -> the true prev_from_cur per frame number ({} without the file); eval's ego
    error and the registration table's "truth" row (`segmentation_eval`) both read it here.  A
    row that is not nine finite numbers is a UserError naming its line."""
    path = Path(recording) / "gt" / "ego.csv"
    ego: dict[int, np.ndarray] = {}
    if not path.is_file():
        return ego
    for line, text, (frame, *h) in _gt_rows(path, EGO_COLUMNS):
        try:
            k, values = int(frame), [float(v) for v in h]
        except ValueError:
            raise UserError(f"{path} line {line}: frame must be an integer and h0..h8 numbers, "
                            f"got {text!r}") from None
        if not all(map(math.isfinite, values)):
            raise UserError(f"{path} line {line}: h0..h8 must be finite, got {text!r}")
        if k in ego:
            raise UserError(f"{path} line {line}: a second row for frame {k}")
        ego[k] = np.array(values).reshape(3, 3)
    return ego


def load_ground_truth(recording: Path, *, target_id: int = 0) -> GroundTruth:
    gt = recording / "gt"
    path = gt / "boxes.csv"
    if not recording.exists():
        raise UserError(f"recording {recording} does not exist")
    if not recording.is_dir():
        raise UserError(f"{recording} is not a recording folder: eval scores results against "
                        f"a folder's ground truth (gt/boxes.csv)")
    if not path.is_file():
        raise UserError(f"{recording} has no ground truth ({path} is missing)")
    boxes, frames = load_boxes(path, target_id=target_id)
    return GroundTruth(boxes, load_gt_ego(recording), frames)


def operator_pick(recording: Path, *, margin_px: float = 2.0) -> tuple[int, Box]:
    """(frame, box) an operator would pick: the first frame whose target box lies wholly inside the
    image (with a margin), so a synthetic flight can be scored like a real one."""
    from .adapters.recording import load_camera_toml

    camera = load_camera_toml(recording / "camera.toml")
    gt = load_ground_truth(recording)
    for k in sorted(gt.boxes):
        b = gt.boxes[k]
        if b.w_px >= 4 and b.h_px >= 4 and _inside(b, camera, margin_px):
            return k, b
    raise UserError(f"{recording}: the target is never wholly inside the image")


def _box(v) -> Box | None:
    return None if v is None else Box(*map(float, v))


def relabel(results: list[dict], gt: GroundTruth) -> tuple[list[dict], GroundTruth]:
    """Results renumbered 0..n-1 in processing order and a ground truth to match: processed frame
    j is recorded frame k_j; its true ego-motion is composed over the frames dropped before it
    (prev_from_cur maps current to previous, so H(k_{j-1} <- k_j) = H_{k_{j-1}+1} ... H_{k_j}).
    A replay processes every frame, and this changes nothing; a live run's results (a frame
    dropped late, a camera stall) span the frames they skipped, and so does the frame after one
    the engine reported and skipped (corrupt, an engine error)."""
    order = [int(r["frame"]) for r in results]
    boxes = {j: gt.boxes[k] for j, k in enumerate(order) if k in gt.boxes}
    ego = {}
    last_processed = 0
    for j in range(1, len(order)):
        h = np.eye(3)
        ok = True
        # from the last frame the engine processed: a skipped frame's result holds no motion and
        # the next frame's spans it (`frame_was_skipped`)
        i = last_processed
        if not frame_was_skipped(str(results[j].get("status", ""))):
            last_processed = j
        for m in range(order[i] + 1, order[j] + 1):
            if m not in gt.ego:
                ok = False
                break
            h = h @ gt.ego[m]
        if ok:
            ego[j] = h
    # `recorded_frame` keeps the camera's number for what is reported (the selection frame)
    return ([dict(r, frame=j, recorded_frame=k) for j, (r, k) in enumerate(zip(results, order))],
            GroundTruth(boxes, ego, len(order)))


def ego_errors_px(results: list[dict], gt: GroundTruth, camera: CameraModel) -> list[float]:
    xs = np.linspace(0, camera.width_px - 1, 9)
    ys = np.linspace(0, camera.height_px - 1, 7)
    grid = np.array([(x, y) for y in ys for x in xs])
    errs = []
    for r in results:
        k = r["frame"]
        if r.get("prev_from_cur") is None or k not in gt.ego:
            continue
        est = np.array(r["prev_from_cur"], dtype=float).reshape(3, 3)
        d = apply_homography(est, grid) - apply_homography(gt.ego[k], grid)
        errs.append(float(np.mean(np.hypot(d[:, 0], d[:, 1]))))
    return errs


def _inside(box: Box, camera: CameraModel, margin_px: float = 1.0) -> bool:
    return (box.x_px >= margin_px and box.y_px >= margin_px
            and box.x_px + box.w_px <= camera.width_px - margin_px
            and box.y_px + box.h_px <= camera.height_px - margin_px)


def window_figures(results: list[dict], gt: GroundTruth, camera: CameraModel) -> dict:
    """Table 4.1 over frame pairs whose target is wholly in view in both frames (a box clipped by
    the image border is not the target's footprint, so no window can be expected to contain it).

    A pair is (last processed frame, frame): a frame the engine skipped (`frame_was_skipped`:
    corrupt, an engine error) holds no motion and is no pair, and the next frame's
    ``prev_from_cur`` goes back to the last frame processed, so its window is built from that
    frame's box (:func:`relabel` composes the truth the same way)."""
    j_c, c_c, j_u, c_u = [], [], [], []
    prev_frame = None  # the last frame the engine processed
    for r in results:
        if frame_was_skipped(str(r.get("status", ""))):
            continue
        k, i = r["frame"], prev_frame
        prev_frame = k
        box = gt.boxes.get(k)
        prev = None if i is None else gt.boxes.get(i)
        if prev is None or box is None or not (_inside(prev, camera) and _inside(box, camera)):
            continue
        window_prev = search_window(prev)
        window_truth = search_window(box)
        ego = r.get("prev_from_cur")
        corrected = window_prev if ego is None else correct_box(
            window_prev, np.array(ego, dtype=float).reshape(3, 3)).box
        j_c.append(overlap(corrected, window_truth))
        c_c.append(containment(box, corrected))
        j_u.append(overlap(window_prev, window_truth))
        c_u.append(containment(box, window_prev))
    return {
        "frames": len(j_c),
        "J": _mean(j_c), "C": _mean(c_c), "C_min": min(c_c) if c_c else None,
        "J_uncorrected": _mean(j_u), "C_uncorrected": _mean(c_u),
        # Tables 4.1 and 4.2 give x̄ ± σ (population σ over the pairs, as numpy's std)
        "J_sd": _sd(j_c), "C_sd": _sd(c_c), "J_uncorrected_sd": _sd(j_u), "C_uncorrected_sd": _sd(c_u),
    }


def clip_to_image(box: Box, width_px: int, height_px: int) -> Box:
    """`box` clipped to the image's extent [-0.5, W-0.5] x [-0.5, H-0.5] (DESIGN.md: pixel
    coordinates have their origin at the top-left pixel's centre), as the simulator clips the
    ground-truth boxes; a box wholly outside becomes an empty one."""
    x0, y0 = max(box.x_px, -0.5), max(box.y_px, -0.5)
    x1 = min(box.x_px + box.w_px, width_px - 0.5)
    y1 = min(box.y_px + box.h_px, height_px - 0.5)
    return Box(x0, y0, max(x1 - x0, 0.0), max(y1 - y0, 0.0))


def _is_selection(r: dict) -> bool:
    """The engine's result for the frame a target was started on: it reports the operator's box
    back as the track, with score 1.0 and no search window (`Engine.process_frame`); a tracker
    step that finds a box always reports the window it searched."""
    return r.get("track") is not None and r.get("window") is None and r.get("score") == 1.0


def tracker_figures(results: list[dict], gt: GroundTruth,
                    image_px: tuple[int, int] | None = None) -> dict:
    """Table 4.2: overlap O_k (eq. 2.1) and PASCAL (eq. 2.2, the share of the K frames with
    O_k > 0.5) from the target's selection on.

    * The frames are scored from the selection frame on: the first one the engine marks as a
      start (:func:`_is_selection`), else the first with a track or a search window.  It and any
      later start (a new selection) are left out: they report the operator's own box back
      (O ~ 1), a free success for corrected and baseline alike.  A track lost right after the
      selection costs the frames since (O = 0), not the frames before a later box.
    * A frame counts in K when the target is visible (O = 0 without a track) or when a track is
      reported while the target is out of view: a false track, TP = 0, hence O = 0
      (``false_tracks``).  A frame with neither is left out.
    * With `image_px` (W, H), the track box is clipped to the image extent first, as the
      ground-truth box is (:func:`clip_to_image`)."""
    marked = [r for r in results if _is_selection(r)]
    # without the engine's mark (a file of another origin, a target picked on an older frame and
    # carried forward): from the first frame the tracker was active, left out if it has a track
    # but no window (the operator's box reported back)
    started = marked or [r for r in results
                         if r.get("track") is not None or r.get("window") is not None]
    if not started:
        return {"frames": 0, "overlap": None, "overlap_sd": None, "pascal": None,
                "false_tracks": 0, "selection_frame": None, "selected": False}
    start = started[0]
    first = start["frame"]
    overlaps = []
    false_tracks = 0
    for r in results:
        k = r["frame"]
        if k < first or _is_selection(r) or (
                r is start and r.get("track") is not None and r.get("window") is None):
            continue
        track = _box(r.get("track"))
        if track is not None and image_px is not None:
            track = clip_to_image(track, *image_px)
        truth = gt.boxes.get(k)
        if truth is None:
            if track is not None:
                false_tracks += 1
                overlaps.append(0.0)
            continue
        overlaps.append(0.0 if track is None else overlap(track, truth))
    arr = np.array(overlaps)
    return {
        "frames": len(overlaps),
        "overlap": float(arr.mean()) if len(arr) else None,
        "overlap_sd": float(arr.std()) if len(arr) else None,
        "pascal": float((arr > 0.5).mean()) if len(arr) else None,
        "false_tracks": false_tracks,
        # the camera's frame number (relabel's results keep it beside their processing index)
        "selection_frame": int(start.get("recorded_frame", first)),
        "selected": True,
    }


def _mean(v: list[float]) -> float | None:
    return float(np.mean(v)) if v else None


def _sd(v: list[float]) -> float | None:
    return float(np.std(v)) if v else None


def evaluate(recording: Path, results_path: Path, baseline_path: Path | None = None, *,
             masks_dir: Path | None = None, registration: bool = False,
             classical: bool = True) -> dict:
    """The figures of `results_path` (`onboard replay`'s results) against `recording`'s ground
    truth; with `masks_dir`, the masks' segmentation figures and, unless `classical` is False,
    the classical workflow's on the same frames beside them (`baselines.classical_figures`)."""
    from .adapters.recording import load_camera_toml

    if (registration and masks_dir is None and baseline_path is None and recording.is_dir()
            and not (recording / "gt" / "boxes.csv").is_file()):
        # Table 4.3 needs no truth (a real recording has none): it was refused for the missing
        # gt/boxes.csv that only the tracker's figures need
        return _registration_only(recording, results_path)
    gt = load_ground_truth(recording)
    camera = load_camera_toml(recording / "camera.toml")
    results = read_results(results_path)
    recording_frames = _check_results_fit(recording, results_path, results)
    baseline = None if baseline_path is None else read_results(baseline_path)
    if baseline is not None:  # checked before the minutes that masks and registration can take
        _check_results_fit(recording, baseline_path, baseline)
    report = {"recording": str(recording), "recording_frames": recording_frames,
              **results_figures(results, gt, camera)}
    if masks_dir is not None:
        from .segmentation_eval import segmentation_figures

        if not masks_dir.is_dir():
            raise UserError(f"masks folder {masks_dir} does not exist")
        report["segmentation"] = segmentation_figures(recording, masks_dir)
        if classical:
            report["classical"] = _classical_beside(recording, results,
                                                    report["segmentation"])
    if registration:
        from .segmentation_eval import registration_figures

        report["registration_mssim"] = registration_figures(recording, results_path)
    if baseline is not None:
        add_baseline_tracker(report, baseline, gt, camera)
    return report


def _registration_only(recording: Path, results_path: Path) -> dict:
    """`evaluate` of a recording without ground truth: the results' counts and Table 4.3."""
    from .segmentation_eval import registration_figures

    results = read_results(results_path)
    recording_frames = _check_results_fit(recording, results_path, results)
    return {"recording": str(recording), "recording_frames": recording_frames,
            "frames": len(results), "ground_truth": False,
            "degraded_frames": _degraded_frames(results),
            "registration_mssim": registration_figures(recording, results_path)}


def _degraded_frames(results: list[dict]) -> int:
    """The results whose status is not "ok" (DESIGN.md: it says why the frame is degraded)."""
    return sum(1 for r in results if r.get("status") != "ok")


def _check_results_fit(recording: Path, results_path: Path, results: list[dict]) -> int | None:
    """Refuse results whose frame numbers the recording does not have: results of another
    flight would otherwise be scored against this one's truth, pixel errors and all, without a
    word (the live service numbers its results by the camera's frames, as a replay does).  An
    empty file and frames out of order or twice are refused too.  Returns the recording's
    number of frames (None without a frames.csv), which the report sets beside the results'."""
    from .adapters.recording import FRAMES_CSV, load_frame_times

    if not results:
        raise UserError(f"{results_path} has no results lines")
    frames = [int(r["frame"]) for r in results]
    # relabel() composes the truth between consecutive results: out of order, it has none
    for before, after in zip(frames, frames[1:]):
        if after <= before:
            raise UserError(f"{results_path}: frame {after} follows frame {before}: a results "
                            f"file has each frame once, in order")
    if not (recording / FRAMES_CSV).is_file():
        return None
    first, times = load_frame_times(recording / FRAMES_CSV)
    last = first + len(times) - 1
    outside = [k for k in frames if not first <= k <= last]
    if outside:
        raise UserError(f"{results_path}: frame {outside[0]} is not in {recording}, whose frames "
                        f"are {first}..{last} ({len(outside)} results outside them): are these "
                        f"results of another recording?")
    return len(times)


def results_figures(results: list[dict], gt: GroundTruth, camera: CameraModel) -> dict:
    """Frames, degraded frames, ego-motion error, Table 4.1's window and the tracker's figures of
    `results` against `gt`, over the frames the run processed (:func:`relabel`: a live run's
    results skip its dropped frames); `onboard eval` and the demo report these."""
    processed, processed_gt = relabel(results, gt)
    errs = ego_errors_px(processed, processed_gt, camera)
    return {
        "frames": len(results),
        "image_px": [camera.width_px, camera.height_px],
        "degraded_frames": _degraded_frames(results),
        "ego_px": {
            "frames": len(errs),
            "median": float(np.median(errs)) if errs else None,
            "p95": float(np.percentile(errs, 95)) if errs else None,
        },
        "window": window_figures(processed, processed_gt, camera),
        "tracker": tracker_figures(processed, processed_gt,
                                   (camera.width_px, camera.height_px)),
    }


def add_baseline_tracker(report: dict, baseline: list[dict], gt: GroundTruth,
                         camera: CameraModel | None = None) -> None:
    """The baseline run's tracker figures into `report`, and PASCAL's ratio of ours to it; the
    tracks are clipped to `camera`'s image, or to the size `report`'s own run was scored at."""
    image_px = (report.get("image_px") if camera is None
                else (camera.width_px, camera.height_px))
    base = tracker_figures(*relabel(baseline, gt), None if image_px is None else tuple(image_px))
    report["baseline_tracker"] = base
    p, b = report["tracker"]["pascal"], base["pascal"]
    report["delta"] = None if p is None or not b else p / b


def _classical_beside(recording: Path, results: list[dict], ours: dict) -> dict:
    """The classical workflow's segmentation figures and time on the recording's frames, with
    ours over its (F1 ratios) and the engine's own per-frame time from the results beside its."""
    from .baselines import classical_figures

    out = classical_figures(recording, warmup=ours["warmup"])

    def ratio(a, b):
        ok = a is not None and b is not None and math.isfinite(a) and math.isfinite(b) and b > 0
        return a / b if ok else None

    out["f1_ratio"] = ratio(ours["f1"], out["f1"])
    out["f1_pooled_ratio"] = ratio(ours["f1_pooled"], out["f1_pooled"])
    # the engine's whole step per frame (sync, ego-motion, refinement, model, blobs, tracker) as
    # the replay timed it; `onboard bench` times model + refinement alone against the workflow
    ms = [float(r["ms"]) for r in results if r.get("frame", 0) > 0 and r.get("ms") is not None]
    out["engine_ms_median"] = float(np.median(ms)) if ms else None
    return out


def format_report(report: dict) -> str:
    def f(v, pct=False, digits=3):
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return "—"
        return f"{100 * v:.1f} %" if pct else f"{v:.{digits}f}"

    of = (f" of its {report['recording_frames']}" if report.get("recording_frames") is not None
          and report["recording_frames"] != report["frames"] else "")
    lines = [f"recording {report['recording']}: {report['frames']}{of} frames "
             f"({report['degraded_frames']} degraded)"
             + ("; no ground truth (gt/): the registration alone" if report.get("ground_truth") is False
                else "")]
    if "ego_px" not in report:
        return "\n".join(lines + _registration_lines(report, f))
    e = report["ego_px"]
    lines.append(f"  ego reprojection error   median {f(e['median'])} px   p95 {f(e['p95'])} px   "
                 f"({e['frames']} frames)")
    w = report["window"]
    def pm(mean, sd):  # the tables' x̄ ± σ
        return f(mean, True) + ("" if sd is None or mean is None else f" ± {100 * sd:.1f}")

    lines.append(f"  perfect-tracker window   J {pm(w['J'], w.get('J_sd'))}   C {pm(w['C'], w.get('C_sd'))}   "
                 f"(uncorrected: J {pm(w['J_uncorrected'], w.get('J_uncorrected_sd'))}   "
                 f"C {pm(w['C_uncorrected'], w.get('C_uncorrected_sd'))})")
    t = report["tracker"]
    lines.append(f"  tracker                  overlap {pm(t['overlap'], t.get('overlap_sd'))}   "
                 f"PASCAL {f(t['pascal'], True)}   ({t['frames']} frames"
                 + (f", {t['false_tracks']} of them false tracks (no target in view)"
                    if t.get("false_tracks") else "")
                 + (": no target was selected; replay with --roi X,Y,W,H or --roi gt)"
                    if not t["selected"] else ")"))
    if "segmentation" in report:
        g = report["segmentation"]
        lines.append("  segmentation             " + "   ".join(
            f"{k} {f(g.get(k))}" for k in ("precision", "recall", "f1", "precision_pooled",
                                           "recall_pooled", "f1_pooled"))
            + f"   ({g['frames']} frames after a {g['warmup']}-frame warm-up"
            + (f", {g['frames_without_gt_foreground']} without foreground in the truth"
               if g.get("frames_without_gt_foreground") else "")
            + (f"; {g['missing_masks']} without a mask file, not scored)" if g["missing_masks"]
               else f": the recording has {g['labelled_frames']}, none after it)"
               if g.get("labelled_frames", g["warmup"] + 1) <= g["warmup"] else ")"))
    if "classical" in report:
        c = report["classical"]
        lines.append("  classical workflow       " + "   ".join(
            f"{k} {f(c.get(k))}" for k in ("precision", "recall", "f1", "precision_pooled",
                                           "recall_pooled", "f1_pooled"))
            + "   (ORB + RANSAC, full-frame warp, MOG2; the same frames and speck removal)")
        lines.append(f"    F1 ours / classical    {f(c['f1_ratio'], digits=2)} x   pooled "
                     f"{f(c['f1_pooled_ratio'], digits=2)} x   per frame: classical "
                     f"{f(c['ms_median'], digits=1)} ms (one core, now), engine "
                     f"{f(c['engine_ms_median'], digits=1)} ms (whole step, as replayed)")
    lines += _registration_lines(report, f)
    if "baseline_tracker" in report:
        b = report["baseline_tracker"]
        lines.append(f"  baseline                 overlap {pm(b['overlap'], b.get('overlap_sd'))}   "
                     f"PASCAL {f(b['pascal'], True)}   ({b['frames']} frames, "
                     f"{b.get('false_tracks', 0)} false tracks)   Δ-factor (PASCAL over the "
                     f"baseline's) {f(report['delta'])}")
    return "\n".join(lines)


def _registration_lines(report: dict, f) -> list[str]:
    if "registration_mssim" not in report:
        return []
    reg = report["registration_mssim"]
    lines = [f"  registration (Table 4.3: mean MSSIM of the warped previous frame, "
             f"{reg['pairs']} pairs; telemetry from {reg['telemetry_source']}; "
             f"'results' is what the results file reports)"]
    for k, v in reg["mean_mssim"].items():
        # five decimals: the methods differ in the fourth on good ground
        failed = reg["failures"].get(k, 0)
        note = f"   ({failed} failed; {f(reg['mean_mssim_failures_as_identity'][k], digits=5)} counting them as no motion)" if failed else ""
        lines.append(f"    {k:<28} {f(v, digits=5)}{note}")
    return lines


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="figures of a results file against a recording's ground truth")
    p.add_argument("recording", type=Path)
    p.add_argument("results", type=Path)
    p.add_argument("--baseline", type=Path, help="results of the baseline (e.g. --no-correction)")
    p.add_argument("--masks", type=Path, help="foreground masks written by `onboard replay --masks`")
    p.add_argument("--no-classical", dest="classical", action="store_false",
                   help="with --masks: skip the classical workflow (ORB + MOG2) run beside them")
    p.add_argument("--registration", action="store_true",
                   help="also Table 4.3: MSSIM of telemetry, DFT and feature registrations (slow)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=_run)


def _run(args) -> int:
    report = evaluate(args.recording, args.results, args.baseline, masks_dir=args.masks,
                      registration=args.registration, classical=args.classical)
    if args.json:
        from .json_finite import finite

        print(json.dumps(finite(report), indent=2, allow_nan=False, default=_json_default))
    else:
        print(format_report(report))
    return 0




def _json_default(v):
    return str(v)
