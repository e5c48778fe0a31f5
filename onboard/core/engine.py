"""The one door into the core: ``Engine.feed(event) -> [FrameResult]``.

Theory of operation
-------------------
Live and replay call the engine the same way, so the same events in the same order give the same
results (which is what makes a replay the golden test).  Per frame:

1. the pose at the frame's capture time (``sync.TelemetrySync.pose_at``), with its issues;
2. the ego-motion ``prev_from_cur`` from the previous frame's pose (geometry, similarity or attitude
   mode) — telemetry only, or refined by gradient DFT registration within the GPS error bound
   (registration.py, Method 2 of the thesis);
3. the background model warped by that motion and updated (background.py) → foreground objects,
   less the ghosts of things that have left (ghosts.py);
4. the target tracker's corrected search window and region-covariance search (tracking.py).

What the frame budget allows is given by a :class:`WorkPlan`; anything skipped or stale is named in
the result's ``status``.  The engine never reads a clock: ``FrameResult.ms`` is filled in by the
caller.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .frame_check import frame_problem
from .geometry import (
    corner_ray_depressions_rad,
    ground_sampling_distance_m,
    ground_side_px,
    prev_from_cur,
    prev_from_cur_rotation,
    sky_fraction,
)
from .settings import EngineConfig
from .sync import TelemetrySync
from .timebase import ClockMapper, OfflineClockMap
from .tracking import MAX_TARGET_FRACTION, MIN_TARGET_PX
from .types import (SKIPPED_FRAME_STATUSES, Box, CameraModel, Frame, FrameResult, Pose, SelectTarget,
                    StopTracking, WorkPlan)


@dataclass(frozen=True, slots=True, eq=False)
class _Past:
    """What a later target selection needs of an earlier frame."""

    index: int
    image: np.ndarray
    ego: np.ndarray | None
    mask: np.ndarray | None
    height_m: float | None
    # the previous frame's horizon line (`ground_side_px`) and the turn between the two frames
    # (`prev_from_cur_rotation`), when that frame saw the horizon: a target above it moves so
    sky_before: tuple[float, float, float] | None = None
    turn: np.ndarray | None = None


def _first_line(exc: BaseException, limit: int) -> str:
    """An exception's message as a status can hold it: its first line, at most `limit` chars."""
    return (str(exc).strip().splitlines() or [""])[0][:limit]


#: float32 MAVLink parameters: a box edge at the image edge comes back a few 1e-5 px over it
_EDGE_TOLERANCE_PX = 1e-3


def validate_roi(box: Box, camera: CameraModel) -> str | None:
    """Why a target box cannot be tracked, or None if it can."""
    if not box.is_finite():
        return "ROI has a non-finite coordinate"
    if box.w_px < MIN_TARGET_PX or box.h_px < MIN_TARGET_PX:
        return f"ROI {box.w_px:g}x{box.h_px:g} px is too small (at least 4x4)"
    if box.w_px > camera.width_px * MAX_TARGET_FRACTION or box.h_px > camera.height_px * MAX_TARGET_FRACTION:
        return f"ROI {box.w_px:g}x{box.h_px:g} px is larger than half the image"
    # Pixel centres are whole numbers, so the image spans -0.5..W-0.5: the operator's box at the
    # top or left edge (the camera component's x = x1·W − 0.5) starts at −0.5, and a check from 0
    # refused it after the COMMAND_ACK had said "accepted".  Up to W, H on the right and bottom,
    # as before: half a pixel over is harmless and a box to W was always taken.
    if box.x_px < -0.5 - _EDGE_TOLERANCE_PX or box.y_px < -0.5 - _EDGE_TOLERANCE_PX or (
        box.x_px + box.w_px > camera.width_px + _EDGE_TOLERANCE_PX) or (
        box.y_px + box.h_px > camera.height_px + _EDGE_TOLERANCE_PX
    ):
        return (
            f"ROI {box.as_list()} is not inside the {camera.width_px}x{camera.height_px} image"
        )
    return None


class Engine:
    """Owns all learned state of one flight: telemetry sync, tracker, background model."""

    def __init__(self, camera: CameraModel, config: EngineConfig = EngineConfig(), *,
                 clock: ClockMapper | OfflineClockMap | None = None) -> None:
        """`clock`: the sync's autopilot -> companion mapping (``TelemetrySync``'s `clock`;
        post-flight, the whole log's)."""
        from .tracking import TargetTracker, TrackerConfig

        self.camera = camera
        self.config = config
        self.sync = TelemetrySync(config.sync, clock=clock)
        self.tracker = TargetTracker(camera, config.tracker or TrackerConfig())
        self._background = None
        self._pending: SelectTarget | StopTracking | None = None
        # whether `_pending` came before any frame was processed (a replay's or evaluation's pick
        # into the recording it is about to feed), which may name a frame far ahead (`_apply_command`)
        self._pending_before_flight = False
        self._retrying: SelectTarget | StopTracking | None = None  # kept after an engine error
        # the frame the tracked target was picked on, named in its loss: the ground matches the
        # engine's word on a pick to its own by that frame (`groundstation.link_model`)
        self._target_picked_frame: int | None = None
        self._prev_pose: Pose | None = None
        self._prev_image: np.ndarray | None = None
        self._prev_t_us: int | None = None  # capture time of the last frame processed
        self._prev_sky: tuple[float, float, float] | None = None  # its horizon line, when in view
        self._prev_colour: bool | None = None  # whether it was BGR (False: grey)
        self._skipped_since_prev = 0  # frames reported skipped (corrupt, engine error) since it
        # telemetry samples whose `sync.add` raised: all told, and since the last frame said so
        self.telemetry_errors = 0
        self._telemetry_refused = 0
        self._telemetry_error = ""
        self._history: deque[_Past] = deque(maxlen=max(config.select_history_frames, 1))
        self._bg_image: np.ndarray | None = None  # the last frame the background model saw
        self._bg_from_prev: np.ndarray | None = None  # previous frame -> that frame
        self._bg_behind = 0  # frames processed since that frame without the model (budget)
        self._gsd_m: float | None = None  # r_c at the last frame with a pose (blob speck floor)
        self._bg_objects: tuple[Box, ...] = ()  # the objects found on that frame
        # how far this frame's work got with the model, for process_frame's recovery from a raise:
        # "before" its update, "updating", or "updated" (then _bg_frame_ego: the frame's motion)
        self._bg_stage = "before"
        self._bg_frame_ego: np.ndarray | None = None
        self._bg_seen_before: int | None = None  # the model's frames_seen before its update
        self.frames = 0
        self.errors = 0  # frames whose work raised (process_frame)
        self.last_error: Exception | None = None

    # ------------------------------------------------------------------------------- events

    def feed(self, event: object) -> list[FrameResult]:
        if isinstance(event, Frame):
            return [self.process_frame(event)]
        if isinstance(event, (SelectTarget, StopTracking)):
            self._pending = event
            self._pending_before_flight = self.frames == 0
            return []
        try:
            self.sync.add(event)  # type: ignore[arg-type]
        except Exception as exc:  # noqa: BLE001 - a sample the sync cannot take must not end the flight
            self.telemetry_errors += 1
            self._telemetry_refused += 1
            self._telemetry_error = f"{type(exc).__name__}: {_first_line(exc, 120)}"
        return []

    def report_corrupt_frame(self, index: int, t_us: int, reason: str) -> FrameResult:
        """A frame that could not be decoded: reported, and skipped as a frame that the camera's
        slot dropped is: the next frame pairs with the last good one, its ego-motion spans the gap
        (the telemetry is there for it) and the tracker is told how many frames passed.  It used
        to start a fresh pair: the next frame then had no ego-motion, which lost a walking target
        for good after one torn frame of a 512×512 transit (IoU 0 with the unbroken flight's
        track from the next frame on), and the background model was reset."""
        return self._skipped_frame(index, t_us, f"{SKIPPED_FRAME_STATUSES[0]}{reason}")

    def _skipped_frame(self, index: int, t_us: int, status: str) -> FrameResult:
        if self._prev_image is not None:
            self._skipped_since_prev += 1
        return FrameResult(
            frame=index, t_us=t_us, prev_from_cur=None, track=None, score=None, window=None,
            objects=(), ms=0.0, status=status,
        )

    # ------------------------------------------------------------------------------- frames

    def _background_model(self):
        if self._background is None:
            from .background import BackgroundConfig, BackgroundModel

            self._background = BackgroundModel(
                self.camera.height_px, self.camera.width_px,
                self.config.background or BackgroundConfig(), fps=self.camera.fps,
            )
        return self._background

    def _segment(self, image: np.ndarray, ego: np.ndarray | None, pose: Pose | None,
                  plan: WorkPlan, issues: list[str], t_us: int):
        """Method 2 for one frame: refine the ego-motion, update the warped mixture, find objects.

        The model lives in the coordinates of the last frame it saw.  When the budget skips it on
        some frames, the motions of those frames are composed (``_bg_from_prev``) so the next
        frame that has the model is warped from where the model really is, not reset.  The
        refinement then corrects that composed telemetry (model <- current), but this frame's own
        motion keeps its telemetry (one frame's error) and says so in its status.  Taking the
        whole correction carries the error of every skipped frame into this one (measured: ~30 px
        after 16 skipped frames of a 2x-loaded hover; the tracker lost its target).  An equal
        share of it per frame was better on average over synthetic flights, but not when one
        skipped frame's telemetry was far off: a stale attitude left 38 px on one frame of a
        loaded live run, the share put 41 px on the next (its telemetry alone: 4 px) and the
        tracker lost its target from its first step.
        Returns the frame's ego-motion (refined when the refinement ran), the mask and the boxes.
        """
        cfg = self.config
        model_ego = None
        if self._bg_image is not None and ego is not None and self._bg_from_prev is not None:
            model_ego = self._bg_from_prev @ ego
        if not plan.segment:
            issues.append("background skipped (budget)")
            self._bg_from_prev = model_ego
            self._bg_behind += 1
            return ego, None, ()
        hold = False
        if pose is not None:
            self._gsd_m = ground_sampling_distance_m(self.camera, pose.height_m)
        if model_ego is not None and cfg.refine:
            if plan.refine:
                from .registration import boxes_in_current, refine_translation

                bound_px = cfg.gps_error_m / self._gsd_m
                # the tiles keep clear of where things moved on the model's frame
                avoid = boxes_in_current(model_ego, self._bg_objects)
                refinement = refine_translation(self._bg_image, image, model_ego, bound_px=bound_px,
                                                avoid=avoid)
                model_ego = refinement.prev_from_cur
                if self._bg_behind == 0:
                    ego = np.linalg.solve(self._bg_from_prev, model_ego)
                    ego /= ego[2, 2]
                else:
                    issues.append(f"ego-motion from telemetry (background model "
                                  f"{self._bg_behind + 1} frames back)")
                # a shift beyond the GPS bound means the telemetry (or the image) is wrong: classify
                # with the model but do not let this frame teach it
                hold = refinement.suspect
                if not refinement.accepted:
                    issues.append(f"refinement rejected: {refinement.reason}")
            else:
                issues.append("registration skipped (budget)")
        model = self._background_model()
        self._bg_stage = "updating"
        self._bg_seen_before = model.frames_seen
        if self._bg_image is not None and model_ego is None:
            model.reset()  # a model warped by an unknown motion would flood the mask
            issues.append("background model restarted")  # its objects wait for it to learn again
            self._bg_seen_before = None  # a raise now restarts it again, and says so
        # the time since the model's last learned frame sets how much it learns (frames skipped count)
        raw_mask = model.update(image, model_ego, hold=hold, t_us=t_us)
        self._bg_image = image
        self._bg_from_prev = np.eye(3)
        self._bg_behind = 0
        self._bg_objects = ()
        self._bg_stage, self._bg_frame_ego = "updated", ego
        from .blobs import speck_area_px
        from .ghosts import foreground_objects

        floor_px = speck_area_px(self._gsd_m, model.config.min_object_m2)
        mask, objects = foreground_objects(model, image, raw_mask, min_area_px=floor_px)
        self._bg_objects = objects
        return ego, mask, objects

    def _apply_command(self, frame: Frame, image: np.ndarray, issues: list[str]) -> Box | None:
        """Start/stop the tracker if a command is due at this frame.

        Returns the operator's box when the target starts on this very frame (the result reports it
        as the track).  A target picked on an older, still held frame starts there and is carried
        through the frames since; then None is returned and this frame is tracked like any other.
        """
        cmd = self._pending
        if cmd is None:
            return None
        if isinstance(cmd, StopTracking):
            self._pending = None
            self.tracker.stop()
            self._target_picked_frame = None
            return None
        if cmd.frame_index is not None and frame.index < cmd.frame_index:
            ahead = cmd.frame_index - frame.index
            if self._pending_before_flight:
                # fed before the flight's first frame: a replay or an evaluation picking on a frame
                # of the recording it is about to feed (`operator_pick`, `bench`), which may be
                # any way in; it waits for that frame without a word, as it always did
                return None
            # Fed during the flight, a pick names a frame the operator saw: the service stamps it
            # with a frame that went to the ground (`camera_component.drawn_frame`), which is never
            # ahead of the last frame processed.  One far ahead comes from another numbering (the
            # camera's indices restarted after a reconnect, a log's commands replayed on another
            # flight): held silently it waited forever, every frame "ok" with no track, and the
            # operator's pick was lost without a word.  It is refused when it is further ahead
            # than the engine holds frames back (`select_history_frames`), and until then each
            # frame says that it waits.
            if ahead > max(1, self.config.select_history_frames):
                self._pending = None
                issues.append(f"target refused: picked on frame {cmd.frame_index}, {ahead} frames "
                              f"ahead of this one (not captured yet)")
            else:
                issues.append(f"target selection waiting for frame {cmd.frame_index}")
            return None
        self._pending = None
        why = validate_roi(cmd.box, self.camera)
        if why is not None:
            # which pick: a refusal that reaches the ground after the operator's next pick is
            # not that one's (the ground compares the frame with the one it drew on)
            issues.append(f"target refused: {why}" if cmd.frame_index is None else
                          f"target refused: {why} (picked on frame {cmd.frame_index})")
            return None
        self._target_picked_frame = frame.index if cmd.frame_index is None else cmd.frame_index
        past = [p for p in self._history if cmd.frame_index is not None and p.index >= cmd.frame_index]
        if cmd.frame_index is None or cmd.frame_index >= frame.index:
            self.tracker.start(image, cmd.box)
            return cmd.box
        if not past or past[0].index != cmd.frame_index:
            issues.append(f"target picked on frame {cmd.frame_index}, no longer held: "
                          f"applied to frame {frame.index}")
            self.tracker.start(image, cmd.box)
            return cmd.box
        # Start where the operator saw the target and catch up through the frames since.
        self.tracker.start(past[0].image, cmd.box)
        for before, p in zip(past, past[1:]):
            step = self.tracker.step(p.image, self._target_ego(p.ego, p.sky_before, p.turn),
                                     foreground=p.mask, corrected=self.config.correction,
                                     height_m=p.height_m, frames_elapsed=p.index - before.index)
            if not self.tracker.active:
                # lost on a held frame: this frame has no step of its own to say so, and said
                # "ok" with no track, so the operator's pick vanished without a word.  (A degraded
                # step that keeps the target is not named: the held frames' results are out.)
                issues.append(f"tracker: {step.status} (on frame {p.index}, carrying the target "
                              f"picked on frame {cmd.frame_index})")
                break
        return None

    def _ground_in_view(self, pose: Pose | None, issues: list[str]
                        ) -> tuple[Pose | None, tuple[float, float, float] | None]:
        """The pose (None when the camera sees no ground), and the horizon's line
        (`ground_side_px`) when it is in view, which is named with the share of the image above it.

        The ego-motion is the ground plane's homography (Sec. 4.1.1.1), which holds only below the
        horizon.  A multirotor does not fly so far over, but a flip, a crash or a wrong attitude
        source can: before this check a flight at roll 180° reported every frame "ok"."""
        if pose is None:
            return None, None
        depression_rad = corner_ray_depressions_rad(self.camera, pose.roll_rad, pose.pitch_rad)
        if depression_rad.min() > 0.0:
            return pose, None
        # the optical axis (body down) from the vertical: cos(tilt) = cos(roll) cos(pitch)
        tilt_deg = math.degrees(math.acos(math.cos(pose.roll_rad) * math.cos(pose.pitch_rad)))
        if depression_rad.max() <= 0.0:
            issues.append(f"camera sees no ground (tilted {tilt_deg:.0f}° from nadir)")
            return None, None
        # a sliver in a corner and half the image are not the same warning
        share = sky_fraction(self.camera, pose.roll_rad, pose.pitch_rad)
        issues.append(f"horizon in view (camera tilted {tilt_deg:.0f}° from nadir, "
                      f"{100 * share:.0f} % of the image above it): ego-motion wrong above it")
        return pose, ground_side_px(self.camera, pose.roll_rad, pose.pitch_rad)

    def _target_ego(self, ego: np.ndarray | None, sky_before: tuple[float, float, float] | None,
                    turn: np.ndarray | None) -> np.ndarray | None:
        """The motion that carries the tracker's window: the ground's (`ego`), or the turn alone
        when the target was above the previous frame's horizon.

        Above the horizon the ground plane's homography means nothing (Sec. 4.1.1.1); what is
        there is far away and moves with the attitude only (`prev_from_cur_rotation`).  The
        ground's homography put such a target 1-4 px per frame off at 0.5 m of travel a frame,
        10-20° above the horizon (12 px at 3 m), growing with the travel and the elevation; on
        a rendered flight at 5 m/s (tests/test_sky_target.py) the tracker's mean error fell
        from 1.0 px to 0.35 px."""
        centre = self.tracker.centre_px
        if sky_before is None or turn is None or centre is None:
            return ego
        a, b, c = sky_before
        return turn if a * centre[0] + b * centre[1] + c <= 0.0 else ego

    def _clear_sky(self, sky: tuple[float, float, float], mask: np.ndarray | None,
                   objects: tuple[Box, ...], issues: list[str]):
        """The foreground above the horizon cleared, and the objects centred there dropped (said).

        The model was warped there by a ground plane's motion that the sky does not have, so its
        foreground there is the warp's error, not something that moved."""
        a, b, c = sky
        kept = tuple(o for o in objects if a * o.cx_px + b * o.cy_px + c > 0.0)
        if len(kept) < len(objects):
            issues.append(f"{len(objects) - len(kept)} objects above the horizon dropped")
        if mask is not None:
            rows = np.arange(mask.shape[0], dtype=np.float64)[:, None]
            cols = np.arange(mask.shape[1], dtype=np.float64)[None, :]
            mask = np.where(a * cols + b * rows + c > 0.0, mask, 0).astype(mask.dtype)
        return mask, kept

    def process_frame(self, frame: Frame, plan: WorkPlan = WorkPlan()) -> FrameResult:
        """One frame's work: its pose, the ego-motion, Method 2 and the tracker -> its result.

        A frame whose work raises (a bug that some input found) does not end the flight: it is
        reported with the error in its status and skipped as a corrupt frame is (the next frame
        pairs with the last good one).  The background model is kept over it unless the frame
        had restarted it (`_keep_background`).  The exception stays in `last_error` (None after
        a frame that went through) for the adapter's log; `errors` counts them.  A replay meets the same exception at the same frame and reports it alike.

        An operator's command that the failed frame had taken is kept for the next frame, once:
        it used to be lost with the frame, and the operator saw neither a track nor a reason.  If
        it raises again it is dropped, and the status says so."""
        self.last_error = None
        command = self._pending
        background_before = (self._bg_image, self._bg_from_prev, self._bg_behind, self._bg_objects)
        self._bg_stage = "before"
        try:
            result = self._process_frame(frame, plan)
        except Exception as exc:  # noqa: BLE001 - see the docstring
            self.last_error = exc
            self.errors += 1
            self._keep_background(background_before)
            status = (f"{SKIPPED_FRAME_STATUSES[1]}{type(exc).__name__}: {_first_line(exc, 160)}); "
                      "frame skipped")
            if command is not None and self._pending is None:  # this frame had taken it
                what = "target selection" if isinstance(command, SelectTarget) else "stop tracking"
                if command is self._retrying:
                    self._retrying = None
                    status += f"; {what} dropped: it failed twice"
                else:
                    self._pending = self._retrying = command
                    status += f"; {what} kept for the next frame"
            return self._skipped_frame(frame.index, frame.t_us, status)
        self._retrying = None
        return result

    def _keep_background(self, before: tuple) -> None:
        """After a raise: carry the background model over the skipped frame, as over a dropped one.

        The next frame pairs with the last good one, so the model must be reachable from there.
        A raise before the model's update left the model as it was: its bookkeeping goes back to
        before the frame.  One after it left the model in the skipped frame's coordinates, which
        the inverse of that frame's motion reaches from the last good one.  The model's update is
        all or nothing (`BackgroundModel.update`): a raise inside it left the model as it was,
        and its `frames_seen` says so.  Only a frame that restarted the model (or an update with no
        motion to carry it) restarts it again on the next frame.  Before, every raise did: on a
        512×512 transit the next frame then found no objects, and the four after it 67–86 % of
        those of the unbroken flight (0.86–1.0 now)."""
        stage = self._bg_stage
        if (stage == "updating" and self._background is not None
                and self._background.frames_seen == self._bg_seen_before):
            stage = "before"  # the update raised, so it did not land: the model is as it was
        if stage == "before":
            self._bg_image, self._bg_from_prev, self._bg_behind, self._bg_objects = before
        elif stage == "updated" and self._bg_frame_ego is not None:
            back = np.linalg.inv(self._bg_frame_ego)
            self._bg_from_prev = back / back[2, 2]
        else:
            self._bg_from_prev = None  # the model's frame is unknown: reset with the next frame

    def _process_frame(self, frame: Frame, plan: WorkPlan) -> FrameResult:
        cfg = self.config
        image = frame.image
        why = frame_problem(image, self.camera)
        if why is not None:
            return self.report_corrupt_frame(frame.index, frame.t_us, why)
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]  # a grey camera's (H, W, 1): the grey path takes (H, W)
        issues: list[str] = []
        if self._telemetry_refused:
            issues.append(f"{self._telemetry_refused} telemetry samples refused ({self._telemetry_error})")
            self._telemetry_refused = 0
        colour = image.ndim == 3
        if self._prev_colour is not None and colour != self._prev_colour and self._bg_from_prev is not None:
            # a grey frame amid colour ones (a camera renegotiating) flooded the mask with 33
            # objects, "ok": the model learned colour.  No motion to it: it restarts
            issues.append(f"frames turned {'colour' if colour else 'grey'}")
            self._bg_from_prev = None
        if self._prev_t_us is not None and frame.t_us <= self._prev_t_us:
            # a camera or a companion clock stepped back: the pose is still looked up at the
            # frame's own time, but its stamp, and so its pose, may be wrong
            back_ms = (self._prev_t_us - frame.t_us) / 1000
            issues.append(f"frame stamped {back_ms:.0f} ms before the previous one" if back_ms > 0
                          else "frame stamped with the previous frame's time")
        estimate = self.sync.pose_at(frame.t_us)
        issues.extend(estimate.issues)
        pose = estimate.pose
        if pose is not None and not all(math.isfinite(v) for v in (
                pose.north_m, pose.east_m, pose.height_m, pose.roll_rad, pose.pitch_rad, pose.yaw_rad)):
            issues.append("pose not finite (telemetry out of range)")  # never published, never paired
            pose = None
        pose, sky = self._ground_in_view(pose, issues)

        ego: np.ndarray | None = None
        turn: np.ndarray | None = None  # the motion of what is above the previous frame's horizon
        if pose is not None and self._prev_pose is not None:
            with np.errstate(over="ignore", invalid="ignore"):  # said below when it overflows
                ego = prev_from_cur(self.camera, self._prev_pose, pose, cfg.ego_mode)
            if not np.isfinite(ego).all():  # finite poses, but far enough apart to overflow
                issues.append("ego-motion not finite (telemetry out of range)")
                ego = None
            elif self._prev_sky is not None:
                turn = prev_from_cur_rotation(self.camera, self._prev_pose, pose)
            stale = _stale_issues(self._prev_pose.issues)
            if ego is not None and stale and not _stale_issues(pose.issues):
                # a fresh pose against the previous frame's held one: the motion of the whole gap
                # lands on this frame, which said "ok" (measured after a 1.5 s reboot gap: 43° of
                # yaw and 1.3 m off; at 4 Hz attitude, 6.9° on each frame after a stale one)
                issues.append(f"ego-motion against the previous frame's stale pose ({'; '.join(stale)})")
        elif self._prev_image is not None:
            # either pose missing leaves no ego-motion: the frame after one with no pose (stale
            # telemetry, no ground in view, a pose not finite) used to say "ok" with prev_from_cur
            # null when nothing else happened to mention it
            issues.append("no ego-motion" if pose is None else "no ego-motion (previous frame had no pose)")
        if ego is not None and self._skipped_since_prev and self._history:
            # DESIGN.md reads row k as k -> k-1: a reader that takes it so must hear that this
            # one spans the frames skipped since the last one processed
            skipped = self._skipped_since_prev
            issues.append(f"ego-motion from frame {self._history[-1].index} ({skipped} frame"
                          f"{'s' if skipped > 1 else ''} skipped)")

        mask = None
        objects: tuple[Box, ...] = ()
        if cfg.segment:
            ego, mask, objects = self._segment(image, ego, pose, plan, issues, frame.t_us)
            if sky is not None:
                mask, objects = self._clear_sky(sky, mask, objects, issues)

        track = score = window = None
        started = self._apply_command(frame, image, issues)
        if started is not None:
            track, score, window = started, 1.0, None
        elif self.tracker.active:
            step = self.tracker.step(
                image, self._target_ego(ego, self._prev_sky, turn) if self._prev_image is not None else None,
                foreground=mask, corrected=cfg.correction,
                height_m=None if pose is None else pose.height_m,
                # camera frames since the last one processed (dropped or corrupt ones between)
                frames_elapsed=frame.index - self._history[-1].index if self._history else 1,
            )
            track, score, window = step.box, step.score, step.window
            if step.status.startswith("lost") and self._target_picked_frame is not None:
                issues.append(f"tracker: {step.status} (picked on frame {self._target_picked_frame})")
            elif step.status != "ok":
                issues.append(f"tracker: {step.status}")

        self._history.append(_Past(frame.index, image, ego, None if mask is None else mask.copy(),
                                    None if pose is None else pose.height_m, self._prev_sky, turn))
        self._prev_image = image
        self._prev_pose = pose
        self._prev_sky = sky
        self._prev_colour = colour
        self._prev_t_us = frame.t_us
        self._skipped_since_prev = 0
        self.frames += 1
        return FrameResult(
            frame=frame.index,
            t_us=frame.t_us,
            prev_from_cur=None if ego is None else tuple(float(v) for v in ego.reshape(-1)),
            track=track,
            score=score,
            window=window,
            objects=objects,
            ms=0.0,
            status="ok" if not issues else "; ".join(issues),
            pose=pose,
            mask=mask,
        )


def _stale_issues(issues: tuple[str, ...]) -> list[str]:
    """The pose issues (`sync.PoseEstimate`) that say a value was held past its stream's last
    sample: "stale …".  Not "… gap (…)": a value interpolated between samples on both sides of a
    gap was right where this was measured (the GPS dropout's first frames after the fix: 0.02 px
    of ego-motion error, flagged "ok" before and then as against a stale pose)."""
    return [i for i in issues if i.startswith("stale ")]
