"""MAVLink camera-tracking commands from the ground: validated, optionally signed, acknowledged.

Theory of operation
-------------------
:func:`validate_rectangle` / :func:`validate_point` are the server-side gate for everything the web
page sends: every coordinate must be a finite number inside 0..1 and a rectangle must not be empty.
They raise :class:`CommandError` naming the problem; the web server turns that into HTTP 400 and the
command is never sent.

:class:`CommandSender` owns a pymavlink codec ``MAVLink(None)`` (MAVLink 2) as the ground station's
identity (system 255, component 190 = MAV_COMP_ID_MISSIONPLANNER) and builds COMMAND_LONG packets for

* MAV_CMD_CAMERA_TRACK_RECTANGLE (param1..4 = top-left x, y, bottom-right x, y, normalised 0..1),
* MAV_CMD_CAMERA_TRACK_POINT (param1, 2 = x, y; param3 = radius, normalised to the image width),
* MAV_CMD_CAMERA_STOP_TRACKING,

addressed to the vehicle's system id and the camera component (100).  A teletrack extension: the
two track commands carry the frame index of the preview the operator drew on, plus one, in param7
(reserved in both, 0 by default: "not given"), so the onboard starts the target on that frame
rather than on the newest preview it sent (which may have reached the operator mid-drag, or not
at all yet); a camera that does not know the extension ignores a reserved param, and an index a
float32 cannot hold exactly is left out.  A second extension tells a command from the one it
replaced: each track command carries its own number in param6 (reserved too), and our camera
echoes it in its COMMAND_ACK's result_param2, so a late ACK of the box it replaced is not taken
for this box's (COMMAND_ACK names only the command).  An ACK whose result_param2 is 0 (a camera
without the extension) answers whichever is waiting, as before.

With a key, outgoing packets are signed (``mav.signing``: secret key, link id, timestamp in 10 µs
units since 2015-01-01, as pymavlink's ``mavutil.setup_signing`` sets it) and incoming packets
must carry a valid signature.

It has no socket and reads no clock: ``send`` takes a ``transmit(bytes)`` callable and waits on an
asyncio future that :meth:`CommandSender.on_message` resolves when the matching COMMAND_ACK arrives;
unanswered commands are re-sent (``confirmation`` incremented, as the MAVLink command protocol asks)
up to ``retries`` times, then reported as ``"timeout"``.  A command sent while one of the same kind
still waits (the operator drew a second box before the first was ACKed) supersedes it: the first
``send`` returns at once with ``"superseded"``, and the next COMMAND_ACK for that command answers the
newer one (COMMAND_ACK names the command, not which instance of it).

Every packet carries the next MAVLink sequence number (mod 256), as ``MAVLink.send`` would advance
it; pymavlink's ``pack``, which is all we call, does not.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from typing import Any, Callable

from pymavlink.dialects.v20 import common as mavlink

CAMERA_COMPONENT_ID = mavlink.MAV_COMP_ID_CAMERA  # 100
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01, the MAVLink 2 signing time origin

RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "accepted",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
    mavlink.MAV_RESULT_DENIED: "denied",
    mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
    mavlink.MAV_RESULT_FAILED: "failed",
    mavlink.MAV_RESULT_IN_PROGRESS: "in progress",
    getattr(mavlink, "MAV_RESULT_CANCELLED", 6): "cancelled",
}
#: the result of a command that a newer one of the same kind replaced before it was ACKed
SUPERSEDED = "superseded"
# what `send` resolves a superseded command's future with: not a MAV_RESULT, so that no ACK can
# be mistaken for it (cancelling the future instead raised CancelledError in the waiting task,
# which the web server took for its own cancellation and closed the request unanswered)
_SUPERSEDED = object()
COMMAND_NAMES = {
    mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE: "track_rectangle",
    mavlink.MAV_CMD_CAMERA_TRACK_POINT: "track_point",
    mavlink.MAV_CMD_CAMERA_STOP_TRACKING: "stop_tracking",
}


class CommandError(ValueError):
    """A command the page asked for that must not be sent (the message says why)."""


def _coordinate(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CommandError(f"{name} must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise CommandError(f"{name} must be finite, got {v!r}")
    if not 0.0 <= f <= 1.0:
        raise CommandError(f"{name} must be inside 0..1, got {f:g}")
    return f


#: float32 holds every integer up to 2**24 exactly (12 days of 15 fps frames)
_MAX_STAMPED_FRAME = 2**24 - 2
#: the track commands' numbers in param6 (1.., whole in a float32)
_MAX_INSTANCE = 2**24
TRACK_COMMANDS = (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_CMD_CAMERA_TRACK_POINT)


def stamped_frame(shown_frame: int | None) -> int | None:
    """The frame a track command's param7 names (`with_shown_frame`), or None: not stamped."""
    if shown_frame is None or not 0 <= shown_frame <= _MAX_STAMPED_FRAME:
        return None
    return shown_frame


def with_shown_frame(params: tuple[float, ...], shown_frame: int | None) -> tuple[float, ...]:
    """Command params with the operator's preview frame in param7 (frame + 1; see the module
    docstring); unchanged when there is none or it is beyond what param7 holds exactly."""
    if stamped_frame(shown_frame) is None:
        return params
    return tuple(params) + (0.0,) * (6 - len(params)) + (float(shown_frame + 1),)


def validate_rectangle(x1: Any, y1: Any, x2: Any, y2: Any) -> tuple[float, float, float, float]:
    """Normalised (top-left, bottom-right) rectangle; corners may come in any order."""
    a, b, c, d = (_coordinate(n, v) for n, v in (("x1", x1), ("y1", y1), ("x2", x2), ("y2", y2)))
    left, right = min(a, c), max(a, c)
    top, bottom = min(b, d), max(b, d)
    if right - left <= 0.0 or bottom - top <= 0.0:
        raise CommandError(
            f"rectangle is empty ({right - left:g} x {bottom - top:g} of the image)"
        )
    return left, top, right, bottom


def validate_point(x: Any, y: Any, radius: Any = 0.0) -> tuple[float, float, float]:
    px, py = _coordinate("x", x), _coordinate("y", y)
    r = _coordinate("radius", radius)
    return px, py, r


def parse_key(text: str) -> bytes:
    """A 32-byte signing key from 64 hex digits."""
    t = text.strip()
    try:
        key = bytes.fromhex(t)
    except ValueError:
        raise CommandError("signing key must be 64 hex digits") from None
    if len(key) != 32:
        raise CommandError(f"signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp (10 µs units since 2015-01-01) for a wall-clock time."""
    return int(max(0.0, unix_s - SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclass(frozen=True, slots=True)
class AckResult:
    command: int
    name: str
    result: str  # one of RESULT_NAMES values, "timeout" or SUPERSEDED
    attempts: int
    result_code: int | None = None

    @property
    def accepted(self) -> bool:
        return self.result == "accepted"


class CommandSender:
    """Builds, signs and acknowledges camera-tracking commands (see module docstring)."""

    def __init__(
        self,
        *,
        target_system: int,
        target_component: int = CAMERA_COMPONENT_ID,
        key: bytes | None = None,
        initial_timestamp: int = 0,
        link_id: int = 0,
        system_id: int = GCS_SYSTEM_ID,
        component_id: int = GCS_COMPONENT_ID,
        ack_timeout_s: float = 1.0,
        retries: int = 2,
    ) -> None:
        self.target_system = target_system
        self.target_component = target_component
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.signed = key is not None
        if key is not None:
            if len(key) != 32:
                raise CommandError("signing key must be 32 bytes")
            self.mav.signing.secret_key = bytes(key)
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = initial_timestamp
            self.mav.signing.allow_unsigned_callback = None  # unsigned packets are rejected
        self._waiting: dict[int, asyncio.Future] = {}
        self._instance: dict[int, int] = {}  # the number in param6 of the track command waiting
        self._instances = 0
        self.rejected = 0  # packets dropped for a bad/missing signature or CRC
        self.acks = 0

    # ---------------------------------------------------------------------------- encoding

    def pack(self, msg: Any) -> bytes:
        """One packet (signed when a key is set), with the next sequence number: pymavlink's
        ``pack`` leaves ``mav.seq`` as it is (only ``MAVLink.send`` advances it), so every packet
        went out as seq 0 and a receiver's loss count (mavutil, MAVProxy, an autopilot's link
        statistics) took 255 packets lost for each one received."""
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def command_long(self, command: int, params: tuple[float, ...], confirmation: int = 0) -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        msg = mavlink.MAVLink_command_long_message(
            self.target_system, self.target_component, command, confirmation, *p[:7])
        return self.pack(msg)

    def heartbeat(self) -> bytes:
        return self.pack(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def request_message(self, message_id: int) -> bytes:
        return self.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, (float(message_id),))

    def set_message_interval(self, message_id: int, interval_us: int) -> bytes:
        return self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                 (float(message_id), float(interval_us)))

    # ---------------------------------------------------------------------------- decoding

    def parse(self, data: bytes) -> list[Any]:
        """Decode one datagram; garbage and packets with a bad CRC or signature are counted in
        `rejected` and dropped (robust parsing: the codec resynchronises on the next start byte)."""
        out: list[Any] = []
        for m in self.mav.parse_buffer(bytes(data)) or []:
            if m.get_type() == "BAD_DATA":
                self.rejected += 1
            else:
                out.append(m)
        return out

    def on_message(self, msg: Any) -> AckResult | None:
        """Feed a decoded message; a COMMAND_ACK from the camera resolves the waiting command."""
        if msg.get_type() != "COMMAND_ACK":
            return None
        if msg.get_srcSystem() != self.target_system or msg.get_srcComponent() != self.target_component:
            return None
        fut = self._waiting.get(int(msg.command))
        self.acks += 1
        echoed = int(getattr(msg, "result_param2", 0) or 0)
        if echoed and fut is not None and echoed != self._instance.get(int(msg.command)):
            return None  # the late answer to a command this one replaced (module docstring)
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            return None  # keep waiting for the final answer
        if fut is not None and not fut.done():
            fut.set_result(int(msg.result))
        return None

    # ---------------------------------------------------------------------------- commands

    async def send(self, command: int, params: tuple[float, ...],
                   transmit: Callable[[bytes], None]) -> AckResult:
        """Send a command and wait for its COMMAND_ACK (re-sending on silence); a newer command of
        the same kind ends the wait with SUPERSEDED (see the module docstring)."""
        name = COMMAND_NAMES.get(command, str(command))
        loop = asyncio.get_running_loop()
        old = self._waiting.get(command)
        if old is not None and not old.done():
            old.set_result(_SUPERSEDED)  # its sender answers now, not after all its retries
        fut = loop.create_future()
        self._waiting[command] = fut
        if command in TRACK_COMMANDS:
            self._instances = self._instances % _MAX_INSTANCE + 1
            self._instance[command] = self._instances
            params = tuple(params) + (0.0,) * (6 - len(params))
            params = params[:5] + (float(self._instances),) + params[6:]
        try:
            for attempt in range(self.retries + 1):
                transmit(self.command_long(command, params, confirmation=attempt))
                try:
                    code = await asyncio.wait_for(asyncio.shield(fut), self.ack_timeout_s)
                except asyncio.TimeoutError:
                    continue
                if code is _SUPERSEDED:
                    return AckResult(command, name, SUPERSEDED, attempt + 1)
                return AckResult(command, name, RESULT_NAMES.get(code, f"result {code}"), attempt + 1, code)
            return AckResult(command, name, "timeout", self.retries + 1)
        finally:
            if self._waiting.get(command) is fut:
                del self._waiting[command]

    async def track_rectangle(self, x1, y1, x2, y2, transmit, shown_frame: int | None = None) -> AckResult:
        rect = validate_rectangle(x1, y1, x2, y2)
        return await self.send(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, with_shown_frame(rect, shown_frame),
                               transmit)

    async def track_point(self, x, y, radius, transmit, shown_frame: int | None = None) -> AckResult:
        pt = validate_point(x, y, radius)
        return await self.send(mavlink.MAV_CMD_CAMERA_TRACK_POINT, with_shown_frame(pt, shown_frame), transmit)

    async def stop_tracking(self, transmit) -> AckResult:
        return await self.send(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, (), transmit)
