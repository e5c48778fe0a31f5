"""Fault injection and abuse: what the service does when telemetry, camera, input or disk go wrong.

Theory of operation
-------------------
Every fault is one function returning a :class:`FaultRow`: the fault tried, what the service did,
what was lost, the figures measured, and whether that matched the goal (nothing lost but the frames
during the outage, every dropped frame or packet counted).  ``run_faults(long=False)`` runs them all;
``onboard faults --report FILE`` writes the Markdown table (docs/faults.md holds one from a real run).

Three rigs, all on this machine and loopback 127.0.0.1 only:

* **flight** (:class:`HoverFlight`) — a simulated autopilot's MAVLink 2 bytes (ATTITUDE,
  GLOBAL_POSITION_INT, SYSTEM_TIME; noise free, so every error is the fault's) and frames of a
  textured ground seen from 12 m by a 160x120 camera flying north at 1 m/s (the true ego-motion is a
  known translation).  Telemetry faults edit the packet list (drop, offset, reorder, duplicate,
  delay, restart boot time, step the companion clock) and the bytes go through the live path
  (``MavlinkStreamDecoder`` → ``event_from_message`` → ``Engine``) in simulated time, so a 10 s
  dropout takes a fraction of a second.
* **live** — the real ``run_service`` with a simulated autopilot over TCP / a pty serial pair /
  UDP and a synthetic camera thread, in real time (outages compressed in the short form, the real
  30 s with ``--long``).
* **abuse** — random and mutated packets through the MAVLink parser path (``MavlinkLink.feed`` →
  camera component + telemetry) and the ground-link ``WireDecoder``; bad ROIs; bad configs; signing;
  secrets in the log; the systemd unit; truncated MCAP; disk full; SIGTERM/SIGKILL of a real
  ``onboard run`` subprocess; and (``--long``) a one-hour accelerated soak.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import os
import random
import statistics
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard.core.types import CameraModel, Frame, FrameResult

# --------------------------------------------------------------------------------------------
# Report rows


@dataclass(frozen=True, slots=True)
class FaultRow:
    """One fault tried: what the service did, what was lost, the figures, and the verdict."""

    group: str
    fault: str
    did: str
    lost: str
    ok: bool
    figures: dict = field(default_factory=dict)


def render_table(rows: Iterable[FaultRow], *, title: str = "Fault injection report") -> str:
    rows = list(rows)
    lines = [f"# {title}", "",
             f"{sum(r.ok for r in rows)} of {len(rows)} faults handled as intended "
             "(goal: nothing lost but the frames during the outage; every drop counted).", "",
             "| group | fault | what the service did | what was lost | ok |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.group} | {r.fault} | {r.did} | {r.lost} | {'yes' if r.ok else '**NO**'} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# The flight rig: a hover-transit with known ego-motion

CAMERA = CameraModel(width_px=160, height_px=120, fx_px=150.0, fy_px=150.0, cx_px=79.5, cy_px=59.5, fps=15.0)
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 41.0, -81.5, 300.0
M_PER_DEG_LAT = 111_050.0  # only used to turn a glitch in metres into degrees (a few % is fine)


def _texture(seed: int = 0, size: int = 1200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = rng.integers(0, 255, (size // 4, size // 4), dtype=np.uint8)
    t = cv2.resize(t, (size, size), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(t, (5, 5), 0)


@dataclass(frozen=True, slots=True)
class Packet:
    """One MAVLink packet as the companion receives it."""

    recv_us: int
    data: bytes
    kind: str  # ATTITUDE, GLOBAL_POSITION_INT, SYSTEM_TIME, HEARTBEAT


class HoverFlight:
    """A camera flying north at `speed_m_s`, 12 m up, yaw 0 (image-up = north): the ground moves
    down the image by speed/GSD px/s, so the true prev_from_cur is a pure translation."""

    def __init__(self, *, t0_us: int = 1_760_000_000_000_000, boot0_us: int = 600_000_000,
                 speed_m_s: float = 1.0, height_m: float = 12.0, camera: CameraModel = CAMERA,
                 seed: int = 0) -> None:
        self.t0_us, self.boot0_us = t0_us, boot0_us
        self.speed_m_s, self.height_m, self.camera = speed_m_s, height_m, camera
        self.gsd_m = height_m / camera.fx_px
        self.texture = _texture(seed)
        self.rng = np.random.default_rng(seed + 1)

    def north_m(self, t_s: float) -> float:
        return self.speed_m_s * t_s

    def true_shift_px(self, t_prev_s: float, t_cur_s: float) -> tuple[float, float]:
        """(dx, dy): prev pixel = cur pixel + (dx, dy)."""
        return 0.0, -(self.north_m(t_cur_s) - self.north_m(t_prev_s)) / self.gsd_m

    def image(self, t_s: float, noise: float = 2.0) -> np.ndarray:
        h, w = self.camera.height_px, self.camera.width_px
        c = self.texture.shape[0] / 2
        centre = (c, c - self.north_m(t_s) / self.gsd_m)
        img = cv2.getRectSubPix(self.texture, (w, h), centre)
        if noise:
            img = np.clip(img + self.rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
        return img

    def packets(self, seconds: float, *, start_s: float = -1.0, mav: Any = None) -> list[Packet]:
        """Telemetry from `start_s` to `seconds`: ATTITUDE 50 Hz, GLOBAL_POSITION_INT 10 Hz,
        SYSTEM_TIME 1 Hz, HEARTBEAT 1 Hz; received 3 ms after their sample."""
        mav = mav or mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        out: list[Packet] = []

        def pack(msg: Any) -> bytes:
            buf = bytes(msg.pack(mav))
            mav.seq = (mav.seq + 1) % 256
            return buf

        n_att = int((seconds - start_s) * 50)
        for k in range(n_att + 1):
            t_s = start_s + k / 50
            boot_ms = (self.boot0_us + int(t_s * 1e6)) // 1000
            recv = self.t0_us + int(t_s * 1e6) + 3000
            out.append(Packet(recv, pack(mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0, 0, 0)),
                              "ATTITUDE"))
            if k % 5 == 0:
                lat = HOME_LAT_DEG + self.north_m(t_s) / M_PER_DEG_LAT
                out.append(Packet(recv + 200, pack(mavlink.MAVLink_global_position_int_message(
                    boot_ms, int(round(lat * 1e7)), int(round(HOME_LON_DEG * 1e7)),
                    int((HOME_ALT_M + self.height_m) * 1000), int(self.height_m * 1000),
                    int(self.speed_m_s * 100), 0, 0, 0)), "GLOBAL_POSITION_INT"))
            if k % 50 == 0:
                out.append(Packet(recv + 400, pack(mavlink.MAVLink_system_time_message(
                    (self.t0_us + int(t_s * 1e6)), boot_ms)), "SYSTEM_TIME"))
                out.append(Packet(recv + 500, pack(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)), "HEARTBEAT"))
        return out

    def frame_times_s(self, seconds: float) -> list[float]:
        return [k / self.camera.fps for k in range(int(seconds * self.camera.fps))]


def retime(mav: Any, packet: Packet, *, boot_shift_us: int = 0, lat_shift_deg: float = 0.0,
           recv_shift_us: int = 0) -> Packet:
    """The same message with its autopilot time / latitude moved (re-packed, so CRCs are right)."""
    msg = mav.decode(bytearray(packet.data))
    if boot_shift_us and hasattr(msg, "time_boot_ms"):
        msg.time_boot_ms = max(0, msg.time_boot_ms + boot_shift_us // 1000)
    if lat_shift_deg and packet.kind == "GLOBAL_POSITION_INT":
        msg.lat = int(round(msg.lat + lat_shift_deg * 1e7))
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    enc.seq = msg.get_seq()
    return Packet(packet.recv_us + recv_shift_us, bytes(msg.pack(enc)), packet.kind)


@dataclass(frozen=True, slots=True)
class FlightRun:
    results: list[FrameResult]
    frame_times_s: list[float]
    ego_error_px: list[float | None]  # per frame: |engine shift - true shift|, None without ego-motion
    decoder_errors: int
    clock_resets: int


def fly(flight: HoverFlight, packets: list[Packet], seconds: float, *,
        frame_shift_us: Callable[[float], int] = lambda t: 0, lag_us: int = 20_000,
        corrupt: set[int] = frozenset(), engine_config: Any = None) -> FlightRun:
    """Feed `packets` (in list order = arrival order) and frames through the live decode path and
    the Engine, in simulated time: before each frame, every packet that arrived by capture + `lag_us`."""
    from onboard.adapters.mavlink_decode import MavlinkStreamDecoder, event_from_message
    from onboard.core.engine import Engine, EngineConfig

    engine = Engine(flight.camera, engine_config or EngineConfig())
    decoder = MavlinkStreamDecoder(mavlink)
    times = flight.frame_times_s(seconds)
    results, errors = [], []
    i = 0
    prev_t: float | None = None
    for k, t_s in enumerate(times):
        t_us = flight.t0_us + int(t_s * 1e6) + frame_shift_us(t_s)
        while i < len(packets) and packets[i].recv_us <= t_us + lag_us:
            for msg, recv_us in decoder.feed(packets[i].data, packets[i].recv_us):
                ev = event_from_message(msg, recv_us)
                if ev is not None:
                    engine.feed(ev)
            i += 1
        if k in corrupt:
            results.append(engine.report_corrupt_frame(k, t_us, "injected"))
            errors.append(None)
            prev_t = None
            continue
        r = engine.process_frame(Frame(k, t_us, flight.image(t_s)))
        results.append(r)
        if r.prev_from_cur is None or prev_t is None:
            errors.append(None)
        else:
            dx, dy = flight.true_shift_px(prev_t, t_s)
            h = r.prev_from_cur
            errors.append(math.hypot(h[2] - dx, h[5] - dy))
        prev_t = t_s
    return FlightRun(results, times, errors, decoder.stats.errors, engine.sync.clock.resets)


# --------------------------------------------------------------------------------------------
# Telemetry faults (flight rig, simulated time)

SLOW_CAMERA = dataclasses.replace(CAMERA, fps=5.0)  # long outages: staleness is in time, not frames


def _window(run: FlightRun, a_s: float, b_s: float) -> list[int]:
    return [k for k, t in enumerate(run.frame_times_s) if a_s <= t < b_s]


def _flagged(run: FlightRun, ks: Iterable[int]) -> int:
    return sum(run.results[k].status != "ok" for k in ks)


def _recovery_s(run: FlightRun, end_s: float, tol_px: float = 0.5) -> float | None:
    """Time from the fault's end to the first frame from which every frame is ok and within tol."""
    good_from = None
    for k in range(len(run.results) - 1, -1, -1):
        e = run.ego_error_px[k]
        if run.results[k].status == "ok" and e is not None and e <= tol_px:
            good_from = k
        else:
            break
    if good_from is None:
        return None
    return max(0.0, run.frame_times_s[good_from] - end_s)


def _max_err(run: FlightRun, ks: Iterable[int]) -> float:
    vals = [run.ego_error_px[k] for k in ks if run.ego_error_px[k] is not None]
    return max(vals) if vals else float("nan")


def fault_gps_dropout(outage_s: float = 10.0) -> FaultRow:
    f = HoverFlight(camera=SLOW_CAMERA)
    a, b, total = 2.0, 2.0 + outage_s, outage_s + 6.0
    pk = [p for p in f.packets(total)
          if not (p.kind == "GLOBAL_POSITION_INT" and f.t0_us + a * 1e6 <= p.recv_us < f.t0_us + b * 1e6)]
    run = fly(f, pk, total)
    during = _window(run, a + 1.0, b)  # positions are stale after 1 s (sync.stale_position_us)
    flagged = _flagged(run, during)
    rec = _recovery_s(run, b)
    ok = flagged == len(during) and rec is not None and rec <= 1.0 and _flagged(run, _window(run, 0, a)) == 0
    sample = next((run.results[k].status for k in during), "")
    return FaultRow("telemetry", f"GPS dropout {outage_s:g} s",
                    f"{flagged}/{len(during)} outage frames flagged ({sample!r}); ego-motion predicted "
                    f"by the position filter (max error {_max_err(run, during):.2f} px); recovered "
                    f"{rec if rec is None else f'{rec:.1f}'} s after the fix returned",
                    "no frame; positions only", ok,
                    {"frames_flagged": flagged, "outage_frames": len(during), "recovery_s": rec,
                     "max_ego_error_px": _max_err(run, during)})


def fault_gps_glitch(jump_m: float = 30.0, dur_s: float = 1.0) -> FaultRow:
    f = HoverFlight()
    a, b, total = 2.0, 2.0 + dur_s, 5.0
    mav = mavlink.MAVLink(None)
    pk = [retime(mav, p, lat_shift_deg=jump_m / M_PER_DEG_LAT)
          if p.kind == "GLOBAL_POSITION_INT" and f.t0_us + a * 1e6 <= p.recv_us < f.t0_us + b * 1e6 else p
          for p in f.packets(total)]
    run = fly(f, pk, total)
    ks = _window(run, a, b + 1.5)
    bad = [k for k in ks if run.ego_error_px[k] is not None and run.ego_error_px[k] > 1.0]
    unflagged_bad = [k for k in bad if run.results[k].status == "ok"]
    rec = _recovery_s(run, b)
    ok = not unflagged_bad and rec is not None and rec <= 2.0
    statuses = sorted({run.results[k].status for k in ks if run.results[k].status != "ok"})
    return FaultRow("telemetry", f"GPS glitch {jump_m:g} m for {dur_s:g} s",
                    f"{_flagged(run, ks)} frames flagged ({'; '.join(statuses)[:90]!r}); max ego error "
                    f"{_max_err(run, ks):.1f} px, {len(unflagged_bad)} frames > 1 px unflagged; "
                    f"recovered {rec if rec is None else f'{rec:.1f}'} s after",
                    f"{len(bad)} frames with > 1 px ego error", ok,
                    {"frames_over_1px": len(bad), "unflagged_over_1px": len(unflagged_bad),
                     "max_ego_error_px": _max_err(run, ks), "recovery_s": rec})


def fault_packet_disorder(seed: int = 0) -> FaultRow:
    """Reordered within 30 ms, 5 % duplicated, 5 % delayed 200 ms (arrive late, out of order)."""
    f = HoverFlight()
    total = 5.0
    rnd = random.Random(seed)
    pk = f.packets(total)
    out: list[Packet] = []
    for p in pk:
        q = Packet(p.recv_us + rnd.randint(0, 30_000), p.data, p.kind)
        if rnd.random() < 0.05:
            q = Packet(q.recv_us + 200_000, q.data, q.kind)
        out.append(q)
        if rnd.random() < 0.05:
            out.append(Packet(q.recv_us + rnd.randint(0, 20_000), p.data, p.kind))
    out.sort(key=lambda p: p.recv_us)
    run = fly(f, out, total)
    ks = range(1, len(run.results))
    flagged = _flagged(run, ks)
    err = _max_err(run, ks)
    ok = err < 0.5 and run.decoder_errors == 0
    return FaultRow("telemetry", "packets reordered (30 ms), 5 % duplicated, 5 % delayed 200 ms",
                    f"every frame processed, {flagged} flagged; max ego error {err:.2f} px",
                    "nothing", ok, {"frames_flagged": flagged, "max_ego_error_px": err,
                                    "duplicates": len(out) - len(pk)})


def fault_autopilot_reboot(at_s: float = 2.0) -> FaultRow:
    f = HoverFlight()
    total = at_s + 3.0
    mav = mavlink.MAVLink(None)
    shift = -(f.boot0_us + int(at_s * 1e6)) + 1_000_000  # boot clock restarts at 1 s
    pk = [retime(mav, p, boot_shift_us=shift) if p.recv_us >= f.t0_us + at_s * 1e6 else p
          for p in f.packets(total)]
    run = fly(f, pk, total)
    ks = _window(run, at_s, total)
    rec = _recovery_s(run, at_s)
    err = _max_err(run, ks)
    ok = rec is not None and rec <= 1.5 and err < 1.0
    return FaultRow("telemetry", "autopilot reboot (time_boot_ms restarts)",
                    f"clock mapper restarted ({run.clock_resets} reset), {_flagged(run, ks)} frames "
                    f"flagged, max ego error {err:.2f} px, recovered {rec if rec is None else f'{rec:.1f}'} s after",
                    "nothing", ok, {"clock_resets": run.clock_resets, "max_ego_error_px": err,
                                    "recovery_s": rec})


def fault_clock_step(step_s: float = 2.0, at_s: float = 2.0) -> FaultRow:
    """The companion clock jumps (NTP/GPS time arriving): receive times and frame times move alike."""
    f = HoverFlight()
    total = at_s + 3.0
    step_us = int(step_s * 1e6)
    cut = f.t0_us + int(at_s * 1e6)
    pk = [Packet(p.recv_us + step_us, p.data, p.kind) if p.recv_us >= cut else p for p in f.packets(total)]
    run = fly(f, pk, total, frame_shift_us=lambda t: step_us if t >= at_s else 0)
    ks = _window(run, at_s, total)
    rec = _recovery_s(run, at_s)
    err = _max_err(run, [k for k in ks if run.frame_times_s[k] > at_s + 0.01])
    ok = rec is not None and rec <= 1.5
    return FaultRow("telemetry", f"companion clock step {step_s:+g} s",
                    f"clock mapper reset {run.clock_resets}x, {_flagged(run, ks)} frames flagged, max ego "
                    f"error after the step {err:.2f} px, recovered {rec if rec is None else f'{rec:.1f}'} s after",
                    "nothing", ok, {"clock_resets": run.clock_resets, "max_ego_error_px": err, "recovery_s": rec})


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


def _free_port(kind: int = 2) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _service_config(tmp: Path, connection: str, **mav: Any) -> Any:
    from onboard.config import config_from_dict

    c = CAMERA
    return config_from_dict({
        "mavlink": {"connection": connection, "request_streams": False, "reconnect_s": 0.2, **mav},
        "camera": {"width": c.width_px, "height": c.height_px, "fx": c.fx_px, "fps": c.fps},
        "log": {"dir": str(tmp / "logs"), "state_dir": str(tmp / "state"), "mcap": False},
    }, base_dir=str(tmp))


class UdpAutopilotLink:
    """The autopilot's end of a UDP link (the service listens: udpin)."""

    def __init__(self) -> None:
        import socket

        self.port = _free_port()
        self.connection = f"udpin:127.0.0.1:{self.port}"
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.on_bytes: Callable[[bytes], None] = lambda b: None

    async def start(self) -> None:
        asyncio.get_running_loop().add_reader(self.sock.fileno(), self._read)

    def _read(self) -> None:
        try:
            self.on_bytes(self.sock.recv(65536))
        except OSError:
            pass

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    async def lose(self) -> None:  # a radio out of range: nothing gets through
        pass

    async def restore(self) -> None:
        pass

    async def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.sock.fileno())
        self.sock.close()


class TcpAutopilotLink:
    """The autopilot (or a router) as a TCP server; losing the link closes the connection and
    refuses new ones until it is restored."""

    def __init__(self) -> None:
        self.port = _free_port(1)
        self.connection = f"tcp:127.0.0.1:{self.port}"
        self.server: asyncio.AbstractServer | None = None
        self.writers: list[asyncio.StreamWriter] = []
        self.accepted = 0
        self.on_bytes: Callable[[bytes], None] = lambda b: None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        self.writers.append(writer)
        try:
            while data := await reader.read(4096):
                self.on_bytes(data)
        except OSError:
            pass

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", self.port)

    def send(self, data: bytes) -> None:
        for w in self.writers:
            if not w.is_closing():
                w.write(data)

    async def lose(self) -> None:
        assert self.server is not None
        self.server.close()
        for w in self.writers:
            w.close()
        self.writers.clear()
        await self.server.wait_closed()

    async def restore(self) -> None:
        await self.start()

    async def close(self) -> None:
        await self.lose()


class PtyAutopilotLink:
    """A serial port on a pty pair behind a stable symlink (as udev makes /dev/serial0): losing
    the link closes the master (the device vanishes: reads fail) and removes the symlink;
    restoring opens a new pty and points the symlink at it."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "ttyAP0"
        self.connection = f"serial:{self.path}"
        self.master: int | None = None
        self.on_bytes: Callable[[bytes], None] = lambda b: None
        self.opened = 0

    async def start(self) -> None:
        import tty

        master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(master, False)
        tmp = self.path.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(name)
        os.replace(tmp, self.path)
        self.master = master
        self.opened += 1
        asyncio.get_running_loop().add_reader(master, self._read)

    def _read(self) -> None:
        try:
            self.on_bytes(os.read(self.master, 65536))  # type: ignore[arg-type]
        except OSError:
            pass

    def send(self, data: bytes) -> None:
        if self.master is not None:
            try:
                os.write(self.master, data)
            except (BlockingIOError, OSError):
                pass

    async def lose(self) -> None:
        if self.master is not None:
            asyncio.get_running_loop().remove_reader(self.master)
            os.close(self.master)
            self.master = None
        self.path.unlink(missing_ok=True)

    async def restore(self) -> None:
        await self.start()

    async def close(self) -> None:
        await self.lose()


def run_live(tmp: Path, link: Any, *, seconds: float, outage: tuple[float, float] | None = None,
             camera_script: Callable[[float], str] = lambda t: "ok", service_log: Any = None,
             mav: dict | None = None, frame_source: Callable[[Any], Any] | None = None,
             during: Callable[[float, Any], None] | None = None) -> LiveRun:
    """Run the real service for `seconds` against `link`'s simulated autopilot and a synthetic camera;
    the link is lost during `outage` = (start_s, end_s)."""
    from onboard.adapters.mavlink import companion_now_us
    from onboard.service import run_service

    cfg = _service_config(tmp, link.connection, **(mav or {}))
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
                                              service_log=service_log, started=services.append))
        ap_task = asyncio.create_task(ap.run())
        t0 = time.monotonic()
        lost = False
        extra: dict = {}
        try:
            while (el := time.monotonic() - t0) < seconds:
                if svc.done():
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


def _live_outage_row(kind: str, tmp: Path, link: Any, outage_s: float) -> FaultRow:
    a = 2.0
    run = run_live(tmp, link, seconds=a + outage_s + 3.0, outage=(a, a + outage_s))
    res = run.results
    i0, i1 = run.extra.get("lost_at_frame", 0), run.extra.get("restored_at_frame", len(res))
    during = res[i0 + 3:i1]  # attitude is stale 100 ms after the last packet
    flagged = sum(degraded_by_data(r.status) for r in during)
    after = res[i1:]
    first_ok = next((k for k, r in enumerate(after) if not degraded_by_data(r.status)), None)
    rec_s = None if first_ok is None else (after[first_ok].t_us - after[0].t_us) / 1e6 if after else None
    stats = run.service.link.stats
    tail_ok = not any(degraded_by_data(r.status) for r in after[-10:]) and len(after) > 10
    frames_missing, frames_counted = frame_accounting(res)
    ok = (flagged == len(during) and tail_ok and stats.connects >= (2 if kind != "UDP" else 1)
          and rec_s is not None and rec_s <= 2.0 and frames_missing == frames_counted)
    sample = next((r.status for r in during), "")
    return FaultRow("telemetry", f"{kind} link loss {outage_s:g} s and reconnect",
                    f"{run.summary.frames} frames processed; {flagged}/{len(during)} during the outage "
                    f"flagged ({sample[:60]!r}); {stats.connects} connects; ok again {rec_s if rec_s is None else f'{rec_s:.1f}'} s "
                    f"after the link returned",
                    f"telemetry of the outage; {frames_missing} frames skipped by the slot, "
                    f"{frames_counted} counted in results", ok,
                    {"frames": run.summary.frames, "flagged_during": flagged, "during": len(during),
                     "connects": stats.connects, "recovery_s": rec_s, "dropped_frames": run.summary.dropped_frames})


def fault_tcp_link_loss(tmp: Path, outage_s: float = 2.0) -> FaultRow:
    return _live_outage_row("TCP", tmp, TcpAutopilotLink(), outage_s)


def fault_serial_vanish(tmp: Path, outage_s: float = 2.0) -> FaultRow:
    return _live_outage_row("serial (pty) device vanishing:", tmp, PtyAutopilotLink(tmp), outage_s)


def fault_udp_link_loss(tmp: Path, outage_s: float = 2.0) -> FaultRow:
    return _live_outage_row("UDP", tmp, UdpAutopilotLink(), outage_s)


# --------------------------------------------------------------------------------------------
# Camera faults (live)

CORRUPT_KINDS = ("size", "garbage", "empty", "float")


def fault_camera(tmp: Path) -> FaultRow:
    """One live run with the MCAP log on (as deployed): 1 s stall, then each kind of corrupt frame,
    then 2 s at twice the rate."""
    from onboard.adapters.mcap_log import McapLogger

    def script(t: float) -> str:
        if 1.5 <= t < 2.5:
            return "stall"
        if 2.5 <= t < 3.1:
            return "corrupt:" + CORRUPT_KINDS[int((t - 2.5) / 0.15) % len(CORRUPT_KINDS)]
        if 3.1 <= t < 5.1:
            return "burst"
        return "ok"

    try:
        log = McapLogger(tmp / "camera.mcap", camera=CAMERA, min_free_bytes=0)
        run = run_live(tmp, UdpAutopilotLink(), seconds=6.5, camera_script=script, service_log=log)
    except Exception as exc:  # noqa: BLE001 - the report says what killed it
        return FaultRow("camera", "stall 1 s, corrupt frames, burst at 2x rate",
                        f"service died: {type(exc).__name__}: {str(exc)[:80]}", "everything after", False)
    res = run.results
    produced = run.camera.produced if run.camera else {}
    n_corrupt = sum(v for k, v in produced.items() if k.startswith("corrupt") and k != "corrupt:garbage")
    corrupt_res = [r for r in res if "corrupt frame" in r.status]
    gaps = [(b.t_us - a.t_us) / 1e6 for a, b in zip(res, res[1:])]
    stall_gap = max(gaps) if gaps else 0.0
    missing, counted = frame_accounting(res)
    after = res[-10:]
    from onboard.adapters.mcap_replay import read_flight_mcap

    flight = read_flight_mcap(tmp / "camera.mcap")
    logged = len(flight.results)
    ok = (len(corrupt_res) > 0 and len(corrupt_res) + counted >= n_corrupt and missing == counted
          and stall_gap >= 0.9 and flight.complete and logged == len(res)
          and not any(degraded_by_data(r.status) for r in after) and len(after) == 10)
    return FaultRow("camera", "stall 1 s, corrupt frames (wrong size, garbage, empty, float), burst at 2x rate",
                    f"kept running: {run.summary.frames} frames; stall seen as a {stall_gap:.1f} s gap (no results, "
                    f"watchdog not fed); {len(corrupt_res)}/{n_corrupt} corrupt frames reported as 'corrupt frame'; "
                    f"burst: newest frame kept",
                    f"the stall's frames (never made); {missing} frames replaced in the slot, {counted} counted "
                    f"in results", ok,
                    {"frames": run.summary.frames, "corrupt_made": n_corrupt, "corrupt_reported": len(corrupt_res),
                     "stall_gap_s": stall_gap, "missing": missing, "counted": counted, "logged": logged,
                     "burst_made": produced.get("burst", 0)})


# --------------------------------------------------------------------------------------------
# Input abuse


def _rss_kb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)


def _mutate(rnd: random.Random, buf: bytes) -> bytes:
    b = bytearray(buf)
    op = rnd.randrange(6)
    if op == 0 and b:  # flip bits
        for _ in range(rnd.randint(1, 4)):
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
    elif op == 1:  # truncate
        b = b[:rnd.randrange(len(b) + 1)]
    elif op == 2:  # random bytes
        b = bytearray(rnd.randbytes(rnd.randint(0, 300)))
    elif op == 3 and len(b) > 3:  # lie about the length
        b[1] = rnd.randrange(256)
    elif op == 4:  # splice two packets / duplicate a tail
        b = b + b[rnd.randrange(len(b) + 1):]
    else:  # insert garbage in the middle
        i = rnd.randrange(len(b) + 1)
        b[i:i] = rnd.randbytes(rnd.randint(1, 20))
    return bytes(b)


def _valid_mavlink(rnd: random.Random, n: int) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [
        mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0),
        mavlink.MAVLink_global_position_int_message(1, 410000000, -815000000, 312000, 12000, 0, 0, 0, 0),
        mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0,
                                             0.1, 0.1, 0.2, 0.2, 0, 0, 0),
        mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0, 0.5, 0.5, 0.05, 0, 0, 0, 0),
        mavlink.MAVLink_command_int_message(1, 100, 0, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_system_time_message(1_760_000_000_000_000, 5000),
        mavlink.MAVLink_gps_raw_int_message(1, 3, 410000000, -815000000, 312000, 100, 100, 0, 0, 10),
        mavlink.MAVLink_timesync_message(0, 123456789),
        mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3),
    ]
    out = []
    for _ in range(n):
        out.append(bytes(rnd.choice(msgs).pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def fault_fuzz_mavlink(n: int = 100_000, seed: int = 1, *, trace: bool = True) -> FaultRow:
    """Random and mutated packets through the service's receive path: MavlinkLink.feed (decoder,
    autopilot detection) → CameraComponent.receive + event_from_message."""
    import tracemalloc

    from onboard.adapters.mavlink import MavlinkLink
    from onboard.camera_component import CameraComponent
    from onboard.config import MavlinkConfig

    rnd = random.Random(seed)
    comp = CameraComponent(system_id=1, width_px=160, height_px=120, start_us=0)
    telemetry_events = [0]
    acks: dict[int, int] = {}

    def on_message(msg: Any, recv_us: int) -> None:
        from onboard.adapters.mavlink_decode import event_from_message

        if event_from_message(msg, recv_us) is not None:
            telemetry_events[0] += 1
        for m in comp.receive(msg, recv_us).messages:
            if m.get_type() == "COMMAND_ACK":
                acks[m.result] = acks.get(m.result, 0) + 1

    async def build() -> Any:
        return MavlinkLink(MavlinkConfig(connection="udpin:127.0.0.1:1", request_streams=False), on_message=on_message)

    link = asyncio.run(build())
    valid = _valid_mavlink(rnd, 500)
    t_start = time.perf_counter()
    chunk = 10_000
    rss0 = mem0 = None
    if trace:
        tracemalloc.start()
    worst_ms = 0.0
    for k in range(n):
        buf = _mutate(rnd, rnd.choice(valid)) if rnd.random() < 0.9 else rnd.choice(valid)
        t = time.perf_counter()
        link.feed(buf, 1_760_000_000_000_000 + k)
        worst_ms = max(worst_ms, (time.perf_counter() - t) * 1000)
        if k == chunk:  # after warm-up (codec caches, pymavlink's class tables)
            rss0, mem0 = _rss_kb(), tracemalloc.get_traced_memory()[0] if trace else 0
    mem1 = tracemalloc.get_traced_memory()[0] if trace else 0
    if trace:
        tracemalloc.stop()
    rss1 = _rss_kb()
    elapsed = time.perf_counter() - t_start
    st = link.decoder.stats
    growth_kb = (mem1 - (mem0 or 0)) / 1024
    ok = growth_kb < 512 and rss1 - (rss0 or rss1) < 4096 and worst_ms < 500
    return FaultRow("abuse", f"MAVLink fuzz: {n} random/mutated packets",
                    f"no crash, no hang (worst packet {worst_ms:.1f} ms, {n / elapsed:.0f} packets/s); "
                    f"{st.packets} decoded, {st.bad_crc} bad CRC, {st.bad_data} bad data counted; "
                    f"{sum(acks.values())} command acks; heap +{growth_kb:.0f} kB, RSS +{rss1 - (rss0 or rss1)} kB after warm-up",
                    "the damaged packets (counted)", ok,
                    {"packets": n, "decoded": st.packets, "bad_crc": st.bad_crc, "bad_data": st.bad_data,
                     "heap_growth_kb": growth_kb, "rss_growth_kb": rss1 - (rss0 or rss1), "worst_ms": worst_ms,
                     "acks": acks, "telemetry_events": telemetry_events[0]})


def fault_fuzz_wire(n: int = 100_000, seed: int = 2, *, trace: bool = True) -> FaultRow:
    import tracemalloc

    from onboard.wire import PreviewMessage, WireDecoder, WireEncoder, result_message

    rnd = random.Random(seed)
    enc = WireEncoder()
    from onboard.core.types import Box

    valid: list[bytes] = []
    for k in range(200):
        r = FrameResult(k, 1_760_000_000_000_000 + k, None, Box(1, 2, 3, 4), 0.5, None, (Box(5, 6, 7, 8),), 3.0, "ok")
        valid.append(enc.result(result_message(r)))
    valid += enc.preview(PreviewMessage(7, 1_760_000_000_000_000, bytes(3000)))  # fragments
    dec = WireDecoder()
    if trace:
        tracemalloc.start()
    mem0 = None
    rss0 = _rss_kb()
    t0 = time.perf_counter()
    worst_ms = 0.0
    for k in range(n):
        buf = _mutate(rnd, rnd.choice(valid)) if rnd.random() < 0.9 else rnd.choice(valid)
        t = time.perf_counter()
        dec.feed(buf)
        worst_ms = max(worst_ms, (time.perf_counter() - t) * 1000)
        if k == 10_000:
            mem0 = tracemalloc.get_traced_memory()[0] if trace else 0
            rss0 = _rss_kb()
    mem1 = tracemalloc.get_traced_memory()[0] if trace else 0
    if trace:
        tracemalloc.stop()
    rss_growth = _rss_kb() - rss0
    elapsed = time.perf_counter() - t0
    growth_kb = (mem1 - (mem0 or 0)) / 1024
    st = dec.stats
    ok = growth_kb < 512 and rss_growth < 4096 and worst_ms < 500
    return FaultRow("abuse", f"ground-link fuzz: {n} random/mutated datagrams",
                    f"no crash, no hang (worst {worst_ms:.1f} ms, {n / elapsed:.0f}/s); {st.bad} rejected and "
                    f"counted, {st.duplicates} duplicates; heap +{growth_kb:.0f} kB after warm-up",
                    "the damaged datagrams (counted)", ok,
                    {"datagrams": n, "bad": st.bad, "heap_growth_kb": growth_kb, "rss_growth_kb": rss_growth,
                     "worst_ms": worst_ms})


def fault_bad_rois() -> FaultRow:
    """Bad regions through the camera component as COMMAND_LONG: each answered DENIED, no command
    reaches the engine; a good one is ACCEPTED."""
    from onboard.camera_component import CameraComponent

    comp = CameraComponent(system_id=1, width_px=160, height_px=120, start_us=0)
    nan = float("nan")
    R, P = mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_CMD_CAMERA_TRACK_POINT
    cases = {
        "zero size": (R, (0.5, 0.5, 0.5, 0.5)), "negative": (R, (-0.2, 0.1, 0.1, 0.2)),
        "inverted": (R, (0.4, 0.4, 0.3, 0.3)), "NaN": (R, (nan, 0.1, 0.2, 0.2)),
        "infinite": (R, (0.1, 0.1, float("inf"), 0.2)), "outside": (R, (1.2, 1.2, 1.4, 1.4)),
        "absurdly large": (R, (0.0, 0.0, 1.0, 1.0)), "huge numbers": (R, (1e30, 1e30, 2e30, 2e30)),
        "point NaN": (P, (nan, 0.5, 0.01)), "point outside": (P, (1.5, 0.5, 0.01)),
        "point negative radius": (P, (0.5, 0.5, -1.0)), "point radius huge": (P, (0.5, 0.5, 10.0)),
    }
    results = {}
    commands = 0
    for name, (cmd, p) in cases.items():
        p7 = list(p) + [0.0] * (7 - len(p))
        msg = mavlink.MAVLink_command_long_message(1, 100, cmd, 0, *p7)
        msg.pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=190))  # as it arrives: with a header
        out = comp.receive(msg, 1_000_000)
        results[name] = out.messages[0].result if out.messages else None
        commands += len(out.commands)
    good = comp.receive(mavlink.MAVLink_command_long_message(1, 100, R, 0, 0.4, 0.4, 0.5, 0.5, 0, 0, 0), 1_000_000)
    denied = sum(v == mavlink.MAV_RESULT_DENIED for v in results.values())
    ok = denied == len(cases) and commands == 0 and good.messages[0].result == mavlink.MAV_RESULT_ACCEPTED
    return FaultRow("abuse", f"bad ROIs ({', '.join(cases)})",
                    f"{denied}/{len(cases)} answered COMMAND_ACK DENIED (invalid parameter), none reached the "
                    f"engine; a good ROI ACCEPTED", "nothing", ok, {"results": results, "commands": commands})


BAD_CONFIGS = {
    "[mavlink] baud = \"fast\"": ({"mavlink": {"baud": "fast"}}, "baud"),
    "unknown key": ({"camera": {"widht": 640}}, "widht"),
    "unknown section": ({"camrea": {}}, "camrea"),
    "bad connection": ({"mavlink": {"connection": "bluetooth:x"}}, "connection"),
    "port out of range": ({"mavlink": {"connection": "udpin:0.0.0.0:70000"}}, "connection"),
    "short signing key": ({"mavlink": {"signing_key": "abcd"}}, "signing_key"),
    "NaN fps": ({"camera": {"fps": float("nan")}}, "fps"),
    "negative width": ({"camera": {"width": -1}}, "width"),
    "headroom > 1": ({"budget": {"headroom": 3.0}}, "headroom"),
    "section not a table": ({"log": 5}, "log"),
    "bool as int": ({"downlink": {"port": True}}, "port"),
    "core key typo": ({"sync": {"stale_attitude": 5}}, "stale_attitude"),
}


def fault_bad_configs(tmp: Path | None = None) -> FaultRow:
    from onboard.config import config_from_dict, load_config
    from onboard.errors import UserError

    named = 0
    bad: list[str] = []
    for what, (doc, key) in BAD_CONFIGS.items():
        try:
            config_from_dict(doc, name="onboard.toml")
            bad.append(f"{what}: accepted")
        except UserError as exc:
            if key in str(exc):
                named += 1
            else:
                bad.append(f"{what}: {exc}")
        except Exception as exc:  # noqa: BLE001 - a traceback instead of a message is the bug
            bad.append(f"{what}: {type(exc).__name__}: {exc}")
    if tmp is not None:  # not TOML at all, and a file that is not there
        (tmp / "broken.toml").write_text("[mavlink\nbaud = 1")
        for p in (tmp / "broken.toml", tmp / "missing.toml"):
            try:
                load_config(p)
                bad.append(f"{p.name}: accepted")
            except UserError:
                named += 1
    total = len(BAD_CONFIGS) + (2 if tmp is not None else 0)
    return FaultRow("abuse", f"malformed configs ({len(BAD_CONFIGS)} kinds + broken TOML + missing file)",
                    f"{named}/{total} refused at load with a message naming the key"
                    + (f"; NOT: {'; '.join(bad)[:150]}" if bad else ""),
                    "nothing (the service does not start)", not bad, {"named": named, "total": total, "bad": bad})


# --------------------------------------------------------------------------------------------
# Security

KEY = bytes(range(1, 33))


def _signed_cmd(key: bytes | None, *, ts: int | None = None, link_id: int = 0) -> bytes:
    from onboard.adapters.mavlink import SIGNING_EPOCH_S, companion_now_us

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = ts if ts is not None else (companion_now_us() // 1_000_000 - SIGNING_EPOCH_S) * 100_000
    return bytes(mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0,
                                                      0, 0, 0, 0, 0, 0, 0).pack(mav))


def fault_signing(tmp: Path) -> FaultRow:
    """With a key: unsigned, wrong-key, replayed and old-timestamp commands refused and counted."""
    from onboard.adapters.mavlink import MavlinkLink, companion_now_us
    from onboard.config import MavlinkConfig

    got: list[str] = []

    async def build() -> Any:
        return MavlinkLink(MavlinkConfig(connection="udpin:127.0.0.1:1"), on_message=lambda m, t: got.append(m.get_type()),
                           key=KEY, state_dir=tmp)

    link = asyncio.run(build())
    now = companion_now_us()
    good = _signed_cmd(KEY)
    link.feed(good, now)
    link.feed(_signed_cmd(None), now)  # unsigned
    link.feed(_signed_cmd(bytes(32)), now)  # wrong key
    link.feed(good, now)  # replayed
    link.feed(_signed_cmd(KEY, ts=1000, link_id=7), now)  # a new stream from 2015: older than a minute
    s = link.stats
    figures = {"accepted": got.count("COMMAND_LONG"), "unsigned": s.refused_unsigned,
               "wrong_key": s.refused_bad_signature, "replay_or_old": s.refused_replay}
    ok = figures == {"accepted": 1, "unsigned": 1, "wrong_key": 1, "replay_or_old": 2}
    return FaultRow("security", "signing: unsigned, wrong key, replayed, old timestamp",
                    f"refused and counted: {s.refused_unsigned} unsigned, {s.refused_bad_signature} wrong key, "
                    f"{s.refused_replay} replayed/old; the good one accepted",
                    "nothing", ok, figures)


def fault_secrets_in_log(tmp: Path) -> FaultRow:
    """A live run with a signing key, MCAP on, the service log at DEBUG: the key (hex either case,
    raw bytes) appears nowhere — raw MCAP bytes, decompressed records, service log, state files."""
    import logging

    from mcap.stream_reader import StreamReader

    from onboard.adapters.mcap_log import McapLogger

    key_hex = KEY.hex()
    handler = logging.FileHandler(tmp / "service.log")
    handler.setLevel(logging.DEBUG)
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        log = McapLogger(tmp / "flight.mcap", camera=CAMERA, config={"mavlink": "udpin"}, min_free_bytes=0)
        run = run_live(tmp, UdpAutopilotLink(), seconds=2.5, service_log=log, mav={"signing_key": key_hex})
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    needles = [key_hex.encode(), key_hex.upper().encode(), KEY]
    blobs = {"service.log": (tmp / "service.log").read_bytes(), "flight.mcap": (tmp / "flight.mcap").read_bytes()}
    with open(tmp / "flight.mcap", "rb") as f:  # decompressed: message data, attachments, metadata
        records = list(StreamReader(f).records)
    blobs["mcap records"] = b"".join(r.data for r in records if isinstance(getattr(r, "data", None), bytes)) \
        + repr(records).encode()
    for p in (tmp / "state").glob("*"):
        blobs[f"state/{p.name}"] = p.read_bytes()
    found = [name for name, b in blobs.items() if any(n in b for n in needles)]
    ok = not found and run.summary.frames > 0 and len(blobs["service.log"]) > 0
    return FaultRow("security", "secrets in logs (signing key configured)",
                    f"key searched as hex, HEX and raw bytes in {', '.join(blobs)}: "
                    + ("not found" if not found else f"FOUND in {', '.join(found)}"),
                    "nothing", ok, {"found": found, "bytes_searched": sum(len(b) for b in blobs.values())})


UNIT = Path(__file__).resolve().parents[2] / "systemd" / "teletrack-onboard.service"
HARDENING = {"ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes", "NoNewPrivileges": "yes",
             "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes", "ProtectControlGroups": "yes",
             "RestrictSUIDSGID": "yes", "CapabilityBoundingSet": "", "LockPersonality": "yes"}


def fault_systemd_hardening(tmp: Path) -> FaultRow:
    import shutil
    import subprocess
    import sys

    values: dict[str, str] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            values[k.strip()] = v.strip()
    missing = [f"{k}={v}" for k, v in HARDENING.items() if values.get(k) != v]
    if values.get("User", "root") == "root":
        missing.append("User (runs as root)")
    exposure = None
    exe = shutil.which("systemd-analyze")
    if exe:
        text = UNIT.read_text().replace("/opt/teletrack/venv/bin/onboard", sys.executable + " -m onboard.cli")
        unit = tmp / UNIT.name
        unit.write_text(text)
        r = subprocess.run([exe, "security", "--offline=yes", str(unit)], capture_output=True, text=True, timeout=60)
        import re

        m = re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout + r.stderr)
        exposure = float(m.group(1)) if m else None
    ok = not missing and (exposure is None or exposure <= 5.0)
    return FaultRow("security", "systemd unit hardening",
                    f"{len(HARDENING) - len([m for m in missing if '=' in m])}/{len(HARDENING)} directives hold"
                    + (f", missing {missing}" if missing else "")
                    + (f"; systemd-analyze security --offline exposure {exposure}" if exposure is not None
                       else "; systemd-analyze security unavailable (parsed the unit)"),
                    "n/a", ok, {"missing": missing, "exposure": exposure})


# --------------------------------------------------------------------------------------------
# Data


def _write_flight_log(path: Path, seconds: float = 3.0) -> int:
    from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log

    f = HoverFlight()
    log = McapLogger(path, camera=CAMERA, chunk_size=16 * 1024, min_free_bytes=0)
    pk = f.packets(seconds, start_s=0.0)
    i = 0
    for k, t_s in enumerate(f.frame_times_s(seconds)):
        t_us = f.t0_us + int(t_s * 1e6)
        while i < len(pk) and pk[i].recv_us <= t_us:
            log.log_mavlink(pk[i].data, pk[i].recv_us)
            i += 1
        img, jpeg = frame_for_engine_and_log(f.image(t_s))
        log.log_frame(Frame(k, t_us, img), jpeg)
    log.close()
    return log.state.inputs


def fault_truncated_mcap(tmp: Path, cuts: int = 25, seed: int = 3) -> FaultRow:
    """Cut a flight log at random offsets: replay must give every input of every complete chunk."""
    from mcap.reader import make_reader

    from onboard.adapters.mcap_replay import read_flight_mcap

    full = tmp / "full.mcap"
    inputs = _write_flight_log(full)
    data = full.read_bytes()
    with open(full, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    # inputs per chunk: the sequence numbers in it (read from the intact file)
    from mcap.stream_reader import StreamReader
    from mcap.records import Chunk, Message

    from onboard.adapters.mcap_log import TOPIC_COMMAND, TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY

    input_ids = {cid for cid, ch in summary.channels.items()
                 if ch.topic in (TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY, TOPIC_COMMAND)}
    per_chunk: list[tuple[int, set[int]]] = []
    with open(full, "rb") as fh:
        recs = StreamReader(fh, emit_chunks=True).records
        chunk_recs = [r for r in recs if isinstance(r, Chunk)]
    import zstandard

    from mcap.stream_reader import breakup_chunk

    for c, ci in zip(chunk_recs, chunks):
        raw = zstandard.ZstdDecompressor().decompress(c.data, max_output_size=c.uncompressed_size) \
            if c.compression == "zstd" else c.data
        seqs = {m.sequence for m in breakup_chunk(dataclasses.replace(c, data=raw, compression=""))
                if isinstance(m, Message) and m.channel_id in input_ids}
        per_chunk.append((ci.chunk_start_offset + ci.chunk_length, seqs))
    rnd = random.Random(seed)
    bad = []
    recovered = []
    for _ in range(cuts):
        cut = rnd.randrange(len(data))
        p = tmp / "cut.mcap"
        p.write_bytes(data[:cut])
        try:
            fl = read_flight_mcap(p)
        except Exception as exc:  # noqa: BLE001
            bad.append(f"{cut}: {type(exc).__name__}")
            continue
        expected = len(set().union(*[s for end, s in per_chunk if end <= cut])) if per_chunk else 0
        recovered.append(fl.input_count / max(1, inputs))
        if fl.input_count < expected:
            bad.append(f"cut {cut}: {fl.input_count} < {expected}")
    ok = not bad and len(chunks) > 5
    return FaultRow("data", f"MCAP truncated at {cuts} random offsets",
                    f"replay read every input of every complete chunk at each cut ({len(chunks)} chunks, "
                    f"{inputs} inputs)" + (f"; NOT: {bad[:3]}" if bad else ""),
                    "the incomplete tail chunk only (≤ 16 kB / 1 s)", ok, {"bad": bad, "chunks": len(chunks)})


def fault_disk_full(tmp: Path) -> FaultRow:
    """Free space falls below the floor mid-flight (injected free-space function): logging stops with
    an alarm and the drops counted; tracking goes on."""
    from onboard.adapters.mcap_log import McapLogger
    from onboard.adapters.mcap_replay import read_flight_mcap

    free = [10**12]
    log = McapLogger(tmp / "full-disk.mcap", camera=CAMERA, min_free_bytes=100 * 2**20, free_bytes=lambda: free[0])

    def during(el: float, svc: Any) -> None:
        if el >= 1.5:
            free[0] = 50 * 2**20

    run = run_live(tmp, UdpAutopilotLink(), seconds=4.0, service_log=log, during=during)
    st = log.state
    fl = read_flight_mcap(tmp / "full-disk.mcap")
    after_alarm = len(run.results) - len(fl.results)
    ok = st.alarm and st.state.startswith("stopped: free disk") and st.dropped > 0 and after_alarm > 10 and fl.complete
    return FaultRow("data", "disk full (free space below the 100 MB floor mid-flight)",
                    f"log finished cleanly and stopped ({st.state!r}, alarm raised); tracking went on: "
                    f"{after_alarm} frames processed after it",
                    f"log records after the floor: {st.dropped} counted as dropped", ok,
                    {"dropped": st.dropped, "frames_after": after_alarm, "state": st.state})


# --------------------------------------------------------------------------------------------
# Soak (--long): an hour of flight through engine + logger, faster than real time


def fault_soak(tmp: Path, flight_s: float = 3600.0, fps: float = 5.0) -> FaultRow:
    """`flight_s` of flight at `fps` (160x120) with 50 Hz telemetry through the live decode path, the
    Engine and the MCAP logger (rotating every 64 MB); RSS and compute time per tenth of the flight."""
    from onboard.adapters.mavlink_decode import MavlinkStreamDecoder, event_from_message
    from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log
    from onboard.core.engine import Engine

    cam = dataclasses.replace(CAMERA, fps=fps)
    f = HoverFlight(camera=cam, speed_m_s=0.5)
    engine = Engine(cam)
    dec = MavlinkStreamDecoder(mavlink)
    log = McapLogger(tmp / "soak.mcap", camera=cam, rotate_bytes=64 * 2**20, min_free_bytes=0)
    n = int(flight_s * fps)
    tenth = max(1, n // 10)
    rss, p50, p99, ms = [], [], [], []
    wall0 = time.perf_counter()
    step_s = 60.0  # telemetry generated a minute at a time (bounded memory)
    pk: list[Packet] = []
    pk_end = -1.0
    i = 0
    for k in range(n):
        t_s = k / fps
        if t_s >= pk_end:
            pk = f.packets(t_s + step_s, start_s=t_s)
            pk_end, i = t_s + step_s, 0
            pk = [p for p in pk if p.recv_us >= f.t0_us + int(t_s * 1e6) - 30_000]
        t_us = f.t0_us + int(t_s * 1e6)
        t0 = time.perf_counter()
        while i < len(pk) and pk[i].recv_us <= t_us + 20_000:
            log.log_mavlink(pk[i].data, pk[i].recv_us)
            for msg, r_us in dec.feed(pk[i].data, pk[i].recv_us):
                ev = event_from_message(msg, r_us)
                if ev is not None:
                    engine.feed(ev)
            i += 1
        img, jpeg = frame_for_engine_and_log(f.image(t_s))
        fr = Frame(k, t_us, img)
        log.log_frame(fr, jpeg)
        res = engine.process_frame(fr)
        log.log_result(res)
        ms.append((time.perf_counter() - t0) * 1000)
        if (k + 1) % tenth == 0:
            rss.append(_rss_kb() / 1024)
            q = statistics.quantiles(ms, n=100)
            p50.append(q[49])
            p99.append(q[98])
            ms.clear()
    log.close()
    wall = time.perf_counter() - wall0
    st = log.state
    growth = rss[-1] - rss[1] if len(rss) > 2 else 0.0
    ok = growth < 50 and p50[-1] < 2 * p50[0] and st.dropped == 0
    return FaultRow("data", f"soak: {flight_s / 3600:g} h of flight at {fps:g} fps in {wall / 60:.1f} min",
                    f"RSS {rss[0]:.0f} → {rss[-1]:.0f} MB (growth after the first tenth {growth:+.1f} MB); "
                    f"per-frame p50 {p50[0]:.1f} → {p50[-1]:.1f} ms, p99 {p99[0]:.1f} → {p99[-1]:.1f} ms; "
                    f"{len(st.files)} log files, {st.bytes_written / 2**20:.0f} MB",
                    f"nothing ({st.dropped} log drops)", ok,
                    {"rss_mb": rss, "p50_ms": p50, "p99_ms": p99, "wall_s": wall, "files": len(st.files)})


# --------------------------------------------------------------------------------------------
# Running them all, and the CLI verb


def all_faults(tmp: Path, *, long: bool = False) -> list[tuple[str, Callable[[], FaultRow]]]:
    """(name, thunk) for every fault; `long` gives the real 30 s outages and the one-hour soak."""
    outage = 30.0 if long else 2.0

    def sub(name: str) -> Path:
        p = tmp / name
        p.mkdir(parents=True, exist_ok=True)
        return p

    items: list[tuple[str, Callable[[], FaultRow]]] = [
        ("gps-dropout", lambda: fault_gps_dropout(10.0)),
        ("gps-glitch", lambda: fault_gps_glitch(30.0)),
        ("packet-disorder", fault_packet_disorder),
        ("autopilot-reboot", fault_autopilot_reboot),
        ("clock-step-forward", lambda: fault_clock_step(2.0)),
        ("clock-step-back", lambda: fault_clock_step(-2.0)),
        ("tcp-link-loss", lambda: fault_tcp_link_loss(sub("tcp"), outage)),
        ("udp-link-loss", lambda: fault_udp_link_loss(sub("udp"), outage)),
        ("serial-vanish", lambda: fault_serial_vanish(sub("pty"), outage)),
        ("camera", lambda: fault_camera(sub("camera"))),
        ("fuzz-mavlink", lambda: fault_fuzz_mavlink(100_000, trace=True)),
        ("fuzz-wire", lambda: fault_fuzz_wire(100_000)),
        ("bad-rois", fault_bad_rois),
        ("bad-configs", lambda: fault_bad_configs(sub("config"))),
        ("signing", lambda: fault_signing(sub("signing"))),
        ("secrets", lambda: fault_secrets_in_log(sub("secrets"))),
        ("systemd", lambda: fault_systemd_hardening(sub("systemd"))),
        ("truncated-mcap", lambda: fault_truncated_mcap(sub("trunc"))),
        ("disk-full", lambda: fault_disk_full(sub("disk"))),
        ("sigterm", lambda: fault_kill(sub("sigterm"), 15)),
        ("sigkill", lambda: fault_kill(sub("sigkill"), 9)),
    ]
    if long:
        items.append(("soak", lambda: fault_soak(sub("soak"))))
    return items


def run_faults(tmp: Path, *, long: bool = False, only: str | None = None,
               progress: Callable[[str], None] = lambda s: None) -> list[FaultRow]:
    rows = []
    for name, thunk in all_faults(tmp, long=long):
        if only and not any(o and o in name for o in only.split(",")):
            continue
        progress(name)
        try:
            rows.append(thunk())
        except Exception as exc:  # noqa: BLE001 - a fault that breaks the harness is a finding too
            rows.append(FaultRow("?", name, f"harness error {type(exc).__name__}: {str(exc)[:100]}", "?", False))
    return rows


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("faults", help="inject faults and abuse into the service, report the table",
                              description="Fault injection on loopback: telemetry, camera, input abuse, "
                                          "security, data.  Exit status 1 when a fault was not handled.")
    p.add_argument("--report", type=Path, help="write the Markdown table here")
    p.add_argument("--long", action="store_true", help="real 30 s outages and a one-hour accelerated soak")
    p.add_argument("--only", help="run only the faults whose name contains one of these (comma-separated)")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    import logging
    import sys
    import tempfile

    logging.basicConfig(level=logging.ERROR)
    with tempfile.TemporaryDirectory(prefix="teletrack-faults-") as d:
        rows = run_faults(Path(d), long=args.long, only=args.only,
                          progress=lambda n: print(f"fault: {n}", file=sys.stderr, flush=True))
    table = render_table(rows, title="Fault injection report" + (" (--long)" if args.long else ""))
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(table, encoding="utf-8")
    print(table)
    return 0 if all(r.ok for r in rows) else 1


# --------------------------------------------------------------------------------------------
# SIGTERM / SIGKILL of a real `onboard run` subprocess


def fault_kill(tmp: Path, sig: int, run_s: float = 4.0) -> FaultRow:
    """`python -m onboard.cli run --config F` with a file camera and a simulated autopilot over UDP,
    killed with `sig` mid-flight: the MCAP log must be readable (SIGTERM: complete)."""
    import signal
    import socket
    import subprocess
    import sys

    from onboard.adapters.mavlink import companion_now_us
    from onboard.adapters.mcap_replay import read_flight_mcap

    flight = HoverFlight()
    video = tmp / "video.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), CAMERA.fps, (CAMERA.width_px, CAMERA.height_px), False)
    for t_s in flight.frame_times_s(3.0):
        out.write(flight.image(t_s))
    out.release()
    port = _free_port()
    (tmp / "onboard.toml").write_text(
        f'[mavlink]\nconnection = "udpin:127.0.0.1:{port}"\nrequest_streams = false\n'
        f'[camera]\nsource = "{video}"\nwidth = 160\nheight = 120\nfx = 150.0\nfps = 15.0\nloop = true\n'
        f'[log]\ndir = "{tmp / "logs"}"\nstate_dir = "{tmp / "state"}"\n')
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, "-m", "onboard.cli", "run", "--config", str(tmp / "onboard.toml"),
                             "--log-level", "WARNING"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    live = LiveAutopilot(HoverFlight(t0_us=companion_now_us()), lambda b: sock.sendto(b, ("127.0.0.1", port)))
    t0 = time.monotonic()
    k = 0
    started = None
    try:
        while time.monotonic() - t0 < 60:
            live.send(live.burst(k))
            k += 1
            time.sleep(0.02)
            logs = list((tmp / "logs").glob("*.mcap"))
            if logs and started is None:
                started = time.monotonic()
            if started is not None and time.monotonic() - started >= run_s:
                break
        proc.send_signal(sig)
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        sock.close()
    output = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    if proc.stdout:
        proc.stdout.close()
    logs = sorted((tmp / "logs").glob("*.mcap"))
    name = signal.Signals(sig).name
    if not logs:
        return FaultRow("data", f"{name} mid-flight", f"no log written (rc {rc}): {output[-120:]!r}", "everything", False)
    fl = read_flight_mcap(logs[0])
    frames = sum(1 for _ in fl.results)
    if sig == signal.SIGTERM:
        ok = rc == 0 and fl.complete and frames > 0 and fl.input_count > 0
        did = f"exit {rc}; log finished (footer written): {frames} results, {fl.input_count} inputs readable"
        lost = "nothing"
    else:
        ok = frames > 0 and fl.input_count > 0 and not fl.complete
        did = f"killed (rc {rc}); truncated log replays: {frames} results, {fl.input_count} inputs readable"
        lost = "the last unflushed chunk (≤ 1 s of data)"
    return FaultRow("data", f"{name} mid-flight (`onboard run` subprocess)", did, lost, ok,
                    {"rc": rc, "complete": fl.complete, "results": frames, "inputs": fl.input_count})
