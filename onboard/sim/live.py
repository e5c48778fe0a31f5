"""A generated flight played back *live*: a simulated autopilot, camera and operator on loopback.

Theory of operation
-------------------
A recording folder written by :func:`onboard.sim.generate` holds every MAVLink packet with its receive
time (``telemetry.tlog``) and every frame with its capture time (``frames.csv``), both on the
recording's companion clock.  :class:`LiveClock` re-times the whole flight to *now*: one shift
``live_us = recorded_us + shift_us`` for packets and frames alike, so inter-packet timing and the
frame/telemetry relation are kept exactly as generated, while the autopilot's own clock
(``time_boot_ms``/``time_usec`` inside the packets) keeps running on its own — the service must map it
with its clock-offset estimator as it would on a vehicle.

* :class:`SimAutopilot` sends the packets' bytes unchanged over UDP (127.0.0.1) to the service at
  their re-timed receive times.  It reads what the service sends back: stream requests
  (``COMMAND_LONG`` SET_MESSAGE_INTERVAL / REQUEST_MESSAGE) are answered with a COMMAND_ACK (the
  recorded rates are what they are), REQUEST_DATA_STREAM is ignored (MAVLink has no reply for it),
  heartbeats and everything else are counted and ignored.
* :class:`SimCamera` is a ``frame_source`` for :func:`onboard.service.run_service`: a thread decodes
  frame k ahead of time, waits for its re-timed capture time, stamps it with that time on the
  companion clock (however late the decoder delivers it) and puts it in the newest-frame slot.
  ``Frame.index`` is the generated frame index, so results map to the ground truth by index;
  ``deliveries`` records which generated frame went out when, and how late.  ``speed`` > 1 delivers the frames faster than they were generated
  (a load test: 2.0 turns the 15 fps rig into 30 fps; telemetry still plays in real time).
* :func:`select_target_blocking` is the ground-side operator: it listens on the downlink, waits until
  a PREVIEW of a frame at or after a given one has arrived (the picture a ground station shows), and
  selects the target with a real MAV_CMD_CAMERA_TRACK_RECTANGLE: normalised coordinates of the
  ground-truth box *of the frame in that preview* — not of the frame the camera has now — sent to the
  service's camera component, then waits for the COMMAND_ACK.  The command carries no frame index;
  the service stamps it with the last preview it sent, so this exercises the selection-lag path.

Only 127.0.0.1; no hardware.
"""

from __future__ import annotations

import asyncio
import csv
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from onboard.adapters.camera import NewestFrameSlot
from onboard.adapters.mavlink import companion_now_us
from onboard.adapters.recording import CorruptFrame, iter_frames, load_recording
from onboard.adapters.tlog import iter_tlog_packets
from onboard.core.types import Box, Frame

log = logging.getLogger(__name__)

STREAM_COMMANDS = (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE)


# --------------------------------------------------------------------------------------------
# The flight and its clock


@dataclass(frozen=True, slots=True)
class LiveFlight:
    """What the simulators play: packets and frame times on the recording's companion clock."""

    folder: Path
    packets: tuple[tuple[int, bytes], ...] = field(repr=False)
    frame_times_us: tuple[int, ...] = field(repr=False)
    fps: float

    @property
    def start_us(self) -> int:
        """The recording's first event (telemetry starts before the first frame)."""
        return min(self.packets[0][0] if self.packets else self.frame_times_us[0], self.frame_times_us[0])


def load_live_flight(folder: Path | str) -> LiveFlight:
    folder = Path(folder)
    packets = tuple(sorted(iter_tlog_packets(folder / "telemetry.tlog"), key=lambda p: p[0]))
    with open(folder / "frames.csv", newline="") as fh:
        times = tuple(int(row["t_us"]) for row in csv.DictReader(fh))
    from onboard.adapters.recording import load_camera_toml

    fps = load_camera_toml(folder / "camera.toml").fps
    return LiveFlight(folder, packets, times, fps)


@dataclass(frozen=True, slots=True)
class LiveClock:
    """``live_us = recorded_us + shift_us``; frames may be compressed in time by `speed` about the
    first frame (the load test), telemetry never is."""

    shift_us: int
    first_frame_us: int
    speed: float = 1.0

    @classmethod
    def starting_in(cls, flight: LiveFlight, lead_s: float, *, speed: float = 1.0) -> "LiveClock":
        """The flight's first event `lead_s` from now."""
        return cls(companion_now_us() + int(lead_s * 1e6) - flight.start_us, flight.frame_times_us[0], speed)

    def packet_us(self, recorded_us: int) -> int:
        return recorded_us + self.shift_us

    def frame_us(self, recorded_us: int) -> int:
        return self.first_frame_us + self.shift_us + int((recorded_us - self.first_frame_us) / self.speed)


async def _sleep_until_us(t_us: int) -> None:
    delay_s = (t_us - companion_now_us()) / 1e6
    if delay_s > 0:
        await asyncio.sleep(delay_s)


# --------------------------------------------------------------------------------------------
# Autopilot


@dataclass(slots=True)
class AutopilotStats:
    sent: int = 0
    late_max_ms: float = 0.0  # worst send lateness against the re-timed schedule
    received: int = 0
    stream_requests: int = 0
    acks_sent: int = 0
    data_stream_requests_ignored: int = 0


class _AutopilotProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: "SimAutopilot") -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr) -> None:
        self.owner._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # service not bound yet: the packet is lost
        pass


class SimAutopilot:
    """Sends a flight's MAVLink packets over UDP in real time (re-timed by `clock`)."""

    def __init__(self, flight: LiveFlight, clock: LiveClock, target: tuple[str, int]) -> None:
        self.flight = flight
        self.clock = clock
        self.target = target
        self.stats = AutopilotStats()
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        sysid = 1
        for _, pkt in flight.packets[:1]:
            sysid = pkt[5] if pkt[0] == 0xFD else pkt[3]
        self._tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self._transport: asyncio.DatagramTransport | None = None

    def _on_datagram(self, data: bytes, addr) -> None:
        try:
            msgs = self._rx.parse_buffer(data) or []
        except mavlink.MAVError:
            return
        for m in msgs:
            self.stats.received += 1
            t = m.get_type()
            if t == "COMMAND_LONG" and m.command in STREAM_COMMANDS and m.target_component in (0, 1):
                self.stats.stream_requests += 1
                ack = mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0,
                                                         m.get_srcSystem(), m.get_srcComponent())
                if self._transport is not None:
                    self._transport.sendto(bytes(ack.pack(self._tx)), addr)
                    self.stats.acks_sent += 1
            elif t == "REQUEST_DATA_STREAM":
                self.stats.data_stream_requests_ignored += 1

    async def run(self) -> None:
        """Play every packet, then return."""
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _AutopilotProtocol(self), local_addr=("127.0.0.1", 0))
        try:
            for recorded_us, packet in self.flight.packets:
                due_us = self.clock.packet_us(recorded_us)
                await _sleep_until_us(due_us)
                self._transport.sendto(packet, self.target)
                self.stats.sent += 1
                self.stats.late_max_ms = max(self.stats.late_max_ms, (companion_now_us() - due_us) / 1000.0)
        finally:
            self._transport.close()


# --------------------------------------------------------------------------------------------
# Camera


@dataclass(frozen=True, slots=True)
class Delivery:
    """Generated frame `index` went out at companion time `t_us` (its live capture time)."""

    index: int
    t_us: int
    late_ms: float


class SimCamera:
    """A FrameSource for run_service: the flight's frames at their re-timed capture times."""

    def __init__(self, folder: Path | str, slot: NewestFrameSlot, clock: LiveClock,
                 *, on_delivered: Callable[[Delivery], None] | None = None) -> None:
        self.folder = Path(folder)
        self.slot = slot
        self.clock = clock
        self.on_delivered = on_delivered
        self.deliveries: list[Delivery] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        try:
            recording = load_recording(self.folder)
            for item in iter_frames(recording):  # decoded ahead of its time, then held
                if self._stop.is_set():
                    return
                if isinstance(item, CorruptFrame):
                    continue  # a real camera would not hand out a frame it could not read
                due_us = self.clock.frame_us(item.t_us)
                delay_s = (due_us - companion_now_us()) / 1e6
                if delay_s > 0 and self._stop.wait(delay_s):
                    return
                # Stamped with its capture time, not its delivery: a camera exposes the frame at
                # that instant however late the simulator decodes it.  Stamping the delivery put
                # the decoder's lateness into the capture time: on the 2-core VM a 1280x720 FFV1
                # frame takes ~31 ms to decode, the live hover-yaw frames went out up to tens of
                # ms late, and their attitude was taken at the wrong instant (ego median 33 px,
                # 4.4 px replaying the same flight with its true capture times).
                now_us = companion_now_us()
                t_us = due_us
                self.slot.put(Frame(item.index, t_us, item.image))
                d = Delivery(item.index, t_us, (now_us - due_us) / 1000.0)
                self.deliveries.append(d)
                if self.on_delivered is not None:
                    self.on_delivered(d)
        finally:
            self.slot.close()


# --------------------------------------------------------------------------------------------
# Operator


@dataclass(frozen=True, slots=True)
class Selection:
    """The operator's pick: the frame shown, the box sent (pixels), the ACK and how long it took."""

    shown_frame: int
    box: Box
    rect_norm: tuple[float, float, float, float]
    ack_result: int | None
    ack_ms: float | None
    attempts: int
    results_seen: int


def rect_norm(box: Box, width_px: int, height_px: int) -> tuple[float, float, float, float]:
    """Pixel box (DESIGN.md pixel centres) → MAVLink normalised edges (x_norm = (x_px + 0.5) / W)."""
    x1 = (box.x_px + 0.5) / width_px
    y1 = (box.y_px + 0.5) / height_px
    x2 = (box.x_px + box.w_px + 0.5) / width_px
    y2 = (box.y_px + box.h_px + 0.5) / height_px
    return tuple(min(max(v, 0.0), 1.0) for v in (x1, y1, x2, y2))  # type: ignore[return-value]


def _recv(sock: socket.socket, deadline_s: float) -> bytes | None:
    timeout = deadline_s - time.monotonic()
    if timeout <= 0:
        return None
    sock.settimeout(timeout)
    try:
        return sock.recv(65536)
    except (socket.timeout, BlockingIOError):
        return None


def select_target_blocking(service: tuple[str, int], downlink: socket.socket, boxes: dict[int, Box],
                           width_px: int, height_px: int, *, after_frame: int,
                           target_system: int = 1, target_component: int = mavlink.MAV_COMP_ID_CAMERA,
                           timeout_s: float = 20.0, ack_timeout_s: float = 1.0,
                           attempts: int = 3) -> Selection:
    """The ground-side step (a plain blocking script: run it in a thread).

    Reads datagrams from `downlink` (a bound UDP socket) until a PREVIEW of a frame ≥ `after_frame`
    with a ground-truth box has been shown, sends MAV_CMD_CAMERA_TRACK_RECTANGLE with the box of
    that previewed frame to the camera component at `service`, and waits for its COMMAND_ACK
    (resending up to `attempts` times).  `results_seen` counts the results received meanwhile."""
    from onboard.wire import PreviewMessage, ResultMessage, WireDecoder

    wire = WireDecoder()
    deadline = time.monotonic() + timeout_s
    shown = None
    seen = 0
    while shown is None:
        data = _recv(downlink, deadline)
        if data is None:
            raise TimeoutError(f"no frame >= {after_frame} shown on the downlink within {timeout_s:g} s")
        for m in wire.feed(data):
            if isinstance(m, ResultMessage):
                seen += 1
            elif isinstance(m, PreviewMessage) and m.frame >= after_frame and m.frame in boxes:
                shown = m.frame  # what the operator looks at when drawing the box
    box = boxes[shown]
    rect = rect_norm(box, width_px, height_px)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        gcs.bind(("127.0.0.1", 0))
        tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        rx = mavlink.MAVLink(None)
        rx.robust_parsing = True
        for attempt in range(1, attempts + 1):
            cmd = mavlink.MAVLink_command_long_message(
                target_system, target_component, mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, attempt - 1,
                *rect, 0.0, 0.0, 0.0)
            sent = time.monotonic()
            gcs.sendto(bytes(cmd.pack(tx)), service)
            ack_deadline = sent + ack_timeout_s
            while (data := _recv(gcs, ack_deadline)) is not None:
                for m in rx.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE:
                        return Selection(shown, box, rect, int(m.result), (time.monotonic() - sent) * 1e3,
                                         attempt, seen)
        return Selection(shown, box, rect, None, None, attempts, seen)
    finally:
        gcs.close()


def drain_downlink(downlink: socket.socket, stop: threading.Event) -> int:
    """Keep reading (and counting) result datagrams until `stop` — the ground station's display."""
    n = 0
    downlink.settimeout(0.1)
    while not stop.is_set():
        try:
            downlink.recv(65536)
            n += 1
        except (socket.timeout, BlockingIOError):
            continue
        except OSError:
            break
    return n


# --------------------------------------------------------------------------------------------
# The whole live path on loopback


@dataclass(frozen=True, slots=True)
class LiveRun:
    """What one live run produced: the service's summary, the pieces' counters, the log."""

    summary: object  # onboard.service.ServiceSummary
    mcap_path: Path
    selection: Selection | None
    deliveries: tuple[Delivery, ...]
    autopilot: AutopilotStats
    downlink_results: int
    peak_rss_mb: float
    wall_s: float


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peak_rss_mb() -> float:
    """Peak resident set of this process (VmHWM), MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def service_config(flight: LiveFlight, out_dir: Path, *, mavlink_port: int, downlink_port: int,
                   speed: float = 1.0, sections: dict | None = None):
    """The service's config for a simulated flight: udpin on loopback, the recording's camera at
    `speed` × its fps (the budget's period follows), downlink to a local port, logs in `out_dir`."""
    from onboard.adapters.recording import load_camera_toml
    from onboard.config import config_from_dict

    cam = load_camera_toml(flight.folder / "camera.toml")
    doc = {
        "mavlink": {"connection": f"udpin:127.0.0.1:{mavlink_port}", "request_streams": True},
        "camera": {"source": f"sim:{flight.folder}", "width": cam.width_px, "height": cam.height_px,
                   "fx": cam.fx_px, "fy": cam.fy_px, "cx": cam.cx_px, "cy": cam.cy_px,
                   "mount_yaw_deg": math.degrees(cam.mount_yaw_rad), "fps": cam.fps * speed},
        "downlink": {"enabled": True, "host": "127.0.0.1", "port": downlink_port},
        "log": {"dir": str(out_dir), "mcap": True, "state_dir": str(out_dir / "state")},
    }
    for k, v in (sections or {}).items():
        doc[k] = dict(v)
    return config_from_dict(doc, name="sim live config", base_dir=str(out_dir))


def run_live(folder: Path | str, out_dir: Path | str, *, speed: float = 1.0, select_after_s: float = 1.0,
             lead_s: float = 0.3, sections: dict | None = None,
             boxes: dict[int, Box] | None = None) -> LiveRun:
    """Play the generated flight in `folder` live through :func:`onboard.service.run_service`.

    The autopilot and camera are re-timed to start `lead_s` from now; the operator selects the
    target (ground-truth `boxes`, by generated frame index; loaded from ``gt/boxes.csv`` if None) once
    the frame `select_after_s` into the video is shown; the run ends when the last frame is processed.
    The MCAP log (``out_dir/flight-*.mcap``) records every engine setting in ``config.json``."""
    from onboard.service import single_thread_compute

    single_thread_compute()  # OpenCV's worker threads make the engine's results irreproducible
    return asyncio.run(_run_live(Path(folder), Path(out_dir), speed=speed, select_after_s=select_after_s,
                                 lead_s=lead_s, sections=sections or {}, boxes=boxes))


async def _run_live(folder: Path, out_dir: Path, *, speed: float, select_after_s: float, lead_s: float,
                    sections: dict, boxes: dict[int, Box] | None) -> LiveRun:
    from onboard.adapters.mcap_log import McapLogger, engine_record
    from onboard.service import run_service

    if boxes is None:
        from onboard.evaluate import load_ground_truth

        boxes = load_ground_truth(folder).boxes
    out_dir.mkdir(parents=True, exist_ok=True)
    flight = load_live_flight(folder)
    mav_port, dl_port = free_udp_port(), free_udp_port()
    cfg = service_config(flight, out_dir, mavlink_port=mav_port, downlink_port=dl_port, speed=speed,
                         sections=sections)
    camera = cfg.camera.model()
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    mcap_path = out_dir / f"flight-{stamp}.mcap"
    logger = McapLogger(mcap_path, camera=camera, config={
        "mavlink": cfg.mavlink.connection, "camera": cfg.camera.source, "sim": str(folder),
        **engine_record(cfg.engine_config())})

    # The kernels first (numba compiles them on a first run, ~20 s, then loads them from its cache
    # in under a second): a real service starts before take-off, and a flight whose clock ran
    # during the compile would be mostly dropped frames.  The service's own warm-up is then free.
    # The compile runs in a child process, as the service's does: in this one it kept the
    # compiler's ~150 MB for the whole flight (the demo's peak RSS with an empty numba cache:
    # 564 MB compiling here, 419 MB with the compile in the child).
    from onboard.kernel_warm_up import WarmUpChild
    from onboard.service import warm_up_compute

    await asyncio.to_thread(warm_up_compute, camera, cfg.engine_config(), child=WarmUpChild())
    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the ground station's downlink port
    ground.bind(("127.0.0.1", dl_port))
    t_start = time.monotonic()
    clock = LiveClock.starting_in(flight, lead_s, speed=speed)
    cameras: list[SimCamera] = []

    def frame_source(slot: NewestFrameSlot) -> SimCamera:
        cameras.append(SimCamera(folder, slot, clock))
        return cameras[-1]

    autopilot = SimAutopilot(flight, clock, ("127.0.0.1", mav_port))
    stop = asyncio.Event()
    drain_stop = threading.Event()
    first = min(boxes) if boxes else 0
    after_frame = first + int(round(select_after_s * flight.fps))
    selection: Selection | None = None
    drained = 0
    try:
        service_task = asyncio.create_task(run_service(cfg, stop=stop, frame_source=frame_source,
                                                       service_log=logger))
        autopilot_task = asyncio.create_task(autopilot.run())
        try:
            selection = await asyncio.to_thread(
                select_target_blocking, ("127.0.0.1", mav_port), ground, boxes, camera.width_px,
                camera.height_px, after_frame=after_frame,
                timeout_s=lead_s + (flight.frame_times_us[0] - flight.start_us) / 1e6 + select_after_s / speed + 10.0)
        except TimeoutError as exc:
            log.warning("operator: %s", exc)
        drain = asyncio.create_task(asyncio.to_thread(drain_downlink, ground, drain_stop))
        summary = await service_task
        drain_stop.set()
        drained = await drain
        autopilot_task.cancel()
        try:
            await autopilot_task
        except asyncio.CancelledError:
            pass
    finally:
        drain_stop.set()
        ground.close()
    return LiveRun(summary=summary, mcap_path=mcap_path, selection=selection,
                   deliveries=tuple(cameras[0].deliveries) if cameras else (), autopilot=autopilot.stats,
                   downlink_results=drained + (selection.results_seen if selection else 0),
                   peak_rss_mb=peak_rss_mb(), wall_s=time.monotonic() - t_start)
