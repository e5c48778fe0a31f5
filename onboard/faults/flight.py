"""The flight rig: a simulated autopilot's MAVLink bytes and a nadir camera's frames over a
textured ground, flying north at a known speed, fed through the live decode path and the Engine in
simulated time (so every ego-motion error is the fault's)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard.core.types import CameraModel, Frame, FrameResult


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
