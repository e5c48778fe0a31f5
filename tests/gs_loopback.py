"""Test support for the ground-station tests: an onboard side on 127.0.0.1.

:class:`LoopbackOnboard` plays a short ``onboard.sim`` flight through the real
:class:`onboard.core.engine.Engine`, sends each result (and a JPEG preview of the frame) to the
ground station with the real wire codec, and answers MAVLink commands with the real sans-I/O
:class:`onboard.camera_component.CameraComponent` (COMMAND_ACK, CAMERA_TRACKING_IMAGE_STATUS), signed
when a key is given.  Not the full ``onboard.service`` (that needs an autopilot link and the
downlink adapter); the parts the ground station talks to are the real ones.

:class:`StationThread` runs an asyncio loop in a background thread, so synchronous test code (and
Playwright's sync API) can drive it.
"""

from __future__ import annotations

import asyncio
import csv
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import cv2
from pymavlink.dialects.v20 import common as mavlink

from groundstation.commands import signing_timestamp
from onboard.camera_component import CameraComponent
from onboard.core.engine import Engine, EngineConfig
from onboard.core.sync import SyncConfig
from onboard.core.types import Frame, SelectTarget
from onboard.wire import PreviewMessage, StatusMessage, WireEncoder, result_message


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load_gt_boxes(folder: Path, object_id: int = 0) -> dict[int, tuple[float, float, float, float]]:
    out = {}
    with open(folder / "gt" / "boxes.csv") as f:
        for row in csv.DictReader(f):
            if int(row["id"]) == object_id and int(row["visible"]):
                out[int(row["frame"])] = tuple(float(row[k]) for k in ("x", "y", "w", "h"))
    return out


def iou(a, b) -> float:
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


class StationThread:
    """An asyncio loop in a daemon thread; `call(coro)` runs a coroutine there and waits."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def call(self, coro, timeout: float = 20.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def stop(self) -> None:
        async def _cancel_all():
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        try:
            self.call(_cancel_all(), timeout=5)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5)
            self.loop.close()


class _MavlinkResponder(asyncio.DatagramProtocol):
    def __init__(self, owner: "LoopbackOnboard") -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.owner.on_mavlink(data, addr)


class LoopbackOnboard:
    """The onboard side (see module docstring).  Times are this process's monotonic clock in µs."""

    def __init__(self, events: list, camera, *, ground_port: int, key: bytes | None = None,
                 system_id: int = 1, frame_period_s: float = 0.1, preview_quality: int = 60,
                 engine_config: EngineConfig = EngineConfig()) -> None:
        self.events = events
        self.camera = camera
        self.ground = ("127.0.0.1", ground_port)
        self.frame_period_s = frame_period_s
        self.preview_quality = preview_quality
        self.engine = Engine(camera, engine_config)
        self.encoder = WireEncoder()
        self.component = CameraComponent(system_id=system_id, width_px=camera.width_px,
                                         height_px=camera.height_px, start_us=self._now_us())
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=mavlink.MAV_COMP_ID_CAMERA)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 7
            self.mav.signing.timestamp = signing_timestamp(time.time())
        self.commands_in: list = []  # SelectTarget / StopTracking as the engine got them
        self.acks_out: list[tuple[int, int]] = []  # (command, result)
        self.rejected = 0
        self.results: list = []
        self.select_frames: list[int] = []
        self.paused = False  # True: stop sending downlink datagrams (link-loss tests)
        self.hold = False  # True: the flight waits before its next frame (the operator's frozen
        #                    frame); the last result and preview are re-sent so the link stays up
        self.mav_transport = None
        self.mav_port = 0
        self.peer = None
        self._pending: list = []
        self._last_result = None
        self.holding = False  # the flight is waiting in `hold` (last_frame is the frozen frame)
        self.last_frame: int | None = None
        self._executor = ThreadPoolExecutor(max_workers=1)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.done = asyncio.Event()

    @staticmethod
    def _now_us() -> int:
        return time.monotonic_ns() // 1000

    # ------------------------------------------------------------------------------ MAVLink

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self.mav_transport, _ = await loop.create_datagram_endpoint(
            lambda: _MavlinkResponder(self), local_addr=("127.0.0.1", 0))
        self.mav_port = self.mav_transport.get_extra_info("sockname")[1]

    def _send_mav(self, msgs) -> None:
        if self.peer is None or self.mav_transport is None:
            return
        for m in msgs:
            if m.get_type() == "COMMAND_ACK":
                self.acks_out.append((m.command, m.result))
            self.mav_transport.sendto(m.pack(self.mav), self.peer)

    def on_mavlink(self, data: bytes, addr) -> None:
        self.peer = addr
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError:
            self.rejected += 1
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                continue
            out = self.component.receive(msg, self._now_us())
            self._pending.extend(out.commands)
            self._send_mav(out.messages)

    async def _duties(self) -> None:
        while True:
            self._send_mav(self.component.tick(self._now_us()).messages)
            await asyncio.sleep(0.05)

    # ------------------------------------------------------------------------------ flight

    def _send(self, datagrams: list[bytes]) -> None:
        if self.paused:
            return
        for d in datagrams:
            self._udp.sendto(d, self.ground)

    def _process(self, frame: Frame, commands: list):
        for c in commands:
            self.engine.feed(c)
        start = time.perf_counter()
        result = self.engine.process_frame(frame)
        return replace(result, ms=(time.perf_counter() - start) * 1e3, mask=None)

    async def play(self) -> None:
        loop = asyncio.get_running_loop()
        duties = asyncio.create_task(self._duties())
        last_status = 0.0
        try:
            for ev in self.events:
                if not isinstance(ev, Frame):
                    self.engine.feed(ev)
                    continue
                while self.hold:
                    self.holding = True
                    if self._last_result is not None:  # fresh sequence numbers: not duplicates
                        self._send([self.encoder.result(self._last_result)])
                    await asyncio.sleep(0.2)
                self.holding = False
                tick = time.monotonic()
                commands, self._pending = self._pending, []
                for c in commands:
                    self.commands_in.append(c)
                    if isinstance(c, SelectTarget):
                        self.select_frames.append(ev.index)
                result = await loop.run_in_executor(self._executor, self._process, ev, commands)
                self.results.append(result)
                self.component.on_result(result)
                ok, jpeg = cv2.imencode(".jpg", ev.image, [cv2.IMWRITE_JPEG_QUALITY, self.preview_quality])
                latency_ms = (time.monotonic() - tick) * 1e3
                self.last_frame = ev.index
                self._last_result = result_message(result, latency_ms=latency_ms, lat_deg=47.4, lon_deg=8.5)
                self._send([self.encoder.result(self._last_result)])
                self.component.on_preview(ev.index)  # before sending: a command may answer it at once
                self._send(self.encoder.preview(PreviewMessage(ev.index, ev.t_us, jpeg.tobytes())))
                if tick - last_status > 0.5:
                    last_status = tick
                    self._send([self.encoder.status(StatusMessage(
                        t_us=ev.t_us, fps=1.0 / self.frame_period_s, budget_misses=0,
                        dropped_frames=0, log_state="off", log_alarm=False))])
                await asyncio.sleep(max(0.0, self.frame_period_s - (time.monotonic() - tick)))
        finally:
            duties.cancel()
            self.done.set()

    def close(self) -> None:
        if self.mav_transport is not None:
            self.mav_transport.close()
        self._udp.close()
        self._executor.shutdown(wait=False)


def sim_events(folder: Path, *, scenario: str = "hover", seconds: float = 6.0, seed: int = 1):
    """Generate (once per folder) a sim flight and return (events in engine order, camera)."""
    from onboard.adapters.recording import iter_frames, load_recording
    from onboard.replay import merged_events
    from onboard.sim import SimConfig, generate

    if not (folder / "frames.csv").exists():
        generate(folder, SimConfig(scenario=scenario, seconds=seconds, seed=seed))
    rec = load_recording(folder)
    events = list(merged_events(rec.telemetry.events, iter_frames(rec), lookahead_us=SyncConfig().lookahead_us))
    return events, rec.camera


__all__ = ["LoopbackOnboard", "StationThread", "free_udp_port", "iou", "load_gt_boxes", "sim_events"]
