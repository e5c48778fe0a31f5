"""Frames the engine cannot take do not end the flight nor the track: a grey camera's (H, W, 1)
images are processed as grey; a corrupt frame, or one whose work raises, is reported skipped and
the next frame pairs with the last good one."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard.adapters.recording import iter_frames, load_recording
from onboard.core.engine import Engine, EngineConfig
from onboard.core.types import Frame, SelectTarget
from onboard.core.window import overlap
from onboard.evaluate import operator_pick
from onboard.replay import DEFAULT_LOOKAHEAD_US, merged_events
from onboard.sim import SimConfig, generate


@pytest.fixture(scope="module")
def transit(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("flights") / "transit"
    generate(out, SimConfig(scenario="transit", rig="512x512", seconds=4.0, seed=3))
    return out


def _fly(recording: Path, engine: Engine, image=lambda frame: frame.image, each=lambda r: None,
         telemetry=None, frames=None) -> list:
    rec = load_recording(recording)
    telemetry = rec.telemetry.events if telemetry is None else telemetry
    frames = iter_frames(rec) if frames is None else frames
    pick_frame, pick_box = operator_pick(recording)
    engine.feed(SelectTarget(pick_box, frame_index=pick_frame))
    results = []
    for ev in merged_events(telemetry, frames, lookahead_us=DEFAULT_LOOKAHEAD_US):
        if isinstance(ev, Frame):
            ev = Frame(ev.index, ev.t_us, image(ev))
        for r in engine.feed(ev):
            each(r)
            results.append(r)
    return results


def _grey(frame: Frame):
    return cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)


def test_a_grey_camera_with_a_channel_axis_is_processed_as_grey(transit):
    # the service's frame check lets (H, W, 1) through as grey; Method 2's colour conversion then
    # raised on it (cv2.error: bad number of channels), which ended the service
    camera = load_recording(transit).camera
    flat = _fly(transit, Engine(camera, EngineConfig()), _grey)
    with_axis = _fly(transit, Engine(camera, EngineConfig()), lambda f: _grey(f)[:, :, None])
    assert len(with_axis) == len(flat) >= 30
    assert all(r.status == "ok" for r in flat[1:]), {r.status for r in flat}
    assert [r.to_json_dict() for r in with_axis] == [r.to_json_dict() for r in flat]
    assert sum(len(r.objects) for r in with_axis) > 0 and any(r.track for r in with_axis)


@pytest.mark.parametrize("where", ["before the model", "inside its update", "after it"])
def test_a_frame_whose_work_raises_is_skipped_and_the_flight_goes_on(transit, where):
    camera = load_recording(transit).camera
    engine = Engine(camera, EngineConfig())
    bad, calls = 12, []

    def with_a_bug(work):
        def buggy(*args, **kwargs):
            # a fault injected where a real one could surface, on one frame only
            calls.append(1)
            if len(calls) == bad + 1:
                raise ValueError("injected\nsecond line")
            return work(*args, **kwargs)
        return buggy

    if where == "before the model":
        engine._segment = with_a_bug(engine._segment)  # Method 2's first step
    elif where == "inside its update":
        # after the kernel has run, just before the update lands (the first frame has no cleaning)
        model = engine._background_model()
        model._clean = with_a_bug(model._clean)
    else:
        engine.tracker.step = with_a_bug(engine.tracker.step)  # the model has learned the frame
    errors_seen = []
    results = _fly(transit, engine, each=lambda r: errors_seen.append(engine.last_error))
    reference = _fly(transit, Engine(camera, EngineConfig()))
    assert len(results) == len(reference)
    hit = results[bad + (where != "before the model")]  # these start a frame later
    assert hit.status == "engine error (ValueError: injected); frame skipped"
    assert hit.prev_from_cur is None and hit.track is None and hit.objects == ()
    assert engine.errors == 1
    assert [e is not None for e in errors_seen].count(True) == 1 and errors_seen[-1] is None
    # the next frame pairs with the last good one; the background model is carried over the
    # skipped frame (its update is all or nothing) and the walkers are found at once (before,
    # every raise restarted it, and so did one inside its update)
    k = results.index(hit) + 1
    after = results[k]
    assert after.prev_from_cur is not None and after.track is not None
    def found_as_unbroken(r, ref):  # the share of the unbroken flight's objects found again
        return sum(max((overlap(a, b) for a in r.objects), default=0.0) for b in ref.objects) / max(
            len(ref.objects), 1)

    found = [found_as_unbroken(r, ref) for r, ref in zip(results[k:k + 5], reference[k:k + 5])]
    assert after.status == f"ego-motion from frame {hit.frame - 1} (1 frame skipped)", after.status
    assert min(found) > 0.8, found  # (0.86-1.0 when measured; 0, then 0.67-0.86 restarted)
    assert all(r.status == "ok" and r.prev_from_cur is not None for r in results[k + 1:]), \
        {r.status for r in results[k + 1:]}
    # the track goes on as in the unbroken flight, and so does the motion
    assert all(overlap(r.track, ref.track) > 0.7 for r, ref in zip(results[k:], reference[k:]))
    assert [r.to_json_dict() for r in results[:k - 1]] == [r.to_json_dict() for r in reference[:k - 1]]
    from onboard.evaluate import ego_errors_px, load_ground_truth, relabel

    errors = sorted(ego_errors_px(*relabel([r.to_json_dict() for r in results],
                                           load_ground_truth(transit)), camera))
    assert errors[-1] < 0.5, errors[-3:]


def test_one_corrupt_frame_does_not_lose_the_target(transit):
    # a torn read on a transit: the frame after it started a fresh pair with no ego-motion, the
    # search window stayed where the walker had been, and the track was lost for good (IoU 0 with
    # the unbroken flight's from that frame on); the background model was reset as well
    camera = load_recording(transit).camera
    reference = _fly(transit, Engine(camera, EngineConfig()))
    engine = Engine(camera, EngineConfig())
    process, bad = engine.process_frame, 12

    def torn_at_bad(frame, plan=None):
        if frame.index == bad:
            return engine.report_corrupt_frame(frame.index, frame.t_us, "truncated JPEG")
        return process(frame) if plan is None else process(frame, plan)

    engine.process_frame = torn_at_bad
    results = _fly(transit, engine)
    assert results[bad].status == "corrupt frame: truncated JPEG" and results[bad].track is None
    # the motion after the gap spans it, and says so (a reader takes row k as k -> k-1)
    assert results[bad + 1].status == f"ego-motion from frame {bad - 1} (1 frame skipped)"
    later = results[bad + 2:]
    assert all(r.status == "ok" and r.prev_from_cur is not None for r in later), {r.status for r in later}
    assert min(overlap(r.track, ref.track) for r, ref in zip(results[bad + 1:], reference[bad + 1:])) > 0.7
    # the model was carried across the gap, not restarted: the walkers are still found at once
    assert all(r.objects for r in results[bad + 1:bad + 4])
    # eval scores the motion after the gap against the truth over both frames it spans
    from onboard.evaluate import ego_errors_px, load_ground_truth, relabel

    rows = [r.to_json_dict() for r in results]
    errors = ego_errors_px(*relabel(rows, load_ground_truth(transit)), camera)
    assert len(errors) == len(results) - 2  # the first frame and the torn one have no motion
    assert max(errors) < 0.5, sorted(errors)[-3:]


def test_the_live_service_goes_on_past_an_engine_error_and_logs_its_traceback(tmp_path, caplog):
    # the real service on loopback (simulated autopilot over UDP, synthetic camera), its engine
    # with a fault injected on three frames: twice one error, once another
    import logging

    from onboard.faults.link import UdpAutopilotLink
    from onboard.faults.live_rig import run_live

    caplog.set_level(logging.INFO, logger="onboard.service")
    faults = {10: "first bug", 11: "first bug", 20: "second bug"}

    def engine_with_bugs(camera):
        engine = Engine(camera, EngineConfig())
        segment, calls = engine._segment, []

        def segment_with_bugs(*args):
            calls.append(1)
            if len(calls) in faults:
                raise RuntimeError(faults[len(calls)])
            return segment(*args)

        engine._segment = segment_with_bugs
        return engine

    run = run_live(tmp_path, UdpAutopilotLink(), seconds=4.0, engine_factory=engine_with_bugs)
    skipped = [r for r in run.results if "engine error" in r.status]
    assert [r.status.split(";")[0] for r in skipped] == [
        "engine error (RuntimeError: first bug)", "engine error (RuntimeError: first bug)",
        "engine error (RuntimeError: second bug)"]
    assert run.summary.engine_errors == 3
    after = run.results[run.results.index(skipped[-1]) + 2:]
    assert len(after) >= 10 and not any("engine error" in r.status for r in after)
    # each kind once with its traceback; the repeat of the first in one line, without
    tracebacks = [r for r in caplog.records if r.name == "onboard.service" and r.exc_info]
    assert [str(r.exc_info[1]) for r in tracebacks] == ["first bug", "second bug"]
    assert all(r.levelname == "ERROR" and "the engine raised" in r.getMessage() for r in tracebacks)
    repeats = [r for r in caplog.records if "frames skipped: the engine raised" in r.getMessage()]
    assert len(repeats) == 1 and "first bug" in repeats[0].getMessage()


@pytest.mark.parametrize("tilt", ["roll 180°", "pitch 80°"])
def test_a_camera_turned_past_the_horizon_is_reported_not_trusted(transit, tilt):
    # a flip, or an attitude source gone wrong: at roll 180° every frame was reported "ok", with an
    # ego-motion from a ground plane the camera could not see
    import dataclasses
    import math
    import re

    from onboard.core.types import AttitudeSample

    rec = load_recording(transit)
    frame_t_us = [f.t_us for f in iter_frames(rec)]
    start_us, end_us = frame_t_us[10], frame_t_us[20]
    turned = {"roll 180°": dict(roll_rad=math.pi), "pitch 80°": dict(pitch_rad=math.radians(80))}[tilt]
    events = [dataclasses.replace(ev, **turned)
              if isinstance(ev, AttitudeSample) and start_us <= ev.recv_us <= end_us else ev
              for ev in rec.telemetry.events]
    results = _fly(transit, Engine(rec.camera, EngineConfig()), telemetry=events)
    reference = _fly(transit, Engine(rec.camera, EngineConfig()))
    inside = results[13:18]
    if tilt == "roll 180°":
        # (the transit's own few degrees of pitch and roll come on top)
        assert all(re.match(r"camera sees no ground \(tilted 1[67]\d° from nadir\); no ego-motion", r.status)
                   and r.prev_from_cur is None for r in inside), [r.status for r in inside]
    else:
        statuses = [re.match(r"horizon in view \(camera tilted 8[0-3]° from nadir, (\d+) % of the "
                             r"image above it\): ego-motion wrong above it(; \d+ objects above the "
                             r"horizon dropped)?$", r.status) for r in inside]
        assert all(statuses) and all(r.prev_from_cur is not None for r in inside), \
            [r.status for r in inside]
        # the horizon is a row some way above the centre (32-34 % when measured)
        assert all(20 <= int(m.group(1)) <= 40 for m in statuses), [r.status for r in inside]
        # nothing the warp of a ground plane found in the sky is kept: not its foreground, not
        # its objects (before, both were reported: 16-30 objects a frame there when measured)
        from onboard.core.geometry import ground_side_px

        for r in inside:
            a, b, c = ground_side_px(rec.camera, r.pose.roll_rad, r.pose.pitch_rad)
            v, u = np.mgrid[0:rec.camera.height_px, 0:rec.camera.width_px]
            assert not r.mask[a * u + b * v + c <= 0].any()
            assert all(a * o.cx_px + b * o.cy_px + c > 0 for o in r.objects)
    assert [r.to_json_dict() for r in results[:9]] == [r.to_json_dict() for r in reference[:9]]
    assert all(r.status == "ok" for r in results[25:]), [r.status for r in results[25:]]


@pytest.mark.parametrize("failures", [1, 2])
def test_a_target_selection_on_a_frame_that_raises_is_kept_for_the_next_one(transit, failures):
    # the command was taken off the queue before the tracker started, so a raise there lost it:
    # no track and no word of why; now it is tried once more on the next frame
    camera = load_recording(transit).camera
    engine = Engine(camera, EngineConfig())
    start, calls = engine.tracker.start, []

    def start_with_a_bug(image, box):
        calls.append(box)
        if len(calls) <= failures:
            raise RuntimeError("injected")
        return start(image, box)

    engine.tracker.start = start_with_a_bug
    results = _fly(transit, engine)
    pick_frame, pick_box = operator_pick(transit)
    hit, after = results[pick_frame], results[pick_frame + 1]
    assert hit.status == ("engine error (RuntimeError: injected); frame skipped; "
                          "target selection kept for the next frame")
    assert len(calls) == 2
    if failures == 1:
        # the frame it was picked on was never held: the box starts on the next one, as it does
        # for a pick older than the held frames
        assert after.track == pick_box and after.score == 1.0
        assert after.status == ("background model restarted; target picked on frame "
                                f"{pick_frame}, no longer held: applied to frame {pick_frame + 1}")
        assert all(r.track is not None for r in results[pick_frame + 1:])
    else:
        assert after.status == ("engine error (RuntimeError: injected); frame skipped; "
                                "target selection dropped: it failed twice")
        assert all(r.track is None for r in results)
        assert all(r.status == "ok" for r in results[pick_frame + 3:]), \
            {r.status for r in results[pick_frame + 3:]}


def test_a_frame_stamped_before_its_predecessor_says_so(transit):
    # a camera whose stamps step back, or a companion clock set back mid-flight: the frame was
    # reported "ok" while its pose was looked up at a time before the previous frame's
    rec = load_recording(transit)
    frames = list(iter_frames(rec))
    frames[12] = Frame(12, frames[11].t_us - 20_000, frames[12].image)
    frames[20] = Frame(20, frames[19].t_us, frames[20].image)
    results = _fly(transit, Engine(rec.camera, EngineConfig()), frames=frames)
    assert results[12].status == "frame stamped 20 ms before the previous one"
    assert results[20].status == "frame stamped with the previous frame's time"
    # the check is against the frame before, so the one after a step back is ok again
    assert {r.status for i, r in enumerate(results) if i not in (12, 20)} == {"ok"}
