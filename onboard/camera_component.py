"""The service as a standard MAVLink camera component: a sans-I/O state machine.

Theory of operation
-------------------
``CameraComponent`` has no sockets and no clock.  The link adapter hands it every decoded message with
the companion time (``receive(msg, now_us)``) and calls ``tick(now_us)`` a few times a second; both
return an :class:`Outcome`: MAVLink messages to send (pymavlink message objects, packed by the link)
and commands for the engine (:class:`~onboard.core.types.SelectTarget` / ``StopTracking``).  The
engine's results come back through ``on_result(result)``, which updates the tracking status.

Which frame the operator saw: MAV_CMD_CAMERA_TRACK_RECTANGLE / _POINT carry no frame index, but the
operator drew on a picture that is older than the frame the engine gets next.  The service tells the
component which frames went to the ground (``on_preview(index)`` for each PREVIEW published — our
ground station draws on that — and ``on_result`` for each result); each SelectTarget carries
``frame_index`` = the last preview's frame, else the last result's frame, else None (nothing shown
yet: the next frame).  The engine keeps the last frames and starts the tracker on that one.  Our
ground station numbers each track command in param6 (reserved, 0 by default), which the
COMMAND_ACK's result_param2 echoes, so that it can tell this answer from a late one to the box
this one replaced.  It also says which preview it drew on (param7 = frame + 1, reserved in both
track commands and 0 by default; `groundstation.commands`): a preview sent while the operator was dragging, or
still on its way, would put the box on a frame the operator never saw (a walker moves ~20 px in
one preview interval, more than its box: measured, the tracker then learns the ground).  That
index is used when it names a frame that went to the ground (at most the last preview's or
result's); anything else (QGroundControl's 0, a NaN, a fraction, a frame not sent) falls back to
the last preview.

Protocol (MAVLink camera protocol v2, https://mavlink.io/en/services/camera.html):

* HEARTBEAT, MAV_TYPE_CAMERA, MAV_AUTOPILOT_INVALID, from (vehicle system id, component 100), at
  `heartbeat_hz` from ``tick``.  The service runs ``tick`` on the event loop while compute runs in
  a worker thread, so compute cannot starve it; a step of the companion clock either way (NTP,
  GPS time) neither silences it nor sends a burst (``tick``).  system_status: MAV_STATE_BOOT
  while `booting` (the service sets it until its engine is loaded and warmed up: the link says
  hello first), then STANDBY until the first frame, then ACTIVE; CRITICAL while no result has
  come for ``FRAMES_STOPPED_US`` (a camera unplugged, a stalled pipeline), ACTIVE again with the
  next.
* COMMAND_LONG / COMMAND_INT addressed to us (our system id or 0, our component or 0).  Only our
  own system id, even when the autopilot's is another (``[mavlink] system_id`` not set to it):
  an answer to a command for system 2 would come from system 1, which MAVSDK and our ground
  station (``groundstation.commands``) do not match to the command, and a camera answering for
  two systems is two cameras to a ground station.  The link says the mismatch once instead,
  naming both ids and the key (``adapters.mavlink.TelemetrySources``):

  ========================================  ==============================================
  MAV_CMD_REQUEST_MESSAGE(CAMERA_INFORMATION) ACCEPTED, then CAMERA_INFORMATION with
                                              CAMERA_CAP_FLAGS_HAS_TRACKING_POINT|_RECTANGLE
  MAV_CMD_REQUEST_MESSAGE(CAMERA_TRACKING_    ACCEPTED, then the status now
  IMAGE_STATUS)
  MAV_CMD_REQUEST_MESSAGE(HEARTBEAT)          ACCEPTED, then a HEARTBEAT
  MAV_CMD_REQUEST_MESSAGE(other)              DENIED (we do not provide that message)
  MAV_CMD_REQUEST_CAMERA_INFORMATION (old)    param1 1: ACCEPTED, then CAMERA_INFORMATION;
                                              0: ACCEPTED, nothing sent ("no action");
                                              anything else DENIED (the spec: invalid)
  MAV_CMD_SET_MESSAGE_INTERVAL(275, us)       ACCEPTED; streams status every `us` (-1 stops,
                                              0 = default 5 Hz; an interval below 20 ms,
                                              the service's tick, streams at 20 ms); other
                                              negative intervals and a NaN DENIED
  MAV_CMD_SET_MESSAGE_INTERVAL(other)         DENIED
  MAV_CMD_CAMERA_TRACK_RECTANGLE(x1,y1,x2,y2) ACCEPTED and SelectTarget, or DENIED (bad ROI,
                                              or another camera's id in param5)
  MAV_CMD_CAMERA_TRACK_POINT(x,y,radius)      ACCEPTED and SelectTarget, or DENIED (bad ROI,
                                              or another camera's id in param4)
  MAV_CMD_CAMERA_STOP_TRACKING                ACCEPTED and StopTracking, or DENIED (another
                                              camera's id in param1)
  anything else addressed to us               UNSUPPORTED
  ========================================  ==============================================

  A broadcast (target_component 0) the camera does not serve gets no answer at all: a command
  we do not support, MAV_CMD_REQUEST_MESSAGE / SET_MESSAGE_INTERVAL for a message we do not
  provide, a track or stop command for another camera.  It is another component's to answer (the
  autopilot's), and our DENIED or UNSUPPORTED would race its real answer; addressed to our
  component id the same commands get the answers above.

  The target camera id (TRACK_POINT param4, TRACK_RECTANGLE param5, STOP_TRACKING param1; 0 = all
  cameras, 1-6 a camera attached to the autopilot, 7-255 a camera component id): 0 and NaN (what
  MAVSDK sends) mean every camera, so us; our own component id means us; any other finite value
  names another camera: silence on a broadcast, DENIED with a STATUSTEXT when addressed to us.

  Retransmissions: a sender whose COMMAND_ACK was lost sends the command again (COMMAND_LONG with
  confirmation 1-255, or, as MAVSDK 4.1 does, the same command with confirmation 0; QGroundControl
  up to 3 times).  Carried out again, a track command would start a new selection on the frame
  shown *now* and move the operator's box.  So the component keeps each sender's (system,
  component) last command — message type, command id and all params except confirmation (NaN
  equal to NaN) — with its COMMAND_ACK for `retransmit_window_us`: 4 s of companion time after the
  last copy, each copy renewing it (MAVSDK 4.1 resends after 0.5 s, measured; our ground station
  after its `ack_timeout_s`, 1 s; any client retrying less than 4 s apart is matched).  A repeat
  of a track command inside that window gets the stored ACK alone: no new SelectTarget (counted
  in ``stats.commands_repeated``).  A different command or different params is a new command; the
  other commands are idempotent and simply carried out again (a REQUEST_MESSAGE repeated sends
  its message again: the message may be what was lost).

  A point selects a square box of side 2·radius·W pixels (radius is normalised to the image
  width), at least `min_roi_px` (radius 0, a click, gives the smallest box), shifted to lie inside
  the image: a click at the edge selects the box touching that edge.  Only a point outside 0..1, a
  NaN or negative radius or a box larger than the trackable size is refused.  Sizes are checked in
  pixels with a tolerance of 1e-3 px, so a box of exactly the minimum is not refused by rounding
  (MAVLink params are float32).

  Every DENIED for a bad ROI is followed by a STATUSTEXT (MAV_SEVERITY_WARNING) naming the
  reason, e.g. ``rectangle denied: too small (2.0x3.0 px, min 4)`` — the camera protocol's
  COMMAND_ACK has no text, and its result_param2 carries the command's number (below);
  STATUSTEXT is what ground stations show the operator.  The same checks are module functions
  (:func:`roi_problem`, :func:`point_roi`) so a ground station can refuse with the reason first.

  Why DENIED for a bad ROI: the MAVLink spec defines MAV_RESULT_DENIED as "the command is supported
  but one or more parameter values are invalid" and FAILED as "valid, but execution failed" — a zero,
  negative, NaN, outside-the-image or absurdly large (more than `max_roi_fraction` of the image in
  either direction, default one half, the engine's own limit) region is an invalid parameter.
  FAILED and TEMPORARILY_REJECTED are not used: a track command before the first camera frame is
  ACCEPTED and starts on the next frame the engine gets (``frame_index`` None), which it can do
  (a client that selects right after discovery, as MAVProxy's and MAVSDK's do in our tests, must
  not be refused while the engine warms up).

* CAMERA_TRACKING_IMAGE_STATUS: tracking_status IDLE/ACTIVE/ERROR (ERROR when the last result lost
  the target), mode NONE/POINT/RECTANGLE, target_data IN_STATUS, coordinates normalised 0..1, NaN
  for whatever is unknown (point fields in rectangle mode and vice versa, everything when idle).
  The tracker's box may reach over the image's edge: the rectangle reported is its intersection
  with the image, the point its centre clamped into the image, so every field stays in 0..1.
  (CAMERA_TRACKING_STATUS_FLAGS_COASTING is not set for a low-score frame: the flags are a bitmask,
  and ACTIVE|COASTING is read as an error by ground stations that compare the value, ours included.)

Normalised image coordinates: 0 is the image's left/top *edge*, 1 its right/bottom edge; with the
pixel-centre convention of DESIGN.md, x_px = x_norm·W − 0.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.core.types import Box, Command, FrameResult, SelectTarget, StopTracking
from onboard.elapsed import Elapsed

TRACKING_STATUS_ID = mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS
CAMERA_INFORMATION_ID = mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION
DEFAULT_STATUS_INTERVAL_US = 200_000
# the stream's floor: the service ticks the component every 20 ms (onboard.service.TICK_S), so a
# shorter interval could not be kept; it is accepted and streams at this one
MIN_STATUS_INTERVAL_US = 20_000
# no result for this long after frames flowed (capture time against now): the camera or the
# pipeline stopped, and HEARTBEAT says MAV_STATE_CRITICAL until results come again
FRAMES_STOPPED_US = 3_000_000
RETRANSMIT_WINDOW_US = 4_000_000  # a repeat of a sender's last command this soon is a retransmission
NAN = float("nan")
MIN_ROI_PX = 4.0  # the smallest box a selection gives or may be
MAX_ROI_FRACTION = 0.5  # the largest, as a fraction of the image in either direction (the engine's)
_PX_TOLERANCE = 1e-3  # float32 params times the width are not exact: 4 px came out 3.99998
_COMMAND_WORDS = {mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE: "rectangle",  # STATUSTEXT holds 50 bytes
                  mavlink.MAV_CMD_CAMERA_TRACK_POINT: "point",
                  mavlink.MAV_CMD_CAMERA_STOP_TRACKING: "stop"}
# where each camera command carries its target camera id (0-based param index)
_CAMERA_ID_PARAM = {mavlink.MAV_CMD_CAMERA_TRACK_POINT: 3, mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE: 4,
                    mavlink.MAV_CMD_CAMERA_STOP_TRACKING: 0}
# commands a repeat of which must not be carried out again (a new selection on another frame)
_NOT_IDEMPOTENT = frozenset({mavlink.MAV_CMD_CAMERA_TRACK_POINT, mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE})
_TRACK_COMMANDS = _NOT_IDEMPOTENT
# what MAV_CMD_REQUEST_MESSAGE can ask us for (`_requested`)
PROVIDED_MESSAGES = frozenset({CAMERA_INFORMATION_ID, TRACKING_STATUS_ID, mavlink.MAVLINK_MSG_ID_HEARTBEAT})


def _finite(*vals: Any) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals)


def roi_problem(x1: float, y1: float, x2: float, y2: float, *, width_px: int, height_px: int,
                min_roi_px: float = MIN_ROI_PX, max_roi_fraction: float = MAX_ROI_FRACTION) -> str | None:
    """Why a normalised rectangle (top-left x1, y1, bottom-right x2, y2) is refused, or None."""
    if not _finite(x1, y1, x2, y2):
        return "non-finite coordinate"
    if min(x1, y1, x2, y2) < 0.0 or max(x1, y1, x2, y2) > 1.0:
        return "outside the image (not in 0..1)"
    return _size_problem((x2 - x1) * width_px, (y2 - y1) * height_px, width_px=width_px,
                         height_px=height_px, min_roi_px=min_roi_px, max_roi_fraction=max_roi_fraction)


def _size_problem(w_px: float, h_px: float, *, width_px: int, height_px: int, min_roi_px: float,
                  max_roi_fraction: float) -> str | None:
    if w_px <= 0 or h_px <= 0:
        return "empty or inverted rectangle"
    if w_px < min_roi_px - _PX_TOLERANCE or h_px < min_roi_px - _PX_TOLERANCE:
        return f"too small ({w_px:.1f}x{h_px:.1f} px, min {min_roi_px:g})"
    if (w_px > max_roi_fraction * width_px + _PX_TOLERANCE
            or h_px > max_roi_fraction * height_px + _PX_TOLERANCE):
        return "larger than the trackable size"
    return None


def point_roi(x: float, y: float, radius: float, *, width_px: int, height_px: int,
              min_roi_px: float = MIN_ROI_PX, max_roi_fraction: float = MAX_ROI_FRACTION,
              ) -> tuple[tuple[float, float, float], None] | tuple[None, str]:
    """The box a point selects (see the module docstring): ``((cx, cy, side_px), None)`` with the
    box's normalised centre, shifted inside the image, and its side in pixels; or ``(None, why)``."""
    if not _finite(x, y, radius):
        return None, "non-finite coordinate or radius"
    if not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0):
        return None, "outside the image (not in 0..1)"
    if radius < 0:
        return None, "negative radius"
    side_px = max(2.0 * radius * width_px, float(min_roi_px))
    problem = _size_problem(side_px, side_px, width_px=width_px, height_px=height_px,
                            min_roi_px=min_roi_px, max_roi_fraction=max_roi_fraction)
    if problem is not None:
        return None, problem
    if side_px > width_px or side_px > height_px:  # only with max_roi_fraction > 1
        return None, "larger than the image"
    half_w, half_h = side_px / (2 * width_px), side_px / (2 * height_px)
    # shifted, not cut: a click at the edge keeps the size it asked for and touches the edge
    cx = min(max(float(x), half_w), 1.0 - half_w)
    cy = min(max(float(y), half_h), 1.0 - half_h)
    return (cx, cy, side_px), None


@dataclass(slots=True)
class Outcome:
    """What one input caused: messages to send and commands for the engine."""

    messages: list[Any] = field(default_factory=list)
    commands: list[Command] = field(default_factory=list)

    def extend(self, other: "Outcome") -> None:
        self.messages.extend(other.messages)
        self.commands.extend(other.commands)


@dataclass(slots=True)
class ComponentStats:
    commands_accepted: int = 0
    commands_denied: int = 0
    commands_unsupported: int = 0
    commands_failed: int = 0
    commands_repeated: int = 0  # retransmissions answered with the stored ACK, not carried out again
    commands_ignored: int = 0  # broadcasts for another component, not answered
    status_sent: int = 0
    heartbeats_sent: int = 0
    selections_stamped: int = 0  # track commands that named the preview they were drawn on


@dataclass(frozen=True, slots=True)
class CameraIdentity:
    vendor: str = "teletrack"
    model: str = "teletrack onboard"
    firmware_version: int = 0x00010000
    focal_length_mm: float = NAN
    sensor_width_mm: float = NAN
    sensor_height_mm: float = NAN


@dataclass(slots=True)
class _LastCommand:
    """A sender's last command: what identifies a retransmission of it, and what it was answered."""

    key: tuple
    ack: Any | None
    at_us: int


def _param_key(v: float) -> Any:
    """A param as it identifies a command (NaN equal to NaN, unlike floats)."""
    f = float(v)
    return "nan" if math.isnan(f) else f


def _clamp01(v: float) -> float:
    return min(max(v, 0.0), 1.0)


def _fixed_bytes(text: str, n: int) -> list[int]:
    data = text.encode("utf-8")[:n]
    return list(data) + [0] * (n - len(data))


class CameraComponent:
    """MAVLink camera-protocol logic; no I/O.  Times are companion microseconds given by the caller."""

    def __init__(
        self,
        *,
        system_id: int,
        width_px: int,
        height_px: int,
        start_us: int,
        component_id: int = mavlink.MAV_COMP_ID_CAMERA,
        heartbeat_hz: float = 1.0,
        identity: CameraIdentity = CameraIdentity(),
        max_roi_fraction: float = MAX_ROI_FRACTION,
        min_roi_px: float = MIN_ROI_PX,
        retransmit_window_us: int = RETRANSMIT_WINDOW_US,
    ) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.width_px = width_px
        self.height_px = height_px
        self.start_us = start_us
        self.heartbeat_period_us = int(round(1e6 / heartbeat_hz))
        self.identity = identity
        self.max_roi_fraction = max_roi_fraction
        self.min_roi_px = min_roi_px
        self.retransmit_window_us = retransmit_window_us
        self._last_commands: dict[tuple[int, int], _LastCommand] = {}  # by sender (system, component)
        self.stats = ComponentStats()
        self.frames_seen = 0
        self.booting = False  # the service's engine is still loading (HEARTBEAT says MAV_STATE_BOOT)
        self.status_interval_us: int | None = None  # None: not streaming
        self._next_status_us = 0
        self._next_heartbeat_us = start_us
        # tracking state as the ground sees it
        self.mode = mavlink.CAMERA_TRACKING_MODE_NONE
        self.lost = False
        self._point: tuple[float, float, float] | None = None  # normalised x, y, radius
        self._rect: tuple[float, float, float, float] | None = None  # normalised x1, y1, x2, y2
        self.last_preview_frame: int | None = None
        self.last_result_frame: int | None = None
        self._since_result: Elapsed | None = None  # since the newest result's capture time

    # ------------------------------------------------------------------------------- inputs

    def tick(self, now_us: int) -> Outcome:
        """Periodic duties: heartbeat and the streamed tracking status.

        `now_us` is the companion's wall clock, which NTP, chrony or a GPS time source may step
        either way mid-flight.  Stepped back by X, the due times stood X ahead and nothing was
        sent for X (measured: no HEARTBEAT in the minute after a 10-min step back; a ground station
        drops a camera after a few seconds without one); so a due time more than one period
        ahead of now is due now.
        Stepped forward, a duty is sent once and its schedule restarts from now, not a burst
        catching up the periods "missed" (`_next_due`)."""
        out = Outcome()
        due = _due_now(self._next_heartbeat_us, self.heartbeat_period_us, now_us)
        if due is not None:
            out.messages.append(self.heartbeat(now_us))
            self._next_heartbeat_us = due
        if self.status_interval_us is not None:
            due = _due_now(self._next_status_us, self.status_interval_us, now_us)
            if due is not None:
                out.messages.append(self.tracking_status())
                self._next_status_us = due
        return out

    def receive(self, msg: Any, now_us: int) -> Outcome:
        """One decoded message from the link (already signature-checked by the link)."""
        mtype = msg.get_type()
        if mtype not in ("COMMAND_LONG", "COMMAND_INT"):
            return Outcome()
        if msg.target_system not in (0, self.system_id) or msg.target_component not in (0, self.component_id):
            return Outcome()
        if mtype == "COMMAND_LONG":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        else:  # COMMAND_INT: x, y are int32 (scaled) positions; params 1-4 are what we use
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        cmd = int(msg.command)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (mtype, cmd, tuple(_param_key(v) for v in p))  # confirmation left out: it counts repeats
        last = self._last_commands.get(src)
        if (last is not None and last.key == key and last.ack is not None and cmd in _NOT_IDEMPOTENT
                and 0 <= now_us - last.at_us <= self.retransmit_window_us):
            last.at_us = now_us  # a client retrying every 3 s still matches on its third try
            self.stats.commands_repeated += 1
            return Outcome(messages=[last.ack])
        if msg.target_component == 0 and not self._serves(cmd, p):
            # a broadcast we do not serve is another component's to answer (see the module docstring)
            self.stats.commands_ignored += 1
            out = Outcome()
        else:
            out = self._command(cmd, p, now_us)
        ack = None
        for m in out.messages:
            if m.get_type() == "COMMAND_ACK":
                m.target_system, m.target_component = src
                if cmd in _TRACK_COMMANDS and _is_int(p[5]) and 1 <= p[5] <= 2**24:
                    # our ground station numbers each track command in param6 (reserved): echoed,
                    # it tells this answer from a late one to the box it replaced
                    m.result_param2 = int(p[5])
                ack = m
        self._last_commands[src] = _LastCommand(key, ack, now_us)
        if len(self._last_commands) > 64:  # senders come and go: keep those of the last window
            self._last_commands = {s: c for s, c in self._last_commands.items()
                                   if 0 <= now_us - c.at_us <= self.retransmit_window_us}
        return out

    def _serves(self, cmd: int, p: tuple[float, ...]) -> bool:
        """Whether a command is ours to answer when broadcast (see the module docstring)."""
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return _is_int(p[0]) and int(p[0]) in PROVIDED_MESSAGES
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return _is_int(p[0]) and int(p[0]) == TRACKING_STATUS_ID
        if cmd in _CAMERA_ID_PARAM:
            return self.other_camera(p[_CAMERA_ID_PARAM[cmd]]) is None
        return cmd == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION

    def other_camera(self, camera_id: float) -> int | float | None:
        """The camera a target camera id names when that is not us (None: us, or all cameras)."""
        if not _finite(camera_id) or camera_id == 0 or camera_id == self.component_id:
            return None
        return int(camera_id) if float(camera_id).is_integer() else float(camera_id)

    def on_frame(self) -> None:
        self.frames_seen += 1

    def on_preview(self, frame_index: int) -> None:
        """A PREVIEW of `frame_index` went to the ground: the operator's picture from now on."""
        self.last_preview_frame = int(frame_index)

    @property
    def shown_frame(self) -> int | None:
        """The frame the operator most plausibly drew on (see the module docstring)."""
        return self.last_preview_frame if self.last_preview_frame is not None else self.last_result_frame

    def on_result(self, result: FrameResult) -> None:
        """Update what CAMERA_TRACKING_IMAGE_STATUS reports from the engine's newest result."""
        self.frames_seen = max(self.frames_seen, 1)
        self.last_result_frame = int(result.frame)
        if self._since_result is None:
            self._since_result = Elapsed(result.t_us)
        else:
            self._since_result.restart(result.t_us)
        if self.mode == mavlink.CAMERA_TRACKING_MODE_NONE:
            return
        if result.track is None or not result.track.is_finite():
            self.lost = True
            return
        self.lost = False
        b = result.track
        x1, y1 = (b.x_px + 0.5) / self.width_px, (b.y_px + 0.5) / self.height_px
        x2, y2 = x1 + b.w_px / self.width_px, y1 + b.h_px / self.height_px
        # the status is normalised 0..1: the box's part inside the image, its centre kept inside
        if self.mode == mavlink.CAMERA_TRACKING_MODE_POINT and self._point is not None:
            self._point = (_clamp01((x1 + x2) / 2), _clamp01((y1 + y2) / 2), self._point[2])
        else:
            self._rect = (_clamp01(x1), _clamp01(y1), _clamp01(x2), _clamp01(y2))

    # ------------------------------------------------------------------------------- outputs

    def heartbeat(self, now_us: int | None = None) -> Any:
        """HEARTBEAT; at `now_us` (companion µs) frames that stopped for `FRAMES_STOPPED_US` make
        it MAV_STATE_CRITICAL (a ground station showed a camera whose frames had stopped ACTIVE).
        The wait is counted by :class:`~onboard.elapsed.Elapsed`: after the clock stepped back, the
        difference from the last capture time was negative and a stop went unsaid for the step."""
        self.stats.heartbeats_sent += 1
        if self.booting:
            state = mavlink.MAV_STATE_BOOT
        elif not self.frames_seen:
            state = mavlink.MAV_STATE_STANDBY
        elif (now_us is not None and self._since_result is not None
              and self._since_result.at(now_us) > FRAMES_STOPPED_US):
            state = mavlink.MAV_STATE_CRITICAL
        else:
            state = mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, state, 3)

    def camera_information(self, now_us: int) -> Any:
        ident = self.identity
        flags = (mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT
                 | mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_RECTANGLE)
        return mavlink.MAVLink_camera_information_message(
            self._boot_ms(now_us), _fixed_bytes(ident.vendor, 32), _fixed_bytes(ident.model, 32),
            ident.firmware_version, ident.focal_length_mm, ident.sensor_width_mm, ident.sensor_height_mm,
            self.width_px, self.height_px, 0, flags, 0, b"", 0, 0)

    def tracking_status(self) -> Any:
        self.stats.status_sent += 1
        if self.mode == mavlink.CAMERA_TRACKING_MODE_NONE:
            status = mavlink.CAMERA_TRACKING_STATUS_FLAGS_IDLE
            target_data = 0
        else:
            status = (mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR if self.lost
                      else mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE)
            target_data = mavlink.CAMERA_TRACKING_TARGET_DATA_IN_STATUS
        px, py, pr = self._point if (self._point and self.mode == mavlink.CAMERA_TRACKING_MODE_POINT
                                     and not self.lost) else (NAN, NAN, NAN)
        rx1, ry1, rx2, ry2 = self._rect if (self._rect and self.mode == mavlink.CAMERA_TRACKING_MODE_RECTANGLE
                                            and not self.lost) else (NAN, NAN, NAN, NAN)
        return mavlink.MAVLink_camera_tracking_image_status_message(
            status, self.mode, target_data, px, py, pr, rx1, ry1, rx2, ry2, 0)

    # ------------------------------------------------------------------------------- commands

    def _ack(self, command: int, result: int) -> Any:
        counter = {mavlink.MAV_RESULT_ACCEPTED: "commands_accepted", mavlink.MAV_RESULT_DENIED: "commands_denied",
                   mavlink.MAV_RESULT_UNSUPPORTED: "commands_unsupported"}.get(result, "commands_failed")
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        return mavlink.MAVLink_command_ack_message(command, result, 0, 0, 0, 0)

    @staticmethod
    def status_text(text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> Any:
        """A STATUSTEXT for the operator (one chunk: at most 50 bytes, cut there)."""
        return mavlink.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50])

    def _command(self, cmd: int, p: tuple[float, ...], now_us: int) -> Outcome:
        out = Outcome()
        if cmd in _CAMERA_ID_PARAM and (other := self.other_camera(p[_CAMERA_ID_PARAM[cmd]])) is not None:
            out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_DENIED))
            out.messages.append(self.status_text(
                f"{_COMMAND_WORDS[cmd]} denied: for camera {other:g}, not {self.component_id}"))
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            reply = self._requested(p[0], now_us)
            out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_DENIED if reply is None
                                          else mavlink.MAV_RESULT_ACCEPTED))
            if reply is not None:
                out.messages.append(reply)
        elif cmd == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION:
            if p[0] in (0, 1):  # the spec: 1 asks for it, 0 is "no action", anything else is invalid
                out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED))
                if p[0] == 1:
                    out.messages.append(self.camera_information(now_us))
            else:
                out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_DENIED))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            interval = p[1]
            ok = (_is_int(p[0]) and int(p[0]) == TRACKING_STATUS_ID and math.isfinite(interval)
                  and (interval >= 0 or interval == -1))  # -1 alone means "stop"
            if ok:
                if interval == -1:
                    self.status_interval_us = None
                else:
                    self.status_interval_us = max(int(interval) or DEFAULT_STATUS_INTERVAL_US,
                                                  MIN_STATUS_INTERVAL_US)
                    self._next_status_us = now_us
            out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED))
        elif cmd == mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE:
            box, why = self._rect_box(p[0], p[1], p[2], p[3])
            out.extend(self._select(cmd, box, why, mavlink.CAMERA_TRACKING_MODE_RECTANGLE, p[6],
                                    rect=(p[0], p[1], p[2], p[3])))
        elif cmd == mavlink.MAV_CMD_CAMERA_TRACK_POINT:
            box, centre, why = self._point_box(p[0], p[1], p[2])
            # the point reported is the selected box's centre: the click, unless shifted inside
            out.extend(self._select(cmd, box, why, mavlink.CAMERA_TRACKING_MODE_POINT, p[6],
                                    point=None if centre is None else (*centre, p[2])))
        elif cmd == mavlink.MAV_CMD_CAMERA_STOP_TRACKING:
            self.mode = mavlink.CAMERA_TRACKING_MODE_NONE
            self._point = self._rect = None
            self.lost = False
            out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED))
            out.commands.append(StopTracking())
        else:
            out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED))
        return out

    def drawn_frame(self, param7: float) -> int | None:
        """The frame a track command was drawn on: the one its param7 names (frame + 1) when that
        frame went to the ground, else `shown_frame` (see the module docstring)."""
        sent = [f for f in (self.last_preview_frame, self.last_result_frame) if f is not None]
        if _is_int(param7) and param7 >= 1 and sent and param7 - 1 <= max(sent):
            self.stats.selections_stamped += 1
            return int(param7) - 1
        return self.shown_frame

    def _select(self, cmd: int, box: Box | None, why: str | None, mode: int, param7: float, *,
                rect=None, point=None) -> Outcome:
        out = Outcome()
        if box is None:
            out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_DENIED))
            out.messages.append(self.status_text(f"{_COMMAND_WORDS.get(cmd, str(cmd))} denied: {why}"))
            return out
        self.mode, self.lost = mode, False
        self._rect = tuple(float(v) for v in rect) if rect else None
        self._point = tuple(float(v) for v in point) if point else None
        out.messages.append(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED))
        out.commands.append(SelectTarget(box, frame_index=self.drawn_frame(param7)))
        return out

    def _requested(self, msg_id: float, now_us: int) -> Any | None:
        if not _is_int(msg_id):
            return None
        if int(msg_id) == CAMERA_INFORMATION_ID:
            return self.camera_information(now_us)
        if int(msg_id) == TRACKING_STATUS_ID:
            return self.tracking_status()
        if int(msg_id) == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat(now_us)
        return None

    # ------------------------------------------------------------------------------- ROI checks

    def roi_problem(self, x1: float, y1: float, x2: float, y2: float) -> str | None:
        """Why a normalised rectangle is refused, or None."""
        return roi_problem(x1, y1, x2, y2, width_px=self.width_px, height_px=self.height_px,
                           min_roi_px=self.min_roi_px, max_roi_fraction=self.max_roi_fraction)

    def _rect_box(self, x1: float, y1: float, x2: float, y2: float) -> tuple[Box | None, str | None]:
        why = self.roi_problem(x1, y1, x2, y2)
        if why is not None:
            return None, why
        return Box(x1 * self.width_px - 0.5, y1 * self.height_px - 0.5,
                   (x2 - x1) * self.width_px, (y2 - y1) * self.height_px), None

    def _point_box(self, x: float, y: float, radius: float
                   ) -> tuple[Box | None, tuple[float, float] | None, str | None]:
        """A point with a radius (normalised to the image width; 0 = the smallest box) → a square
        box, at least `min_roi_px` wide, shifted to lie inside the image (:func:`point_roi`), and
        its normalised centre; or (None, None, why)."""
        roi, why = point_roi(x, y, radius, width_px=self.width_px, height_px=self.height_px,
                             min_roi_px=self.min_roi_px, max_roi_fraction=self.max_roi_fraction)
        if roi is None:
            return None, None, why
        cx, cy, side = roi
        box = Box(cx * self.width_px - 0.5 - side / 2, cy * self.height_px - 0.5 - side / 2, side, side)
        return box, (cx, cy), None

    def _boot_ms(self, now_us: int) -> int:
        return max(0, (now_us - self.start_us) // 1000) & 0xFFFFFFFF


def _due_now(due_us: int, period_us: int, now_us: int) -> int | None:
    """If a periodic duty due at `due_us` is to be sent at `now_us`, when it is due next
    (`_next_due`); else None.  A due time more than a period ahead is due now: the clock stepped
    back (`CameraComponent.tick`)."""
    if due_us - now_us > period_us:
        due_us = now_us
    return _next_due(due_us, period_us, now_us) if now_us >= due_us else None


def _next_due(due_us: int, period_us: int, now_us: int) -> int:
    """When a periodic duty due at `due_us` and sent at `now_us` is due next: a period after its
    due time, so a tick a little late does not drift the rate; a period after now when that is
    already past (a stalled loop, or the clock stepped forward), so the next tick does not send
    it again to catch up."""
    next_us = due_us + period_us
    return next_us if next_us > now_us else now_us + period_us


def _is_int(v: float) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v) and float(v).is_integer()
