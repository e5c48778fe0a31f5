"""A short synthetic flight through replay and eval, with asserted figures (issue 2 done-when)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.core.engine import EngineConfig
from onboard.evaluate import evaluate, operator_pick
from onboard.replay import ReplayOptions, replay_recording, write_results
from onboard.sim import SimConfig, generate


@pytest.fixture(scope="module")
def hover_yaw(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("flights") / "hover-yaw"
    generate(out, SimConfig(scenario="hover-yaw", seconds=4.0, seed=11))
    return out


def run(recording: Path, out: Path, **engine) -> dict:
    frame, box = operator_pick(recording)
    options = ReplayOptions(roi=box, roi_frame=frame,
                            engine=EngineConfig(**engine))
    results = replay_recording(recording, options)
    write_results(out, results)
    return [r.to_json_dict() for r in results]


def test_hover_yaw_corrected_beats_baseline(hover_yaw, tmp_path):
    res = run(hover_yaw, tmp_path / "corr.jsonl")
    run(hover_yaw, tmp_path / "base.jsonl", correction=False)
    assert len(res) == len(list((hover_yaw / "frames.csv").read_text().splitlines())) - 1
    assert [r["frame"] for r in res] == list(range(len(res)))
    report = evaluate(hover_yaw, tmp_path / "corr.jsonl", tmp_path / "base.jsonl")
    assert report["ego_px"]["median"] <= 1.5
    assert report["ego_px"]["p95"] <= 4.0
    assert report["window"]["C"] >= 0.995
    assert report["window"]["C"] >= report["window"]["C_uncorrected"]
    assert report["tracker"]["pascal"] >= 0.8
    # the Δ-factor; a baseline that keeps the target on no frame after its selection (PASCAL 0,
    # the selection frame's free success no longer counted) has none: ours over 0
    base = report["baseline_tracker"]["pascal"]
    assert report["tracker"]["pascal"] >= 1.5 * base
    assert report["delta"] is None if base == 0 else report["delta"] >= 1.5
    # the report's lines give Tables 4.1-4.2's x̄ ± σ, the baseline's too
    from onboard.evaluate import format_report

    text = format_report(report)
    for line in ("perfect-tracker window", "tracker   ", "baseline   "):
        shown = [ln for ln in text.splitlines() if ln.strip().startswith(line.strip())]
        assert shown and " ± " in shown[0], (line, text)


def test_telemetry_only_ego_motion(hover_yaw, tmp_path):
    """Without the image refinement the ego-motion is telemetry alone: still within a few pixels.
    (The 10 ms lookahead that keeps live latency within one frame period costs ~0.3 px here against
    15-20 ms: 2.7 vs 2.4 px median; the refined ego-motion is 0.3-0.4 px either way.)"""
    run(hover_yaw, tmp_path / "tel.jsonl", segment=False)
    report = evaluate(hover_yaw, tmp_path / "tel.jsonl")
    assert report["ego_px"]["median"] <= 3.0
    assert report["ego_px"]["p95"] <= 5.0
    assert report["window"]["C"] >= 0.99


def _telemetry_only_ego(recording: Path, tmp_path: Path, **sync) -> dict:
    """The ego reprojection error of a segment-off replay with these SyncConfig settings."""
    from onboard.core.sync import SyncConfig

    out = tmp_path / ("-".join(f"{k}={v}" for k, v in sync.items()) + ".jsonl")
    run(recording, out, segment=False, sync=SyncConfig(**sync))
    return evaluate(recording, out)["ego_px"]


def test_post_flight_smoothing_lowers_the_telemetry_only_ego_error(hover_yaw, tmp_path):
    """`onboard replay --smooth` feeds the telemetry of the 2 s after each frame first: the RTS
    smoother has the fixes after each frame and the attitude fit the samples after it.  Median
    0.50 -> 0.33 px, p95 1.07 -> 0.66 px here.  Without the attitude rates (the polynomial fit,
    through which post-flight a quadratic follows the yaw sweeps) 2.37 -> 0.93 and 4.53 -> 1.78
    (2.18 / 3.47 with the line the live fit uses).  Fed up to the 10 ms lookahead only, as live,
    --smooth changed nothing."""
    errs = {smooth: _telemetry_only_ego(hover_yaw, tmp_path, smooth=smooth) for smooth in (False, True)}
    assert errs[True]["median"] < 0.75 * errs[False]["median"]
    assert errs[True]["p95"] < 0.75 * errs[False]["p95"]


def test_the_attitude_rates_lower_the_live_telemetry_only_ego_error(hover_yaw, tmp_path):
    """ATTITUDE's body rates carry each sample of the ±0.5 s around a frame to its capture time
    (`sync.TelemetrySync._gyro_fit`): the turn between two frames is the gyro's, not the
    difference of two fits of noisy angles.  Live on this hover-yaw: median 2.37 -> 0.50 px,
    p95 4.53 -> 1.07 px."""
    errs = {rates: _telemetry_only_ego(hover_yaw, tmp_path, attitude_rates=rates) for rates in (False, True)}
    assert errs[True]["median"] < 0.4 * errs[False]["median"]
    assert errs[True]["p95"] < 0.4 * errs[False]["p95"]


def test_post_flight_replay_of_a_tlog_that_lagged_by_a_backlog(hover_yaw, tmp_path, capsys):
    """A ground station's tlog whose first 1.5 s of telemetry arrived in one burst (the radio
    link came up late), first in, first out.  The online clock mapping stamps those samples up
    to 1.5 s late until the backlog drains, and a replay posed the frames of those seconds by
    them: p95 28.9 px, one frame without a position.  Post-flight the whole log's mapping
    (`sync.post_flight_clock`) has every sample at its autopilot time: p95 0.66 px, as for the
    same flight with a prompt link (2.4 against 1.8 px without the attitude rates).  Replayed as
    live, the command notes the lag."""
    import shutil

    from onboard.adapters.tlog import iter_tlog_packets, write_tlog
    from onboard.core.sync import SyncConfig

    rec = tmp_path / "lagged"
    shutil.copytree(hover_yaw, rec)
    records = list(iter_tlog_packets(rec / "telemetry.tlog"))
    t0 = records[0][0]
    lagged, last = [], 0
    for recv, packet in records:
        if recv < t0 + 1_500_000:
            recv = t0 + 1_500_000
        # the burst passes a packet per millisecond, and what follows queues behind it
        last = max(recv, last + (1000 if recv < t0 + 3_500_000 else 1))
        lagged.append((last, packet))
    write_tlog(rec / "telemetry.tlog", lagged)
    errs = {}
    for name, folder in (("prompt", hover_yaw), ("lagged", rec)):
        out = tmp_path / f"{name}.jsonl"
        res = run(folder, out, segment=False, sync=SyncConfig(smooth=True))
        assert all(r["status"] == "ok" for r in res)
        errs[name] = evaluate(folder, out)["ego_px"]
    # the samples the backlog's draining still leaves a few tens of ms off are left out of the
    # attitude's gyro fit (`sync.TelemetrySync._gyro_fit`): with them, p95 0.80 px
    assert errs["lagged"]["p95"] < 1.1 * errs["prompt"]["p95"]
    assert errs["lagged"]["median"] < 1.2 * errs["prompt"]["median"]
    # replayed as live (no --smooth), the command says why those frames' poses are off
    from onboard.cli import main

    for folder, flags, noted in ((rec, [], True), (rec, ["--smooth"], False), (hover_yaw, [], False)):
        capsys.readouterr()
        assert main(["replay", str(folder), "--no-segment", "--no-progress",
                     "--out", str(tmp_path / "cli.jsonl"), *flags]) == 0
        out = capsys.readouterr().out
        assert ("note: the telemetry's clock, mapped as live, is 1.50 s off" in out) == noted, out


def test_results_follow_the_schema(hover_yaw, tmp_path):
    res = run(hover_yaw, tmp_path / "r.jsonl", segment=False)
    keys = {"frame", "t_us", "prev_from_cur", "track", "score", "window", "objects", "ms", "status"}
    for r in res:
        assert set(r) == keys
        assert r["prev_from_cur"] is None or len(r["prev_from_cur"]) == 9
        assert isinstance(r["status"], str)
    # every line of the file is one JSON object, in frame order
    lines = (tmp_path / "r.jsonl").read_text().splitlines()
    assert [json.loads(l)["frame"] for l in lines] == [r["frame"] for r in res]


def test_replay_is_deterministic(hover_yaw, tmp_path):
    a = run(hover_yaw, tmp_path / "a.jsonl")
    b = run(hover_yaw, tmp_path / "b.jsonl")
    strip = lambda rows: [{k: v for k, v in r.items() if k != "ms"} for r in rows]  # noqa: E731
    assert strip(a) == strip(b)



def test_replay_runs_opencv_on_one_thread_as_the_live_service_does(hover_yaw):
    # a fresh process: this one may have been made single-threaded by another test already
    code = ("import sys, cv2; from pathlib import Path; "
            "from onboard.replay import ReplayOptions, replay_recording; "
            "before = cv2.getNumThreads(); "
            "replay_recording(Path(sys.argv[1]), ReplayOptions()); "
            "print(before, cv2.getNumThreads())")
    done = subprocess.run([sys.executable, "-c", code, str(hover_yaw)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    before, after = (int(v) for v in done.stdout.split())
    assert after == 1, (before, after)

def test_cli_replay_and_eval(hover_yaw, tmp_path):
    frame, box = operator_pick(hover_yaw)
    roi = ",".join(str(v) for v in box.as_list())
    out = tmp_path / "cli.jsonl"
    cmd = [sys.executable, "-m", "onboard.cli", "replay", str(hover_yaw), "--roi", roi,
           "--roi-frame", str(frame), "--no-segment", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(hover_yaw), str(out),
                           "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["tracker"]["frames"] > 0


def test_target_picked_on_an_older_frame_is_carried_forward(hover_yaw):
    """The operator's preview lags the camera: a box drawn on frame k arriving at frame k+6 must
    track the target, not start on wherever the box now lies."""
    from onboard.adapters.recording import iter_frames, load_recording
    from onboard.core.engine import Engine
    from onboard.core.types import Frame, SelectTarget
    from onboard.core.window import overlap
    from onboard.evaluate import load_ground_truth
    from onboard.replay import merged_events

    rec = load_recording(hover_yaw)
    gt = load_ground_truth(hover_yaw)
    pick, box = operator_pick(hover_yaw)
    late = pick + 6
    engine = Engine(rec.camera, EngineConfig())
    overlaps = []
    for ev in merged_events(rec.telemetry.events, iter_frames(rec), lookahead_us=EngineConfig().sync.lookahead_us):
        if isinstance(ev, Frame) and ev.index == late:
            engine.feed(SelectTarget(box, frame_index=pick))
        for r in engine.feed(ev):
            if r.frame > late and r.frame in gt.boxes and r.track is not None:
                overlaps.append(overlap(r.track, gt.boxes[r.frame]))
    assert len(overlaps) > 20
    assert sum(o > 0.5 for o in overlaps) / len(overlaps) >= 0.8


@pytest.fixture(scope="module")
def transit(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("flights") / "transit"
    generate(out, SimConfig(scenario="transit", seconds=4.0, seed=12))
    return out


def test_full_attitude_beats_the_similarity_on_a_tilting_flight(transit, tmp_path):
    """The multirotor tilts to accelerate; the thesis's similarity ignores roll and pitch."""
    errors = {}
    for mode in ("similarity", "attitude"):
        run(transit, tmp_path / f"{mode}.jsonl", segment=False, ego_mode=mode)
        errors[mode] = evaluate(transit, tmp_path / f"{mode}.jsonl")["ego_px"]["median"]
    assert errors["attitude"] < 0.8 * errors["similarity"], errors


def test_mount_180_gives_the_same_figures(tmp_path):
    rec = tmp_path / "mount180"
    generate(rec, SimConfig(scenario="hover-yaw", seconds=3.0, seed=11, mount_yaw_deg=180.0))
    run(rec, tmp_path / "r.jsonl")
    report = evaluate(rec, tmp_path / "r.jsonl")
    assert report["ego_px"]["median"] <= 1.5
    assert report["window"]["C"] >= 0.995
    assert report["tracker"]["pascal"] >= 0.8


def test_correction_never_hurts_a_slow_flight(tmp_path):
    rec = tmp_path / "hover"
    generate(rec, SimConfig(scenario="hover", seconds=3.0, seed=13))
    run(rec, tmp_path / "c.jsonl")
    run(rec, tmp_path / "b.jsonl", correction=False)
    report = evaluate(rec, tmp_path / "c.jsonl", tmp_path / "b.jsonl")
    assert report["tracker"]["pascal"] >= 0.95 * report["baseline_tracker"]["pascal"]


def budgeted_results(recording: Path, segment_on):
    """The engine over a recording as the live service drives it when the frame budget sheds the
    background: frame k gets ``WorkPlan(segment=segment_on(k))``.  Yields each frame's result."""
    from onboard.adapters.recording import iter_frames, load_recording
    from onboard.core.engine import Engine, WorkPlan
    from onboard.core.types import Frame
    from onboard.replay import merged_events

    rec = load_recording(recording)
    engine = Engine(rec.camera, EngineConfig())
    for ev in merged_events(rec.telemetry.events, iter_frames(rec),
                            lookahead_us=EngineConfig().sync.lookahead_us):
        if isinstance(ev, Frame):
            yield engine.process_frame(ev, WorkPlan(segment=segment_on(ev.index)))
        else:
            engine.feed(ev)


def test_thinned_background_keeps_its_model(hover_yaw):
    """The budget's every-other-frame mode: the model is warped across the skipped frame."""
    from onboard.segmentation_eval import load_labels
    from onboard.core.similarity import segmentation_scores

    labels = load_labels(hover_yaw)
    f1 = []
    for r in budgeted_results(hover_yaw, lambda k: k % 2 == 0):
        if r.frame % 2 == 1:
            assert r.mask is None and "background skipped (budget)" in r.status
        elif r.frame >= 30:
            f1.append(segmentation_scores(r.mask, labels[r.frame])[2])
    assert len(f1) >= 10 and float(np.median(f1)) >= 0.5


def test_a_frame_after_skipped_background_keeps_its_own_ego_motion(tmp_path):
    """After the budget skipped the background for a while, the refinement registers the model's
    old frame, which corrects the telemetry composed over the skipped frames; the frame's own
    motion must not inherit that composed error (it did: ~30 px after 16 skipped frames of a 2x
    loaded hover, and the tracker lost its target in `test_live_load`).  It keeps its own
    telemetry ego-motion instead, and says so.  GPS-only telemetry (no fused position), whose drift over a
    second of skipped frames is the largest."""
    from onboard.core.geometry import apply_homography
    from onboard.segmentation_eval import load_gt_ego

    rec_dir = tmp_path / "hover"
    generate(rec_dir, SimConfig(scenario="hover", seconds=4.0, seed=5, gps_only=True))
    truth = load_gt_ego(rec_dir)
    grid = np.array([(x, y) for x in np.linspace(0, 751, 5) for y in np.linspace(0, 479, 4)])
    skipped = range(12, 28)
    errors, after = {}, None
    for r in budgeted_results(rec_dir, lambda k: k not in skipped):
        if r.prev_from_cur is not None and r.frame in truth:
            h = np.array(r.prev_from_cur).reshape(3, 3)
            d = apply_homography(h, grid) - apply_homography(truth[r.frame], grid)
            errors[r.frame] = float(np.median(np.hypot(d[:, 0], d[:, 1])))
        if r.frame == skipped[-1] + 1:
            after = r
    telemetry_only = [errors[k] for k in skipped if k in errors]
    assert after is not None and "ego-motion from telemetry (background model 17 frames back)" in after.status
    print(f"\nafter the gap {errors[after.frame]:.2f} px; skipped frames (telemetry only) median "
          f"{np.median(telemetry_only):.2f}, max {max(telemetry_only):.2f} px")
    # measured: 2.4 px against a 3.2 px median (10.4 px max) over the skipped frames; 16.4 px when
    # the frame took all of the refinement's correction of the composed telemetry
    assert errors[after.frame] <= 2 * np.median(telemetry_only)


def test_attitude_fit_beats_slerp_beats_latest_sample(hover_yaw, tmp_path):
    """Which attitude at the capture time (issue 2): the thesis's latest sample, slerp between the
    two around it, or the local fit over the samples around it (the default)."""
    from onboard.core.sync import SyncConfig

    median = {}
    for mode in ("latest", "slerp", "fit"):
        run(hover_yaw, tmp_path / f"{mode}.jsonl", segment=False, sync=SyncConfig(attitude=mode))
        median[mode] = evaluate(hover_yaw, tmp_path / f"{mode}.jsonl")["ego_px"]["median"]
    assert median["fit"] < median["slerp"] < median["latest"], median


def test_eval_scores_a_run_that_dropped_frames_over_the_frames_it_skipped(hover_yaw, tmp_path):
    # A live run drops a frame now and then (late, a camera stall): its next result's
    # prev_from_cur goes back to the last frame it processed.  Scored against gt/ego of one
    # frame, those frames came out tens of pixels off; `onboard eval` composes the truth over
    # the skipped frames, as the demo does.
    from onboard.adapters.recording import iter_frames, load_recording
    from onboard.core.engine import Engine
    from onboard.evaluate import ego_errors_px, load_ground_truth
    from onboard.replay import merged_events, read_results

    rec = load_recording(hover_yaw)
    reports = {}
    for name, keep in (("all", lambda k: True), ("dropped", lambda k: k % 5 != 3)):
        engine = Engine(rec.camera, EngineConfig(segment=False))  # telemetry-only ego-motion
        kept = (f for f in iter_frames(rec) if keep(f.index))
        results = [r for ev in merged_events(rec.telemetry.events, kept,
                                             lookahead_us=EngineConfig().sync.lookahead_us)
                   for r in engine.feed(ev)]
        write_results(tmp_path / f"{name}.jsonl", results)
        reports[name] = evaluate(hover_yaw, tmp_path / f"{name}.jsonl")
        assert reports[name]["ego_px"]["frames"] == len(results) - 1
    assert reports["dropped"]["frames"] < 0.85 * reports["all"]["frames"]
    # over two frames the telemetry's error is about what it is over one (2-3 px here)
    assert reports["dropped"]["ego_px"]["median"] < 1.3 * reports["all"]["ego_px"]["median"]
    assert reports["dropped"]["ego_px"]["p95"] < 1.5 * reports["all"]["ego_px"]["p95"]
    # the one-frame truth, as eval had it: the frames after a drop are far off
    one_frame = ego_errors_px(read_results(tmp_path / "dropped.jsonl"), load_ground_truth(hover_yaw),
                              rec.camera)
    assert max(one_frame) > 5 * reports["dropped"]["ego_px"]["p95"]


# --- Known answers of `onboard eval`'s tracker (Table 4.2) and window (Table 4.1) figures, on
# hand-made results whose scores are worked out by hand in the comments.

def _gt(boxes: dict, n: int):
    from onboard.core.types import Box
    from onboard.evaluate import GroundTruth

    return GroundTruth({k: Box(*b) for k, b in boxes.items()}, {}, n)


def _row(k, track=None, *, window=(0.0, 0.0, 1.0, 1.0), score=0.9, status="ok", ego=None):
    # a tracker step that finds a box reports the window it searched and its score
    return {"frame": k, "track": None if track is None else list(track),
            "window": None if window is None else list(window), "score": score,
            "status": status, "prev_from_cur": ego}


def _selected(k, box):
    # the engine's result for the frame a target was started on: the operator's box, score 1.0,
    # no window (Engine.process_frame)
    return _row(k, box, window=None, score=1.0)


def test_tracker_counts_a_track_while_the_target_is_out_of_view_as_overlap_0():
    # eq. 2.1: a track with no target in view has TP = 0, so O = 0, and it is one of the K frames
    # of eq. 2.2; a frame with neither a track nor a target is not.
    from onboard.evaluate import tracker_figures

    b = (10.0, 10.0, 10.0, 10.0)
    gt = _gt({0: b, 1: b, 2: b, 6: b}, 7)  # out of view on frames 3, 4, 5
    results = [_selected(0, b), _row(1, b), _row(2, b), _row(3, (40, 40, 10, 10)),
               _row(4, (40, 40, 10, 10)), _row(5, None), _row(6, b)]
    t = tracker_figures(results, gt)
    # K = frames 1, 2, 3, 4, 6 with O = 1, 1, 0, 0, 1 (frame 0 is the selection)
    assert t["frames"] == 5 and t["false_tracks"] == 2, t
    assert t["overlap"] == pytest.approx(0.6) and t["pascal"] == pytest.approx(0.6), t


def test_tracker_clips_the_track_box_to_the_image_as_the_truth_is():
    # 100x80 image, extent [-0.5, 99.5] x [-0.5, 79.5]: the simulator's truth boxes are clipped
    # to it; an unclipped track box of the same target overlaps them by less than 1.
    from onboard.evaluate import tracker_figures

    gt = _gt({0: (40, 40, 10, 10), 1: (95, 10, 4.5, 10), 2: (-0.5, 20, 6.5, 10),
              3: (40, 75, 10, 4.5)}, 4)
    results = [_selected(0, (40, 40, 10, 10)),
               _row(1, (95, 10, 10, 10)),    # unclipped O = 45/100 = 0.45
               _row(2, (-4, 20, 10, 10)),    # unclipped O = 65/100 = 0.65
               _row(3, (40, 75, 10, 8))]     # unclipped O = 45/80 = 0.5625
    t = tracker_figures(results, gt, (100, 80))
    assert t["frames"] == 3 and t["overlap"] == pytest.approx(1.0) and t["pascal"] == 1.0, t
    unclipped = tracker_figures(results, gt)
    assert unclipped["overlap"] == pytest.approx((0.45 + 0.65 + 0.5625) / 3)
    assert unclipped["pascal"] == pytest.approx(2 / 3)


def test_tracker_leaves_the_selection_frame_out_and_scores_from_it_on():
    # frames 0, 1 before the selection at 2 are not scored; 2 reports the operator's own box
    # (a free O = 1) and is not scored; the track is lost on 3 (O = 0), found on 4 (O = 1) and
    # on 5 at (15, 10, 10, 10) against (10, 10, 10, 10): O = 50 / 150 = 1/3.
    from onboard.evaluate import add_baseline_tracker, tracker_figures

    b = (10.0, 10.0, 10.0, 10.0)
    gt = _gt({k: b for k in range(6)}, 6)
    corrected = [_row(0, window=None, score=None), _row(1, window=None, score=None),
                 _selected(2, b), _row(3, None, status="tracker: lost: no candidate fits"),
                 _row(4, b), _row(5, (15, 10, 10, 10))]
    t = tracker_figures(corrected, gt)
    assert t["selection_frame"] == 2 and t["frames"] == 3, t
    assert t["overlap"] == pytest.approx(4 / 9) and t["pascal"] == pytest.approx(1 / 3), t
    # the Δ-factor: ours 1/3 over a baseline that keeps the target on frames 3 and 4: 2/3 once
    # its own selection frame is out, 0.5; with the selection frames scored it was (2/4) / (3/4)
    baseline = [_row(0, window=None, score=None), _row(1, window=None, score=None),
                _selected(2, b), _row(3, b), _row(4, b), _row(5, None)]
    report = {"tracker": t, "image_px": [100, 80]}
    add_baseline_tracker(report, baseline, gt)
    assert report["baseline_tracker"]["pascal"] == pytest.approx(2 / 3)
    assert report["delta"] == pytest.approx(0.5)
    # without the engine's mark (a hand-made file): from the first frame with a track, that
    # frame left out as the operator's box
    unmarked = [dict(r, window=None, score=None) for r in corrected]
    u = tracker_figures(unmarked, gt)
    assert u["selection_frame"] == 2 and u["frames"] == 3 and u["pascal"] == pytest.approx(1 / 3)


def test_the_selection_frame_is_the_cameras_frame_number_on_a_run_that_dropped_frames():
    # a live run's results skip its dropped frames (0, 3, 5, 7 here): relabel numbers them 0..n-1
    # to pair the truth, and the selection on camera frame 5 was reported as 2
    from onboard.evaluate import relabel, tracker_figures

    b = (10.0, 10.0, 10.0, 10.0)
    gt = _gt({k: b for k in range(8)}, 8)
    results = [_row(0, window=None, score=None), _row(3, window=None, score=None),
               _selected(5, b), _row(7, b)]
    t = tracker_figures(*relabel(results, gt))
    assert t["selection_frame"] == 5 and t["frames"] == 1 and t["pascal"] == 1.0, t


def test_window_pairs_after_a_skipped_frame_go_back_to_the_last_processed_frame():
    # the ground moves 4 px a frame to the left under a still target: truth box x = 100 - 4k;
    # prev_from_cur = T(4, 0) per frame.  Frame 2 is corrupt (skipped); frame 3's transform goes
    # back to frame 1 (T(8, 0)).  Pairs (0,1), (1,3), (3,4): the exact ego-motion carries each
    # window onto the truth's, J = C = 1.  Uncorrected, the window stays on the previous box:
    # J = 720/880, 640/960, 720/880 (C = 1 each).
    from onboard.core.types import CameraModel
    from onboard.evaluate import relabel, window_figures

    def t(dx):
        return [1.0, 0, dx, 0, 1.0, 0, 0, 0, 1.0]

    camera = CameraModel(320, 240, 300.0, 300.0, 159.5, 119.5)
    gt = _gt({k: (100.0 - 4 * k, 100.0, 20.0, 10.0) for k in range(5)}, 5)
    results = [_row(0), _row(1, ego=t(4)), _row(2, status="corrupt frame: truncated"),
               _row(3, ego=t(8)), _row(4, ego=t(4))]
    w = window_figures(*relabel(results, gt), camera)
    assert w["frames"] == 3, w
    assert w["J"] == pytest.approx(1.0) and w["C"] == pytest.approx(1.0), w
    assert w["J_uncorrected"] == pytest.approx((720 / 880 * 2 + 640 / 960) / 3), w
    assert w["C_uncorrected"] == pytest.approx(1.0), w
    # Tables 4.1-4.2's x̄ ± σ: σ over the same pairs
    assert w["J_sd"] == pytest.approx(0.0, abs=1e-12) and w["C_uncorrected_sd"] == pytest.approx(0.0, abs=1e-12)
    assert w["J_uncorrected_sd"] == pytest.approx(float(np.std([720 / 880, 720 / 880, 640 / 960]))), w
    # a frame dropped (not in the results at all) is spanned the same way
    dropped = [r for r in results if r["frame"] != 2]
    assert window_figures(*relabel(dropped, gt), camera) == w
