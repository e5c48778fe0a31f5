"""Camera capture on OpenCV: one thread, stamped at grab, newest-frame slot.

Theory of operation
-------------------
:class:`CameraReader` runs ``cv2.VideoCapture`` in its own thread (capture calls block and hold no
asyncio loop).  Each frame is stamped with the companion clock
(:func:`onboard.adapters.mavlink.companion_now_us`) right after ``grab()`` returns — the closest the
process gets to the capture instant — then decoded with ``retrieve()``.  Frames go into a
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
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import cv2

from onboard.adapters.mavlink import companion_now_us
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


def open_capture(source: str) -> cv2.VideoCapture:
    if source.strip().isdigit():
        return cv2.VideoCapture(int(source))
    if "!" in source:
        return cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
    return cv2.VideoCapture(source)


def _is_file(source: str) -> bool:
    return not source.strip().isdigit() and "!" not in source and "://" not in source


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
        period_s = 1.0 / self.config.fps
        try:
            while not self._stop.is_set():
                cap = open_capture(src)
                if not cap.isOpened():
                    cap.release()
                    log.warning("camera %r did not open; retrying in %.1f s", src, self.config.reconnect_s)
                    self._stop.wait(self.config.reconnect_s)
                    continue
                self.stats.opened += 1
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
