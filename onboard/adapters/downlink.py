"""Results downlink: UDP datagrams of :mod:`onboard.wire` to the ground station.

Theory of operation
-------------------
The link is lossy and narrow; a stale result is worth nothing.  So the downlink keeps one *slot* per
kind (result, status, preview), not a queue: publishing overwrites what has not been sent yet
("latest wins, never a backlog"; `stats.replaced` counts the overwritten ones).  `run()` — one task
under the service's TaskGroup — wakes when a slot fills and sends result, then status, then preview
(a preview is a burst of ≤ 1200-byte fragments, sent back to back so fragments of two frames never
interleave).

Previews are rate-limited on the frames' own capture times (`preview_fps`, 2–5 fps by default 3):
`wants_preview(t_us)` tells the service whether to make one at all, so it scales and encodes only
those frames.  `make_preview_jpeg` downsizes the frame for the link.

`publish_*` may be called from any thread (the compute worker): the slot is set under a lock and the
sender woken with `loop.call_soon_threadsafe`.

Public API
    make_preview_jpeg(image, *, max_width_px=320, quality=60) -> bytes
    Downlink(remote=(host, port), *, preview_fps=3.0, local=None)
      await .start(); await .run(); .close()
      .publish_result(ResultMessage); .publish_status(StatusMessage)
      .wants_preview(t_us) -> bool; .publish_preview(PreviewMessage)
      .stats -> DownlinkStats
"""

from __future__ import annotations

import asyncio
import secrets
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.wire import PreviewMessage, ResultMessage, StatusMessage, WireEncoder


def make_preview_jpeg(image: np.ndarray, *, max_width_px: int = 320, quality: int = 60) -> bytes:
    """A small JPEG for the operator's view (a 320×204 preview is ~10 kB: ~10 fragments)."""
    h, w = image.shape[:2]
    if w > max_width_px:
        image = cv2.resize(image, (max_width_px, max(1, round(h * max_width_px / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cannot JPEG-encode a preview of shape {image.shape}")
    return buf.tobytes()


@dataclass(slots=True)
class DownlinkStats:
    datagrams: int = 0
    results: int = 0
    statuses: int = 0
    previews: int = 0
    replaced: int = 0  # published but overwritten before it could be sent
    send_errors: int = 0


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, stats: DownlinkStats) -> None:
        self.stats = stats

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable: ground not up yet
        self.stats.send_errors += 1


class Downlink:
    """Latest-wins UDP sender of RESULT, STATUS and PREVIEW datagrams."""

    def __init__(
        self,
        remote: tuple[str, int],
        *,
        preview_fps: float = 3.0,
        local: tuple[str, int] | None = None,
    ) -> None:
        if not (0 < preview_fps <= 30):
            raise ValueError(f"preview_fps must be in (0, 30], got {preview_fps}")
        self.remote = remote
        self.local = local
        self.preview_period_us = int(round(1e6 / preview_fps))
        self.stats = DownlinkStats()
        # a random first number per session: a restarted service's 0, 1, 2 ... were the last
        # session's, which the ground station dropped as duplicates (blind for as many datagrams
        # as the last session sent, up to the 4096 it remembers); from a random start the
        # receiver sees the jump of a restart
        self._encoder = WireEncoder(first_seq=secrets.randbits(32))
        self._lock = threading.Lock()
        self._result: ResultMessage | None = None
        self._status: StatusMessage | None = None
        self._preview: PreviewMessage | None = None
        self._last_preview_us: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._transport: asyncio.DatagramTransport | None = None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._transport, _ = await self._loop.create_datagram_endpoint(
            lambda: _Protocol(self.stats), remote_addr=self.remote, local_addr=self.local
        )

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    # -- producers (any thread) --------------------------------------------------------------
    def publish_result(self, msg: ResultMessage) -> None:
        with self._lock:
            if self._result is not None:
                self.stats.replaced += 1
            self._result = msg
        self._poke()

    def publish_status(self, msg: StatusMessage) -> None:
        with self._lock:
            if self._status is not None:
                self.stats.replaced += 1
            self._status = msg
        self._poke()

    def wants_preview(self, t_us: int) -> bool:
        last = self._last_preview_us
        return last is None or t_us - last >= self.preview_period_us or t_us < last

    def publish_preview(self, msg: PreviewMessage) -> None:
        """Taken only when `wants_preview(msg.t_us)`; otherwise ignored (rate limit)."""
        with self._lock:
            if not self.wants_preview(msg.t_us):
                return
            self._last_preview_us = msg.t_us
            if self._preview is not None:
                self.stats.replaced += 1
            self._preview = msg
        self._poke()

    def _poke(self) -> None:
        loop, wake = self._loop, self._wake
        if loop is None or wake is None:
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            wake.set()
        elif not loop.is_closed():
            loop.call_soon_threadsafe(wake.set)

    # -- sender task ---------------------------------------------------------------------------
    def _take(self) -> tuple[ResultMessage | None, StatusMessage | None, PreviewMessage | None]:
        with self._lock:
            taken = (self._result, self._status, self._preview)
            self._result = self._status = self._preview = None
        return taken

    def send_pending(self) -> int:
        """Send whatever the slots hold now; returns the number of datagrams sent."""
        if self._transport is None:
            raise RuntimeError("Downlink.start() first")
        result, status, preview = self._take()
        grams: list[bytes] = []
        if result is not None:
            grams.append(self._encoder.result(result))
            self.stats.results += 1
        if status is not None:
            grams.append(self._encoder.status(status))
            self.stats.statuses += 1
        if preview is not None:
            try:
                grams.extend(self._encoder.preview(preview))
                self.stats.previews += 1
            except ValueError:
                self.stats.send_errors += 1  # too large for the link: skipped, never blocks results
        for g in grams:
            try:
                self._transport.sendto(g)
            except OSError:
                self.stats.send_errors += 1
        self.stats.datagrams += len(grams)
        return len(grams)

    async def run(self) -> None:
        """Send until cancelled (one task under the service's TaskGroup)."""
        if self._transport is None:
            await self.start()
        assert self._wake is not None
        try:
            while True:
                await self._wake.wait()
                self._wake.clear()
                self.send_pending()
        finally:
            self.close()
