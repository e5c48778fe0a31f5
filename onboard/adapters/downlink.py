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

**The ground's address.**  `[downlink] host` may be a name, and a name may not resolve yet when the
service starts (the vehicle's DNS or its /etc/hosts entry comes up later, a modem is still dialling).
That is no reason to stop: `start()` never raises on it; the downlink is then *down*, `state` says
why ("down: host ... does not resolve: ..."), the journal says so once (and once more when it comes
up), and `run()` tries again every `retry_s` (5 s).  The name is looked up on a daemon thread
(:mod:`onboard.adapters.lookup`), so a lookup that hangs never holds up the service's stop.
Meanwhile the slots keep only the newest of each kind, so what goes out first once the link is
up is current, never a backlog.

Public API
    make_preview_jpeg(image, *, max_width_px=320, quality=60) -> bytes
    Downlink(remote=(host, port), *, preview_fps=3.0, local=None, retry_s=5.0)
      await .start() -> bool (up?); await .run(); .close(); .up; .state
      .publish_result(ResultMessage); .publish_status(StatusMessage)
      .wants_preview(t_us) -> bool; .publish_preview(PreviewMessage)
      .stats -> DownlinkStats
"""

from __future__ import annotations

import asyncio
import logging
import math
import secrets
import socket
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.adapters.lookup import NameLookup
from onboard.adapters.retry_log import RetryWarnings
from onboard.wire import PreviewMessage, ResultMessage, StatusMessage, WireEncoder

log = logging.getLogger(__name__)
RETRY_S = 5.0  # between attempts to resolve/open the ground's address while the downlink is down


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
    connect_failures: int = 0  # attempts to resolve/open the ground's address that failed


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
        retry_s: float = RETRY_S,
    ) -> None:
        if not (0 < preview_fps <= 30):
            raise ValueError(f"preview_fps must be in (0, 30], got {preview_fps}")
        if not retry_s > 0:
            raise ValueError(f"retry_s must be positive, got {retry_s}")
        self.remote = remote
        self.local = local
        self.retry_s = float(retry_s)
        self.state = "starting"  # "up", or "down: <why>"
        # once when it goes down, once when it is back (no reminders: `state` and the ground's
        # own "no data" say it meanwhile)
        self._warnings = RetryWarnings(log, f"downlink to {remote[0]}:{remote[1]}", every_s=math.inf)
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
        self._look_up = NameLookup(socket.SOCK_DGRAM)

    @property
    def up(self) -> bool:
        return self._transport is not None

    async def start(self) -> bool:
        """Open the socket to the ground; False (and `state` says why) when it cannot be opened
        yet, e.g. the host name does not resolve: `run()` then tries again every `retry_s`."""
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
            self._wake = asyncio.Event()
        if self._transport is not None:
            return True
        host, port = self.remote
        try:
            remote = await self._look_up(self.remote)
            local = None if self.local is None else await self._look_up(self.local)
            self._transport, _ = await self._loop.create_datagram_endpoint(
                lambda: _Protocol(self.stats), remote_addr=remote, local_addr=local
            )
        except socket.gaierror as exc:
            why = f"host {host} does not resolve ({exc.strerror or exc})"
        except OSError as exc:  # no route, no such local address: as transient as a name
            why = f"cannot open {host}:{port} ({exc.strerror or exc})"
        else:
            self.state = "up"
            self._warnings.recovered()
            return True
        self.stats.connect_failures += 1
        self.state = f"down: {why}"
        self._warnings.failed(f"downlink to {host}:{port} down: {why}; nothing goes to the ground "
                              f"until it is up (retrying every {self.retry_s:g} s)")
        return False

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
        """Send whatever the slots hold now; returns the number of datagrams sent (0 while the
        downlink is down: the slots keep the newest of each kind)."""
        if self._loop is None:
            raise RuntimeError("Downlink.start() first")
        if self._transport is None:
            return 0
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
        """Send until cancelled (one task under the service's TaskGroup); while the ground's
        address cannot be opened, try again every `retry_s`."""
        try:
            while True:
                if self._transport is None and not await self.start():
                    await asyncio.sleep(self.retry_s)
                    continue
                assert self._wake is not None
                await self._wake.wait()
                self._wake.clear()
                self.send_pending()
        finally:
            self.close()
