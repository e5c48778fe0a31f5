"""The live rig: the real ``run_service`` against a simulated autopilot (over one of the links in
:mod:`onboard.faults.link`) and a synthetic camera thread, in real time; and how its results are
read (data problems vs. budget skips, frames missing vs. counted)."""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard.core.types import Frame, FrameResult
from onboard.faults.flight import CAMERA, HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG, M_PER_DEG_LAT, HoverFlight


# --------------------------------------------------------------------------------------------
# The live rig: the real run_service, a simulated autopilot and a synthetic camera, in real time


class LiveAutopilot:
    """Sends the HoverFlight's telemetry as MAVLink bytes in real time through `send(bytes)`;
    `paused` (a threading.Event) stops the stream (the transport decides what a pause means)."""

    def __init__(self, flight: HoverFlight, send: Callable[[bytes], None]) -> None:
        self.flight, self.send = flight, send
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.paused = threading.Event()
        self.sent = 0
        self.rx = mavlink.MAVLink(None)  # what the service sent us (heartbeats, acks)
        self.received: list[Any] = []

    def _pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def burst(self, k: int) -> bytes:
        from onboard.adapters.mavlink import companion_now_us

        f = self.flight
        now_us = companion_now_us()
        t_s = (now_us - f.t0_us) / 1e6
        boot_ms = (f.boot0_us + now_us - f.t0_us) // 1000
        out = [self._pack(mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0, 0, 0))]
        if k % 5 == 0:
            lat = HOME_LAT_DEG + f.north_m(t_s) / M_PER_DEG_LAT
            out.append(self._pack(mavlink.MAVLink_global_position_int_message(
                boot_ms, int(round(lat * 1e7)), int(round(HOME_LON_DEG * 1e7)),
                int((HOME_ALT_M + f.height_m) * 1000), int(f.height_m * 1000), int(f.speed_m_s * 100), 0, 0, 0)))
        if k % 50 == 0:
            out.append(self._pack(mavlink.MAVLink_system_time_message(now_us, boot_ms)))
            out.append(self._pack(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)))
        return b"".join(out)

    async def run(self) -> None:
        k = 0
        while True:
            if not self.paused.is_set():
                try:
                    self.send(self.burst(k))
                    self.sent += 1
                except OSError:
                    pass
            k += 1
            await asyncio.sleep(0.02)

    def on_bytes(self, data: bytes) -> None:
        self.received += self.rx.parse_buffer(data) or []


class SyntheticCamera:
    """A camera thread filling the service's slot with HoverFlight frames at `fps`.

    `script(t_s) -> mode`: "ok", "stall" (nothing), "burst" (twice the rate), or "corrupt:<kind>"
    (wrong size, garbage bytes, empty, float pixels)."""

    def __init__(self, slot: Any, flight: HoverFlight, *, seconds: float,
                 script: Callable[[float], str] = lambda t: "ok") -> None:
        self.slot, self.flight, self.seconds, self.script = slot, flight, seconds, script
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="synthetic-camera", daemon=True)
        self.produced: dict[str, int] = {}
        self.index = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _image(self, mode: str, t_s: float) -> np.ndarray:
        h, w = self.flight.camera.height_px, self.flight.camera.width_px
        if mode == "corrupt:size":
            return np.zeros((h // 2, w // 2), np.uint8)
        if mode == "corrupt:garbage":
            return np.random.default_rng(self.index).integers(0, 255, (h, w), dtype=np.uint8)
        if mode == "corrupt:empty":
            return np.zeros((0, 0), np.uint8)
        if mode == "corrupt:float":
            return self.flight.image(t_s).astype(np.float32) / 255.0
        return self.flight.image(t_s)

    def _run(self) -> None:
        from onboard.adapters.mavlink import companion_now_us

        start = time.monotonic()
        period = 1.0 / self.flight.camera.fps
        next_s = start
        try:
            while not self._stop.is_set():
                el = time.monotonic() - start
                if el >= self.seconds:
                    return
                mode = self.script(el)
                self._stop.wait(max(0.0, next_s - time.monotonic()))
                next_s += period / 2 if mode == "burst" else period
                if mode == "stall":
                    continue
                t_us = companion_now_us()
                image = self._image(mode, (t_us - self.flight.t0_us) / 1e6)
                self.slot.put(Frame(self.index, t_us, image))
                self.produced[mode] = self.produced.get(mode, 0) + 1
                self.index += 1
        finally:
            self.slot.close()


@dataclass(slots=True)
class LiveRun:
    summary: Any
    results: list[FrameResult]
    service: Any
    camera: SyntheticCamera | None
    autopilot: LiveAutopilot
    extra: dict = field(default_factory=dict)


class _Collect:
    def __init__(self) -> None:
        self.results: list[FrameResult] = []

    def send(self, result: FrameResult) -> None:
        self.results.append(result)


def _service_config(tmp: Path, connection: str, **mav: Any) -> Any:
    from onboard.config import config_from_dict

    c = CAMERA
    return config_from_dict({
        "mavlink": {"connection": connection, "request_streams": False, "reconnect_s": 0.2, **mav},
        "camera": {"width": c.width_px, "height": c.height_px, "fx": c.fx_px, "fps": c.fps},
        "log": {"dir": str(tmp / "logs"), "state_dir": str(tmp / "state"), "mcap": False},
    }, base_dir=str(tmp))


FIRST_RESULT_WAIT_S = 60.0


def run_live(tmp: Path, link: Any, *, seconds: float, outage: tuple[float, float] | None = None,
             camera_script: Callable[[float], str] = lambda t: "ok", service_log: Any = None,
             mav: dict | None = None, frame_source: Callable[[Any], Any] | None = None,
             during: Callable[[float, Any], None] | None = None,
             engine_factory: Callable[[Any], Any] | None = None) -> LiveRun:
    """Run the real service for `seconds` against `link`'s simulated autopilot and a synthetic camera;
    the link is lost during `outage` = (start_s, end_s). With an outage, both it and `seconds` count
    from the service's first result (at most `FIRST_RESULT_WAIT_S` after the start).

    The kernels are compiled first, as `onboard demo` does: on a fresh checkout numba compiles
    them inside the service's start (~20 s), and a fault run alone there (one test file, or
    `onboard faults` right after an install) spent its seconds compiling and failed, as one live
    test of each of tests/test_engine_errors.py, test_faults_camera.py, test_faults_data.py and
    test_faults_security.py did when run alone with numba's cache empty."""
    from onboard.adapters.mavlink import companion_now_us
    from onboard.service import run_service, warm_up_compute

    cfg = _service_config(tmp, link.connection, **(mav or {}))
    warm_up_compute(cfg.camera.model(), cfg.engine_config())
    collect = _Collect()
    services: list[Any] = []
    cams: list[SyntheticCamera] = []

    async def main() -> LiveRun:
        flight = HoverFlight(t0_us=companion_now_us())
        ap = LiveAutopilot(flight, link.send)
        link.on_bytes = ap.on_bytes
        await link.start()
        stop = asyncio.Event()

        def source(slot: Any) -> Any:
            if frame_source is not None:
                return frame_source(slot)
            cam = SyntheticCamera(slot, flight, seconds=seconds + 30, script=camera_script)
            cams.append(cam)
            return cam

        svc = asyncio.create_task(run_service(cfg, stop=stop, frame_source=source, sinks=(collect,),
                                              service_log=service_log, started=services.append,
                                              engine_factory=engine_factory))
        ap_task = asyncio.create_task(ap.run())
        t0 = time.monotonic()
        # an outage is timed from the service's first result: before it the service is still
        # starting (imports, the first compile: seconds on a loaded machine), and an outage it
        # never saw would test nothing
        clock0 = None if outage else t0
        lost = False
        extra: dict = {}
        try:
            while True:
                now = time.monotonic()
                if clock0 is None and collect.results:
                    clock0 = now
                    extra["first_result_s"] = now - t0
                if svc.done() or (clock0 is None and now - t0 > FIRST_RESULT_WAIT_S):
                    break
                if clock0 is None:
                    await asyncio.sleep(0.02)
                    continue
                if (el := now - clock0) >= seconds:
                    break
                if outage and not lost and outage[0] <= el < outage[1]:
                    lost = True
                    ap.paused.set()
                    await link.lose()
                    extra["lost_at_frame"] = len(collect.results)
                elif outage and lost and el >= outage[1]:
                    lost = False
                    await link.restore()
                    ap.paused.clear()
                    extra["restored_at_frame"] = len(collect.results)
                if during is not None:
                    during(el, services[0] if services else None)
                await asyncio.sleep(0.02)
        finally:
            stop.set()
            ap_task.cancel()
            try:
                summary = await asyncio.wait_for(svc, 30)
            finally:
                await link.close()
        return LiveRun(summary, collect.results, services[0], cams[0] if cams else None, ap, extra)

    return asyncio.run(main())


BUDGET_WORDS = ("(budget)", "dropped (late)")


def degraded_by_data(status: str) -> bool:
    """True when a live frame's status names a data problem (not just what the frame budget skipped
    on a busy CPU, nor frames replaced in the newest-frame slot)."""
    return any(p and not any(w in p for w in BUDGET_WORDS) for p in status.split("; ") if p != "ok")


def frame_accounting(results: list[FrameResult]) -> tuple[int, int]:
    """(frames missing between the first and last result, frames the results say were dropped)."""
    import re

    if not results:
        return 0, 0
    missing = results[-1].frame - results[0].frame + 1 - len(results)
    counted = sum(int(m.group(1)) for r in results[1:]
                  for m in [re.search(r"(\d+) frames? dropped", r.status)] if m)
    return missing, counted
