"""`onboard bench`: per-frame cost of the pipeline's stages, against the budget and the baselines.

Everything is measured on one core (OpenCV and BLAS single-threaded, as the live service runs them)
over generated synthetic flights, so the figures are comparable between machines as ratios: the
frame period (the budget) and, for segmentation, the classical workflow (ORB registration +
full-frame warp + MOG2) run side by side on the same frames, and the memory-traffic floor.  The
segmentation passes alternate with the baseline's `--repeats` times and keep the lowest medians
(a shared or virtualised machine's neighbours only ever add time).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="per-frame time of sync + ego + tracker (+ segmentation)")
    p.add_argument("--seconds", type=float, default=6.0,
                   help=f"length of the synthetic flights (default 6; at least "
                        f"{min_seconds(segment=True):g}, or {min_seconds(segment=False):g} with "
                        f"--no-segment)")
    p.add_argument("--no-segment", action="store_true", help="skip the background-model figures")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed passes of the segmentation figures, alternating with the baseline's; "
                        "the lowest median is kept (default 3)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


#: the rigs each figure flies (tracking; segmentation), and the most seconds a flight may have
TRACKING_RIG = "752x480"
SEGMENTATION_RIGS = ("512x512", "752x480")
MAX_SECONDS = 600.0  # SimConfig's bound
#: frames a flight needs for a figure: the first is not timed (nothing before it to warp from),
#: and a median and a 95th percentile need at least one timed frame
MIN_FRAMES = 2


def min_seconds(*, segment: bool) -> float:
    """The shortest --seconds whose flights all hold MIN_FRAMES frames (to the 1/100 s)."""
    from .sim.config import RIGS

    rigs = (TRACKING_RIG, *SEGMENTATION_RIGS) if segment else (TRACKING_RIG,)
    return max(math.ceil(100.0 * MIN_FRAMES / RIGS[r].fps) / 100.0 for r in rigs)


def check_seconds(seconds: float, *, segment: bool) -> None:
    """UserError unless a `seconds` flight gives every figure frames to time.

    Before, --seconds 0 (or -2) was SimConfig's ValueError as a traceback, and a flight of one
    frame (--seconds 0.1) an IndexError from the percentile of nothing, after the flight was
    generated."""
    from .errors import UserError
    from .sim.config import RIGS, frame_count

    rigs = (TRACKING_RIG, *SEGMENTATION_RIGS) if segment else (TRACKING_RIG,)
    fits = 0.0 < seconds <= MAX_SECONDS and all(  # NaN fails every comparison: refused too
        frame_count(seconds, RIGS[r].fps) >= MIN_FRAMES for r in rigs)
    if not fits:
        slowest = min(RIGS[r].fps for r in rigs)
        raise UserError(
            f"--seconds must be in [{min_seconds(segment=segment):g}, {MAX_SECONDS:g}]"
            f"{'' if segment else ' with --no-segment'} (the figures time the frames after a "
            f"flight's first: {MIN_FRAMES} frames at {slowest:g} fps at least), got {seconds:g}")


def _stage(text: str) -> None:
    """One line on stderr as each stage starts: the whole bench takes minutes, and stdout holds
    only the report (the JSON with --json)."""
    print(f"bench: {text}", file=sys.stderr, flush=True)


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "frames": len(a)}


def bench_tracking(recording: Path) -> dict:
    """sync + ego-motion + tracker per frame, as the engine runs them with segmentation off."""
    from .adapters.recording import iter_frames, load_recording
    from .core.engine import Engine, EngineConfig
    from .core.types import Frame, SelectTarget
    from .evaluate import operator_pick
    from .replay import DEFAULT_LOOKAHEAD_US, merged_events

    rec = load_recording(recording)
    engine = Engine(rec.camera, EngineConfig(segment=False, refine=False))
    pick_frame, pick_box = operator_pick(recording)
    engine.feed(SelectTarget(pick_box, frame_index=pick_frame))
    ms: list[float] = []
    for ev in merged_events(rec.telemetry.events, iter_frames(rec), lookahead_us=DEFAULT_LOOKAHEAD_US):
        start = time.perf_counter()
        engine.feed(ev)
        if isinstance(ev, Frame):
            ms.append((time.perf_counter() - start) * 1e3)
    out = _stats(ms[1:])
    out["budget_ms"] = 1e3 / rec.camera.fps
    out["budget_ratio"] = out["median_ms"] / out["budget_ms"]
    return out


def run(args) -> int:
    from .errors import UserError
    from .service import single_thread_compute
    from .sim import SimConfig, generate

    if args.repeats < 1:
        raise UserError(f"--repeats must be at least 1, got {args.repeats}")
    check_seconds(args.seconds, segment=not args.no_segment)

    single_thread_compute()  # one core: OpenCV and BLAS on this thread, as the live service runs
    report: dict = {}
    with tempfile.TemporaryDirectory(prefix="teletrack-bench-") as tmp:
        rec = Path(tmp) / "flight-752"
        _stage(f"sync + ego + tracker: flying a {args.seconds:g} s hover-yaw at {TRACKING_RIG}, "
               f"then timing it")
        generate(rec, SimConfig(scenario="hover-yaw", rig=TRACKING_RIG, seconds=args.seconds, seed=7))
        report["tracking_752x480"] = bench_tracking(rec)
        if not args.no_segment:
            from .baselines import measure_segmentation

            for rig in SEGMENTATION_RIGS:
                seg_rec = Path(tmp) / f"flight-seg-{rig}"
                _stage(f"segmentation at {rig}: flying a {args.seconds:g} s transit, then "
                       f"{args.repeats} pass{'' if args.repeats == 1 else 'es'} of Method 2 alternating "
                       f"with the classical workflow")
                generate(seg_rec, SimConfig(scenario="transit", rig=rig, seconds=args.seconds, seed=8))
                report[f"segmentation_{rig}"] = measure_segmentation(seg_rec, repeats=args.repeats)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    t = report["tracking_752x480"]
    print(f"sync + ego + tracker @752x480, one core: median {t['median_ms']:.2f} ms, "
          f"p95 {t['p95_ms']:.2f} ms over {t['frames']} frames; budget (one frame period) "
          f"{t['budget_ms']:.1f} ms -> median = {t['budget_ratio']:.2f} x budget")
    for key, seg in report.items():
        if not key.startswith("segmentation_"):
            continue
        if seg["scored_frames"]:
            f1 = (f"F1 {seg['f1']:.2f} vs classical {seg['classical_f1']:.2f} (pooled over pixels "
                  f"{seg['f1_pooled']:.2f} vs {seg['classical_f1_pooled']:.2f})")
        else:  # a short flight: the masks are scored after the model's warm-up only
            f1 = "F1 not scored: no frame after the warm-up (a longer --seconds scores it)"
        print(f"background + warp + refinement @{seg['size']}, one core: median "
              f"{seg['total_median_ms']:.2f} ms (model {seg['background_median_ms']:.2f} ms, "
              f"refinement {seg['refine_median_ms']:.2f} ms); classical ORB workflow "
              f"{seg['classical_orb_median_ms']:.2f} ms -> {seg['ratio_vs_orb']:.2f} x ORB; "
              f"memory floor {seg['floor_ms']:.2f} ms -> {seg['total_median_ms'] / seg['floor_ms']:.1f} x floor; "
              f"then blobs {seg['blobs_median_ms']:.2f} ms; {f1}")
    return 0
