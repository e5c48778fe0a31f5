"""The live on-board service: one asyncio process under one TaskGroup, compute in one worker thread.

Theory of operation
-------------------
Tasks (all under one ``asyncio.TaskGroup``; any failure ends them all and is re-raised):

* **link** — :class:`~onboard.adapters.mavlink.MavlinkLink`: reads the autopilot/router, stamps every
  chunk once on the companion clock, hands each message to the camera component (commands) and to the
  telemetry buffer (``event_from_message``), and sends what the component answers.
* **duties** — ticks the sans-I/O :class:`~onboard.camera_component.CameraComponent` every 20 ms:
  HEARTBEAT at 1 Hz and the CAMERA_TRACKING_IMAGE_STATUS stream.  It runs on the event loop, never
  behind compute, so compute cannot starve the heartbeat.
* **camera** — a capture thread (:mod:`onboard.adapters.camera`) fills a newest-frame slot.
* **process** — takes the newest frame captured at ``t``; waits until the companion clock reaches
  ``t + lookahead`` (``SyncConfig.lookahead_us``, 10 ms by default) so the telemetry *around* the
  capture time is in and the attitude is interpolated, not extrapolated (the worker thread, idle
  meanwhile, does the frame's JPEG round trip for the log then, `Service._encode`); takes the telemetry received
  up to ``t + lookahead`` (in arrival order; later packets wait for the next frame — exactly the merge
  offline replay does, ``onboard.replay.merged_events``) and the operator's commands; asks the frame
  budget (:mod:`onboard.core.budget`, allowance ``period − lookahead``) for a WorkPlan; runs
  ``engine.feed(event)`` for each event then ``engine.process_frame(frame, plan)`` in ONE worker
  thread (a single-thread executor: the engine is single-threaded); publishes the result (tracking
  status, downlink, results file, log; the downlink and the log with the latest position fix the
  engine was fed, :class:`VehicleFix`) and, 2–5 times a second, a PREVIEW of the frame the engine saw.  Frames that
  arrived meanwhile were replaced in the slot, never queued; the result's status says how many were
  dropped before it and what the budget skipped (these notes are logged with the frame, so replay
  gives the same status).  Latency is capture (``frame.t_us``, stamped at grab) to result published;
  it includes the lookahead, and is logged with each result.
* **operator's frame** — MAV_CMD_CAMERA_TRACK_RECTANGLE carries no frame index, yet the operator drew
  the box on an older picture.  The camera component stamps each selection with the frame the
  operator most plausibly saw: the last PREVIEW published on the downlink (what our ground station
  shows), else the last result; the engine starts the tracker on that frame and catches up.
* **mavsdk** (optional) — telemetry from MAVSDK instead of the link.
* **stopper** — ends the group when `stop` is set or the camera is exhausted.

Start-up: before the tasks start, only the light parts are loaded and built (config, link, camera
reader, log); the core's settings live apart from its numeric code (``core.settings``) for this.
The link and the duties then say hello at once (HEARTBEAT with MAV_STATE_BOOT) while the worker
loads the engine (filterpy and scipy, numba's kernels: ~2 s of imports on a 2-core VM) and warms
the compute up; then STANDBY, and ACTIVE from the first frame.  Measured on a slow hour of the
2-core VM (`tests/test_service_process.py`, `onboard run` as its own process): the first HEARTBEAT
came 3.2 s after the process started when everything was imported first, 0.65-0.69 s in this
order (with the CLI loading only the verb it runs, `onboard.cli`).

Compute threads: :func:`single_thread_compute` runs OpenCV and the BLAS single-threaded.  OpenCV's
worker threads make the background model's results vary from run to run (a live log would not
replay exactly); OpenBLAS's threads spin against the other work on a 2-core companion and made the DFT
registration's small matrix products ~10× slower (measured: a full frame 122 ms -> 39 ms median).
STATUS (about once a second, from the duties task): fps, budget misses, drops, log state, latency,
what the budget runs now, and the image size (so the ground can scale boxes without
CAMERA_INFORMATION).

Journal (``onboard.service``): a start line (link, camera, downlink, the MCAP file written), every
100 frames the latency and budget, and a stop line with the same figures to one decimal and the
MCAP file again.  No attitude telemetry for ``TELEMETRY_QUIET_S`` (no autopilot at all, a router
that died, streams never started) is a warning, once, then one reminder a minute while it lasts and
an INFO line when it is back: the frames say "stale attitude" in their status, which the journal
would otherwise never show.  A ground address that does not resolve leaves the service running
without the downlink (:mod:`onboard.adapters.downlink` retries); a MAVLink port that another process
holds at start-up ends it with one line and exit status 75, EX_TEMPFAIL
(:class:`~onboard.adapters.mavlink.MavlinkLink`); a bad config exits with 2, which the unit does not
restart.

systemd: ``READY=1`` after the first processed frame and ``WATCHDOG=1`` only after processed frames
(rate-limited to twice per watchdog period), so a camera or engine that stalls gets the unit restarted.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import logging
import math
import os
import socket
import statistics
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

from onboard.adapters.camera import CameraReader, FrameSource, NewestFrameSlot
from onboard.adapters.mavlink import LinkTelemetry, MavlinkLink, MavsdkTelemetry, companion_now_us
from onboard.adapters.retry_log import RetryWarnings
from onboard.camera_component import CameraComponent, CameraIdentity
from onboard.config import ServiceConfig, lookahead_problem
from onboard.core.budget import FrameBudget
from onboard.core.frame_check import frame_problem
from onboard.core.settings import POSITION_SOURCES
from onboard.core.types import AttitudeSample, Command, FrameResult, PositionSample
from onboard.elapsed import Elapsed
from onboard.errors import EXIT_TEMPFAIL, UserError
from onboard.kernel_warm_up import WarmUpChild, WarmUpStopped, warm_up_frames
from onboard.results_jsonl import results_line, results_record

log = logging.getLogger("onboard.service")
TICK_S = 0.02
STATUS_PERIOD_US = 1_000_000
MAVSDK_RETRY_S = 2.0  # after a MAVSDK telemetry failure (no autopilot within its timeout, an error)
INBOX_MAX = 20_000  # link messages waiting for their frame (~20 s of 1 kHz telemetry)
TELEMETRY_QUIET_S = 3.0  # no ATTITUDE for this long: a journal warning (the frames say "stale attitude")
TELEMETRY_REMINDER_S = 60.0  # while it lasts, at most one reminder this often

_THREAD_LIMITS: list[Any] = []


def single_thread_compute() -> None:
    """OpenCV and the BLAS (OpenBLAS/MKL through threadpoolctl) run on the calling thread only.

    Why: OpenCV's parallel loops make the background model's results differ from run to run, so a
    live log would not replay exactly (``onboard replay`` runs the same way); and BLAS worker threads
    busy-wait against the rest of the process on a 2-core companion (the registration's matrix
    products took ~10× longer).  Process-wide and idempotent."""
    import cv2

    cv2.setNumThreads(1)
    if not _THREAD_LIMITS:
        from threadpoolctl import threadpool_limits

        _THREAD_LIMITS.append(threadpool_limits(limits=1, user_api="blas"))


_WARMED: list[bool] = []  # this process has run warm_up_compute to the end once


def warm_up_compute(camera: Any, config: Any, *, child: WarmUpChild | None = None) -> None:
    """Run every piece of per-frame work once on synthetic images, on throwaway objects.

    The first frame of each kind pays for lazy imports, FFT plans, kernel caches and first
    allocations (measured ~100-200 ms against ~40 ms later), which would count as a budget miss and,
    worse, an estimate the budget must unlearn.  Nothing here touches the flight's engine, so the
    results (and an exact replay) do not change.

    `child` (the service's): the first warm-up of the process has that child process compile
    numba's kernels first (`kernel_warm_up`), so that a start that has to compile them leaves the
    compiler's ~145 MB in the child; this process then loads them from the cache.  WarmUpStopped
    when the service stops meanwhile."""
    if child is not None and not _WARMED:
        t0 = time.perf_counter()
        why = child.run(camera, config)
        if why is not None:
            log.warning("the compute warm-up in a child process failed (%s): warming up in the "
                        "service's own process, which keeps the compiler's memory if it compiles", why)
        elif time.perf_counter() - t0 > 5.0:
            log.info("numba's kernels compiled in a child process in %.0f s (a first start of this "
                     "build); loaded from its cache from now on", time.perf_counter() - t0)
    _warm_up_here(camera, config)
    if not _WARMED:
        _WARMED.append(True)


def _warm_up_here(camera: Any, config: Any) -> None:
    import numpy as np

    from onboard.core.background import BackgroundConfig, BackgroundModel
    from onboard.core.background import warm_up as warm_up_background
    from onboard.core.ghosts import foreground_objects
    from onboard.core.registration import refine_translation
    from onboard.core.tracking import TargetTracker, TrackerConfig
    from onboard.core.types import Box

    h, w = camera.height_px, camera.width_px
    a, b = warm_up_frames(camera)
    eye = np.eye(3)
    for _ in range(2):
        refine_translation(a, b, eye, bound_px=20.0)
    background = config.background or BackgroundConfig()
    warm_up_background(background)  # every kernel path a flight can take, not only this one's
    model = BackgroundModel(h, w, background)
    mask = model.update(a, None)
    for img in (b, a):
        mask = model.update(img, eye)
    foreground_objects(model, a, mask, min_area_px=30)  # the blob stage, ghosts too
    tracker = TargetTracker(camera, config.tracker or TrackerConfig())
    tracker.start(a, Box(w / 2 - 10, h / 2 - 10, 20, 16))
    for img in (b, a):
        tracker.step(img, eye, foreground=mask, corrected=True, height_m=10.0)


# --------------------------------------------------------------------------------------------
# Seams


class ResultSink(Protocol):
    """Where results go besides the tracking status, the downlink and `[log] results_jsonl`
    (tests and the fault rig collect them)."""

    def send(self, result: FrameResult) -> None: ...


class ServiceLog(Protocol):
    """The flight log (``onboard.adapters.mcap_log.McapLogger`` when [log] mcap = true, else
    :class:`NullLog`).  Inputs are logged in the worker thread, right before the engine gets them, in
    the order it gets them (the link's inputs — a raw MAVLink packet, or a TelemetryEvent from a
    source without packets, MAVSDK — then commands, then the frame)."""

    def log_frame(self, frame: Any, jpeg: bytes, *, plan: Any = None, notes: tuple[str, ...] = ()) -> None: ...

    def log_mavlink(self, packet: bytes, recv_us: int) -> None: ...

    def log_telemetry(self, event: Any) -> None: ...

    def log_result(self, result: FrameResult, *, latency_ms: float | None = None, lat_deg: float | None = None,
                   lon_deg: float | None = None, alt_m: float | None = None) -> None: ...

    def log_command(self, command: Command, recv_us: int) -> None: ...

    def close(self) -> None: ...


class NullLog:
    def log_frame(self, frame: Any, jpeg: bytes, *, plan: Any = None, notes: tuple[str, ...] = ()) -> None:
        pass

    def log_mavlink(self, packet: bytes, recv_us: int) -> None:
        pass

    def log_telemetry(self, event: Any) -> None:
        pass

    def log_result(self, result: FrameResult, *, latency_ms: float | None = None, lat_deg: float | None = None,
                   lon_deg: float | None = None, alt_m: float | None = None) -> None:
        pass

    def log_command(self, command: Command, recv_us: int) -> None:
        pass

    def close(self) -> None:
        pass


class DownlinkSink:
    """Results to the ground over UDP (onboard.adapters.downlink, latest wins), with latency."""

    def __init__(self, host: str, port: int) -> None:
        from onboard.adapters.downlink import Downlink

        self.downlink = Downlink((host, port))

    def send(self, result: FrameResult, *, latency_ms: float | None = None,
             budget_flags: tuple[str, ...] = (), lat_deg: float | None = None,
             lon_deg: float | None = None) -> None:
        from onboard.wire import result_message

        self.downlink.publish_result(result_message(result, budget_flags=budget_flags, latency_ms=latency_ms,
                                                    lat_deg=lat_deg, lon_deg=lon_deg))

    def wants_preview(self, t_us: int) -> bool:
        return self.downlink.wants_preview(t_us)

    def send_preview(self, index: int, t_us: int, image: Any, *, before_publish: Callable[[], None]) -> None:
        """`before_publish` runs once the JPEG is made, before the ground can possibly see it."""
        from onboard.adapters.downlink import make_preview_jpeg
        from onboard.wire import PreviewMessage

        jpeg = make_preview_jpeg(image)
        before_publish()
        self.downlink.publish_preview(PreviewMessage(frame=index, t_us=t_us, jpeg=jpeg))

    def send_status(self, status: Any) -> None:
        self.downlink.publish_status(status)

    @property
    def state(self) -> str:
        """ "up", or "down: <why>" (e.g. the ground's host name does not resolve yet)."""
        return self.downlink.state

    def close(self) -> None:
        self.downlink.close()


class JsonlSink:
    """`[log] results_jsonl`: results.jsonl lines (`results_line`, with the live `latency_ms`).

    Appended to, never rewritten: systemd restarts the service mid-flight (the watchdog, a crash)
    and each start wiped the lines of the runs before it.  A restart's lines follow on, told apart
    by their frame numbers (from 0 again) and `t_us`.  A line cut short by a power loss is ended
    first, so that it stays one bad line and the next run's first line stays whole.

    A line that cannot be written (the card full, or remounted read-only after I/O errors, which
    a Pi's SD card does) is dropped, counted in `dropped_lines` and said in the journal (once,
    then once a minute), and the flight goes on: this file is a convenience beside the flight
    log, and its write ended the service (and, restarted, every next start at its first line).
    Each line is one unbuffered write, so a failure leaves no half line in a buffer to come out
    later; one cut short is ended before the next line, as after a power loss."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f = path.open("ab", buffering=0)
        # a pipe or /dev/stdout (a consumer reading the lines live) cannot seek: nothing to end
        self._cut = self._f.seekable() and self._f.tell() > 0 and not _ends_with_newline(path)
        self.dropped_lines = 0
        self._run_why: str | None = None  # the first reason of the failures since the last line written
        self._warnings = RetryWarnings(log, f"results file {path}")

    def send(self, result: FrameResult, *, latency_ms: float | None = None) -> None:
        line = (results_line(results_record(result, latency_ms=latency_ms)) + "\n").encode("utf-8")
        data = (b"\n" + line) if self._cut else line
        try:
            written = self._f.write(data) or 0  # None: a non-blocking pipe that is full
            why = None if written == len(data) else "written in part"
        except OSError as exc:
            written, why = 0, str(exc)
        if why is None:
            self._cut = False
            self._run_why = None
            self._warnings.recovered()
            return
        self.dropped_lines += 1
        self._cut = self._cut or written > 0
        # one message for the run of failures, with its first reason: RetryWarnings logs each new
        # message at once, and a card filling up said "written in part", then "No space left"
        self._run_why = self._run_why or why
        self._warnings.failed(f"results file {self.path}: lines not written ({self._run_why}); "
                              "they are dropped and counted, the flight log goes on")

    def close(self) -> None:
        try:
            self._f.close()
        except OSError as exc:  # nothing is buffered: a close error loses nothing more
            log.warning("results file %s: %s", self.path, exc)


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


class VehicleFix:
    """The vehicle's position for the downlink (`lat_deg`, `lon_deg`) and the log's
    /vehicle/location: the latest fix the engine was fed, as the sync chooses its source.

    The engine keeps position only as north/east about its origin; the fixes themselves pass
    through the service on their way to it (`Service._take_inputs`), so they are read there.
    The sync's main rules, for what the ground is shown: `position_source` (auto:
    GLOBAL_POSITION_INT, else GPS_RAW_INT), `min_fix_type`, lat/lon in range and not 0/0 (no
    fix), and a fix received more than `stale_position_us` before the frame's capture time is
    none (the ground shows "unknown", not a position minutes old).  Not all of them: the sync
    also refuses a fix stamped far ahead or an altitude out of range, which are shown here (the
    position of a display, not of the ego-motion)."""

    def __init__(self, sync: Any) -> None:
        self.order = POSITION_SOURCES[sync.position_source]
        self.min_fix_type = int(sync.min_fix_type)
        self.stale_us = int(sync.stale_position_us)
        self._latest: dict[str, PositionSample] = {}

    def feed(self, events: list[Any]) -> None:
        for e in events:
            if isinstance(e, PositionSample) and e.is_fix(self.min_fix_type):
                last = self._latest.get(e.source)
                if last is None or e.recv_us >= last.recv_us:
                    self._latest[e.source] = e

    def at(self, t_us: int) -> tuple[float, float, float | None] | None:
        """(lat_deg, lon_deg, alt_m above mean sea level or None) at capture time `t_us`."""
        for source in self.order:
            fix = self._latest.get(source)
            if fix is not None and t_us - fix.recv_us <= self.stale_us:
                alt = fix.alt_m if math.isfinite(fix.alt_m) else None
                return float(fix.lat_deg), float(fix.lon_deg), alt
        return None


# --------------------------------------------------------------------------------------------
# sd_notify (no dependency: one datagram to $NOTIFY_SOCKET)


def sd_notify(state: str, *, env: dict[str, str] | None = None) -> bool:
    """Send `state` (e.g. "READY=1") to systemd; False when not run by systemd (no NOTIFY_SOCKET)."""
    addr = (env if env is not None else os.environ).get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):  # abstract namespace
        addr = "\0" + addr[1:]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        try:
            s.sendto(state.encode(), addr)
        except OSError as exc:
            log.warning("sd_notify %s failed: %s", state, exc)
            return False
    return True


class Watchdog:
    """READY=1 once, WATCHDOG=1 at most twice per WatchdogSec — called only when a frame was processed."""

    def __init__(self, env: dict[str, str] | None = None) -> None:
        self.env = env if env is not None else dict(os.environ)
        wd_us = int(self.env.get("WATCHDOG_USEC", "0") or 0)
        self.min_gap_us = wd_us // 2 if wd_us > 0 else 1_000_000
        self.ready = False
        self._last_us = 0
        self.pings = 0

    def frame_done(self, now_us: int) -> None:
        if not self.ready:
            self.ready = True
            sd_notify("READY=1\nSTATUS=processing frames", env=self.env)
        # a negative gap: the clock stepped back (NTP, chrony); waiting it out starved systemd
        gap_us = now_us - self._last_us
        if gap_us >= self.min_gap_us or gap_us < 0:
            self._last_us = now_us
            if sd_notify("WATCHDOG=1", env=self.env):
                self.pings += 1


# --------------------------------------------------------------------------------------------
# Summary


@dataclass(frozen=True, slots=True)
class ServiceSummary:
    frames: int
    budget_misses: int
    dropped_frames: int
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    compute_p50_ms: float | None
    background_skipped: int
    commands_accepted: int
    commands_denied: int
    commands_refused_signing: int
    heartbeats_sent: int
    status_sent: int
    telemetry_events: int
    first_heartbeat_s: float | None
    lookahead_ms: float = 0.0
    full_frames: int = 0  # background + registration
    no_refine_frames: int = 0  # background without registration
    tracker_only_frames: int = 0
    thinned_frames: int = 0  # background frames chosen by thinning (every other frame)
    previews_sent: int = 0
    selections_on_past_frames: int = 0  # SelectTarget stamped with the frame the operator saw
    warm_up_ms: float | None = None
    # stopped while the worker was still building the engine / compiling the kernels: the worker
    # was left running (`onboard run` then exits without waiting for it)
    warm_up_abandoned: bool = False
    engine_errors: int = 0  # frames skipped because the engine's work raised (logged, and in their status)
    log_files: tuple[str, ...] = ()  # the MCAP files written (several when the log rotated)
    downlink_state: str = "off"  # "off", "up", "down: <why>"
    telemetry_ignored: int = 0  # telemetry from senders other than the autopilot followed
    results_lines_dropped: int = 0  # [log] results_jsonl lines that could not be written
    link_send_errors: int = 0  # MAVLink datagrams the system refused to send (LinkStats.send_errors)
    mcap: bool = False  # the run had a flight log ([log] mcap, or one given to run_service)
    log_state: str = ""  # the flight log's LogState.state at the stop ("stopped: <why>", ...)
    corrupt_frames: int = 0  # frames not processed: wrong size or pixel format (`frame_problem`)
    # reads of the camera that failed (the camera then reopened: CameraStats.read_failures),
    # warned of in the journal once a minute and counted nowhere else
    camera_read_failures: int = 0


#: frames whose latency and compute time the stop line's percentiles are taken over (the last
#: ones): 100 000 is 55 min at 30 fps, 3 MB each
RUN_STATS_FRAMES = 100_000


def _pct(values: Sequence[float], q: float) -> float | None:
    if not values:
        return None
    if len(values) == 1:
        return values[0]
    return statistics.quantiles(list(values), n=100, method="inclusive")[int(q) - 1]


# --------------------------------------------------------------------------------------------
# The service


class _Stopped(Exception):
    pass


class CameraEnded(UserError):
    """The camera's capture thread ended while the service ran, not at the end of a file: the
    service exits with EX_TEMPFAIL, which the unit (Restart=on-failure) restarts, rather than
    stopping cleanly without its camera."""

    exit_status = EXIT_TEMPFAIL


def log_files(service_log: Any) -> tuple[str, ...]:
    """The files a flight log writes (McapLogger's `state.files`), () for another log."""
    state = getattr(service_log, "state", None)
    return tuple(getattr(state, "files", ()) or ())


def describe_log(files: tuple[str, ...], *, mcap: bool, state: str = "") -> str:
    """The start and stop lines' word on the flight log.  `mcap`: [log] mcap as configured (a
    log stopped before its first file was called "[log] mcap = false"); `state`: the logger's
    (LogState.state), so that a log that stopped is not taken for the whole flight's."""
    if state.startswith("stopped: "):
        why = state[len("stopped: "):]
        if not files:
            return f"log stopped: {why} before its first file"
        return f"log stopped: {why} after {files[-1]}" + (f" ({len(files)} files)" if len(files) > 1 else "")
    if not files:
        return "log on" if mcap else "no MCAP log ([log] mcap = false)"
    more = len(files) - 1
    return f"log {files[0]}" + (f" and {more} more file{'s' if more > 1 else ''}" if more else "")


def log_state(service_log: Any) -> str:
    """The flight log's state ("recording", "closed", "stopped: <why>"), "" for another log."""
    return str(getattr(getattr(service_log, "state", None), "state", "") or "")


class Service:
    def __init__(self, config: ServiceConfig, *, engine_factory: Callable[[Any], Any] | None = None,
                 frame_source: Callable[[NewestFrameSlot], FrameSource] | None = None,
                 sinks: tuple[ResultSink, ...] = (), service_log: ServiceLog | None = None,
                 watchdog: Watchdog | None = None) -> None:
        self.config = config
        self.camera = config.camera.model()
        self.engine_factory = engine_factory or self._default_engine
        self.frame_source_factory = frame_source or (lambda slot: CameraReader(config.camera, slot))
        self.sinks = list(sinks)
        self.log = service_log or NullLog()
        self.watchdog = watchdog or Watchdog()
        self.start_us = companion_now_us()
        cam = config.camera
        # CAMERA_INFORMATION's lens and sensor: as configured, NaN (unknown) for a camera given in
        # pixels (fx > 0 wins, as in CameraSection.model)
        identity = CameraIdentity() if cam.fx > 0 else CameraIdentity(
            focal_length_mm=float(cam.focal_length_mm), sensor_width_mm=float(cam.sensor_width_mm),
            sensor_height_mm=float(cam.sensor_height_mm))
        self.component = CameraComponent(
            system_id=config.mavlink.system_id, component_id=config.mavlink.component_id,
            width_px=self.camera.width_px, height_px=self.camera.height_px, start_us=self.start_us,
            heartbeat_hz=config.mavlink.heartbeat_hz, identity=identity)
        self.component.booting = True  # until _prepare has loaded the engine
        self.telemetry = LinkTelemetry()
        key = config.mavlink.key_bytes(Path(config.base_dir))
        self.link = MavlinkLink(config.mavlink, on_message=self._on_message, key=key,
                                state_dir=config.path(config.log.state_dir))
        b = config.budget
        period_us = int(b.period_ms * 1000) if b.period_ms > 0 else self.camera.frame_period_us
        self.lookahead_us = int(config.engine_config().sync.lookahead_us)
        # checked at load (`config.lookahead_problem`); here too for a config built without
        # a [camera] or [budget] table, which load does not check against the frame period
        if (problem := lookahead_problem(config)) is not None:
            raise UserError(problem)
        self.budget = FrameBudget(period_us, lookahead_us=self.lookahead_us, headroom=b.headroom)
        self._commands: list[tuple[Command, int]] = []
        # link messages in arrival order, each with its raw bytes (for the log) and its telemetry
        # events: a frame takes the prefix received up to its capture time + lookahead
        self._inbox: deque[tuple[int, bytes | None, list[Any]]] = deque()
        self.inbox_dropped = 0
        # before the flight log: one that fails to open left a header-only MCAP behind, a new
        # one at every restart of the unit
        self.results_file = JsonlSink(config.path(config.log.results_jsonl)) if config.log.results_jsonl else None
        self.mcap = service_log is None and config.log.mcap
        if self.mcap:
            from onboard.adapters.mcap_log import McapLogger, engine_record

            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(self.start_us / 1e6))
            # every setting of the core, so that a replay of the log runs the engine the flight
            # ran whatever the replaying software's defaults (`mcap_replay.engine_config_from_log`).
            # never_overwrite: a companion without a real-time clock boots to the same saved time,
            # and a restart can come within the second: the name is then flight-STAMP-2.mcap …
            self.log = McapLogger(config.path(config.log.dir) / f"flight-{stamp}.mcap", camera=self.camera,
                                  config={"mavlink": config.mavlink.connection, "camera": config.camera.source,
                                          **engine_record(config.engine_config()),
                                          # what a budget miss is measured against (the review
                                          # counts them as the service does: compute > period − lookahead)
                                          "frame_budget": {"period_us": period_us,
                                                           "lookahead_us": self.lookahead_us}},
                                  never_overwrite=True,
                                  rotate_bytes=int(config.log.rotate_mb * 1e6) or None,
                                  min_free_bytes=int(config.log.min_free_mb * 1e6),
                                  floor_name=f"[log] min_free_mb = {config.log.min_free_mb:g}")
        elif service_log is not None:
            self.mcap = True
        self.downlink = DownlinkSink(config.downlink.host, config.downlink.port) if config.downlink.enabled else None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="engine")
        self._engine: Any = None
        # the run's figures for the stop line, over its last RUN_STATS_FRAMES frames: a unit up for
        # days at 30 fps kept every frame's two floats (~170 MB a day)
        self.latencies_ms: deque[float] = deque(maxlen=RUN_STATS_FRAMES)
        self.compute_ms: deque[float] = deque(maxlen=RUN_STATS_FRAMES)
        self.frames = 0
        self.background_skipped = 0
        self.telemetry_events = 0
        self.mavsdk_failures = 0  # MAVSDK telemetry connections that failed and were retried
        self.first_heartbeat_s: float | None = None
        self._dropped_seen = 0
        self._engine_errors_logged: set[str] = set()
        self._engine_error_repeats = RetryWarnings(log, "engine")
        # frames the engine cannot take (a source of another size than [camera] width/height):
        # each one's status said so, the journal did not, and the 100-frame line looked healthy
        self.corrupt_frames = 0
        self._corrupt_warnings = RetryWarnings(log, "corrupt frames")
        self.slot: NewestFrameSlot | None = None
        self._source: Any = None  # the frame source `run` started
        self._stop_event = asyncio.Event()  # `run`'s stop
        self.previews_sent = 0
        self.warm_up_ms: float | None = None
        self._preparing = False  # the worker is in _prepare (read by the loop thread on stop)
        self._warm_up_child = WarmUpChild()  # the kernels' compile, in a child (stopped with us)
        self.warm_up_abandoned = False
        self.selections_on_past_frames = 0
        self._recent: deque[tuple[int, float]] = deque(maxlen=256)  # (sent_us, latency_ms)
        self._mode = "starting"
        self._next_status_us = 0
        # the journal's word on the attitude telemetry (see TELEMETRY_QUIET_S)
        self.telemetry_quiet_us = int(TELEMETRY_QUIET_S * 1e6)
        self.telemetry_reminder_us = int(TELEMETRY_REMINDER_S * 1e6)
        # counted by Elapsed, so a clock stepped back does not hold the warning back for the step
        self._attitude_quiet = Elapsed(self.start_us)  # since the last ATTITUDE, or the start
        self._quiet_for_us = 0  # the count at the last look
        self._warned: Elapsed | None = None  # warned: time since the warning or its last reminder
        self._attitudes = 0  # ATTITUDE samples received
        self._attitudes_at_warning = 0
        self.fix = VehicleFix(config.engine_config().sync)

    def _default_engine(self, camera: Any) -> Any:
        from onboard.core.engine import Engine

        return Engine(camera, self.config.engine_config())

    # ------------------------------------------------------------------------------- link side

    def _send(self, messages: list[Any]) -> None:
        for m in messages:
            if self.link.send(m) and m.get_type() == "HEARTBEAT" and self.first_heartbeat_s is None:
                self.first_heartbeat_s = (companion_now_us() - self.start_us) / 1e6

    def _queue_input(self, recv_us: int, raw: bytes | None, events: list[Any]) -> None:
        if raw is None and not events:
            return
        if any(isinstance(e, AttitudeSample) for e in events):
            self._attitude_quiet.restart(recv_us)
            self._attitudes += 1
        if len(self._inbox) >= INBOX_MAX:  # compute has stalled for many seconds: oldest go
            self._inbox.popleft()
            self.inbox_dropped += 1
        self._inbox.append((recv_us, raw, events))

    def _on_message(self, msg: Any, recv_us: int) -> None:
        if self.config.mavlink.source == "pymavlink":
            self.telemetry.on_message(msg, recv_us)
            events = [e for _, e in self.telemetry.drain()]
            raw = bytes(msg.get_msgbuf()) if self.mcap else None  # logged in the worker, in order
            self._queue_input(recv_us, raw, events)
        out = self.component.receive(msg, recv_us)
        self.selections_on_past_frames += sum(
            1 for c in out.commands if getattr(c, "frame_index", None) is not None)
        self._commands.extend((c, recv_us) for c in out.commands)
        self._send(out.messages)
        if self.first_heartbeat_s is None:
            # a new peer: say who we are now rather than at the next 1 Hz tick
            self._send([self.component.heartbeat(companion_now_us())])

    def _other_system_note(self) -> str | None:
        """A frame note while the telemetry followed is another system's than [mavlink] system_id
        (on a router, a second vehicle heard before ours; or system_id set wrong), its autopilot
        or, before any HEARTBEAT, the first sender of telemetry: its poses say nothing of which
        vehicle they are, and the journal said so once only.  Logged with the frame, so a replay
        says it too."""
        sources = self.link.sources
        if (self.config.mavlink.source != "pymavlink" or sources.locked is None
                or sources.locked[0] == sources.system_id):
            return None
        return f"telemetry from system {sources.locked[0]}, not [mavlink] system_id {sources.system_id}"

    def _telemetry_source(self) -> str:
        m = self.config.mavlink
        return f"mavsdk {m.mavsdk_url}" if m.source == "mavsdk" else f"mavlink {m.connection}"

    def _watch_telemetry(self, now_us: int) -> None:
        """A journal warning when no ATTITUDE came for `telemetry_quiet_us` (once, then at most one
        reminder per `telemetry_reminder_us`), and an INFO line when it is back."""
        quiet_us = self._attitude_quiet.at(now_us)
        if self._warned is not None:
            if self._attitudes != self._attitudes_at_warning:
                # the count at the look before: the ATTITUDE that ended the quiet restarted it
                log.info("attitude telemetry on %s is back (none for %.1f s)", self._telemetry_source(),
                         self._quiet_for_us / 1e6)
                self._warned = None
            elif self._warned.at(now_us) >= self.telemetry_reminder_us:
                self._warned.restart(now_us)
                log.warning("still no attitude telemetry on %s (for %.0f s): frames report stale attitude",
                            self._telemetry_source(), quiet_us / 1e6)
        elif quiet_us >= self.telemetry_quiet_us:
            self._warned = Elapsed(now_us)
            self._attitudes_at_warning = self._attitudes
            log.warning("no attitude telemetry on %s for %.1f s%s: frames report stale attitude",
                        self._telemetry_source(), quiet_us / 1e6,
                        " (none since the start)" if not self._attitudes else "")
        self._quiet_for_us = quiet_us

    async def _duties(self) -> None:
        while True:
            now_us = companion_now_us()
            self._watch_telemetry(now_us)
            self._send(self.component.tick(now_us).messages)
            # a due time more than a period ahead: the clock stepped back; send now, not after the step
            if self.downlink is not None and not 0 < self._next_status_us - now_us <= STATUS_PERIOD_US:
                self._next_status_us = now_us + STATUS_PERIOD_US
                self.downlink.send_status(self.status_message(now_us))
            await asyncio.sleep(TICK_S)

    async def _mavsdk(self) -> None:
        """Telemetry through MAVSDK, reconnecting after a failure (no autopilot yet, a dropped
        link, a MAVSDK error) instead of taking the service down: meanwhile the frames report
        stale telemetry, which is the visible status."""
        while True:
            source = MavsdkTelemetry(self.config.mavlink.mavsdk_url)
            try:
                async for recv_us, event in source:
                    self._queue_input(recv_us, None, [event])
            except Exception as exc:  # noqa: BLE001 - any MAVSDK failure: say so and retry
                self.mavsdk_failures += 1
                log.warning("mavsdk telemetry on %s: %s: %s; retrying in %g s",
                            self.config.mavlink.mavsdk_url, type(exc).__name__, exc, MAVSDK_RETRY_S)
            await asyncio.sleep(MAVSDK_RETRY_S)

    def _take_inputs(self, deadline_us: int) -> list[tuple[int, bytes | None, list[Any]]]:
        """Link inputs received up to `deadline_us`, in arrival order: (recv_us, the raw packet or
        None for a source without packets (MAVSDK), its events)."""
        taken: list[tuple[int, bytes | None, list[Any]]] = []
        while self._inbox and self._inbox[0][0] <= deadline_us:
            taken.append(self._inbox.popleft())
        return taken

    def status_message(self, now_us: int) -> Any:
        """The STATUS datagram: rates and counters of the last second, log health, image size."""
        from onboard.wire import StatusMessage

        recent = [lat for t, lat in self._recent if now_us - t <= STATUS_PERIOD_US]
        state = getattr(self.log, "state", None)
        if state is not None:
            log_state, alarm, log_dropped = state.state, state.alarm, state.dropped
        else:
            log_state, alarm, log_dropped = ("recording" if self.mcap else "off"), False, 0
        return StatusMessage(
            t_us=now_us, fps=float(len(recent)), budget_misses=self.budget.stats.misses,
            dropped_frames=0 if self.slot is None else self.slot.dropped, log_state=log_state,
            log_alarm=bool(alarm), log_dropped=int(log_dropped),
            latency_p50_ms=_pct(recent, 50), latency_p99_ms=_pct(recent, 99), budget_mode=self._mode,
            background_skipped=self.background_skipped, width_px=self.camera.width_px,
            height_px=self.camera.height_px)

    # ------------------------------------------------------------------------------- compute side

    def _encode(self, image: Any) -> tuple[Any, bytes] | None:
        """In the worker thread, during the frame's telemetry wait (the engine is idle then): the
        JPEG round trip the log needs (`frame_for_engine_and_log`), which took 2.6 ms of each
        frame's latency after the wait.  None where `_work` should do it (no log, a frame the
        engine cannot take: its check is `_work`'s)."""
        if not self.mcap or frame_problem(image, self.camera) is not None:
            return None
        from onboard.adapters.mcap_log import frame_for_engine_and_log

        return frame_for_engine_and_log(image)

    def _work(self, inputs: list[tuple[int, bytes | None, list[Any]]], commands: list[tuple[Command, int]],
              frame: Any, plan: Any, notes: tuple[str, ...],
              encoded: tuple[Any, bytes] | None = None) -> tuple[FrameResult, int, Any]:
        """In the worker thread: the engine's whole life is on this one thread.  Inputs are logged
        right before the engine gets them, in the same order, so a replay of the log is exact: a
        raw packet as /mavlink/raw (the replay decodes it as the link did), the events of a
        source without packets (MAVSDK) each as /engine/telemetry.  `encoded`: the frame's JPEG
        round trip, done during the wait (`_encode`)."""
        if self._engine is None:
            self._engine = self.engine_factory(self.camera)
        t0 = time.perf_counter_ns()
        for recv_us, packet, events in inputs:
            if packet is not None:
                self.log.log_mavlink(packet, recv_us)
            for e in events:
                if packet is None:
                    self.log.log_telemetry(e)
                self._engine.feed(e)
        for c, recv_us in commands:
            self.log.log_command(c, recv_us)
            self._engine.feed(c)
        why = frame_problem(frame.image, self.camera)
        if why is not None:
            self.corrupt_frames += 1
            self._corrupt_warnings.failed(self._corrupt_message(frame.image, why))
            # a camera can hand over a broken frame (renegotiated caps, a torn read): report it as
            # the engine's degraded result and log it as corrupt rather than let it end the service
            log_corrupt = getattr(self.log, "log_corrupt_frame", None)
            if log_corrupt is not None:
                log_corrupt(frame.index, frame.t_us, why, notes=notes)
            result = self._engine.report_corrupt_frame(frame.index, frame.t_us, why)
            return result, (time.perf_counter_ns() - t0) // 1000, None
        if self.mcap:
            from onboard.adapters.mcap_log import frame_for_engine_and_log

            # the engine sees what the log holds
            image, jpeg = encoded if encoded is not None else frame_for_engine_and_log(frame.image)
            frame = dataclasses.replace(frame, image=image)
            self.log.log_frame(frame, jpeg, plan=plan, notes=notes)
        result = self._engine.process_frame(frame, plan)
        error = getattr(self._engine, "last_error", None)
        if error is not None:
            self._log_engine_error(frame.index, error)
        return result, (time.perf_counter_ns() - t0) // 1000, frame.image

    def _corrupt_message(self, image: Any, why: str) -> str:
        """The journal's line for frames the engine cannot take; the same for every such frame
        (no frame number), so that RetryWarnings says it once, then once a minute."""
        msg = f"camera {self.config.camera.source}: frames not processed: {why}"
        shape = getattr(image, "shape", ())
        w, h = self.camera.width_px, self.camera.height_px
        if len(shape) >= 2 and (shape[1], shape[0]) != (w, h):
            msg += (f" ([camera] width = {w}, height = {h}): set them to the source's "
                    f"{shape[1]}x{shape[0]}, or have the source scale its frames to {w}x{h} (GStreamer: "
                    f"videoscale ! video/x-raw,width={w},height={h})")
        return msg + "; each such frame is counted, and its result says so"

    def _log_engine_error(self, index: int, error: Exception) -> None:
        """The engine skipped a frame whose work raised (its result says so): each kind of error
        once with its traceback, which is what finding the bug needs; repeats once a minute."""
        what = f"{type(error).__name__}: {error}"
        if what not in self._engine_errors_logged and len(self._engine_errors_logged) < 20:
            self._engine_errors_logged.add(what)
            log.error("frame %d skipped: the engine raised (the flight goes on)", index,
                      exc_info=(type(error), error, error.__traceback__))
        else:
            self._engine_error_repeats.failed(f"frames skipped: the engine raised {what[:200]}")

    def _prepare(self) -> None:
        """In the worker, before the first frame: build the engine and warm the compute up."""
        self._preparing = True
        try:
            if self._engine is None:
                self._engine = self.engine_factory(self.camera)
            t0 = time.perf_counter()
            try:
                warm_up_compute(self.camera, self.config.engine_config(), child=self._warm_up_child)
            except WarmUpStopped:
                return  # the service is stopping (`run`'s finally stopped the child)
            except Exception as exc:  # noqa: BLE001 - a failed warm-up only costs a slow first frame
                log.warning("compute warm-up failed (%s: %s); the first frames will be slow",
                            type(exc).__name__, exc)
            self.warm_up_ms = (time.perf_counter() - t0) * 1e3
        finally:
            self._preparing = False

    def _preview(self, index: int, t_us: int, image: Any) -> None:
        """In the worker, after the result went out: the operator's picture of this frame."""
        try:
            # the component learns of the preview before it can reach the ground: a command drawn
            # on it may arrive (on the loop thread) before this thread runs its next line
            self.downlink.send_preview(index, t_us, image,  # type: ignore[union-attr]
                                       before_publish=lambda: self.component.on_preview(index))
        except ValueError as exc:  # an image cv2 cannot encode: no preview, tracking goes on
            log.warning("preview of frame %d: %s", index, exc)
            return
        self.previews_sent += 1

    async def _process(self) -> None:
        from onboard.core.budget import status_with_notes

        loop = asyncio.get_running_loop()
        assert self.slot is not None
        while True:
            frame = await self.slot.get()
            if frame is None:
                if getattr(self._source, "file_ended", True) or self._stop_event.is_set():
                    return  # camera exhausted (a file without loop), or the service stops
                # the capture thread ended some other way: an exit 0 here was a clean stop to
                # systemd (Restart=on-failure), and the flight went on without the service
                last = getattr(getattr(self._source, "stats", None), "last_error", None)
                raise CameraEnded(f"camera {self.config.camera.source}: the capture ended"
                                  + (f" ({last})" if last else "") + "; exiting for a restart")
            dropped = self.slot.dropped - self._dropped_seen  # replaced before this one was taken
            self._dropped_seen = self.slot.dropped
            deadline_us = frame.t_us + self.lookahead_us
            # never more than the lookahead: after the clock stepped back (NTP, chrony, a GPS time
            # source) a frame stamped before the step looks that far ahead, and was waited for
            wait_s = min((deadline_us - companion_now_us()) / 1e6, self.lookahead_us / 1e6)
            encoding = loop.run_in_executor(self._executor, self._encode, frame.image)
            if wait_s > 0:
                await asyncio.sleep(wait_s)  # the telemetry around the capture time is still coming
            try:
                encoded = await encoding
            except Exception:  # noqa: BLE001 - an image cv2 cannot encode: `_work` meets it as before
                encoded = None
            inputs = self._take_inputs(deadline_us)
            events = [e for _, _, evs in inputs for e in evs]
            commands, self._commands = self._commands, []
            self.telemetry_events += len(events)
            decision = self.budget.plan()
            notes = list(decision.notes)
            if dropped:
                notes.append(f"{dropped} frame{'s' if dropped > 1 else ''} dropped (late)")
            if (other := self._other_system_note()) is not None:
                notes.append(other)
            result, compute_us, seen = await loop.run_in_executor(
                self._executor, self._work, inputs, commands, frame, decision.plan, tuple(notes), encoded)
            self.budget.record(decision.plan, compute_us, reason=decision.reason)
            self._mode = decision.reason if decision.reason != "fits" else (
                "full" if decision.plan.refine else "no registration")
            if not decision.plan.segment:
                self.background_skipped += 1
            result = dataclasses.replace(result, ms=compute_us / 1000.0,
                                         status=status_with_notes(result.status, notes))
            self.component.on_result(result)
            self.fix.feed(events)
            fix = self.fix.at(frame.t_us)
            lat_deg, lon_deg, alt_m = (None, None, None) if fix is None else fix
            # the latency is known before any output, so that the results file has it too; the
            # ground's is sent first (the operator waits for it, the files do not)
            sent_us = companion_now_us()
            latency_ms = (sent_us - frame.t_us) / 1000.0
            if self.downlink is not None:
                self.downlink.send(result, latency_ms=latency_ms, budget_flags=tuple(decision.notes),
                                   lat_deg=lat_deg, lon_deg=lon_deg)
            for sink in self.sinks:
                sink.send(result)
            if self.results_file is not None:
                self.results_file.send(result, latency_ms=latency_ms)
            self.log.log_result(result, latency_ms=latency_ms, lat_deg=lat_deg, lon_deg=lon_deg, alt_m=alt_m)
            self.latencies_ms.append(latency_ms)
            self._recent.append((sent_us, latency_ms))
            self.compute_ms.append(compute_us / 1000.0)
            self.frames += 1
            self.watchdog.frame_done(sent_us)
            if seen is not None and self.downlink is not None and self.downlink.wants_preview(frame.t_us):
                await loop.run_in_executor(self._executor, self._preview, frame.index, frame.t_us, seen)
            log.debug("frame %d latency %.1f ms compute %.1f ms status %s",
                      result.frame, latency_ms, compute_us / 1000.0, result.status)
            if self.frames % 100 == 0:
                down = "" if self.downlink is None or self.downlink.state == "up" else \
                    f"; downlink {self.downlink.state}"
                corrupt = f", {self.corrupt_frames} corrupt (not processed)" if self.corrupt_frames else ""
                log.info("%d frames, latency p50 %.1f ms, %d budget misses, %d dropped%s%s",
                         self.frames, _pct(list(itertools.islice(reversed(self.latencies_ms), 100)), 50),
                         self.budget.stats.misses,
                         self.slot.dropped, corrupt, down)

    # ------------------------------------------------------------------------------- running

    async def run(self, stop: asyncio.Event) -> ServiceSummary:
        single_thread_compute()
        loop = asyncio.get_running_loop()
        self.slot = NewestFrameSlot(loop)
        source = self._source = self.frame_source_factory(self.slot)
        self._stop_event = stop
        camera_done = asyncio.Event()

        async def process() -> None:
            try:
                await loop.run_in_executor(self._executor, self._prepare)
                self.component.booting = False
                await self._process()
            finally:
                camera_done.set()

        async def stopper() -> None:
            waits = [asyncio.create_task(stop.wait()), asyncio.create_task(camera_done.wait())]
            try:
                await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for w in waits:
                    w.cancel()
            raise _Stopped

        cfg = self.config
        refused = source_started = False
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(stopper(), name="stopper")
                tg.create_task(process(), name="process")  # the worker loads the engine meanwhile
                tg.create_task(self.link.run(), name="link")
                if cfg.mavlink.transport == "udpin":
                    # a port another process holds ends the start (the link raises
                    # EndpointRefused after a few tries) before the camera runs and the flight log
                    # gets anything; otherwise a bind settles at once (open, or failed and retried
                    # meanwhile: an address this host has not got yet).  A TCP connect or a serial
                    # open may take long: the camera does not wait for them.
                    await self.link.settled.wait()
                source.start()
                source_started = True
                log.info("started: %s, camera %s %dx%d @ %g fps, %s, %s", self._telemetry_source(),
                         cfg.camera.source, self.camera.width_px, self.camera.height_px, self.camera.fps,
                         f"downlink {cfg.downlink.host}:{cfg.downlink.port}" if self.downlink else "no downlink",
                         describe_log(log_files(self.log), mcap=self.mcap, state=log_state(self.log)))
                tg.create_task(self._duties(), name="duties")
                if self.downlink is not None:
                    # its task opens it, and never raises: a ground host that does not resolve
                    # yet leaves the downlink down (said once in the journal) and is retried; a
                    # lookup that hangs holds up nothing else (it was awaited here, before MAVSDK)
                    tg.create_task(self.downlink.downlink.run(), name="downlink")
                if cfg.mavlink.source == "mavsdk":
                    tg.create_task(self._mavsdk(), name="mavsdk")
        except* _Stopped:
            pass
        except* UserError as group:
            # a configuration the service cannot run with, found once running (the MAVLink port
            # another process holds): one line and the error's exit status from the CLI, not a traceback
            refused = True
            raise group.exceptions[0] from None
        finally:
            if source_started:
                await asyncio.to_thread(source.stop)
            # A stop during the first start's compile (17-36 s on the 2-core dev VM, minutes on a
            # small board) does not wait for it: `systemctl stop` would hang that long, and be
            # killed at TimeoutStopSec.  Nothing the worker does there touches the logs or the
            # link; numba writes its cache files whole (renamed into place), so the next start
            # compiles again.
            abandon = self._preparing
            self.warm_up_abandoned = abandon
            self._warm_up_child.stop()  # one still running, or about to start
            self._executor.shutdown(wait=not abandon, cancel_futures=abandon)
            self.log.close()
            if refused:
                self._remove_empty_log()
            if self.downlink is not None:
                self.downlink.close()
            for sink in self.sinks:
                close = getattr(sink, "close", None)
                if close:
                    close()
            if self.results_file is not None:
                self.results_file.close()
        return self.summary()

    def _remove_empty_log(self) -> None:
        """A start refused for its configuration logged nothing: no file of it is left behind
        (systemd restarts the unit, and each start would leave one)."""
        state = getattr(self.log, "state", None)
        if state is None or getattr(state, "inputs", 1) != 0:
            return
        for f in log_files(self.log):
            try:
                Path(f).unlink()
            except OSError:
                pass

    def summary(self) -> ServiceSummary:
        st = self.component.stats
        return ServiceSummary(
            frames=self.frames, budget_misses=self.budget.stats.misses,
            dropped_frames=0 if self.slot is None else self.slot.dropped,
            latency_p50_ms=_pct(self.latencies_ms, 50), latency_p99_ms=_pct(self.latencies_ms, 99),
            compute_p50_ms=_pct(self.compute_ms, 50), background_skipped=self.background_skipped,
            commands_accepted=st.commands_accepted, commands_denied=st.commands_denied,
            commands_refused_signing=self.link.stats.refused, heartbeats_sent=st.heartbeats_sent,
            status_sent=st.status_sent, telemetry_events=self.telemetry_events,
            first_heartbeat_s=self.first_heartbeat_s, lookahead_ms=self.lookahead_us / 1000.0,
            full_frames=self.budget.stats.full, no_refine_frames=self.budget.stats.no_refine,
            tracker_only_frames=self.budget.stats.tracker_only, thinned_frames=self.budget.stats.thinned,
            previews_sent=self.previews_sent, selections_on_past_frames=self.selections_on_past_frames,
            warm_up_ms=self.warm_up_ms, warm_up_abandoned=self.warm_up_abandoned,
            engine_errors=int(getattr(self._engine, "errors", 0)), log_files=log_files(self.log),
            mcap=self.mcap, log_state=log_state(self.log), corrupt_frames=self.corrupt_frames,
            downlink_state="off" if self.downlink is None else self.downlink.state,
            telemetry_ignored=self.link.stats.telemetry_ignored,
            results_lines_dropped=0 if self.results_file is None else self.results_file.dropped_lines,
            link_send_errors=int(getattr(self.link.stats, "send_errors", 0)),
            camera_read_failures=int(getattr(getattr(self._source, "stats", None), "read_failures", 0)))


async def run_service(config: ServiceConfig, *, stop: asyncio.Event,
                      engine_factory: Callable[[Any], Any] | None = None,
                      frame_source: Callable[[NewestFrameSlot], FrameSource] | None = None,
                      sinks: tuple[ResultSink, ...] = (), service_log: ServiceLog | None = None,
                      watchdog: Watchdog | None = None,
                      started: Callable[[Service], None] | None = None) -> ServiceSummary:
    """Run the live service until `stop` is set (or a file camera ends); return its summary.

    `engine_factory(camera)` defaults to the core Engine with the config's engine sections;
    `frame_source(slot)` to the OpenCV CameraReader; `started(service)` is called once everything is
    built (tests and the demo use it to reach counters)."""
    service = Service(config, engine_factory=engine_factory, frame_source=frame_source, sinks=sinks,
                      service_log=service_log, watchdog=watchdog)
    if started is not None:
        started(service)
    return await service.run(stop)
