"""Post-flight review of an MCAP flight log: the live page over a recorded flight, with a timeline.

Theory of operation
-------------------
:func:`load_review` reads a log written by :mod:`onboard.adapters.mcap_log` once, up front: the
logged results and camera come from :func:`onboard.adapters.mcap_replay.read_flight_mcap` (the
project's reader: rotations, truncated tails); the frame JPEGs (``/camera/image``, paired with
``/camera/frame`` by their shared engine-input sequence number), the WorkPlan each frame got and the
vehicle's position (``/vehicle/location``, written with its result at the result's time) and the
operator's commands (``/operator/command``) are read with the same tolerant ``StreamReader`` pass,
keeping at most ``max_image_bytes`` of JPEG (when a long flight exceeds it, every k-th frame is
kept and the page shows the nearest earlier one).

:class:`ReviewBackend` serves it: ``GET /api/review/meta`` (frame list, image size and the per-frame
series the page plots: score, window offset, compute time, latency when logged, budget skips,
degraded frames; the timeline's marks: the operator's commands and the engine's word on them,
:meth:`ReviewFlight.marks`), ``GET /api/review/frame?i=N`` (one frame's result, page format) and
``GET /api/review/preview.jpg?i=N``.

Window offset of frame k (:func:`window_offset`): how far the reported target sits from the centre
of its search window, as a fraction of the room the window leaves it on that axis (0: where the
ego-corrected prediction put the window; 1: the box's edge on the window's edge, the search could
not have followed further).  Not area(track ∩ window) / area(track), which this page once plotted as
"window containment": the tracker searches only inside its window, so that was 1.0 on every frame,
and it shared a name with ``onboard eval``'s C, the ground-truth target's containment.

Budget: the page counts the frames whose work the budget skipped (the logged WorkPlan, else the
status notes) and, beside them, the service's "budget misses" (compute over the budget period
less the lookahead, `onboard.core.budget`), from the period and lookahead a log records in its
config (``frame_budget``, since 2026-12-25; an older log has no miss count).
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from onboard.errors import UserError

from .link_model import pick_outcomes
from .web import HttpError, Request, Response, error_response, json_response

DEFAULT_MAX_IMAGE_BYTES = 256 * 1024 * 1024


def _box(b) -> list[float] | None:
    if b is None or len(b) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in b):
        return None
    return [float(v) for v in b]


def window_offset(track: list[float] | None, window: list[float] | None) -> float | None:
    """The target's offset from its search window's centre, per axis over the room the window
    leaves it there ((window side − box side) / 2), the larger of the two; None when either box is
    missing or the window leaves no room.  It rises when the ego-corrected prediction (the window's
    centre) falls behind the target, before the target is lost to the window's edge."""
    if track is None or window is None:
        return None
    worst = 0.0
    for axis in (0, 1):
        room = (window[axis + 2] - track[axis + 2]) / 2.0
        if room <= 0:
            return None
        off = (track[axis] + track[axis + 2] / 2.0) - (window[axis] + window[axis + 2] / 2.0)
        worst = max(worst, abs(off) / room)
    return round(worst, 4)


def _num(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def page_result(d: dict) -> dict:
    """A logged results line in the page's result format (see link_model.result_dict)."""
    pose = d.get("pose") or {}
    yaw = _num(pose.get("yaw_rad"))
    return {
        "frame": d.get("frame"),
        "t_us": d.get("t_us"),
        "track": _box(d.get("track")),
        "score": _num(d.get("score")),
        "window": _box(d.get("window")),
        "objects": [b for b in (_box(o) for o in d.get("objects") or []) if b is not None],
        "objects_dropped": 0,
        "ms": _num(d.get("ms")),
        "status": str(d.get("status", "")),
        "height_m": _num(pose.get("height_m")),
        "yaw_deg": None if yaw is None else round(math.degrees(yaw), 2),
        "lat_deg": None,  # from /vehicle/location, paired by load_review (not in the results line)
        "lon_deg": None,
        "budget_flags": [],
        "latency_ms": _num(d.get("latency_ms")),
    }


@dataclass(slots=True)
class ReviewFlight:
    path: Path
    results: list[dict]  # page format, frame order
    image_size: tuple[int, int] | None
    images: dict[int, bytes] = field(default_factory=dict)  # frame index -> JPEG
    plans: dict[int, dict | None] = field(default_factory=dict)
    complete: bool = True
    image_stride: int = 1
    damage: tuple[str, ...] = ()  # the reader's sentence for each damaged chunk it skipped
    # compute over this is a budget miss (the log's frame_budget: period − lookahead; None: a log
    # from before 2026-12-25, which does not say)
    miss_over_us: int | None = None
    # the operator's commands in log order: {kind: "select" | "stop", t_us (received), box,
    # picked_frame (the frame the operator drew on), frame (the first frame fed after it, which
    # the engine took it with; None: the log has no frame after it)}
    commands: list[dict] = field(default_factory=list)

    @property
    def frames(self) -> list[int]:
        return [r["frame"] for r in self.results]

    def result_at(self, frame: int) -> dict | None:
        frames = self.frames
        i = bisect.bisect_right(frames, frame) - 1
        return self.results[i] if i >= 0 else None

    def image_at(self, frame: int) -> tuple[int, bytes] | None:
        keys = sorted(self.images)
        i = bisect.bisect_right(keys, frame) - 1
        return (keys[i], self.images[keys[i]]) if i >= 0 else None

    def series(self) -> dict:
        # frames the budget took work from, not its misses (module doc: the log lacks the period)
        budget = []
        for r in self.results:
            plan = self.plans.get(r["frame"])
            skipped = plan is not None and not all(plan.values())
            budget.append(1 if skipped or "budget" in r["status"] else 0)
        return {
            "frame": self.frames,
            "t_s": [None if r["t_us"] is None else (r["t_us"] - self.results[0]["t_us"]) / 1e6 for r in self.results],
            "score": [r["score"] for r in self.results],
            "window_offset": [window_offset(r["track"], r["window"]) for r in self.results],
            "ms": [r["ms"] for r in self.results],
            "latency_ms": [r["latency_ms"] for r in self.results],
            "budget_skipped": budget,
            # the service's own count: the frames whose compute ran over period − lookahead
            "budget_miss": None if self.miss_over_us is None else [
                int(r["ms"] is not None and r["ms"] * 1000.0 > self.miss_over_us) for r in self.results],
            "degraded": [0 if r["status"] == "ok" else 1 for r in self.results],
        }

    def marks(self) -> dict:
        """The timeline's marks: ``commands`` (see the field) at the frame that took each, and
        ``outcomes``, the engine's word on a pick (link_model.pick_outcomes: refused, waiting,
        applied late, lost), which is in one frame's status only; a clause said on consecutive frames (a
        pick waiting for its frame) is one mark of ``frames`` frames.  ``pos``: the timeline's
        position (index into the results)."""
        frames, t0 = self.frames, self.results[0]["t_us"]

        def t_s(t_us):
            return None if t_us is None or t0 is None else round((t_us - t0) / 1e6, 3)

        commands = []
        for c in self.commands:
            # one after the log's last frame (the flight ended, the log was cut) goes at its end
            at = len(frames) if c["frame"] is None else bisect.bisect_left(frames, c["frame"])
            commands.append({**c, "pos": min(at, len(frames) - 1), "t_s": t_s(c["t_us"])})
        outcomes: list[dict] = []
        for pos, r in enumerate(self.results):
            for kind, clause in pick_outcomes(r["status"]):
                run = next((o for o in reversed(outcomes) if o["text"] == clause), None)
                if run is not None and run["pos"] + run["frames"] == pos:
                    run["frames"] += 1
                else:
                    outcomes.append({"kind": kind, "text": clause, "frame": r["frame"], "pos": pos,
                                     "t_s": t_s(r["t_us"]), "frames": 1})
        return {"commands": commands, "outcomes": outcomes}


def _miss_over_us(config: dict) -> int | None:
    """The compute time over which the service counted a budget miss, from the log's config."""
    b = config.get("frame_budget") if isinstance(config, dict) else None
    try:
        return int(b["period_us"]) - int(b["lookahead_us"])
    except (TypeError, KeyError, ValueError):
        return None


def load_review(path: Path | str, *, max_image_bytes: int = DEFAULT_MAX_IMAGE_BYTES) -> ReviewFlight:
    """Results, camera size, frame JPEGs and plans of a flight log (raises UserError)."""
    from onboard.adapters.mcap_log import TOPIC_COMMAND, TOPIC_FRAME, TOPIC_IMAGE, TOPIC_LOCATION
    from onboard.adapters.mcap_replay import log_messages, read_flight_mcap

    path = Path(path)
    flight = read_flight_mcap(path)  # raises UserError for a missing file
    if not flight.results:
        if flight.damage:
            # not "the service stopped": the messages were logged, in the chunks that were skipped
            # (named as the replay names them); a cut tail may have held some too
            cut = " (or in its cut-off end)" if flight.cut_short else ""
            raise UserError(f"{path}: no /results message could be read: the damaged part of the "
                            f"log held every one{cut}: " + "; ".join(flight.damage)
                            + ": nothing to review")
        if not flight.complete:
            raise UserError(f"{path}: the log is cut short before its first /results message "
                            f"({path.stat().st_size} bytes): nothing to review")
        if flight.camera is not None:  # the service's own log (its camera.json), before a frame
            raise UserError(f"{path}: the service stopped before its first result "
                            f"({flight.input_count} inputs logged): nothing to review")
        raise UserError(f"{path}: no /results in this MCAP log (is it a teletrack flight log?)")
    results = sorted((page_result(d) for d in flight.results), key=lambda r: r["frame"])
    size = None if flight.camera is None else (flight.camera.width_px, flight.camera.height_px)
    # a damaged chunk's frames are missing from the review as from a cut log's tail
    review = ReviewFlight(path, results, size, complete=flight.complete and not flight.damage,
                          damage=flight.damage, miss_over_us=_miss_over_us(flight.config))

    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    jpeg_by_seq: dict[int, bytes] = {}
    fix_at: dict[int, tuple[float | None, float | None]] = {}  # result t_us -> (lat, lon)
    kept_bytes = 0
    untaken: list[dict] = []  # commands no frame has come after yet
    for file in flight.files:
        # the replay's reader: past a damaged chunk to the ones after it, as the results are
        for topic, rec in log_messages(file):
            if topic == TOPIC_IMAGE:
                img = CompressedImage()
                img.ParseFromString(rec.data)
                jpeg_by_seq = {rec.sequence: bytes(img.data)}
            elif topic == TOPIC_LOCATION:
                fix = LocationFix()
                fix.ParseFromString(rec.data)
                # logged with its result, at the result's time: that time pairs them (a log from
                # before the topic, or a frame without a fix, leaves the position unknown)
                fix_at[rec.log_time // 1000] = (_num(fix.latitude), _num(fix.longitude))
            elif topic == TOPIC_COMMAND:
                d = json.loads(rec.data)
                kind = {"SelectTarget": "select", "StopTracking": "stop"}.get(d.get("type"))
                if kind is not None:
                    untaken.append({"kind": kind, "t_us": d.get("recv_us"), "frame": None,
                                    "box": _box(d.get("box")), "picked_frame": d.get("frame_index")})
                    review.commands.append(untaken[-1])
            elif topic == TOPIC_FRAME:
                info = json.loads(rec.data)
                index = int(info["index"])
                # the engine takes a command with the next frame fed (inputs are logged in the
                # order they were fed): that frame is the command's place on the timeline
                for c in untaken:
                    c["frame"] = index
                untaken.clear()
                review.plans[index] = info.get("plan")
                jpeg = jpeg_by_seq.pop(rec.sequence, None)
                if jpeg is None or index % review.image_stride:
                    continue
                review.images[index] = jpeg
                kept_bytes += len(jpeg)
                while kept_bytes > max_image_bytes and len(review.images) > 1:
                    # too long a flight for memory: keep every other remaining frame
                    review.image_stride *= 2
                    for k in [k for k in review.images if k % review.image_stride]:
                        kept_bytes -= len(review.images.pop(k))
    for r in review.results:
        r["lat_deg"], r["lon_deg"] = fix_at.get(r["t_us"], (None, None))
    return review


class ReviewBackend:
    """``groundstation review``: the recorded flight behind the same page."""

    def __init__(self, flight: ReviewFlight) -> None:
        self.flight = flight

    def meta(self) -> dict:
        f = self.flight
        return {
            "mode": "review",
            "file": f.path.name,
            "complete": f.complete,
            "frames": len(f.results),
            "first_frame": f.frames[0],
            "last_frame": f.frames[-1],
            "images": len(f.images),
            "image_stride": f.image_stride,
            "image_size": None if f.image_size is None else list(f.image_size),
            "series": f.series(),
            **f.marks(),
        }

    async def handle(self, request: Request) -> Response | None:
        if request.method != "GET":
            return error_response(405, "review is read-only")
        f = self.flight
        if request.path == "/api/state":
            return json_response({"mode": "review", "file": f.path.name, "frames": len(f.results)})
        if request.path == "/api/review/meta":
            return json_response(self.meta())
        if request.path == "/api/review/frame":
            frame = request.number("i")
            r = f.result_at(frame)
            if r is None:
                raise HttpError(404, f"no frame at or before {frame}")
            img = f.image_at(frame)
            return json_response({
                "mode": "review",
                "index": frame,
                "result": r,
                "preview": None if img is None else {"frame": img[0], "bytes": len(img[1])},
                "image_size": None if f.image_size is None else list(f.image_size),
                "window_offset": window_offset(r["track"], r["window"]),
                "plan": f.plans.get(r["frame"]),
            })
        if request.path == "/api/review/preview.jpg":
            img = f.image_at(request.number("i"))
            if img is None:
                raise HttpError(404, "no image at or before that frame")
            return Response(200, img[1], "image/jpeg", {"X-Frame-Index": str(img[0]),
                                                         "Cache-Control": "private, max-age=3600"})
        return None
