"""Third-party peers for the interoperability test (tests/test_mavsdk_interop.py).

* :class:`MavsdkCamera` — MAVSDK's own ``CameraServer`` (the native libcmavsdk binding, mavsdk 4.x) as a
  reference MAVLink camera on a UDP port: it answers tracking commands the way an application built on
  MAVSDK would (``CameraFeedback.OK``, then reports the rectangle / "off" through the status setters).
* :class:`Gcs` — a pymavlink ground station on its own UDP socket: sends one fixed command sequence
  (optionally MAVLink-2 signed) to a camera at (system 1, component 100) and records what came back as
  a :class:`Transcript` of plain values, so two cameras' transcripts can be compared field by field.
* :class:`MavsdkGcs` — MAVSDK as a *client* (component type GROUND_STATION): discovery of the camera
  component, MAVSDK's Camera plugin (CAMERA_INFORMATION) and ``mavlink_direct`` for commands.

Blocking sockets and MAVSDK callback threads only; the caller bounds every wait.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

CAMERA_SYSTEM_ID = 1
CAMERA_COMPONENT_ID = mavlink.MAV_COMP_ID_CAMERA  # 100
SIGNING_EPOCH_S = 1420070400  # 2015-01-01, the MAVLink signing epoch


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------------ the sequence


@dataclass(frozen=True, slots=True)
class Step:
    name: str
    command: int
    params: tuple[float, ...]


RECT = (0.25, 0.40, 0.33, 0.50)  # a valid normalised box: 13x12 px on a 160x120 image
SEQUENCE: tuple[Step, ...] = (
    Step("request CAMERA_INFORMATION", mavlink.MAV_CMD_REQUEST_MESSAGE,
         (mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION,)),
    Step("stream tracking status 10 Hz", mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
         (mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS, 100_000)),
    Step("track rectangle", mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, RECT),
    Step("track point", mavlink.MAV_CMD_CAMERA_TRACK_POINT, (0.5, 0.5, 0.05)),
    Step("stop tracking", mavlink.MAV_CMD_CAMERA_STOP_TRACKING, ()),
    Step("request CAMERA_TRACKING_IMAGE_STATUS", mavlink.MAV_CMD_REQUEST_MESSAGE,
         (mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS,)),
    Step("track inverted rectangle", mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, (0.9, 0.9, 0.1, 0.1)),
    Step("unsupported command (NAV_TAKEOFF)", mavlink.MAV_CMD_NAV_TAKEOFF, ()),
    Step("stop the status stream", mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
         (mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS, -1)),
)


@dataclass(frozen=True, slots=True)
class StatusView:
    """CAMERA_TRACKING_IMAGE_STATUS reduced to what both sides define."""

    tracking_status: int
    tracking_mode: int
    rect: tuple[float, float, float, float]

    @classmethod
    def of(cls, m) -> "StatusView":
        return cls(m.tracking_status, m.tracking_mode, (m.rec_top_x, m.rec_top_y, m.rec_bottom_x, m.rec_bottom_y))


@dataclass(frozen=True, slots=True)
class Reply:
    """What one step got: the COMMAND_ACK (None when none came) and the camera's messages after it."""

    step: str
    command: int
    ack_result: int | None
    ack_progress: int | None
    ack_target: tuple[int, int] | None
    messages: frozenset[str]  # message types from the camera between this command and the next
    status_count: int  # CAMERA_TRACKING_IMAGE_STATUS received in that window
    status_after_ack: int  # of those, how many came after the ack
    last_status: StatusView | None


@dataclass(slots=True)
class Transcript:
    heartbeat: tuple[int, int, int, int] | None = None  # (system, component, type, autopilot)
    camera_information: dict | None = None  # flags, resolution, vendor
    replies: list[Reply] = field(default_factory=list)

    def reply(self, step: str) -> Reply:
        return next(r for r in self.replies if r.step == step)


# ------------------------------------------------------------------------------------ pymavlink GCS


class Gcs:
    """A pymavlink ground station (system 255, component 190) talking to one UDP camera."""

    def __init__(self, camera_port: int, *, key: bytes | None = None, link_id: int = 7) -> None:
        self.addr = ("127.0.0.1", camera_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        if key is not None:  # MAVLink 2 signing on the codec (pymavlink's codec has no setup helper)
            sig = self.tx.signing
            sig.secret_key, sig.sign_outgoing, sig.link_id = key, True, link_id
            sig.timestamp = int((time.time() - SIGNING_EPOCH_S) * 100_000)  # 10 us units since 2015
        self.rx = mavlink.MAVLink(None)  # parses signed and unsigned alike (no key: no check)
        self._next_hb_s = 0.0

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        buf = bytes(msg.pack(self.tx))
        self.tx.seq = (self.tx.seq + 1) % 256
        self.sock.sendto(buf, self.addr)

    def command(self, command: int, params: tuple[float, ...]) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(CAMERA_SYSTEM_ID, CAMERA_COMPONENT_ID, command, 0, *p))

    def _heartbeat_if_due(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb_s:  # 1 Hz, as a GCS does, so neither side times us out
            self._next_hb_s = now + 1.0
            self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                        0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def receive(self, duration_s: float, until=None) -> list:
        """Camera messages for up to `duration_s` (stops early once `until(messages)` is true)."""
        out: list = []
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self._heartbeat_if_due()
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for m in self.rx.parse_buffer(data) or []:
                if (m.get_srcSystem(), m.get_srcComponent()) == (CAMERA_SYSTEM_ID, CAMERA_COMPONENT_ID):
                    out.append(m)
            if until is not None and until(out):
                break
        return out

    def run_sequence(self, *, discover_s: float = 10.0, ack_wait_s: float = 2.0,
                     settle_s: float = 0.35) -> Transcript:
        """HEARTBEAT until the camera's heartbeat comes back, then every step of SEQUENCE in order."""
        t = Transcript()
        got = self.receive(discover_s, until=lambda ms: any(m.get_type() == "HEARTBEAT" for m in ms))
        hb = next((m for m in got if m.get_type() == "HEARTBEAT"), None)
        if hb is None:
            return t
        t.heartbeat = (hb.get_srcSystem(), hb.get_srcComponent(), hb.type, hb.autopilot)
        for step in SEQUENCE:
            self.command(step.command, step.params)

            def acked(ms, cmd=step.command):
                return any(m.get_type() == "COMMAND_ACK" and m.command == cmd for m in ms)

            msgs = self.receive(ack_wait_s, until=acked)
            msgs += self.receive(settle_s)  # what the command caused (CAMERA_INFORMATION, the stream)
            ack = next((m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == step.command), None)
            statuses = [m for m in msgs if m.get_type() == "CAMERA_TRACKING_IMAGE_STATUS"]
            after = msgs[msgs.index(ack) + 1:] if ack is not None else []
            info = next((m for m in msgs if m.get_type() == "CAMERA_INFORMATION"), None)
            if info is not None and t.camera_information is None:
                t.camera_information = {
                    "flags": info.flags, "resolution_px": (info.resolution_h, info.resolution_v),
                    "vendor": bytes(info.vendor_name).rstrip(b"\0").decode("utf-8", "replace")}
            t.replies.append(Reply(
                step=step.name, command=step.command,
                ack_result=None if ack is None else ack.result,
                ack_progress=None if ack is None else ack.progress,
                ack_target=None if ack is None else (ack.target_system, ack.target_component),
                messages=frozenset(m.get_type() for m in msgs),
                status_count=len(statuses),
                status_after_ack=sum(m.get_type() == "CAMERA_TRACKING_IMAGE_STATUS" for m in after),
                last_status=StatusView.of(statuses[-1]) if statuses else None))
        return t


# ------------------------------------------------------------------------------------ MAVSDK camera


class MavsdkCamera:
    """MAVSDK's CameraServer on ``udpin://127.0.0.1:port`` (system 1, component 100 by default)."""

    def __init__(self, port: int, *, width_px: int = 160, height_px: int = 120) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.camera_server.camera_server import CameraServer, Information

        self.commands: list[tuple[str, tuple[float, ...]]] = []
        self._lock = threading.Lock()
        config = Configuration.create_with_component_type(ComponentType.CAMERA)
        self.system_id, self.component_id = config.system_id, config.component_id
        self.mavsdk = Mavsdk(config)
        config.destroy()
        try:
            result = self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            if int(result) != 0:  # ConnectionResult.SUCCESS
                raise RuntimeError(f"mavsdk add_any_connection: {result!r}")
            self.server = CameraServer(self.mavsdk.server_component())
            self.server.set_information(Information(
                vendor_name="mavsdk-peer", model_name="CameraServer", firmware_version="1.0.0",
                horizontal_resolution_px=width_px, vertical_resolution_px=height_px))
            self.server.subscribe_tracking_rectangle_command(self._on_rectangle)
            self.server.subscribe_tracking_point_command(self._on_point)
            self.server.subscribe_tracking_off_command(self._on_off)
        except BaseException:
            self.mavsdk.destroy()
            raise

    # MAVSDK leaves the answer to the application: accept, as our service does for a valid ROI, and
    # report the rectangle.  The C API has no point-status setter (only rectangle and off).
    def _on_rectangle(self, rect, _ud) -> None:
        from mavsdk.plugins.camera_server.camera_server import CameraFeedback

        with self._lock:
            self.commands.append(("rectangle", (rect.top_left_corner_x, rect.top_left_corner_y,
                                                rect.bottom_right_corner_x, rect.bottom_right_corner_y)))
        self.server.respond_tracking_rectangle_command(CameraFeedback.OK)
        self.server.set_tracking_rectangle_status(rect)

    def _on_point(self, point, _ud) -> None:
        from mavsdk.plugins.camera_server.camera_server import CameraFeedback

        with self._lock:
            self.commands.append(("point", (point.point_x, point.point_y, point.radius)))
        self.server.respond_tracking_point_command(CameraFeedback.OK)

    def _on_off(self, _data, _ud) -> None:
        from mavsdk.plugins.camera_server.camera_server import CameraFeedback

        with self._lock:
            self.commands.append(("off", ()))
        self.server.respond_tracking_off_command(CameraFeedback.OK)
        self.server.set_tracking_off_status()

    def close(self) -> None:
        self.mavsdk.destroy()

    def __enter__(self) -> "MavsdkCamera":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------ MAVSDK client


class MavsdkGcs:
    """MAVSDK as a ground station on ``udpout://127.0.0.1:port`` (it sends the first heartbeat)."""

    def __init__(self, port: int) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk

        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self.mavsdk = Mavsdk(config)
        config.destroy()
        self.statuses: list[dict] = []
        self._lock = threading.Lock()
        result = self.mavsdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        if int(result) != 0:
            self.mavsdk.destroy()
            raise RuntimeError(f"mavsdk add_any_connection: {result!r}")
        self.system = None
        self.camera = None
        self.direct = None

    def wait_for_camera(self, timeout_s: float) -> dict | None:
        """The first system that has a camera component: its ids, as MAVSDK sees them."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for system in self.mavsdk.get_systems():
                if system.has_camera():
                    self.system = system
                    return {"system_id": system.get_system_id(), "component_ids": system.component_ids(),
                            "has_camera": True, "has_autopilot": system.has_autopilot(),
                            "is_connected": system.is_connected()}
            time.sleep(0.05)
        return None

    def camera_list(self, timeout_s: float) -> list:
        """MAVSDK's Camera plugin view: it requests CAMERA_INFORMATION itself (unsigned)."""
        from mavsdk.plugins.camera.camera import Camera

        if self.camera is None:
            self.camera = Camera(self.system)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            cams = self.camera.camera_list().cameras
            if cams:
                return cams
            time.sleep(0.05)
        return []

    def _direct(self):
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirect

        if self.direct is None:
            self.direct = MavlinkDirect(self.system)
            self.direct.subscribe_message("CAMERA_TRACKING_IMAGE_STATUS", self._on_status)
        return self.direct

    def _on_status(self, msg, _ud) -> None:
        with self._lock:
            self.statuses.append(json.loads(msg.fields_json))

    def send_command(self, command: int, *params: float) -> int | None:
        """COMMAND_LONG through MAVSDK (it retransmits); the ack's MAV_RESULT, or None when none came."""
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirectError, MavlinkMessage

        p = list(params) + [0.0] * (7 - len(params))
        fields = {"target_system": CAMERA_SYSTEM_ID, "target_component": CAMERA_COMPONENT_ID,
                  "command": command, "confirmation": 0}
        fields.update({f"param{i + 1}": (0.0 if not math.isfinite(v) else float(v)) for i, v in enumerate(p)})
        msg = MavlinkMessage(message_name="COMMAND_LONG", system_id=245, component_id=190,
                             target_system_id=CAMERA_SYSTEM_ID, target_component_id=CAMERA_COMPONENT_ID,
                             fields_json=json.dumps(fields))
        try:
            ack = self._direct().send_command(msg)
        except MavlinkDirectError:
            return None
        return int(json.loads(ack.fields_json)["result"])

    def status_snapshot(self) -> list[dict]:
        with self._lock:
            return list(self.statuses)

    def close(self) -> None:
        self.mavsdk.destroy()

    def __enter__(self) -> "MavsdkGcs":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
