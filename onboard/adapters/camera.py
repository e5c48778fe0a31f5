"""Camera capture on OpenCV: one thread, stamped at capture, newest-frame slot.

Theory of operation
-------------------
:class:`CameraReader` runs ``cv2.VideoCapture`` in its own thread (capture calls block and hold no
asyncio loop).  Each frame is stamped with the companion clock
(:func:`onboard.adapters.mavlink.companion_now_us`) at its capture: a V4L2 camera's own buffer
timestamp where the driver gives a believable one (`driver_capture_us`), else the instant
``grab()`` returns — then decoded with ``retrieve()``.  Why the driver's: ``grab()`` returns when
the process gets round to dequeuing the buffer, after the frame has waited in the driver's queue
for as long as the capture thread was starved (the GIL, a slow decode, a busy core), and the
attitude is looked up at the stamp — at a 1 rad/s yaw, 10 ms of lateness is 10 mrad of ego-motion
error, ~4 px at the corners of 640×480 (the same fault the simulator's camera had, see
`onboard.sim.live`).  A device source is asked for the configured size and rate when it opens;
what it grants is logged, and a frame of another size is refused by the service with that size
as its status.  Frames go into a
:class:`NewestFrameSlot`: it holds one frame, a new one replaces an unconsumed one (latest wins) and
the replaced ones are counted, so compute never works on a queue of stale frames.

`source`: a device index ("0"), a file path, an RTSP/HTTP URL, or a GStreamer pipeline (any string
containing "!", opened with ``cv2.CAP_GSTREAMER``).  A failed open or read closes the capture, waits
`reconnect_s` and opens it again; a file that ends is reopened only with `loop`, else the reader stops
and the slot is closed.  With `pace`, a file is delivered at the configured fps like a live camera.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import cv2

from onboard.adapters.mavlink import companion_now_us
from onboard.adapters.retry_log import RetryWarnings
from onboard.config import CameraSection
from onboard.core.types import Frame

log = logging.getLogger(__name__)


class FrameSource(Protocol):
    """What the service needs from a camera: start/stop and a slot it fills."""

    slot: "NewestFrameSlot"

    def start(self) -> None: ...

    def stop(self) -> None: ...


class NewestFrameSlot:
    """A one-frame mailbox between a producer thread and the asyncio consumer: latest wins."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._closed = False
        self._event = asyncio.Event()
        self.dropped = 0  # frames replaced before anyone took them
        self.put_count = 0

    def put(self, frame: Frame) -> None:
        """From any thread."""
        with self._lock:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self.put_count += 1
        self._loop.call_soon_threadsafe(self._event.set)

    @property
    def waiting(self) -> bool:
        """A frame is in the slot that the consumer has not taken yet (the next put replaces it)."""
        with self._lock:
            return self._frame is not None

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self._loop.call_soon_threadsafe(self._event.set)

    async def get(self) -> Frame | None:
        """The newest frame (waiting for one), or None once closed and empty."""
        while True:
            with self._lock:
                frame, self._frame = self._frame, None
                closed = self._closed
                if frame is None and not closed:
                    self._event.clear()
            if frame is not None:
                return frame
            if closed:
                return None
            await self._event.wait()


@dataclass(slots=True)
class CameraStats:
    opened: int = 0
    frames: int = 0
    read_failures: int = 0
    driver_stamped: int = 0   # frames stamped with the driver's buffer timestamp
    grab_stamped: int = 0     # frames stamped when grab() returned (no believable driver stamp)
    granted: str = ""         # the mode a device granted, "WxH@fps" ("" for files and streams)


#: A driver timestamp older than this when grab() returns is not believed.  A V4L2 queue holds a
#: few buffers (4 at 30 fps: 133 ms); a stamp a second old is another clock or a stale buffer.
MAX_DRIVER_AGE_US = 1_000_000


def driver_capture_us(pos_msec: float, monotonic_now_us: int, unix_now_us: int, *,
                      max_age_us: int = MAX_DRIVER_AGE_US) -> int | None:
    """Companion time (Unix µs) of a V4L2 buffer timestamp, or None when it is not believable.

    OpenCV's V4L2 backend reports the dequeued buffer's timestamp as ``CAP_PROP_POS_MSEC`` (0
    before the first capture).  Drivers stamp on CLOCK_MONOTONIC (``V4L2_BUF_FLAG_TIMESTAMP_
    MONOTONIC``, uvcvideo and most others) and a few old ones on the wall clock; the stamp is
    believed on whichever clock puts it between now and `max_age_us` ago, and carried onto the
    companion clock by that clock's offset from it now.
    """
    if not math.isfinite(pos_msec) or pos_msec <= 0.0:
        return None
    stamp_us = round(pos_msec * 1000.0)
    age_us = monotonic_now_us - stamp_us
    if 0 <= age_us <= max_age_us:
        return unix_now_us - age_us
    age_us = unix_now_us - stamp_us
    if 0 <= age_us <= max_age_us:
        return stamp_us
    return None


def _is_device(source: str) -> bool:
    """A device index ("0"): a camera to ask for a mode, not a file, stream or pipeline."""
    return source.strip().isdigit()


def open_capture(source: str) -> cv2.VideoCapture:
    if _is_device(source):
        return cv2.VideoCapture(int(source))
    if "!" in source:
        return cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
    return cv2.VideoCapture(source)


def _is_file(source: str) -> bool:
    return not _is_device(source) and "!" not in source and "://" not in source


def request_mode(cap: cv2.VideoCapture, config: CameraSection) -> tuple[int, int, float]:
    """Ask a device for the configured size and frame rate; -> (width, height, fps) it granted.

    Without the request a camera opens in its default mode (often 640×480) whatever the
    configuration says, and every frame would be refused for its size.  The pixel format
    (`fourcc`, when set) goes first: the sizes and rates a camera offers depend on it.
    """
    if config.fourcc:
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*config.fourcc))
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.width)
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height)
    cap.set(cv2.CAP_PROP_FPS, config.fps)
    return (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            float(cap.get(cv2.CAP_PROP_FPS)))


def _backend(cap: cv2.VideoCapture) -> str:
    try:
        return cap.getBackendName()
    except cv2.error:
        return ""


class CameraReader:
    """Capture thread feeding a NewestFrameSlot."""

    def __init__(self, config: CameraSection, slot: NewestFrameSlot) -> None:
        self.config = config
        self.slot = slot
        self.stats = CameraStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._index = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        src = self.config.source
        is_file = _is_file(src)
        is_device = _is_device(src)
        period_s = 1.0 / self.config.fps
        last_pos_ms = 0.0
        retries = RetryWarnings(log, f"camera {src!r}")
        try:
            while not self._stop.is_set():
                cap = open_capture(src)
                if not cap.isOpened():
                    cap.release()
                    # a device node comes and goes with its USB cable, so a missing path is
                    # retried too, but named: "did not open" alone sent users to codecs
                    why = " (no such file)" if is_file and not os.path.exists(src) else ""
                    retries.failed(f"camera {src!r} did not open{why}; retrying every "
                                   f"{self.config.reconnect_s:g} s")
                    self._stop.wait(self.config.reconnect_s)
                    continue
                retries.recovered()
                self.stats.opened += 1
                if is_device:
                    self._granted(src, request_mode(cap, self.config))
                # only V4L2's POS_MSEC is a capture clock; a file's or a stream's is its position
                driver_stamps = _backend(cap) == "V4L2"
                next_s = time.monotonic()
                ended = False
                while not self._stop.is_set():
                    if is_file and self.config.pace:
                        delay = next_s - time.monotonic()
                        if delay > 0:
                            self._stop.wait(delay)
                        next_s = max(next_s + period_s, time.monotonic() - period_s)
                    if not cap.grab():
                        ended = True
                        break
                    t_us = companion_now_us()  # capture time on the companion clock, at grab
                    driver_us = None
                    if driver_stamps:
                        # a driver stamp that does not move forward is a repeated or stale
                        # buffer's: compared with the driver's own last stamp, exactly (against
                        # the frame before's grab stamp, late when the thread was starved, the
                        # frames after would fall back one after the other)
                        pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                        if pos_ms > last_pos_ms:
                            driver_us = driver_capture_us(pos_ms, time.monotonic_ns() // 1000, t_us)
                            if driver_us is not None:
                                last_pos_ms = pos_ms
                    if driver_us is not None:
                        t_us = driver_us
                        self.stats.driver_stamped += 1
                    else:
                        self.stats.grab_stamped += 1
                    if self.stats.frames == 0:
                        log.info("camera %s: frames stamped %s", src, "by the driver" if driver_us
                                 is not None else "when grab() returns")
                    ok, image = cap.retrieve()
                    if not ok or image is None:
                        self.stats.read_failures += 1
                        ended = True
                        break
                    self.slot.put(Frame(self._index, t_us, image))
                    self._index += 1
                    self.stats.frames += 1
                cap.release()
                if ended and is_file and not self.config.loop:
                    return
                if ended and not is_file:
                    self.stats.read_failures += 1
                    log.warning("camera %r read failed; reopening in %.1f s", src, self.config.reconnect_s)
                    self._stop.wait(self.config.reconnect_s)
        finally:
            self.slot.close()

    def _granted(self, src: str, mode: tuple[int, int, float]) -> None:
        width, height, fps = mode
        self.stats.granted = f"{width}x{height}@{fps:g}"
        cfg = self.config
        if (width, height) != (cfg.width, cfg.height):
            log.warning("camera %s gave %dx%d, not the configured %dx%d: its frames will be "
                        "refused for their size; set [camera] width and height to a mode it has "
                        "(v4l2-ctl --list-formats-ext)", src, width, height, cfg.width, cfg.height)
        elif fps > 0 and abs(fps - cfg.fps) > 0.01 * cfg.fps:
            log.warning("camera %s runs at %g fps, not the configured %g: the frame budget "
                        "follows [camera] fps", src, fps, cfg.fps)
        else:
            log.info("camera %s: %s", src, self.stats.granted)
