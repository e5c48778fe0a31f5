"""A pure model of what the operator sees: link health, the newest results, vehicle telemetry, alarms.

Theory of operation
-------------------
No sockets and no clock.  The receiver hands every decoded downlink message and every piece of vehicle
telemetry to :class:`LinkModel` together with the ground station's monotonic time in seconds
(``now_s``); the web server asks for :meth:`LinkModel.snapshot` (a JSON-ready dict) at the time it
renders.  Everything time-dependent (age of the last packet, the link-lost alarm, frame rate) is a
function of that ``now_s``, so tests drive the model with made-up times and get exact answers.

Alarms (``snapshot()["alarms"]``, each ``{"kind", "level", "text"}``; ``level`` "alarm" is the red
banner, "info" a yellow note):

* ``link``      — no datagram for more than ``lost_after_s`` (1.5 s), or none ever;
* ``degraded``  — the newest result's status names a problem that changes what the operator may
  trust (stale telemetry, no ground, a refused target, an engine error, ...): ``level`` "alarm";
* ``budget``    — its status names only what the frame budget left out or the frames dropped late
  (routine on a busy companion computer, up most of a flight there): ``level`` "info", not the red
  banner, or the banner up all the time taught the operator to ignore it;
* ``restart``   — the onboard service restarted (its sequence numbers or frame numbers went back):
  the old run's target is gone, until the operator selects again or the new run tracks;
* ``log``       — the onboard reports its MCAP log in trouble;
* ``vehicle``   — a vehicle endpoint is configured and nothing heard from it for ``lost_after_s``.

The link-lost alarm clears by itself with the next valid datagram.  While it is up nothing from the
downlink is now: :meth:`LinkModel.tracking_state` says ``"unknown"`` unless the camera's own status
(the vehicle link) is heard, and the page greys the rest.

The last :data:`PREVIEWS_KEPT` previews and :data:`RESULTS_KEPT` results are kept by frame: the web
server serves the preview the page asked for (:meth:`LinkModel.preview_for`), and the snapshot's
``preview.result`` is the previewed frame's own result, whose boxes the page draws over it.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field, replace

from onboard.wire import LinkStats, PreviewMessage, ResultMessage, StatusMessage

LINK_LOST_AFTER_S = 1.5
RATE_WINDOW_S = 2.0
LOSS_WINDOW_S = 5.0
# Previews kept by frame, so the page gets the very picture it was told of (`preview_for`): the
# newest one served for "frame N" was up to 9 frames newer behind an 800 ms link, and the box drawn
# on it was sent as drawn on N.  16 previews cover a few seconds of the usual preview rates.
PREVIEWS_KEPT = 16
# Results kept by frame, to draw over a preview the boxes of its own frame, not the newest's
# (previews come every few frames and arrive after their result).
RESULTS_KEPT = 64
# Status clauses that say only what the frame budget left out (onboard.core.budget's notes, the
# service's "N frames dropped (late)"): routine on a loaded companion computer, not a reason to
# distrust the frame (onboard.faults.live_rig.degraded_by_data draws the same line).
BUDGET_WORDS = ("(budget)", "dropped (late)")
# The engine's word on a pick, which comes after the camera's ACK "accepted" and in one frame's
# status only (gone 1/15 s later): kept as the outcome of the last command (`command_outcome`).
# "tracker: lost" too: a pick at the edge, accepted, lost five frames later as the target left the
# image, left the ack line green "accepted" beside a red "lost" whose reason was gone next frame.
OUTCOME_PREFIXES = (("target refused", "refused"), ("target selection waiting", "waiting"),
                    ("target picked on frame", "late"), ("tracker: lost", "lost"))
RESTART_TEXT = "ONBOARD RESTARTED: the old target is lost, select again"


def pick_outcomes(status: str) -> list[tuple[str, str]]:
    """(kind, clause) for each clause of a result's status that is the engine's word on a pick
    (`OUTCOME_PREFIXES`), in the status's order: the live ack line keeps the first, the review's
    timeline marks them all."""
    return [(kind, clause) for clause in status.split("; ")
            for prefix, kind in OUTCOME_PREFIXES if clause.startswith(prefix)]


# Where the engine's word names the frame its pick was drawn on (onboard.core.engine: "target
# refused: ... (picked on frame N)", "waiting for frame N", "... picked on frame N, no longer
# held", a loss "(picked on frame N)").
_PICK_FRAME = re.compile(r"(?:picked on|waiting for) frame (\d+)")


def picked_frame(clause: str) -> int | None:
    """The frame of the pick an outcome clause is about (None: it does not say)."""
    m = _PICK_FRAME.search(clause)
    return None if m is None else int(m.group(1))


@dataclass(frozen=True, slots=True)
class VehicleTelemetry:
    """What the vehicle's own MAVLink told us (None: not sent)."""

    altitude_m: float | None = None  # above home (GLOBAL_POSITION_INT.relative_alt)
    yaw_deg: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    gps_fix: int | None = None  # GPS_RAW_INT.fix_type (3 = 3D)
    satellites: int | None = None
    battery_pct: float | None = None
    battery_v: float | None = None


@dataclass(frozen=True, slots=True)
class CameraTracking:
    """CAMERA_TRACKING_IMAGE_STATUS as plain values (normalised rectangle, NaN -> None)."""

    status: str  # "idle" | "active" | "error"
    mode: str  # "none" | "point" | "rectangle"
    rect: tuple[float, float, float, float] | None = None
    point: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """The last command the operator sent and what became of it."""

    name: str  # "track_rectangle" | "track_point" | "stop_tracking"
    params: tuple[float, ...]
    result: str  # "pending", "accepted", "denied", "unsupported", "failed", "timeout", ...
    sent_s: float
    done_s: float | None = None
    attempts: int = 1
    # the preview frame the box was drawn on, as param7 told the onboard (None: not stamped)
    shown_frame: int | None = None
    # the page that sent it (its own random name; None: not said), so that another page's
    # command is not shown as this page's (two operators' tabs, or a tablet beside a laptop)
    page: str | None = None


def _finite_or_none(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


@dataclass(slots=True)
class LinkModel:
    """Link and track state of one session (see module docstring)."""

    lost_after_s: float = LINK_LOST_AFTER_S
    vehicle_configured: bool = False
    commands_enabled: bool = False
    signing: bool = False
    image_size: tuple[int, int] | None = None  # (width, height) of the onboard camera, when known
    result: ResultMessage | None = None
    status: StatusMessage | None = None
    preview: PreviewMessage | None = None
    preview_s: float | None = None
    stats: LinkStats = field(default_factory=LinkStats)
    vehicle: VehicleTelemetry = field(default_factory=VehicleTelemetry)
    tracking: CameraTracking | None = None
    tracking_s: float | None = None  # when `tracking` was heard
    camera_text: tuple[str, float] | None = None  # the camera's last STATUSTEXT, when heard
    command: CommandRecord | None = None
    last_packet_s: float | None = None
    last_vehicle_s: float | None = None
    results_received: int = 0
    degraded_received: int = 0
    result_s: float | None = None  # when `result` arrived
    # the engine's word on the last pick after its ACK: (kind, text), kind "refused" | "waiting" |
    # "late" (applied to a later frame than drawn on) | "restart" (the onboard restarted since);
    # None: nothing said (applied as drawn)
    command_outcome: tuple[str, str] | None = None
    restarted_s: float | None = None  # when the onboard was last seen to restart (None: never)
    runs: int = 0  # restarts seen (`_new_run`): the page drops its frame-keyed boxes and picture
    _result_times: deque = field(default_factory=lambda: deque(maxlen=512))
    _previews: deque = field(default_factory=lambda: deque(maxlen=PREVIEWS_KEPT))
    _results: deque = field(default_factory=lambda: deque(maxlen=RESULTS_KEPT))
    _loss_history: deque = field(default_factory=lambda: deque(maxlen=256))
    # the frames this run's picks were stamped with (`CommandRecord.shown_frame`): a word on a
    # pick naming one of them is that pick's; one naming a frame none was stamped with is the
    # last pick's, which the onboard stamped itself (param7 named a frame it had not sent)
    _stamps: deque = field(default_factory=lambda: deque(maxlen=64))

    # ---------------------------------------------------------------------------- inputs

    def on_datagram(self, now_s: float, stats: LinkStats) -> None:
        """Any datagram arrived (valid or not); `stats` is the decoder's running count.  The
        receiver calls it before it hands on the datagram's messages, so a restart the decoder saw
        in this datagram drops the old run before the new run's first message comes."""
        if stats.restarts > self.stats.restarts:
            self._new_run(now_s)
        self.stats = replace(stats)
        self._loss_history.append((now_s, stats.lost, stats.received - stats.bad - stats.duplicates))

    def on_message(self, msg: ResultMessage | PreviewMessage | StatusMessage, now_s: float) -> None:
        """A valid downlink message: it proves the link is alive."""
        self.last_packet_s = now_s
        if isinstance(msg, ResultMessage):
            # an older frame captured later, or one far older than any reordering: the onboard's
            # frame numbers started again (a restart the decoder did not see, e.g. one datagram of
            # the new run so far; a rebooted companion computer's clock starts again too)
            r = self.result
            if r is not None and msg.frame < r.frame and (msg.t_us > r.t_us or msg.frame < r.frame - 1000):
                self._new_run(now_s)
            # a reordered older result must not replace the newest one on screen
            if self.result is None or msg.frame >= self.result.frame:
                self.result, self.result_s = msg, now_s
            self._note_outcome(msg, now_s)
            self.results_received += 1
            if msg.status != "ok":
                self.degraded_received += 1
            self._result_times.append(now_s)
            self._results.append(msg)
        elif isinstance(msg, PreviewMessage):
            self.preview, self.preview_s = msg, now_s
            self._previews.append(msg)
        elif isinstance(msg, StatusMessage):
            self.status = msg
            if msg.width_px > 0 and msg.height_px > 0:  # the onboard says its image size itself
                self.on_image_size(msg.width_px, msg.height_px)

    def _new_run(self, now_s: float) -> None:
        """The onboard service restarted: its target, its results and previews (kept by frame
        number, which starts again) are the old run's.  Kept, the page said "tracking" over the
        new run's idle camera and drew the old run's boxes of frame N over the new run's frame N
        until the new numbers passed the old (a crash at frame 999 held it 66 s)."""
        c = self.command
        picked = (c is not None and c.name != "stop_tracking" and c.result in ("pending", "accepted")
                  and (self.command_outcome is None or self.command_outcome[0] not in ("refused", "lost")))
        # a target to lose: the old run tracked one, the camera said so, or a pick stood; a restart
        # before any pick or after Stop raised the red notice until the next command (all flight)
        had_target = picked or (self.result is not None and self.result.track is not None) or (
            self.tracking_fresh(now_s) and self.tracking is not None and self.tracking.status != "idle")
        self.result = self.result_s = self.preview = self.preview_s = None
        self._results.clear()
        self._previews.clear()
        self._result_times.clear()
        self._stamps.clear()
        if had_target:
            # the last pick's "accepted" (green on the ack line) is void with the target it started
            if picked:
                self.command_outcome = ("restart", "the onboard restarted: target lost")
            self.restarted_s = now_s
        self.runs += 1

    def restart_notice(self) -> bool:
        """Whether to say the onboard restarted: until the operator sends a command after it, or
        the new run tracks a target."""
        return (self.restarted_s is not None
                and (self.command is None or self.command.sent_s < self.restarted_s)
                and (self.result is None or self.result.track is None))

    def _note_outcome(self, msg: ResultMessage, now_s: float) -> None:
        """Keep the engine's word on the last pick (see OUTCOME_PREFIXES)."""
        c = self.command
        if c is None or c.name == "stop_tracking" or now_s < c.sent_s:
            return
        # A word on another pick is not this one's: a refusal or a loss of pick A that arrives
        # after pick B was sent showed on B's ack line ("refused" beside the target B tracked).
        said = [(kind, clause) for kind, clause in pick_outcomes(msg.status)
                if self._about_pick(clause, c)]
        if said:
            self.command_outcome = said[0]
            return
        # waiting no more and nothing said: the pick was applied on the frame it waited for
        if self.command_outcome is not None and self.command_outcome[0] == "waiting":
            self.command_outcome = None

    def _about_pick(self, clause: str, c: CommandRecord) -> bool:
        """Whether an outcome clause may be about pick `c`: it names no frame, or c's, or one no
        pick of this run was stamped with (the onboard re-stamped c); c unstamped takes any."""
        frame = picked_frame(clause)
        return c.shown_frame is None or frame is None or frame == c.shown_frame or frame not in self._stamps

    def preview_for(self, frame: int) -> PreviewMessage | None:
        """The preview of `frame`, while it is kept (None: never received, or no longer kept)."""
        return next((p for p in reversed(self._previews) if p.frame == frame), None)

    def result_for(self, frame: int) -> ResultMessage | None:
        """The result of `frame`, while it is kept."""
        return next((r for r in reversed(self._results) if r.frame == frame), None)

    def on_vehicle(self, now_s: float, **fields: float | int | None) -> None:
        """Vehicle telemetry fields (names of :class:`VehicleTelemetry`)."""
        self.last_vehicle_s = now_s
        if fields:
            self.vehicle = replace(self.vehicle, **fields)

    def on_tracking(self, tracking: CameraTracking, now_s: float) -> None:
        self.last_vehicle_s = now_s
        self.tracking, self.tracking_s = tracking, now_s

    def tracking_fresh(self, now_s: float) -> bool:
        """Whether the camera's tracking status (a 5 Hz stream) was heard within `lost_after_s`.
        A restarted camera streams nothing until asked again, and its last word before the
        restart ("active") held the page at "tracking" for good."""
        return (self.tracking is not None and self.tracking_s is not None
                and now_s - self.tracking_s <= self.lost_after_s)

    def on_command(self, record: CommandRecord) -> None:
        if self.command is None or record.sent_s != self.command.sent_s:  # a new one, not its ACK
            self.command_outcome = None
            if record.shown_frame is not None:
                self._stamps.append(record.shown_frame)
        self.command = record

    def on_camera_text(self, text: str, now_s: float) -> None:
        """A STATUSTEXT of the camera component: the reason that follows its DENIED of a box."""
        self.camera_text = (text, now_s)

    def command_reason(self) -> str | None:
        """The camera's word on the last command, when it refused it (a STATUSTEXT after it)."""
        c, t = self.command, self.camera_text
        if c is None or t is None or c.result in ("pending", "accepted") or t[1] < c.sent_s:
            return None
        return t[0]

    def on_image_size(self, width_px: int, height_px: int) -> None:
        if width_px > 0 and height_px > 0:
            self.image_size = (int(width_px), int(height_px))

    # ---------------------------------------------------------------------------- derived

    def age_s(self, now_s: float) -> float | None:
        return None if self.last_packet_s is None else max(0.0, now_s - self.last_packet_s)

    def link_lost(self, now_s: float) -> bool:
        age = self.age_s(now_s)
        return age is None or age > self.lost_after_s

    def fps(self, now_s: float) -> float:
        """Results per second over the last RATE_WINDOW_S seconds of arrivals."""
        times = [t for t in self._result_times if now_s - t <= RATE_WINDOW_S]
        if len(times) < 2:
            return 0.0
        span = times[-1] - times[0]
        return (len(times) - 1) / span if span > 0 else 0.0

    def recent_loss(self, now_s: float) -> float | None:
        """Fraction of datagrams lost over the last LOSS_WINDOW_S seconds (None: too few)."""
        hist = [h for h in self._loss_history if now_s - h[0] <= LOSS_WINDOW_S]
        if len(hist) < 2:
            return None
        lost = hist[-1][1] - hist[0][1]
        got = hist[-1][2] - hist[0][2]
        total = lost + got
        return max(0.0, lost / total) if total > 0 else None

    def alarms(self, now_s: float) -> list[dict]:
        out: list[dict] = []
        age = self.age_s(now_s)
        if age is None:
            out.append({"kind": "link", "level": "alarm", "text": "LINK LOST: nothing received from the onboard yet"})
        elif age > self.lost_after_s:
            out.append({"kind": "link", "level": "alarm", "text": f"LINK LOST: no packet for {age:.1f} s"})
        if self.restart_notice():
            out.append({"kind": "restart", "level": "alarm", "text": RESTART_TEXT})
        r = self.result
        if r is not None and r.status != "ok" and not self.link_lost(now_s):
            clauses = [c for c in r.status.split("; ") if c and c != "ok"]
            budget = [c for c in clauses if any(w in c for w in BUDGET_WORDS)]
            serious = [c for c in clauses if c not in budget]
            if serious:
                out.append({"kind": "degraded", "level": "alarm",
                            "text": f"DEGRADED frame {r.frame}: {'; '.join(serious)}"})
            if budget:
                out.append({"kind": "budget", "level": "info", "text": f"frame {r.frame}: {'; '.join(budget)}"})
        if self.status is not None and self.status.log_alarm:
            out.append({"kind": "log", "level": "alarm",
                        "text": f"LOG: {self.status.log_state} ({self.status.log_dropped} dropped)"})
        if self.vehicle_configured and (
            self.last_vehicle_s is None or now_s - self.last_vehicle_s > self.lost_after_s
        ):
            out.append({"kind": "vehicle", "level": "alarm", "text": "VEHICLE LINK: no MAVLink heard from the vehicle"})
        # the red ones first: the header keeps to one line, and what overflows it is cut
        return sorted(out, key=lambda a: a["level"] != "alarm")

    def tracking_state(self, now_s: float) -> str:
        # the camera's own status, while heard, is now; "idle" included: the camera tracks nothing
        # (it never was asked, or was stopped, or restarted), whatever the last result's track
        # says (a restarted service's old result said "tracking" over an idle camera) -- unless
        # that "idle" came before the last pick was sent: its next status (5 Hz) says "active",
        # and the pick's first tracked result can come before it
        if self.tracking_fresh(now_s):
            status, heard_s = self.tracking.status, self.tracking_s  # type: ignore[union-attr]
            c = self.command
            picked_since = c is not None and c.name != "stop_tracking" and c.sent_s > heard_s  # type: ignore[operator]
            if status != "idle" or not picked_since:
                return {"idle": "idle", "active": "tracking"}.get(status, "lost")
        # the last result is not now: with the downlink gone (and the camera's own status not
        # heard) nothing says whether the target is still tracked, and "tracking" in green over a
        # frozen picture read as if it were
        if self.result is None or self.link_lost(now_s):
            return "unknown"
        return "tracking" if self.result.track is not None else "idle"

    def snapshot(self, now_s: float) -> dict:
        """Everything the page shows, JSON-ready (no NaN)."""
        r = self.result
        s = self.status
        age = self.age_s(now_s)
        st = self.stats
        expected = st.received - st.bad - st.duplicates + st.lost  # distinct sequence numbers
        return {
            "mode": "live",
            "now_s": now_s,
            "link": {
                "lost": self.link_lost(now_s),
                "age_s": None if age is None else round(age, 3),
                "received": st.received,
                "bad": st.bad,
                "lost_datagrams": st.lost,
                "reordered": st.reordered,
                "duplicates": st.duplicates,
                "restarts": st.restarts,
                "loss": round(st.lost / expected, 4) if expected > 0 else 0.0,
                # unknown while the link is lost: loss is counted from the gaps a later datagram
                # closes, and read "0.0 %" all through a total outage
                "recent_loss": None if self.link_lost(now_s) else self.recent_loss(now_s),
                "previews": st.previews,
                "previews_incomplete": st.previews_incomplete,
            },
            "result": None if r is None else result_dict(r),
            # how long ago the newest result arrived: with its latency (capture -> send) and the
            # capture-time gap to the picture, how old the picture on screen is (the page's
            # pictureAge)
            "result_age_s": None if self.result_s is None else round(now_s - self.result_s, 3),
            "run": self.runs,
            "restart_notice": self.restart_notice(),
            "results_received": self.results_received,
            "degraded_received": self.degraded_received,
            "fps": round(self.fps(now_s), 2),
            "onboard": None if s is None else {
                "fps": _finite_or_none(s.fps),
                "budget_misses": s.budget_misses,
                "dropped_frames": s.dropped_frames,
                "log_state": s.log_state,
                "log_alarm": s.log_alarm,
                "log_dropped": s.log_dropped,
                "latency_p50_ms": _finite_or_none(s.latency_p50_ms),
                "latency_p99_ms": _finite_or_none(s.latency_p99_ms),
                "budget_mode": s.budget_mode,
                "background_skipped": s.background_skipped,
                # the last STATUS before the link went: kept, but the page does not show it as now
                "stale": self.link_lost(now_s),
            },
            "preview": None if self.preview is None else {
                "frame": self.preview.frame, "t_us": self.preview.t_us, "bytes": len(self.preview.jpeg),
                "age_s": None if self.preview_s is None else round(now_s - self.preview_s, 3),
                # the boxes of the previewed frame itself (None: its result not received or no
                # longer kept): the page draws these over the picture, the newest in the panel
                "result": None if (pr := self.result_for(self.preview.frame)) is None else result_dict(pr),
            },
            "image_size": None if self.image_size is None else list(self.image_size),
            "tracking_state": self.tracking_state(now_s),
            "camera_tracking": None if not self.tracking_fresh(now_s) else {  # type: ignore[union-attr]
                "status": self.tracking.status, "mode": self.tracking.mode,
                "rect": None if self.tracking.rect is None else list(self.tracking.rect),
                "point": None if self.tracking.point is None else list(self.tracking.point),
            },
            "vehicle": {
                "configured": self.vehicle_configured,
                "age_s": None if self.last_vehicle_s is None else round(now_s - self.last_vehicle_s, 3),
                "altitude_m": _finite_or_none(self.vehicle.altitude_m),
                "yaw_deg": _finite_or_none(self.vehicle.yaw_deg),
                "lat_deg": _finite_or_none(self.vehicle.lat_deg),
                "lon_deg": _finite_or_none(self.vehicle.lon_deg),
                "gps_fix": self.vehicle.gps_fix,
                "satellites": self.vehicle.satellites,
                "battery_pct": _finite_or_none(self.vehicle.battery_pct),
                "battery_v": _finite_or_none(self.vehicle.battery_v),
            },
            "commands": {"enabled": self.commands_enabled, "signing": self.signing},
            "command": None if self.command is None else {
                "name": self.command.name,
                "params": [_finite_or_none(p) for p in self.command.params],
                "result": self.command.result,
                "attempts": self.command.attempts,
                "page": self.command.page,
                "age_s": round(now_s - self.command.sent_s, 3),
                "reason": self.command_reason(),
                # the engine's word after the ACK (see command_outcome), e.g. "target refused: ..."
                "outcome": None if self.command_outcome is None else self.command_outcome[1],
                "outcome_kind": None if self.command_outcome is None else self.command_outcome[0],
            },
            "alarms": self.alarms(now_s),
        }


def result_dict(r: ResultMessage) -> dict:
    """A result as the page draws it (boxes [x, y, w, h] in full-resolution pixels)."""

    def box(b):
        return None if b is None or not all(v is not None and math.isfinite(v) for v in b) else list(b)

    return {
        "frame": r.frame,
        "t_us": r.t_us,
        "track": box(r.track),
        "score": _finite_or_none(r.score),
        "window": box(r.window),
        "objects": [b for b in (box(o) for o in r.objects) if b is not None],
        "objects_dropped": r.objects_dropped,
        "ms": _finite_or_none(r.ms),
        "status": r.status,
        "height_m": _finite_or_none(r.height_m),
        "yaw_deg": None if r.yaw_rad is None or not math.isfinite(r.yaw_rad) else round(math.degrees(r.yaw_rad), 2),
        "lat_deg": _finite_or_none(r.lat_deg),
        "lon_deg": _finite_or_none(r.lon_deg),
        "budget_flags": list(r.budget_flags),
        "latency_ms": _finite_or_none(r.latency_ms),
    }
