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

import math
import tokenize
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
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
    gsd_m: tuple[float | None, ...]      # r_c (eq. 4.4) at each frame: the blob stage's speck floor
    gps_error_m: float
    fps: float | None = None             # the camera's nominal frame rate (camera.toml)
    # the GPS error bound gps_error_m / r_c at each frame, derived from gsd_m once
    bound_px: tuple[float | None, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "bound_px", tuple(
            None if g is None else self.gps_error_m / g for g in self.gsd_m))


def telemetry_frames(recording, *, max_frames: int | None = None
                     ) -> Iterator[tuple[int, np.ndarray, np.ndarray | None, float | None,
                                         float | None]]:
    """(frame index, image, telemetry-only `prev_from_cur`, height in m, r_c in m per pixel
    (eq. 4.4)) per decoded frame of a recording (a folder, or one `load_recording` opened),
    streamed: a segment-off engine run, corrupt frames skipped, None where the telemetry has
    nothing yet."""
    from onboard.adapters.recording import CorruptFrame, Recording, iter_frames, load_recording
    from onboard.core.engine import Engine, EngineConfig
    from onboard.core.geometry import ground_sampling_distance_m
    from onboard.core.types import Frame
    from onboard.replay import DEFAULT_LOOKAHEAD_US, merged_events

    rec = recording if isinstance(recording, Recording) else load_recording(recording)
    # no pick is made here: the 30 frames the engine holds back for one were 23 MB at 512²
    engine = Engine(rec.camera, EngineConfig(segment=False, refine=False, select_history_frames=1))
    n = 0
    for ev in merged_events(rec.telemetry.events, iter_frames(rec), lookahead_us=DEFAULT_LOOKAHEAD_US):
        if isinstance(ev, CorruptFrame):
            engine.report_corrupt_frame(ev.index, ev.t_us, ev.reason)
            continue
        out = engine.feed(ev)
        if not isinstance(ev, Frame):
            continue
        r = out[0]
        ego = None if r.prev_from_cur is None else np.array(r.prev_from_cur).reshape(3, 3)
        h = None if r.pose is None else r.pose.height_m
        gsd = None if h is None else ground_sampling_distance_m(rec.camera, h)
        yield ev.index, ev.image, ego, h, gsd
        n += 1
        if max_frames is not None and n >= max_frames:
            return


def telemetry_sequence(recording: Path, *, gps_error_m: float = 2.5,
                       max_frames: int | None = None) -> TelemetrySequence:
    """Frames and telemetry-only `prev_from_cur` of a recording (segment-off engine run), all in
    memory (`telemetry_frames` streams them)."""
    from onboard.adapters.recording import load_recording

    rec = load_recording(recording)
    frames, idx, egos, heights, gsds = [], [], [], [], []
    for k, image, ego, h, gsd in telemetry_frames(rec, max_frames=max_frames):
        frames.append(image)
        idx.append(k)
        egos.append(ego)
        heights.append(h)
        gsds.append(gsd)
    return TelemetrySequence(tuple(frames), tuple(idx), tuple(egos), tuple(heights), tuple(gsds),
                             gps_error_m, rec.camera.fps)


class FrameLabels:
    """gt/masks.npz's ``labels`` read one frame at a time: ``labels[k]`` is frame k's H×W array,
    ``shape``, ``dtype`` and ``len`` as the array's (`open_labels`).

    The whole array was inflated into memory, frames×H×W bytes (~0.35 MB a frame at 752×480:
    2.2 GB for a 10-minute flight at 10 fps) to score one frame at a time.  Frames are read in
    order through the member (zipfile seeks forward by inflating, backward by starting again);
    `close` (or the end of a ``with``) lets the file go."""

    def __init__(self, path: Path, member: str, shape: tuple[int, ...], dtype: np.dtype,
                 data_offset: int) -> None:
        self.path, self.shape, self.dtype, self.ndim = path, shape, dtype, len(shape)
        self._frame_bytes = int(np.prod(shape[1:])) * dtype.itemsize
        self._offset = data_offset
        self._name = member
        self._fh = open(path, "rb")
        try:
            self._zip = zipfile.ZipFile(self._fh)
            self._member = self._zip.open(member)
        except BaseException:
            self._fh.close()
            raise
        self._pos = 0  # of the member's stream

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, k: int) -> np.ndarray:
        import operator

        k = operator.index(k)
        if not 0 <= k < self.shape[0]:
            raise IndexError(f"frame {k} of {self.shape[0]} labelled frames")
        try:
            at = self._offset + k * self._frame_bytes
            if at < self._pos:  # back: from the start again (a deflated member has no index)
                self._member.close()
                self._member, self._pos = self._zip.open(self._name), 0
            # forward a frame at a time: ZipExtFile.seek reads up to 16 MB at once
            while self._pos < at:
                skipped = len(self._member.read(min(at - self._pos, max(self._frame_bytes, 1 << 16))))
                if not skipped:
                    break
                self._pos += skipped
            data = self._member.read(self._frame_bytes)
            self._pos += len(data)
        except _DAMAGED as exc:
            raise UserError(f"{self.path} is a damaged .npz: its labels of frame {k} cannot be "
                            f"read ({exc})") from None
        if len(data) != self._frame_bytes:
            raise UserError(f"{self.path} is cut: its labels end before frame {k}")
        return np.frombuffer(data, dtype=self.dtype).reshape(self.shape[1:])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = np.stack([self[k] for k in range(self.shape[0])]) if self.shape[0] else \
            np.zeros(self.shape, self.dtype)
        return whole if dtype is None else whole.astype(dtype)

    def close(self) -> None:
        self._member.close()
        self._zip.close()
        self._fh.close()

    def __enter__(self) -> "FrameLabels":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        fh = getattr(self, "_fh", None)
        if fh is not None and not fh.closed:
            self.close()


#: What numpy and zipfile raise on a damaged archive, member or .npy header (found by flipping
#: bytes: a flag flipped reads as encryption or an unknown method, RuntimeError and
#: NotImplementedError; numpy tokenizes the header as Python: TokenError, SyntaxError).
_DAMAGED = (OSError, ValueError, EOFError, RuntimeError, zipfile.BadZipFile, zlib.error,
            tokenize.TokenError, SyntaxError)


def open_labels(recording: Path) -> FrameLabels:
    """gt/masks.npz's ``labels`` (frames×H×W integers; DESIGN.md: 0 background, i object i), read
    a frame at a time (:class:`FrameLabels`).

    What is not that is a UserError naming the file: a cut or damaged file, one that is no .npz
    (text; a single .npy saved under the name, which np.load opens as an array), pickled objects
    (never loaded: a pickle runs code), no ``labels``, or labels of another shape or of floats (a
    0.5 mask was scored > 0 nowhere: recall 0.005, without a word).  The member is read through
    once here, its CRC checked, so a damaged one is refused before any work, as when it was
    loaded whole."""
    path = recording / "gt" / "masks.npz"
    if not path.is_file():
        raise UserError(f"{recording} has no ground-truth masks ({path} is missing)")
    try:
        # opened here, not by np.load: it leaves its file open when the archive is refused
        with open(path, "rb") as fh:
            head = fh.read(6)
            if not head:
                raise UserError(f"{path} is empty")
            if head == b"\x93NUMPY":  # np.load opens it as the array, not as the npz's archive
                raise UserError(f"{path} is a single .npy array, not an .npz holding a 'labels' "
                                f"array (np.savez_compressed(path, labels=labels))")
            if not head.startswith(b"PK"):  # np.load would try a pickle: "pickled data"
                raise UserError(f"{path} is not an .npz (a zip of .npy arrays, as "
                                f"np.savez_compressed writes): it starts with {head!r}")
            fh.seek(0)
            with zipfile.ZipFile(fh) as archive:
                names = archive.namelist()
                if "labels.npy" not in names:
                    held = [n[:-4] for n in names if n.endswith(".npy")]
                    raise UserError(f"{path} has no 'labels' array (it holds {', '.join(held) or 'none'})")
                with archive.open("labels.npy") as member:
                    version = np.lib.format.read_magic(member)
                    if version == (1, 0):
                        shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
                    elif version == (2, 0):
                        shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
                    else:
                        raise ValueError(f".npy format version {version[0]}.{version[1]}")
                    if dtype.hasobject:  # a pickle runs code: never read
                        raise ValueError("Object arrays cannot be loaded when allow_pickle=False")
                    if len(shape) != 3 or dtype.kind not in "uib":  # before a read through it
                        raise UserError(f"{path}: 'labels' must be frames×H×W integers (0 background, "
                                        f"i object i), got shape {shape} of {dtype}")
                    offset = member.tell()
                    frame_bytes = int(np.prod(shape[1:])) * dtype.itemsize
                    # through to the end (the CRC is checked there): a damaged member fails here
                    read = 0
                    while chunk := member.read(max(frame_bytes, 1 << 16)):
                        read += len(chunk)
    except _DAMAGED as exc:  # also objects, which are never read: a pickle runs code
        if isinstance(exc, OSError) and exc.errno is not None:  # the disk's, not the file's
            raise UserError(f"cannot read {path}: {exc.strerror}") from None
        raise UserError(f"{path} is a damaged or cut .npz, or holds objects ({exc})") from None
    if read != int(np.prod(shape)) * dtype.itemsize:
        raise UserError(f"{path} is a damaged or cut .npz: its labels hold {read} bytes, not the "
                        f"{int(np.prod(shape)) * dtype.itemsize} of {shape} {dtype}")
    if fortran:  # column-major: a frame is not one run of bytes; rare enough to read whole
        with np.load(path, allow_pickle=False) as data:
            whole = data["labels"]
        return _WholeLabels(whole)  # type: ignore[return-value]
    return FrameLabels(path, "labels.npy", tuple(shape), dtype, offset)


class _WholeLabels:
    """A column-major `labels` array, read whole, behind FrameLabels' interface."""

    def __init__(self, array: np.ndarray) -> None:
        self._array = np.ascontiguousarray(array)
        self.shape, self.dtype, self.ndim = self._array.shape, self._array.dtype, 3

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, k: int) -> np.ndarray:
        return self._array[k]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return self._array if dtype is None else self._array.astype(dtype)

    def close(self) -> None:
        pass

    def __enter__(self) -> "_WholeLabels":
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def load_labels(recording: Path) -> np.ndarray:
    """gt/masks.npz's ``labels``, whole in memory (`open_labels`, which reads a frame at a time,
    says what is refused)."""
    with open_labels(recording) as labels:
        return np.asarray(labels)


def load_frame_labels(recording: Path) -> tuple[int, FrameLabels]:
    """(first frame number, labels) of a recording: ``labels[k]`` is the truth of frames.csv's
    k-th row, whose frame number is first + k (DESIGN.md: labels are frames×H×W), so the mask
    ``replay --masks`` wrote for it is ``{first + k:06d}.png``.  A flight of `onboard sim` numbers
    its frames from 0, and position and number agree; a recording numbered from 10 was scored
    against the labels of the frame ten later (F1 0.022 for 0.927).

    Labels for another number of frames than frames.csv lists, or of another size than
    camera.toml's image, are a UserError: which frame a label belongs to, or which pixel, would
    be a guess.  Without frames.csv (hand-made truth) the frames are numbered from 0."""
    from onboard.adapters.recording import FRAMES_CSV, load_camera_toml, load_frame_times

    recording = Path(recording)
    labels = open_labels(recording)
    path = recording / "gt" / "masks.npz"
    first = 0
    try:
        if (recording / FRAMES_CSV).is_file():
            first, times = load_frame_times(recording / FRAMES_CSV)
            if labels.shape[0] != len(times):
                raise UserError(f"{path} holds labels of {labels.shape[0]} frames, {FRAMES_CSV} "
                                f"lists {len(times)}: labels[k] is the truth of its k-th frame")
        if (recording / "camera.toml").is_file():
            camera = load_camera_toml(recording / "camera.toml")
            if labels.shape[1:] != (camera.height_px, camera.width_px):
                raise UserError(f"{path}: its labels are {labels.shape[2]}x{labels.shape[1]}, "
                                f"camera.toml's image is {camera.width_px}x{camera.height_px}")
    except BaseException:
        labels.close()
        raise
    return first, labels


def load_gt_ego(recording: Path) -> dict[int, np.ndarray]:
    """gt/ego.csv's true prev_from_cur per frame number ({} without it): `evaluate.load_gt_ego`,
    the one loader eval's ego error reads too."""
    from onboard.evaluate import load_gt_ego as load

    return load(Path(recording))


def _prf_summary(scores: list[tuple[float, float, float]], counts: np.ndarray) -> dict:
    """Per-frame means of precision/recall/F1 over the frames where each is defined (NaN-aware:
    `similarity.scores_from_counts` makes an undefined ratio NaN), the precision, recall and F1 of
    the pixels pooled over the frames, and the number of frames without ground-truth foreground
    (recall undefined)."""
    from onboard.core.similarity import scores_from_counts

    if not scores:
        return {"precision": None, "recall": None, "f1": None, "precision_pooled": None,
                "recall_pooled": None, "f1_pooled": None, "frames": 0,
                "frames_without_gt_foreground": 0}
    arr = np.asarray(scores, dtype=float).reshape(-1, 3)
    p, r, f = (_nanmean(arr[:, i]) for i in range(3))
    p_pooled, r_pooled, f_pooled = scores_from_counts(counts)  # the pooled F1 is `pooled_f1`'s
    return {"precision": p, "recall": r, "f1": f, "precision_pooled": p_pooled,
            "recall_pooled": r_pooled, "f1_pooled": f_pooled, "frames": len(scores),
            "frames_without_gt_foreground": int(np.isnan(arr[:, 1]).sum())}


def _nanmean(v: np.ndarray) -> float:
    """Mean of the finite entries; NaN when there are none (without numpy's warning)."""
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def segmentation_figures(recording: Path, masks_dir: Path, *, warmup: int = 30) -> dict:
    """Pixel precision/recall/F1 of ``DIR/{frame:06d}.png`` masks against gt/masks.npz after the
    first `warmup` frames of frames.csv (`load_frame_labels`: the k-th label is the k-th frame's).

    Precision, recall and `f1` are means over the frames where each is defined
    (`similarity.segmentation_scores`: precision is undefined in a frame where nothing is
    predicted, recall in one without ground-truth foreground, F1 in one with neither);
    `precision_pooled`, `recall_pooled` and `f1_pooled` are those of all scored pixels together
    (`similarity.scores_from_counts` of the summed counts), and `frames_without_gt_foreground`
    counts the scored frames with nobody in them.  A frame after the warm-up without a mask file counts as missing
    (reported, not scored).
    """
    first, labels = load_frame_labels(Path(recording))
    with labels:
        return _score_masks(first, labels, Path(masks_dir), warmup)


def _score_masks(first: int, labels: FrameLabels, masks_dir: Path, warmup: int) -> dict:
    from onboard.core.similarity import pixel_counts, scores_from_counts

    if not masks_dir.is_dir():
        raise UserError(f"masks folder {masks_dir} does not exist")
    scores, missing, counts = [], 0, np.zeros(3)
    for k in range(warmup, labels.shape[0]):
        # labels[k] is frames.csv's k-th frame; its mask is named by that frame's number
        path = masks_dir / f"{first + k:06d}.png"
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if mask is None:
            missing += 1
            continue
        _check_mask(path, mask)
        if mask.shape != labels.shape[1:]:
            raise UserError(f"{path} is {mask.shape[1]}x{mask.shape[0]}, labels are "
                            f"{labels.shape[2]}x{labels.shape[1]}")
        frame_counts = pixel_counts(mask, labels[k])
        scores.append(scores_from_counts(frame_counts))
        counts += frame_counts
    out = _prf_summary(scores, counts)
    out.update({"warmup": warmup, "missing_masks": missing, "labelled_frames": int(labels.shape[0])})
    return out


def _check_mask(path: Path, mask: np.ndarray) -> None:
    """UserError unless `mask` is one 8-bit channel of 0 and 255 (DESIGN.md's masks): a photo
    in the folder was read as grey and scored as a mask (f1_pooled 0.035), without a word."""
    if mask.ndim != 2 or mask.dtype != np.uint8:
        kind = f"{mask.shape[2]} channels" if mask.ndim == 3 else f"{mask.ndim} dimensions"
        raise UserError(f"{path} is not a mask: {kind if mask.ndim != 2 else mask.dtype} "
                        f"(masks are one 8-bit channel of 0 and 255)")
    other = int(np.count_nonzero((mask != 0) & (mask != 255)))
    if other:
        raise UserError(f"{path} is not a mask: {other} pixels are neither 0 nor 255")


REGISTRATION_ROWS = (
    "identity", "truth", "telemetry", "tel+dft_colour", "tel+dft_gradient",
    "orb", "orb+dft_gradient", "sift", "sift+dft_gradient",
)


def _results_egos(results_path: Path) -> dict[int, np.ndarray | None]:
    from onboard.replay import read_results

    out: dict[int, np.ndarray | None] = {}
    previous = None
    for row in read_results(Path(results_path)):
        k, h = int(row["frame"]), row.get("prev_from_cur")
        # after a frame the run dropped, its transform goes back over two frames, not to k - 1
        out[k] = None if h is None or previous != k - 1 else np.array(h, float).reshape(3, 3)
        previous = k
    return out


def _composed_truth(truth: dict[int, np.ndarray], before: int, frame: int) -> np.ndarray | None:
    """The true prev_from_cur from frame `frame` back to frame `before` (< `frame`): the
    single-frame steps of gt/ego.csv composed over the frames between, which a sequence that
    skipped a corrupt frame pairs (as `evaluate.relabel` composes them:
    H(before <- frame) = H_{before+1} ... H_frame); None where a step is missing."""
    h = np.eye(3)
    for m in range(before + 1, frame + 1):
        step = truth.get(m)
        if step is None:
            return None
        h = h @ step
    return h


class _RegistrationRows:
    """The MSSIM of each registration method's transform, one consecutive pair at a time
    (`registration_table`, `registration_figures`)."""

    def __init__(self, *, truth: bool, results: bool) -> None:
        self.truth, self.names = truth, REGISTRATION_ROWS + (("results",) if results else ())
        self.rows: dict[str, list[float]] = {k: [] for k in self.names}
        # the same, with a failed registration scored as no motion model at all (the identity)
        self.fallback: dict[str, list[float]] = {k: [] for k in self.names}
        self.failures = {k: 0 for k in self.names}
        self.pairs = 0

    def add(self, prev: np.ndarray, cur: np.ndarray, tel: np.ndarray | None, bound: float | None,
            truth_h: np.ndarray | None, result_h: np.ndarray | None = None) -> None:
        from onboard.baselines import feature_homography
        from onboard.core.registration import refine_translation
        from onboard.core.similarity import registration_mssim

        self.pairs += 1
        bound = bound if bound is not None else 0.05 * max(cur.shape[:2])
        cands: dict[str, np.ndarray | None] = {"identity": np.eye(3), "truth": truth_h, "telemetry": tel}
        for on, key in (("colour", "tel+dft_colour"), ("gradient", "tel+dft_gradient")):
            cands[key] = None if tel is None else refine_translation(
                prev, cur, tel, bound_px=bound, on=on).prev_from_cur
        for method in ("orb", "sift"):
            h = feature_homography(prev, cur, method)
            cands[method] = h
            cands[f"{method}+dft_gradient"] = None if h is None else refine_translation(
                prev, cur, h, bound_px=bound).prev_from_cur
        if "results" in self.names:
            cands["results"] = result_h
        ident = registration_mssim(prev, cur, np.eye(3))
        for key, h in cands.items():
            if h is None:
                if not (key == "truth" and not self.truth):
                    self.failures[key] += 1
                    self.fallback[key].append(ident if math.isfinite(ident) else 0.0)
                continue
            v = ident if key == "identity" else registration_mssim(prev, cur, h)
            if math.isfinite(v):
                self.rows[key].append(v)
                self.fallback[key].append(v)
            else:
                self.failures[key] += 1
                self.fallback[key].append(ident if math.isfinite(ident) else 0.0)

    def table(self) -> dict:
        mean = {k: (float(np.mean(v)) if v else None) for k, v in self.rows.items()}
        with_fail = {k: (float(np.mean(v)) if v else None) for k, v in self.fallback.items()}
        if not self.truth:
            mean.pop("truth")
            with_fail.pop("truth")
        return {"mean_mssim": mean, "mean_mssim_failures_as_identity": with_fail,
                "failures": self.failures, "pairs": self.pairs}


def _pair_positions(n: int, pairs: int | None) -> list[int]:
    """The positions k of the pairs (k - 1, k) scored among `n` frames: all, or `pairs` of them
    spread evenly."""
    ks = list(range(1, n))
    if pairs is not None and len(ks) > pairs:
        ks = [ks[int(i)] for i in np.linspace(0, len(ks) - 1, pairs)]
    return ks


def registration_table(
    frames, egos, bounds, *, truth: dict[int, np.ndarray] | None = None,
    indices=None, pairs: int | None = None, results: list | None = None,
) -> dict:
    """Mean MSSIM per registration method over consecutive pairs (nan-free means; failures counted).

    `egos[k]` is the telemetry prev_from_cur of frame k (None: no telemetry for that pair),
    `bounds[k]` the refinement bound in pixels.  `results[k]`, when given, is the prev_from_cur a
    results file reports for frame k (refined when the run refined), scored as the row "results".
    """
    acc = _RegistrationRows(truth=truth is not None, results=results is not None)
    for k in _pair_positions(len(frames), pairs):
        truth_h = None if truth is None else _composed_truth(
            truth, k - 1 if indices is None else indices[k - 1], k if indices is None else indices[k])
        acc.add(frames[k - 1], frames[k], egos[k], bounds[k], truth_h,
                None if results is None else results[k])
    return acc.table()


def registration_figures(recording: Path, results_path: Path | None = None, *,
                         pairs: int | None = None, gps_error_m: float = 2.5) -> dict:
    """Table 4.3-style mean MSSIM of the registrations of a recording's consecutive frames.

    The telemetry transform is always the telemetry alone, from a segment-off engine run over the
    recording; the transform a results file (`results_path`, results.jsonl of a replay) reports
    is scored as one more row, "results" (a refining replay reports the refined transform, so it
    stands for telemetry + gradient DFT as flown).  `pairs` subsamples the pairs evenly (None:
    all).  The frames stream through, two at a time: every decoded frame was held (~1.1 MB a
    frame at 752×480), to score pairs a few of which `pairs` kept.
    """
    from onboard.adapters.recording import CorruptFrame, iter_frames, load_recording

    recording = Path(recording)
    rec = load_recording(recording)
    by_frame = None if results_path is None else _results_egos(Path(results_path))
    truth = load_gt_ego(recording) or None
    if pairs is None:
        wanted = None
    else:  # spread over the frames the run will decode (corrupt ones are skipped): counted first
        decoded = sum(1 for f in iter_frames(rec) if not isinstance(f, CorruptFrame))
        wanted = set(_pair_positions(decoded, pairs))
    acc = _RegistrationRows(truth=truth is not None, results=by_frame is not None)
    prev = None
    for position, (index, image, ego, _h, gsd) in enumerate(telemetry_frames(rec)):
        if prev is not None and (wanted is None or position in wanted):
            truth_h = None if truth is None else _composed_truth(truth, prev[0], index)
            acc.add(prev[1], image, ego, None if gsd is None else gps_error_m / gsd, truth_h,
                    None if by_frame is None else by_frame.get(index))
        prev = (index, image)
    out = acc.table()
    out["telemetry_source"] = "engine (segment off)"
    return out


# --------------------------------------------------------------------------------------------
# Issue 3 figure checks: texture regimes (simulated flights over real photos) and real frames

#: Ground sampling distance of the shared photos (metres of ground per photo pixel).  Seneca
#: (both photos, one flight): 3600 px across at 68–73 m AGL ≈ 2.5 cm/px; Caliterra: 4000 px,
#: similar height ≈ 2.5 cm/px; NEON: 10 cm/px (published); Aukerman: the mosaic is downscaled to
#: ~1000 px, taken as 5 cm/px (the project's bundled crop of it uses 5 cm/px).
IMAGERY_M_PER_PX = {
    "odm-seneca-IMG_0474.jpg": 0.025,
    "odm-seneca-IMG_0478.jpg": 0.025,
    "odm-caliterra-IMG_9354.jpg": 0.025,
    "odm-aukerman-mosaic.png": 0.05,
    "neon-yell-528000-4978000-crop2.png": 0.10,
}


def fly_over(imagery: Path, out_dir: Path, *, m_per_px: float | None = None,
             scenario: str = "transit", rig: str = "512x512", seconds: float = 4.0,
             seed: int = 1) -> Path:
    """Generate a synthetic flight over the full-resolution photo at its ground sampling distance."""
    from onboard.sim import SimConfig, generate

    imagery = Path(imagery)
    if not imagery.is_file():
        raise UserError(f"imagery not found: {imagery}")
    gsd = m_per_px if m_per_px is not None else IMAGERY_M_PER_PX.get(imagery.name, 0.05)
    generate(Path(out_dir), SimConfig(scenario=scenario, rig=rig, seconds=seconds, seed=seed,
                                      imagery=imagery, texture_m_per_px=gsd))
    return Path(out_dir)


def texture_figures(imagery: Path, work_dir: Path, *, m_per_px: float | None = None,
                    seconds: float = 4.0, pairs: int | None = 12, segmentation: bool = False,
                    warmup: int = 30) -> dict:
    """Registration MSSIM table (and optionally segmentation F1 vs the classical workflow) of a
    transit flown over `imagery` (issue 3 checks (a) and (b)).

    Returns ``{"imagery", "mean_mssim", "failures", "pairs"}`` plus, with `segmentation`, the
    `baselines.measure_segmentation` dict under ``"segmentation"`` (F1 after `warmup` frames).
    """
    from onboard.baselines import measure_segmentation

    rec = fly_over(imagery, Path(work_dir) / Path(imagery).stem, m_per_px=m_per_px, seconds=seconds)
    out = registration_figures(rec, pairs=pairs)
    out["imagery"] = Path(imagery).name
    if segmentation:
        out["segmentation"] = measure_segmentation(rec, warmup=warmup)
    return out


def real_figures(dataset_dir: Path, *, scale: float = 0.25, max_frames: int | None = None,
                 gps_error_m: float = 2.5, camera_params: Path | None = None) -> dict:
    """Refinement + background model on a real nadir set (issue 3 check (c)).

    Sets with a ``flight.tlog`` get the telemetry ego-motion (offset and mount fitted from the
    images by `realdata.fit_ego_params`, attitude mode) refined within the GPS bound; sets without
    one are refined from the identity within a quarter of the frame.  Reports mean MSSIM of the
    consecutive pairs before and after the refinement, how many refinements were accepted, and the
    mean foreground fraction of the model's masks (after its first 3 frames).
    """
    from onboard.core.background import BackgroundModel
    from onboard.core.geometry import ground_sampling_distance_m, prev_from_cur
    from onboard.core.registration import refine_translation
    from onboard.core.similarity import registration_mssim
    from onboard.realdata import (PoseSource, _with_mount, fit_ego_params, load_dataset,
                                  usable_pairs)

    root = Path(dataset_dir)
    has_tlog = (root / "flight.tlog").is_file()
    ds = load_dataset(root, scale=scale, tlog=has_tlog, camera_params=camera_params)
    images = [np.clip(im, 0, 255).astype(np.uint8) for im in ds.images]
    if max_frames is not None:
        images = images[:max_frames]
    n = len(images)
    pairs = [k for k in usable_pairs(ds) if k < n]
    h_px, w_px = images[0].shape[:2]
    egos: dict[int, np.ndarray] = {}
    bounds: dict[int, float] = {}
    params = None
    if has_tlog:
        poses = PoseSource(ds.events)
        params, _ = fit_ego_params(ds, poses, pairs)
        cam = _with_mount(ds.camera, params.mount_yaw_deg)
        for k in pairs:
            prev, _ = poses.pose(ds.t_us[k - 1], params.offset_s, params.height_source)
            cur, _ = poses.pose(ds.t_us[k], params.offset_s, params.height_source)
            if prev is None or cur is None:
                continue
            egos[k] = prev_from_cur(cam, prev, cur, "attitude")
            bounds[k] = gps_error_m / ground_sampling_distance_m(cam, cur.height_m)
    else:
        for k in pairs:
            egos[k] = np.eye(3)
            bounds[k] = 0.25 * min(h_px, w_px)
    before, after, reasons = [], [], {}
    model = BackgroundModel(h_px, w_px)
    fractions = []
    for k in range(n):
        ego = egos.get(k)
        hold = False
        if ego is not None:
            ref = refine_translation(images[k - 1], images[k], ego, bound_px=bounds[k])
            reasons[ref.reason] = reasons.get(ref.reason, 0) + 1
            b = registration_mssim(images[k - 1], images[k], ego)
            a = registration_mssim(images[k - 1], images[k], ref.prev_from_cur)
            if math.isfinite(a) and math.isfinite(b):
                before.append(b)
                after.append(a)
            ego, hold = ref.prev_from_cur, ref.suspect
        if k > 0 and ego is None:
            model.reset()
        # these sets' frames are 0.5–1 s apart: α from the time that passed (elapsed/τ), as the
        # engine sets it, not per frame at the reference rate
        mask = model.update(images[k], ego, hold=hold, t_us=ds.t_us[k])
        if model.frames_seen > 3:
            fractions.append(float(np.mean(mask > 0)))
    return {
        "dataset": ds.name,
        "frames": n,
        "size": f"{w_px}x{h_px}",
        "ego": "telemetry (attitude)" if has_tlog else "identity",
        "params": None if params is None else {"offset_s": params.offset_s,
                                               "mount_yaw_deg": params.mount_yaw_deg},
        "pairs": len(before),
        "mssim_before": float(np.mean(before)) if before else None,
        "mssim_after": float(np.mean(after)) if after else None,
        "refinement": reasons,
        "foreground_fraction": float(np.mean(fractions)) if fractions else None,
        "foreground_frames": len(fractions),
    }
