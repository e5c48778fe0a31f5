"""Offline wiring: an external recording (or a flight MCAP) -> the same Engine -> results.

The recording's telemetry and frames are merged on the companion clock exactly as the live service
sees them: a frame captured at ``t_us`` is processed once every telemetry packet received up to
``t_us + SyncConfig.lookahead_us`` has been fed (the live service waits the same lookahead before
it processes a frame, so attitude can be interpolated rather than extrapolated).  Post-flight
(``SyncConfig.smooth``, ``onboard replay --smooth``) the telemetry of the next 2 s is fed first,
and a recording's samples are stamped with the whole log's clock mapping
(``sync.post_flight_clock``).
"""

from __future__ import annotations

import contextlib
import heapq
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np

from .core.engine import Engine, EngineConfig, validate_roi
from .core.sync import SyncConfig, clock_pairs, post_flight_clock
from .core.timebase import TimebaseConfig, live_clock_strays
from .core.types import Box, Frame, FrameResult, SelectTarget
from .errors import UserError, missing_folders, remove_made_folders

DEFAULT_LOOKAHEAD_US = SyncConfig().lookahead_us

#: Post-flight, telemetry is fed this far past each frame before it is processed: the fixes of the
#: next 2 s, nearly all an RTS estimate at 1-10 Hz fixes draws on (within 3 cm of the whole
#: flight's smoother on 0.3 m noisy fixes, tests/test_sync.py).  Not the whole log first: every
#: frame in between would be held in memory (0.75 GB for 2 min of 512² frames at 8 fps).  A
#: companion clock step stops the lookahead (:func:`telemetry_ahead`).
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
    # the frame number (frames.csv's, the log's) the ROI is drawn on; None: the first frame
    roi_frame: int | None = None
    engine: EngineConfig = EngineConfig()
    # the `engine` fields the command line set ("sync.height"): on an MCAP log they win even at
    # today's default (`cli.engine_given`)
    engine_given: frozenset[str] = frozenset()
    # --attitude-rates / --no-attitude-rates for an MCAP log, whose own record (or age) decides
    # otherwise (`mcap_replay.engine_config_from_log`); a recording runs `engine` as it is
    attitude_rates: bool | None = None
    # a recording only: added to frames.csv's t_us, the tlog's clock = the camera's + this
    # (--time-offset-s, realcheck's sign); an MCAP log's frame times are the service's own
    time_offset_us: int = 0
    # a recording only: the MAVLink system whose telemetry poses the frames (None: the vote,
    # `tlog.read_tlog`); an MCAP log's telemetry is what the service fed
    system_id: int | None = None
    # an MCAP log only (--no-budget): every frame gets the full work the config allows, not the
    # logged WorkPlan the live frame budget chose; a recording is never budgeted
    ignore_budget: bool = False


def refuse_options_for(options: object, *, mcap: bool) -> None:
    """UserError for an option that the kind of input cannot honour, so it is not silently
    ignored: a recording has no frame budget to lift (every frame gets the full work already); an
    MCAP log's frame times are the service's own capture times on its telemetry's clock, and its
    telemetry is what the service fed, from the system it took."""
    if not mcap and getattr(options, "ignore_budget", False):
        raise UserError("--no-budget is for an MCAP log: a recording folder's replay has no frame "
                        "budget, every frame already gets the full work")
    if mcap and getattr(options, "time_offset_us", 0):
        raise UserError("--time-offset-s is for a recording folder: an MCAP log's frame times are "
                        "the service's own, already on its telemetry's clock")
    if mcap and getattr(options, "system_id", None) is not None:
        raise UserError("--system-id is for a recording folder's tlog: an MCAP log's telemetry is "
                        "what the service fed, from the system it took")


def parse_roi(text: str) -> Box:
    parts = text.split(",")
    if len(parts) != 4:
        raise UserError(f"--roi expects X,Y,W,H (four numbers), got {text!r}")
    try:
        x, y, w, h = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"--roi expects X,Y,W,H numbers, got {text!r}") from None
    return Box(x, y, w, h)


def merged_events(telemetry: Iterable[object], frames: Iterable[object], *, lookahead_us: int,
                  clock_step_from: Callable[[object], int | None] | None = None,
                  timebase: TimebaseConfig = TimebaseConfig()) -> Iterator[object]:
    """Telemetry (sorted by recv_us) and frames (in capture order) in the order the engine sees them.

    Ties go to telemetry, so a packet received exactly at the deadline is used.  `clock_step_from`
    and `timebase`: see :func:`telemetry_ahead`.
    """

    def keyed_telemetry():
        for i, ev in enumerate(telemetry):
            yield (ev.recv_us, 0, i, ev)

    def keyed_frames():
        for i, fr in enumerate(frames):
            yield (fr.t_us, 1, i, fr)

    # in capture order first (a frame after the telemetry received up to its capture time), then
    # held back by the lookahead
    received = heapq.merge(keyed_telemetry(), keyed_frames())
    for *_, ev in telemetry_ahead(received, lookahead_us,
                                  telemetry_of=lambda entry: entry[3] if entry[1] == 0 else None,
                                  capture_us_of=lambda entry: entry[3].t_us,
                                  clock_step_from=clock_step_from, timebase=timebase):
        yield ev


def telemetry_ahead(entries: Iterable[object], lookahead_us: int, *,
                    telemetry_of: Callable[[object], object | None],
                    capture_us_of: Callable[[object], int | None],
                    clock_step_from: Callable[[object], int | None] | None = None,
                    timebase: TimebaseConfig = TimebaseConfig()) -> Iterator[object]:
    """Inputs in the order they were received (telemetry, frames, commands), with each frame held
    back until the telemetry received up to its capture time + `lookahead_us` has gone by; a
    command keeps its place among the frames, telemetry its own order, and ties go to telemetry.

    `telemetry_of(entry)` is the telemetry event in an entry (None for a frame or a command),
    `capture_us_of(entry)` a frame's capture time (None for a command).

    `clock_step_from` (``TelemetrySync.clock_step_from`` of the engine being fed): post-flight,
    where frames are held for seconds, a companion clock step among the telemetry ahead moves the
    buffered samples onto the new time line, and a frame captured before the step, stamped on the
    old one, would be posed that far away (the frames of the 2 s before a step, at
    ``POST_FLIGHT_LOOKAHEAD_US``).  So before the event that reveals a step, the frames received
    after telemetry from before it (autopilot time, and any from before a reboot) go first;
    those received after telemetry from after it are on the new line and stay held.  The
    generator is lazy: the engine has been fed everything before an event when
    `clock_step_from` is asked about it.  `timebase`: the engine's clock settings, whose
    reboot rule (`TimebaseConfig.is_reboot`) counts the autopilot's reboots here.
    """
    # Autopilot times restart at a reboot, so the telemetry before a held entry is placed by
    # (reboots seen, autopilot time): a step revealed after a reboot is after everything held
    # from before it.  (Comparing autopilot times alone, the frames before a reboot that came
    # within 2 s of a step stayed held, and were posed on the wrong side of it.)
    held: deque[tuple[tuple[int, int] | None, object]] = deque()  # (when the telemetry before it was, entry)
    last: tuple[int, int] | None = None  # (reboots, autopilot time) of the latest telemetry
    for entry in entries:
        event = telemetry_of(entry)
        if event is None:
            held.append((last, entry))
            continue
        step_boot_us = clock_step_from(event) if held and clock_step_from is not None else None
        if step_boot_us is not None:
            step_at = (last[0] if last is not None else 0, step_boot_us)
            while held and (held[0][0] is None or held[0][0] < step_at):
                yield held.popleft()[1]
        while held:
            capture_us = capture_us_of(held[0][1])
            if capture_us is not None and capture_us + lookahead_us >= event.recv_us:  # type: ignore[attr-defined]
                break
            yield held.popleft()[1]
        boot_us = getattr(event, "boot_us", None)
        if boot_us is not None:
            if last is None:
                last = (0, boot_us)
            else:
                last = (last[0] + timebase.is_reboot(last[1], boot_us), boot_us)
        yield entry
    for _, entry in held:
        yield entry


def replay_recording(folder: Path, options: ReplayOptions, *,
                     on_result: Callable[[FrameResult], None] | None = None,
                     progress: bool = False,
                     on_note: Callable[[str], None] | None = None,
                     keep_results: bool = True) -> list[FrameResult]:
    """Run the engine over an external recording (DESIGN.md layout).

    Each result goes to `on_result` (mask included) as it is produced.  `keep_results`: also
    return them all (masks left out); False returns an empty list and holds nothing per frame,
    for a caller that writes each result as it comes (`onboard replay`, :class:`ResultsFile`):
    the list grew by some KB a frame, a GB over an hour's flight.

    `on_note`: told, as a sentence, what the operator should know of the recording as a whole:
    the frame-time offset applied (:func:`time_offset_note`), which MAVLink system the telemetry
    came from when several sent it (`recording.vehicle_system_note`), and without ``smooth``,
    that its telemetry clock mapped as live strays from the whole log's mapping
    (:func:`live_clock_note`), and what a damaged telemetry.tlog lost (`tlog.damage_note`)."""
    from .adapters.recording import (TELEMETRY, CorruptFrame, iter_frames, load_recording,
                                     vehicle_system_note)
    from .adapters.tlog import damage_note

    refuse_options_for(options, mcap=False)
    recording = load_recording(folder, time_offset_us=options.time_offset_us,
                               system_id=options.system_id)
    if on_note is not None:
        # bad CRCs, garbage and a cut tail were counted by the framer and said nowhere: 8 % of
        # the packets gone was "0 degraded" with no word
        note = damage_note(recording.telemetry.stats, TELEMETRY)
        if note is not None:
            on_note(note)
    if on_note is not None and options.time_offset_us:
        on_note(time_offset_note(options.time_offset_us))
    if on_note is not None:
        note = vehicle_system_note(recording.telemetry, asked=options.system_id is not None)
        if note is not None:
            on_note(note)
    if on_note is not None and not options.engine.sync.smooth:
        note = live_clock_note(recording.telemetry.events, options.engine.sync.timebase)
        if note is not None:
            on_note(note)
    camera = recording.camera
    if options.roi is not None:
        why = validate_roi(options.roi, camera)
        if why is not None:
            raise UserError(why)
        first, last = recording.first_frame, recording.first_frame + recording.frame_count - 1
        if options.roi_frame is not None and not first <= options.roi_frame <= last:
            # frames.csv's own numbers: an ffmpeg export numbers from 1, and an index counted
            # from 0 there matched no frame, so the target was never selected and nothing said so
            raise UserError(
                f"--roi-frame {options.roi_frame} is not a frame of the recording: frames.csv "
                f"numbers its {recording.frame_count} frames {first}..{last}"
            )
    # as the live service and the MCAP replay run: OpenCV's worker threads make the background
    # model's results vary from run to run, and on a 2-core machine they contend with the frame
    # reader (measured on a 512² hover: 38 ms per frame with them, 20 ms without)
    from .service import single_thread_compute

    single_thread_compute()
    # Post-flight the clock mapping has the whole log (a ground station's tlog may lag the
    # autopilot by a backlog that drains, which the online estimate cannot tell from clock steps)
    clock = (post_flight_clock(recording.telemetry.events, options.engine.sync)
             if options.engine.sync.smooth else None)
    engine = Engine(camera, options.engine, clock=clock)
    results: list[FrameResult] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(recording.frame_times_us), unit="frame", desc=folder.name)
    try:
        sync_config = options.engine.sync
        events = merged_events(recording.telemetry.events, iter_frames(recording),
                               lookahead_us=feed_lookahead_us(sync_config),
                               clock_step_from=engine.sync.clock_step_from if sync_config.smooth else None,
                               timebase=sync_config.timebase)
        selection = options.roi
        for ev in events:
            if isinstance(ev, (Frame, CorruptFrame)):
                if selection is not None and (options.roi_frame is None
                                              or ev.index >= options.roi_frame):
                    engine.feed(SelectTarget(selection, frame_index=options.roi_frame))
                    selection = None
                start = time.perf_counter()
                if isinstance(ev, CorruptFrame):
                    result = engine.report_corrupt_frame(ev.index, ev.t_us, ev.reason)
                else:
                    result = engine.process_frame(ev)
                result = replace(result, ms=(time.perf_counter() - start) * 1e3)
                if on_result is not None:
                    on_result(result)
                if keep_results:
                    results.append(replace(result, mask=None))  # masks go to disk, not to memory
                if bar is not None:
                    bar.update(1)
            else:
                engine.feed(ev)
    finally:
        if bar is not None:
            bar.close()
    return results


def time_offset_note(offset_us: int) -> str:
    """What a replay with ``--time-offset-s`` says: the offset used, and that the results' t_us
    carry it (they are the frames' times on the telemetry's clock, as live; `onboard eval`
    matches results by frame number, so a shifted t_us scores the same)."""
    return (f"note: frame times are frames.csv's t_us {offset_us / 1e6:+.6f} s "
            f"(--time-offset-s: the tlog's clock = the camera's + the offset); the results' t_us "
            f"are those shifted times, on the tlog's clock")


def live_clock_note(events, config: TimebaseConfig = TimebaseConfig()) -> str | None:
    """A note when the telemetry's clock, mapped as live, strays from the whole log's mapping (a
    ground station's tlog lagging by a backlog): the poses of those frames are off, and
    --smooth maps the clock with the whole log.  None when it does not stray."""
    n, strays, worst_us = live_clock_strays(clock_pairs(events), config)
    if not strays:
        return None
    return (f"note: the telemetry's clock, mapped as live, is {worst_us / 1e6:.2f} s off the whole "
            f"log's mapping at worst ({strays} of {n} samples beyond "
            f"{config.offline_tolerance_us / 1e3:.0f} ms: the ground station received a backlog "
            f"late); --smooth maps it with the whole log")


def write_results(path: Path, results: Iterable[FrameResult]) -> None:
    """results.jsonl, DESIGN.md's schema, as the live service writes it (`results_line`: a
    number that is not finite as null; it raised here, after the whole replay).

    Written to ``PATH.part`` beside it and moved over `path` once whole: a disk that filled
    left a results file cut mid-line (and a traceback), which `onboard eval` then refused or,
    cut at a line's end, scored as a shorter replay.  Now `path` is either the whole new file or
    what it was before, and the failure is a UserError ("cannot write PATH: No space left on
    device").  A target that is not a regular file (/dev/null, /dev/full, a pipe, a process
    substitution's /dev/fd/N, /dev/stdout to one of them) cannot be replaced by a rename: it is
    written directly, with the same UserError.  A symlink to a file: that file is replaced, and
    the link kept.  :class:`ResultsFile` writes the same file a result at a time."""
    sink = ResultsFile(path)
    try:
        for r in results:
            sink.add(r)
    except OSError as exc:  # from `results` itself (a write's own error is a UserError already)
        sink.discard()
        raise UserError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        sink.discard()
        raise
    sink.commit()


class ResultsFile:
    """`onboard replay --out PATH [--masks DIR]`, written as the replay goes: each result's line
    (and its mask) when the result comes, so a replay holds no results in memory (it held them
    all until the end: ~10 KB a frame, +0.9 GB for an hour at 30 fps, and an OOM lost them all).

    The lines go to ``PATH.part`` (flushed line by line) and :meth:`commit` moves it over `path`
    once the replay is done, so `path` is either the whole new file or what it was before: a
    replay that fails or is interrupted (:meth:`discard`, which the ``with`` block calls on an
    exception) leaves the previous file and nothing beside it.  A symlink's file is the one
    replaced (the link stays); a target that is not a regular file (/dev/null, a pipe) is written
    directly.  The file is opened with
    the first result (or at the commit, an empty file), and `make_folders` makes `path`'s
    folders then (taken away again by :meth:`discard`).  A write error is a UserError ("cannot
    write PATH: …"), a mask that cannot be written too (`write_mask`).

    Counts for the summary line: `count`, `degraded` (status not "ok"), `skipped` (frames the
    engine skipped, `frame_was_skipped`) and the first :data:`SKIPPED_SHOWN` of them."""

    SKIPPED_SHOWN = 5

    def __init__(self, path: Path, *, masks: Path | None = None, make_folders: bool = False) -> None:
        self.path = path
        self.masks = masks
        target = Path(path)
        # not a regular file (/dev/null, a pipe, /dev/stdout's terminal): written directly
        self._direct = target.exists() and not target.is_file()
        if not self._direct:
            # a symlink's file is the one replaced, and the link kept: writing through the link
            # as it went left a half file there when the replay stopped midway
            target = Path(os.path.realpath(target))
        self._target = target
        self.part = target if self._direct else target.with_name(target.name + ".part")
        self._make_folders = make_folders
        self._made: list[Path] = []  # folders made for the file, deepest first
        self._fh = None
        self.count = 0
        self.degraded = 0
        self.skipped = 0
        self.skipped_first: list[int] = []

    def __enter__(self) -> "ResultsFile":
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None:
            self.commit()
        else:
            self.discard()

    def _fail(self, exc: OSError) -> UserError:
        return UserError(f"cannot write {self.path}: {exc.strerror or exc}")

    def _open(self) -> None:
        if self._make_folders:
            self._made = missing_folders(self._target)
            self._target.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.part, "w", encoding="utf-8")

    def add(self, result: FrameResult) -> None:
        """Write one result's line (its mask first, with `masks`), and count it."""
        from .core.types import frame_was_skipped
        from .results_jsonl import results_line, results_record

        if self.masks is not None:
            write_mask(self.masks, result)
        line = results_line(results_record(result)) + "\n"
        try:
            if self._fh is None:
                self._open()
            self._fh.write(line)
            self._fh.flush()  # on disk as it comes (a write error shows here, not at the end)
        except OSError as exc:
            raise self._fail(exc) from None
        self.count += 1
        if result.status != "ok":
            self.degraded += 1
        if frame_was_skipped(result.status):
            self.skipped += 1
            if len(self.skipped_first) < self.SKIPPED_SHOWN:
                self.skipped_first.append(result.frame)

    def commit(self) -> None:
        """Close the file and move it over `path` (UserError when it cannot be written whole)."""
        try:
            if self._fh is None:  # no result: an empty file, as write_results([]) wrote
                self._open()
            fh, self._fh = self._fh, None
            fh.close()  # a write error may surface at close
            if not self._direct:
                os.replace(self.part, self._target)
        except OSError as exc:
            self.discard()
            raise self._fail(exc) from None

    def discard(self) -> None:
        """Close and remove the part file (and the folders made for it); `path` is left as it was."""
        if self._fh is not None:
            fh, self._fh = self._fh, None
            with contextlib.suppress(OSError):
                fh.close()
        if not self._direct:
            with contextlib.suppress(OSError):
                self.part.unlink(missing_ok=True)
        remove_made_folders(self._made)  # not empty (the masks went there): left
        self._made = []


def write_mask(folder: Path, result: FrameResult) -> None:
    """The frame's mask as ``folder/{frame:06d}.png`` (DESIGN.md), the folder made with the first
    mask; UserError when it cannot be written.

    Encoded in memory and written by Python, which raises on a full disk: cv2.imwrite never
    checks the fclose that a small PNG's bytes reach the disk in, so on a full disk it returned
    True and left 0-byte masks, "0 degraded", rc 0 (and `onboard eval` later counted them as
    missing)."""
    if result.mask is None:
        return
    path = folder / f"{result.frame:06d}.png"
    ok, png = cv2.imencode(".png", result.mask)
    if not ok:
        raise UserError(f"cannot encode the mask {path} as PNG")
    data = png.tobytes()
    try:
        try:
            path.write_bytes(data)
        except FileNotFoundError:  # the first mask: its folder is made now
            folder.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
    except OSError as exc:
        raise UserError(f"cannot write the mask {path}: {exc.strerror or exc}") from None


def read_results(path: Path) -> list[dict]:
    if path.is_dir():
        raise UserError(f"results file {path} is a folder (results are a .jsonl file)")
    if not path.is_file():
        raise UserError(f"results file {path} does not exist")
    rows = []
    with open(path, "rb") as fh:
        for n, raw in enumerate(fh, 1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError:
                raise UserError(f"{path}:{n}: not text (results are JSON lines, UTF-8)") from None
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise UserError(f"{path}:{n}: not a JSON line ({exc.msg})") from None
            problem = _result_row_problem(row)
            if problem is not None:
                raise UserError(f"{path}:{n}: not a results line (DESIGN.md's schema): {problem}")
            rows.append(row)
    return rows


def _result_row_problem(row: object) -> str | None:
    """What makes `row` no results line, for the fields that the figures read; None if fine.
    Only `frame` is required, so a hand-made file of transforms alone is scored too.

    Numbers must be finite: json.loads takes a bare NaN or Infinity (no writer of ours emits
    them, `results_line` writes null), and a NaN track was scored as a lost track, a NaN
    `prev_from_cur` ended `onboard eval` in a traceback.  `prev_from_cur` must be invertible as
    well: the window figures carry a box forward with its inverse (a matrix of zeros was
    ``LinAlgError: Singular matrix``)."""

    def numbers(v: object, n: int) -> bool:
        return isinstance(v, list) and len(v) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
            for x in v)

    if not isinstance(row, dict):
        return "not a JSON object"
    frame = row.get("frame")
    if not isinstance(frame, int) or isinstance(frame, bool):
        return "'frame' must be the frame's number"
    for key, n in (("prev_from_cur", 9), ("track", 4), ("window", 4)):
        if row.get(key) is not None and not numbers(row[key], n):
            return f"'{key}' must be null or {n} finite numbers"
    h = row.get("prev_from_cur")
    if h is not None and _singular(np.reshape(np.asarray(h, dtype=float), (3, 3))):
        return f"'prev_from_cur' {h} is singular: a homography between two frames has an inverse"
    objects = row.get("objects", [])
    if not isinstance(objects, list) or not all(numbers(o, 4) for o in objects):
        return "'objects' must be a list of [x, y, w, h] boxes of finite numbers"
    if not isinstance(row.get("status", ""), str):
        return "'status' must be a string"
    return None


def _singular(h: np.ndarray) -> bool:
    """True when the 3x3 `h` has no usable inverse.  Judged by its singular values' ratio, not by
    its determinant, so that a homography's arbitrary scale (any multiple maps the same) does
    not decide it; 1e-12 leaves room for translations of many thousand pixels (a condition
    number near 1e8)."""
    s = np.linalg.svd(h, compute_uv=False)
    return not s[-1] > s[0] * 1e-12
