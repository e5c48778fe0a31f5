"""The ground station's only socket code: the UDP downlink receiver and the MAVLink vehicle link.

Theory of operation
-------------------
Both are thin asyncio datagram shells around sans-I/O codecs:

* :class:`DownlinkReceiver` feeds every datagram to :class:`onboard.wire.WireDecoder` (which counts and
  drops garbage, duplicates and CRC failures, tracks loss and reordering, reassembles previews) and
  hands the decoded messages to the :class:`~groundstation.link_model.LinkModel` with the monotonic
  receive time.  Nothing a datagram contains can raise out of it.
* :class:`VehicleLink` carries MAVLink to the vehicle (``udpout:HOST:PORT`` sends to a fixed peer,
  its name looked up off the loop and retried until it resolves, from a socket of the peer's
  address family (IPv4 or IPv6, reopened if a name's number turns out to be of the other),
  ``udpin:HOST:PORT`` listens and answers whoever spoke last), parses with the
  :class:`~groundstation.commands.CommandSender`'s codec (signature-checked when a key is set),
  resolves COMMAND_ACKs, and turns vehicle telemetry into plain values for the model (pymavlink
  types stop here).  It sends a GCS HEARTBEAT once a second and asks the camera for
  CAMERA_INFORMATION (image size) and a 5 Hz CAMERA_TRACKING_IMAGE_STATUS stream until it answers.
  A datagram the socket refuses to send is counted in ``send_errors``, not in ``sent``, and each
  kind of refusal is said once on stderr.
"""

from __future__ import annotations

import asyncio
import math
import socket
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

from pymavlink.dialects.v20 import common as mavlink

from onboard.adapters.lookup import NameLookup, is_ipv6, is_numeric, udp_socket_for
from onboard.wire import WireDecoder

from .commands import CommandSender
from .link_model import CameraTracking, LinkModel

Clock = Callable[[], float]


class DownlinkReceiver(asyncio.DatagramProtocol):
    """Onboard results / preview / status datagrams -> decoder -> model."""

    def __init__(self, model: LinkModel, clock: Clock = time.monotonic) -> None:
        self.model = model
        self.clock = clock
        self.decoder = WireDecoder()
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        now = self.clock()
        msgs = self.decoder.feed(data)
        # the counts first: a restart the decoder saw in this datagram drops the old run's results
        # before the new run's first message is kept (LinkModel.on_datagram)
        self.model.on_datagram(now, self.decoder.stats)
        for msg in msgs:
            self.model.on_message(msg, now)

    def error_received(self, exc: Exception) -> None:  # type: ignore[override]
        pass  # ICMP errors on UDP are not the receiver's business; loss shows in the model

    @property
    def port(self) -> int:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[1]


async def open_downlink(model: LinkModel, host: str, port: int,
                        clock: Clock = time.monotonic) -> DownlinkReceiver:
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(
        lambda: DownlinkReceiver(model, clock), local_addr=(host, port))
    return proto  # type: ignore[return-value]


@dataclass(frozen=True, slots=True)
class Endpoint:
    mode: str  # "udpin" | "udpout"
    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> "Endpoint":
        """``udpout:HOST:PORT`` (default when no prefix) or ``udpin:HOST:PORT``."""
        mode, rest = "udpout", text
        if ":" in text and text.split(":", 1)[0] in ("udpin", "udpout", "udp"):
            mode, rest = text.split(":", 1)
            mode = "udpout" if mode == "udp" else mode
        host, sep, port_s = rest.rpartition(":")
        if not sep or not host:
            raise ValueError(f"vehicle endpoint must be [udpin:|udpout:]HOST:PORT, got {text!r}")
        if ":" in host and not is_ipv6(host):
            # "tcp:127.0.0.1:5760" was taken for the host "tcp:127.0.0.1", and commands timed out
            raise ValueError(f"vehicle endpoint must be udpout:HOST:PORT or udpin:HOST:PORT (the "
                             f"ground station speaks MAVLink over UDP), got {text!r}")
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host  # [::1]
        try:
            port = int(port_s)
        except ValueError:
            raise ValueError(f"vehicle endpoint port must be a number, got {text!r}") from None
        if not 0 < port < 65536:
            raise ValueError(f"vehicle endpoint port must be 1..65535, got {port}")
        return cls(mode, host, port)


_TRACK_STATUS = {
    mavlink.CAMERA_TRACKING_STATUS_FLAGS_IDLE: "idle",
    mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE: "active",
    mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR: "error",
}
_TRACK_MODE = {
    mavlink.CAMERA_TRACKING_MODE_NONE: "none",
    mavlink.CAMERA_TRACKING_MODE_POINT: "point",
    mavlink.CAMERA_TRACKING_MODE_RECTANGLE: "rectangle",
}


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def vehicle_fields(msg: Any) -> dict | None:
    """Telemetry fields for the model from one vehicle message (None: nothing for us)."""
    t = msg.get_type()
    if t == "GLOBAL_POSITION_INT":
        return {"altitude_m": msg.relative_alt / 1000.0, "lat_deg": msg.lat / 1e7, "lon_deg": msg.lon / 1e7,
                **({"yaw_deg": msg.hdg / 100.0} if msg.hdg != 65535 else {})}
    if t == "ATTITUDE":
        return {"yaw_deg": math.degrees(msg.yaw) % 360.0}
    if t == "GPS_RAW_INT":
        return {"gps_fix": int(msg.fix_type),
                **({"satellites": int(msg.satellites_visible)} if msg.satellites_visible != 255 else {})}
    if t == "SYS_STATUS":
        out: dict = {}
        if msg.battery_remaining >= 0:
            out["battery_pct"] = float(msg.battery_remaining)
        if msg.voltage_battery != 65535:
            out["battery_v"] = msg.voltage_battery / 1000.0
        return out
    if t == "BATTERY_STATUS":
        return {"battery_pct": float(msg.battery_remaining)} if msg.battery_remaining >= 0 else {}
    if t == "HEARTBEAT":
        return {}
    return None


def tracking_from(msg: Any) -> CameraTracking:
    rect = tuple(_num(v) for v in (msg.rec_top_x, msg.rec_top_y, msg.rec_bottom_x, msg.rec_bottom_y))
    point = tuple(_num(v) for v in (msg.point_x, msg.point_y))
    return CameraTracking(
        status=_TRACK_STATUS.get(msg.tracking_status, "error"),
        mode=_TRACK_MODE.get(msg.tracking_mode, "none"),
        rect=None if None in rect else rect,  # type: ignore[arg-type]
        point=None if None in point else point,  # type: ignore[arg-type]
    )


class VehicleLink(asyncio.DatagramProtocol):
    """MAVLink over UDP to the vehicle's camera component (see module docstring)."""

    def __init__(self, model: LinkModel, sender: CommandSender, endpoint: Endpoint,
                 clock: Clock = time.monotonic) -> None:
        self.model = model
        self.sender = sender
        self.endpoint = endpoint
        self.clock = clock
        self.transport: asyncio.DatagramTransport | None = None
        # udpout: the number `run()` looks the host up to (a name in `sendto` was looked up on
        # the loop's thread for every datagram, and one that did not resolve was dropped unsaid)
        self.peer: tuple[str, int] | None = None
        self.peer_problem: str | None = None  # why udpout's host has no number yet
        self._look_up = NameLookup(socket.SOCK_DGRAM)
        self.camera_heard = False
        self.status_heard_s: float | None = None  # the last CAMERA_TRACKING_IMAGE_STATUS
        self.sent = 0  # datagrams the socket took
        self.send_errors = 0  # datagrams it refused (or errors it reported after taking them)
        self.send_problem: str | None = None  # the latest of those, in words
        self._send_problems_said: set[tuple[str, int | None]] = set()

    # ---------------------------------------------------------------------------- asyncio

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        now = self.clock()
        msgs = list(self.sender.parse(data))
        # udpin: answer where the vehicle speaks from; any datagram (a port scan, a stray
        # ground tool) used to take the commands' address over
        if self.endpoint.mode == "udpin" and any(
                m.get_srcSystem() == self.sender.target_system for m in msgs):
            self.peer = addr
        for msg in msgs:
            self._handle(msg, now)

    def error_received(self, exc: Exception) -> None:  # type: ignore[override]
        """asyncio hands a send the socket refused here, not to the sender (an IPv6 peer from an
        IPv4 socket, a broadcast address, no route to the host, a firewall).  This used to pass,
        while `sent` counted every such datagram and the station looked as if it spoke to the
        vehicle; now it is counted in `send_errors` and each kind is said once on stderr (not on
        every heartbeat, for as long as it lasts).  A peer that is not listening (yet) does not
        come here on Linux (ICMP errors reach only a connected socket): the vehicle alarm shows it."""
        self.send_errors += 1
        self.send_problem = str(getattr(exc, "strerror", None) or exc)
        kind = (type(exc).__name__, getattr(exc, "errno", None))
        if kind not in self._send_problems_said:
            self._send_problems_said.add(kind)
            to = "the vehicle" if self.peer is None else _address_text(self.peer)
            print(f"groundstation: warning: --vehicle {endpoint_text(self.endpoint)}: cannot send to "
                  f"{to} ({self.send_problem}); such datagrams are dropped and counted, and this is "
                  f"said only once", file=sys.stderr, flush=True)

    def transmit(self, data: bytes) -> bool:
        """Send one datagram to the peer: True when the socket took it, False (and not counted in
        `sent`) when there is no socket or peer yet, or the socket refused it."""
        if self.transport is None or self.peer is None or self.transport.is_closing():
            return False
        errors = self.send_errors
        # a refusal comes back through error_received before sendto returns
        self.transport.sendto(data, self.peer)
        if self.send_errors != errors:
            return False
        self.sent += 1
        return True

    async def _open_socket(self, peer_host: str | None = None) -> None:
        """udpout: (re)open the socket, of `peer_host`'s address family (a number; None: IPv4,
        the guess for a name not looked up yet).  It was always bound to 0.0.0.0, and an IPv6 peer
        (``udpout:[::1]:P``, a name with only IPv6 addresses) was sent nothing, silently."""
        family, local_host = _socket_for(peer_host, self.endpoint.host)
        old = self.transport
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=(local_host, 0), family=family)
        if old is not None and old is not self.transport:
            old.close()

    def _socket_family(self) -> int | None:
        sock = None if self.transport is None else self.transport.get_extra_info("socket")
        return None if sock is None else sock.family

    # ---------------------------------------------------------------------------- messages

    def _handle(self, msg: Any, now: float) -> None:
        if msg.get_srcSystem() != self.sender.target_system:
            return
        self.sender.on_message(msg)
        t = msg.get_type()
        if msg.get_srcComponent() == self.sender.target_component:
            self.camera_heard = True
            if t == "CAMERA_TRACKING_IMAGE_STATUS":
                self.status_heard_s = now
                self.model.on_tracking(tracking_from(msg), now)
                return
            if t == "CAMERA_INFORMATION":
                self.model.on_image_size(msg.resolution_h, msg.resolution_v)
            if t == "STATUSTEXT":  # the reason the camera gives after a DENIED
                text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
                self.model.on_camera_text(text.rstrip("\x00").strip(), now)
        fields = vehicle_fields(msg)
        if fields is not None:
            self.model.on_vehicle(now, **fields)

    @property
    def status_streaming(self) -> bool:
        """Whether the camera's 5 Hz tracking status is coming (heard within the model's
        `lost_after_s`).  Asked for until it comes, and again when it stops: a camera that
        restarted streams nothing until asked, and it was asked only once."""
        return (self.status_heard_s is not None
                and self.clock() - self.status_heard_s <= self.model.lost_after_s)

    async def _find_peer(self, period_s: float) -> None:
        """udpout: look the host up until it resolves (said once on stderr, and when it does), and
        send from a socket of its number's family (see `_open_socket`)."""
        while self.peer is None:
            try:
                peer = await self._look_up((self.endpoint.host, self.endpoint.port))
            except OSError as exc:
                if self.peer_problem is None:
                    self.peer_problem = f"host {self.endpoint.host} does not resolve ({exc.strerror or exc})"
                    print(f"groundstation: warning: --vehicle udpout:{self.endpoint.host}:{self.endpoint.port}: "
                          f"{self.peer_problem}; nothing goes to the vehicle until it does (retrying "
                          f"every {period_s:g} s)", file=sys.stderr, flush=True)
                await asyncio.sleep(period_s)
                continue
            family, _ = _socket_for(peer[0], self.endpoint.host)
            current = self._socket_family()
            if current is not None and current != family:
                # a name opened as IPv4 (the guess) whose number is IPv6: from that socket nothing
                # would leave.  Reopened before the peer is set, so that no datagram (a command
                # from the page meanwhile) is tried from the old one.
                try:
                    await self._open_socket(peer[0])
                except OSError as exc:  # IPv6 off on this host: each send's error says it, counted
                    print(f"groundstation: warning: --vehicle {endpoint_text(self.endpoint)}: cannot "
                          f"open a socket for {peer[0]} ({exc.strerror or exc})", file=sys.stderr, flush=True)
            self.peer = peer
        if self.peer_problem is not None:
            print(f"groundstation: --vehicle {self.endpoint.host} resolves now ({self.peer[0]})",
                  file=sys.stderr, flush=True)
            self.peer_problem = None

    async def run(self, period_s: float = 1.0) -> None:
        """Heartbeat, and ask the camera for its size and tracking stream until it answers."""
        if self.endpoint.mode == "udpout":
            await self._find_peer(period_s)
        while True:
            self.transmit(self.sender.heartbeat())
            if self.model.image_size is None:
                self.transmit(self.sender.request_message(mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION))
            if not self.status_streaming:
                self.transmit(self.sender.set_message_interval(
                    mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS, 200_000))
            await asyncio.sleep(period_s)


def _socket_for(peer_host: str | None, endpoint_host: str) -> tuple[int, str]:
    """udpout: the address family and local address for a socket that sends to `peer_host` (a
    number; None: not looked up yet, taken for IPv4): its family's loopback for a peer on the
    loopback, so that nothing from the network reaches the socket, else any address."""
    if peer_host is None:
        return socket.AF_INET, "127.0.0.1" if endpoint_host == "localhost" else "0.0.0.0"
    return udp_socket_for(peer_host)


def _address_text(address: tuple) -> str:
    host, port = address[0], address[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def endpoint_text(endpoint: Endpoint) -> str:
    """``udpout:HOST:PORT`` as given on the command line (an IPv6 host in brackets)."""
    return f"{endpoint.mode}:{_address_text((endpoint.host, endpoint.port))}"


async def open_vehicle_link(model: LinkModel, sender: CommandSender, endpoint: Endpoint,
                            clock: Clock = time.monotonic) -> VehicleLink:
    """The link, its socket open: udpin bound to the endpoint; udpout of the peer's address family
    when the host is a number (the peer is known at once), else IPv4 until `run` has looked the name
    up (which does not hold the start up, and reopens the socket if the number is IPv6)."""
    loop = asyncio.get_running_loop()
    link = VehicleLink(model, sender, endpoint, clock)
    if endpoint.mode == "udpin":
        await loop.create_datagram_endpoint(lambda: link, local_addr=(endpoint.host, endpoint.port))
    elif is_numeric(endpoint.host):
        link.peer = (endpoint.host, endpoint.port)
        await link._open_socket(endpoint.host)
    else:
        await link._open_socket(None)
    return link
