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

An exception from OpenCV (``cv2.error`` out of ``grab()``, ``retrieve()`` or the opening, e.g.
GStreamer's "unsupported format" after a caps renegotiation) is a failed read like a False return:
counted in ``stats.read_failures``, kept in ``stats.last_error``, warned of once per kind (then a
line a minute, :class:`~onboard.adapters.retry_log.RetryWarnings`), and the capture reopened after
`reconnect_s`.  It used to end the capture thread, whose closed slot read as a file's end: the
service stopped with exit 0 mid-flight, which systemd's ``Restart=on-failure`` does not restart.
A file without `loop` is not reopened (it would play again from its first frame): the reader stops
there, and that is not the file's end.  The slot is closed at :meth:`CameraReader.stop`, at a file's
end, and when the thread ends any other way; :attr:`CameraReader.file_ended` tells the file's end
from the others (the service must not take a dead capture thread for a finished camera).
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
    last_error: str = ""      # the last exception from OpenCV, "retrieve() raised cv2.error: ..."


#: A capture that has delivered frames for this long since it opened is back: a read failing
#: after that starts a new run of failures, warned of at once.  One failing sooner (a camera that
#: raises every few frames, reopened each time) is the same run: a line a minute, not one a reopen.
READS_RECOVERED_S = 10.0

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


def _kind(exc: Exception) -> str:
    """An exception's type as a reader of the journal knows it: "cv2.error", not "error"."""
    kind = type(exc)
    return kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"


def _raised(call: str, exc: Exception) -> str:
    """What a capture call raised, on one line ("retrieve() raised cv2.error: ..."): OpenCV's
    messages end in a newline and some span several."""
    text = " ".join(str(exc).split())
    return f"{call}() raised {_kind(exc)}: {text}" if text else f"{call}() raised {_kind(exc)}"


def _release(cap: cv2.VideoCapture | None) -> None:
    """Close a capture that may be broken: its release() raising must not end the reader."""
    if cap is None:
        return
    try:
        cap.release()
    except Exception as exc:
        log.debug("camera release() raised %s: %s", _kind(exc), exc)


class CameraReader:
    """Capture thread feeding a NewestFrameSlot.

    A failed open, a failed read and an exception from OpenCV are retried (the capture reopened
    after `reconnect_s`); the thread ends, closing the slot, only on :meth:`stop`, at the end of
    a file source without `loop`, when OpenCV raises on such a file (reopened, it would play
    again from its start), or on an exception outside the capture calls (a bug).
    :attr:`file_ended` tells the file's end from the others: a slot closed while `file_ended` is
    False and nobody called :meth:`stop` is a failure, not a source that ran out, and the service
    must not stop as if the flight's camera had finished.
    """

    def __init__(self, config: CameraSection, slot: NewestFrameSlot) -> None:
        self.config = config
        self.slot = slot
        self.stats = CameraStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._index = 0
        self._file_ended = False

    @property
    def file_ended(self) -> bool:
        """True once a file source without `loop` played to its end (a read gave no frame) and
        the reader closed the slot for that reason: the one normal end of the source besides
        :meth:`stop`.  False while the reader runs, after :meth:`stop`, and when the thread ended
        any other way: OpenCV raising on a file without `loop` (``stats.last_error`` says what;
        reopening it would play it again from its first frame), or an exception outside the
        capture calls."""
        return self._file_ended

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
        reconnect_s = self.config.reconnect_s
        last_pos_ms = 0.0
        retries = RetryWarnings(log, f"camera {src!r}")
        # reads of an opened capture fail on their own schedule: a camera that opens and then
        # raises on every frame (a GStreamer caps change) would otherwise be said at each reopen,
        # every `reconnect_s`, the opening's warner being reset by every successful open
        read_retries = RetryWarnings(log, f"camera {src!r} frames")
        try:
            while not self._stop.is_set():
                # OpenCV raises (cv2.error) from its calls as well as returning False: GStreamer's
                # "unsupported format" after a caps renegotiation comes out of retrieve().  Raised
                # through this thread it ended it, the slot closing as at a file's end, and the
                # service stopped with exit 0, which systemd's Restart=on-failure does not restart.
                # So every call on the capture is a read that may fail: the capture is closed and
                # opened again after `reconnect_s`, as for a read that returns nothing.
                failure: str | None = None  # what raised, as "grab() raised cv2.error: ..."
                raised: Exception | None = None
                step = "open"
                cap = None
                try:
                    cap = open_capture(src)
                    opened = cap.isOpened()
                except Exception as exc:
                    failure, raised = _raised(step, exc), exc
                    opened = False
                if not opened:
                    _release(cap)
                    if failure is not None:
                        self._read_failed(failure, raised)
                        why = f" ({failure})"
                    else:
                        # a device node comes and goes with its USB cable, so a missing path is
                        # retried too, but named: "did not open" alone sent users to codecs
                        why = " (no such file)" if is_file and not os.path.exists(src) else ""
                    retries.failed(f"camera {src!r} did not open{why}; retrying every "
                                   f"{reconnect_s:g} s")
                    self._stop.wait(reconnect_s)
                    continue
                retries.recovered()
                self.stats.opened += 1
                next_s = opened_s = time.monotonic()
                ended = False
                try:
                    if is_device:
                        step = "set"
                        self._granted(src, request_mode(cap, self.config))
                    # only V4L2's POS_MSEC is a capture clock; a file's or a stream's is its position
                    driver_stamps = _backend(cap) == "V4L2"
                except Exception as exc:
                    failure, raised = _raised(step, exc), exc
                while failure is None and not self._stop.is_set():
                    if is_file and self.config.pace:
                        delay = next_s - time.monotonic()
                        if delay > 0:
                            self._stop.wait(delay)
                        next_s = max(next_s + period_s, time.monotonic() - period_s)
                    try:
                        step = "grab"
                        if not cap.grab():
                            ended = True
                            break
                        t_us = companion_now_us()  # capture time on the companion clock, at grab
                        driver_us = None
                        if driver_stamps:
                            # a driver stamp that does not move forward is a repeated or stale
                            # buffer's: compared with the driver's own last stamp, exactly
                            # (against the frame before's grab stamp, late when the thread was
                            # starved, the frames after would fall back one after the other)
                            step = "get"
                            pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                            if pos_ms > last_pos_ms:
                                driver_us = driver_capture_us(pos_ms, time.monotonic_ns() // 1000, t_us)
                                if driver_us is not None:
                                    last_pos_ms = pos_ms
                        step = "retrieve"
                        ok, image = cap.retrieve()
                    except Exception as exc:
                        failure, raised = _raised(step, exc), exc
                        break
                    if not ok or image is None:
                        ended = True
                        if is_file:  # a live source's is counted below, with its reopening
                            self.stats.read_failures += 1
                        break
                    if driver_us is not None:
                        t_us = driver_us
                        self.stats.driver_stamped += 1
                    else:
                        self.stats.grab_stamped += 1
                    if self.stats.frames == 0:
                        log.info("camera %s: frames stamped %s", src, "by the driver" if driver_us
                                 is not None else "when grab() returns")
                    if time.monotonic() - opened_s >= READS_RECOVERED_S:
                        read_retries.recovered()
                    # outside the try: the slot's failure is not the camera's, reopening would
                    # not mend it, and the thread ends on it (file_ended stays False)
                    self.slot.put(Frame(self._index, t_us, image))
                    self._index += 1
                    self.stats.frames += 1
                _release(cap)
                if failure is not None:
                    self._read_failed(failure, raised)
                    if is_file and not self.config.loop:
                        # reopened, the file would play again from its first frame: the frames
                        # already processed a second time, and a broken frame for ever
                        log.error("camera %r: %s; the file is not read further", src, failure)
                        return
                    read_retries.failed(f"camera {src!r}: {failure}; closed it, reopening every "
                                        f"{reconnect_s:g} s")
                    self._stop.wait(reconnect_s)
                elif ended and is_file and not self.config.loop:
                    self._file_ended = True
                    return
                elif ended and not is_file:
                    self.stats.read_failures += 1
                    read_retries.failed(f"camera {src!r} read failed; reopening every "
                                        f"{reconnect_s:g} s")
                    self._stop.wait(reconnect_s)
        finally:
            self.slot.close()

    def _read_failed(self, failure: str, raised: Exception | None) -> None:
        """Count an exception from OpenCV as a failed read, and keep its text for the status
        (the warning is said once per kind by the caller; the traceback goes to debug)."""
        self.stats.read_failures += 1
        self.stats.last_error = failure
        log.debug("camera %r: %s", self.config.source, failure, exc_info=raised)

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
