"""Offline wiring: an external recording (or a flight MCAP) -> the same Engine -> results.

The recording's telemetry and frames are merged on the companion clock exactly as the live service
sees them: a frame captured at ``t_us`` is processed once every telemetry packet received up to
``t_us + SyncConfig.lookahead_us`` has been fed (the live service waits the same lookahead before
it processes a frame, so attitude can be interpolated rather than extrapolated).  Post-flight
(``SyncConfig.smooth``, ``onboard replay --smooth``) the telemetry of the next 2 s is fed first.
"""

from __future__ import annotations

import heapq
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2

from .core.engine import Engine, EngineConfig, validate_roi
from .core.sync import SyncConfig
from .core.types import Box, Frame, FrameResult, SelectTarget
from .errors import UserError

DEFAULT_LOOKAHEAD_US = SyncConfig().lookahead_us

#: Post-flight, telemetry is fed this far past each frame before it is processed: the fixes of the
#: next 2 s, nearly all an RTS estimate at 1-10 Hz fixes draws on (within 3 cm of the whole
#: flight's smoother on 0.3 m noisy fixes, tests/test_sync.py).  Not the whole log first:
#: a companion clock step moves the buffered samples onto the new time line while the frames
#: before it keep the old one, so only the frames of the 2 s before a step are displaced.
POST_FLIGHT_LOOKAHEAD_US = 2_000_000


def feed_lookahead_us(sync: SyncConfig) -> int:
    """How far past a frame's capture time the telemetry is fed before the frame is processed.

    Live, and in a plain replay, ``sync.lookahead_us``.  Post-flight (``sync.smooth``) the smoother
    needs the fixes after each frame as well as before it (fed up to ``t + lookahead`` only, the
    smoothed state at each frame was the filtered one and ``--smooth`` changed nothing), so
    :data:`POST_FLIGHT_LOOKAHEAD_US`.
    """
    return max(POST_FLIGHT_LOOKAHEAD_US, sync.lookahead_us) if sync.smooth else sync.lookahead_us


@dataclass(frozen=True, slots=True)
class ReplayOptions:
    roi: Box | None = None
    roi_frame: int = 0
    engine: EngineConfig = EngineConfig()


def parse_roi(text: str) -> Box:
    parts = text.split(",")
    if len(parts) != 4:
        raise UserError(f"--roi expects X,Y,W,H (four numbers), got {text!r}")
    try:
        x, y, w, h = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"--roi expects X,Y,W,H numbers, got {text!r}") from None
    return Box(x, y, w, h)


def merged_events(telemetry: Iterable[object], frames: Iterable[object], *,
                  lookahead_us: int) -> Iterator[object]:
    """Telemetry (sorted by recv_us) and frames (in capture order) in the order the engine sees them.

    Ties go to telemetry, so a packet received exactly at the deadline is used.
    """

    def keyed_telemetry():
        for i, ev in enumerate(telemetry):
            yield (ev.recv_us, 0, i, ev)

    def keyed_frames():
        for i, fr in enumerate(frames):
            yield (fr.t_us + lookahead_us, 1, i, fr)

    for *_, ev in heapq.merge(keyed_telemetry(), keyed_frames()):
        yield ev


def replay_recording(folder: Path, options: ReplayOptions, *,
                     on_result: Callable[[FrameResult], None] | None = None,
                     progress: bool = False) -> list[FrameResult]:
    """Run the engine over an external recording (DESIGN.md layout)."""
    from .adapters.recording import CorruptFrame, iter_frames, load_recording

    recording = load_recording(folder)
    camera = recording.camera
    if options.roi is not None:
        why = validate_roi(options.roi, camera)
        if why is not None:
            raise UserError(why)
        if not 0 <= options.roi_frame < len(recording.frame_times_us):
            raise UserError(
                f"--roi-frame {options.roi_frame} is outside the recording's "
                f"{len(recording.frame_times_us)} frames"
            )
    # as the live service and the MCAP replay run: OpenCV's worker threads make the background
    # model's results vary from run to run, and on a 2-core machine they contend with the frame
    # reader (measured on a 512² hover: 38 ms per frame with them, 20 ms without)
    from .service import single_thread_compute

    single_thread_compute()
    engine = Engine(camera, options.engine)
    results: list[FrameResult] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(recording.frame_times_us), unit="frame", desc=folder.name)
    try:
        events = merged_events(recording.telemetry.events, iter_frames(recording),
                               lookahead_us=feed_lookahead_us(options.engine.sync))
        for ev in events:
            if isinstance(ev, (Frame, CorruptFrame)):
                if options.roi is not None and ev.index == options.roi_frame:
                    engine.feed(SelectTarget(options.roi, frame_index=ev.index))
                start = time.perf_counter()
                if isinstance(ev, CorruptFrame):
                    result = engine.report_corrupt_frame(ev.index, ev.t_us, ev.reason)
                else:
                    result = engine.process_frame(ev)
                result = replace(result, ms=(time.perf_counter() - start) * 1e3)
                if on_result is not None:
                    on_result(result)
                results.append(replace(result, mask=None))  # masks go to disk, not to memory
                if bar is not None:
                    bar.update(1)
            else:
                engine.feed(ev)
    finally:
        if bar is not None:
            bar.close()
    return results


def write_results(path: Path, results: Iterable[FrameResult]) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        for r in results:
            fh.write(json.dumps(r.to_json_dict(), allow_nan=False) + "\n")


def write_mask(folder: Path, result: FrameResult) -> None:
    if result.mask is not None:
        cv2.imwrite(str(folder / f"{result.frame:06d}.png"), result.mask)


def read_results(path: Path) -> list[dict]:
    if not path.is_file():
        raise UserError(f"results file {path} does not exist")
    rows = []
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise UserError(f"{path}:{n}: not a JSON line ({exc.msg})") from None
    return rows
