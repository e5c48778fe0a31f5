"""Telemetry ego-motion against real cuav frames (../shared/data/real); skipped where that is absent."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from onboard.adapters.tlog import iter_tlog_packets, read_tlog, write_tlog
from onboard.errors import UserError
from onboard.realdata import (
    EgoParams,
    PoseSource,
    available_height_sources,
    fit_ego_params,
    frame_time_us,
    load_camera_params,
    load_dataset,
    format_report,
    format_streamed_height,
    realcheck,
    score_pair,
    streamed_height_figures,
    usable_pairs,
)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
REAL = SHARED / "data" / "real"


def _need(name: str) -> Path:
    path = REAL / name
    if not (path / "flight.tlog").is_file():
        pytest.skip(f"real data {path} is absent (it lives in ../shared next to the project)")
    return path


def test_frame_time_from_cuav_name():
    # 2018-08-05 01:00:44.80 UTC
    assert frame_time_us("2018080501004480Z.jpg") == 1533430844_800_000
    assert frame_time_us("raw2016111223465120Z.png") - frame_time_us("exif2016111223464876Z.png") \
        == 2_440_000
    with pytest.raises(UserError, match="time stamp"):
        frame_time_us("frame_0001.png")


def test_camera_params_errors_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_camera_params(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"K": [1, 2]}')
    with pytest.raises(UserError, match="not a cuav params file"):
        load_camera_params(bad)


@pytest.mark.parametrize("name", ["2018132401182626Z.jpg",   # month 13
                                  "2018023001000000Z.jpg",   # 30 February
                                  "2018080524000000Z.png"])  # hour 24
def test_a_frame_name_with_an_impossible_date_is_a_user_error(name):
    # it was strptime's ValueError ("unconverted data remains: 826") as a traceback
    with pytest.raises(UserError, match=f"^frame name '{name}': {name[:14]} is not a date and time"):
        frame_time_us(name)


_PARAMS = {"xresolution": 1640, "yresolution": 1232, "lens": 3.0, "version": 0, "sensorwidth": 3.68,
           "K": [[1329.49, 0.0, 809.95], [0.0, 1329.34, 618.55], [0.0, 0.0, 1.0]],
           "D": [[0.166, -0.223, -0.0038, 0.0024, -0.608]]}


@pytest.mark.parametrize("change, why", [
    # each came out of OpenCV or CameraModel as a traceback
    ({"K": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]},
     r"K must be \[\[fx, s, cx\], \[0, fy, cy\], \[0, 0, 1\]\] with fx, fy > 0"),
    ({"K": [[1329.49, 0, 809.95], [1329.34, 0, 618.55], [0, 0, 1]]}, "K must be"),  # singular, fy = 0
    ({"K": [[400, 0, 800], [1, 400, 600], [0, 0, 2]]}, "K must be"),
    ({"K": [[float("nan")] * 3] * 3}, "K must be finite numbers"),
    ({"D": [[0.1]]}, "D must hold 4, 5, 8, 12 or 14 distortion coefficients \\(or none\\), got 1"),
    ({"D": [0.1, float("inf"), 0, 0]}, "D must be finite numbers"),
    ({"xresolution": float("inf")}, "cannot convert float infinity to integer"),
])
def test_camera_params_that_cannot_undistort_are_user_errors(tmp_path, change, why):
    import json

    path = tmp_path / "params.json"
    path.write_text(json.dumps(dict(_PARAMS, **change)))  # NaN/Infinity: json reads them back
    with pytest.raises(UserError, match=f"^camera parameters {path} are not a cuav params file: .*{why}"):
        load_camera_params(path)
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_PARAMS))
    k, d, w, h = load_camera_params(good)
    assert (w, h, d.size) == (1640, 1232, 5) and k[2].tolist() == [0, 0, 1]
    good.write_text(json.dumps(dict(_PARAMS, D=[])))  # no distortion: OpenCV takes an empty D
    assert load_camera_params(good)[1].size == 0


def test_realcheck_no_method2_on_a_frames_only_set_has_nothing_to_check(tmp_path, capsys):
    # without flight.tlog Method 2 is all there is to run: --no-method2 was ignored (rc 0)
    import shutil

    from onboard.cli import main

    path = REAL / "cuav-2018-08-24"
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (it lives in ../shared next to the project)")
    (tmp_path / "camera-params").mkdir()
    for p in (REAL / "camera-params").iterdir():
        shutil.copy(p, tmp_path / "camera-params")
    root = tmp_path / "set"
    root.mkdir()
    for p in sorted(path.glob("*Z.jpg"))[:3]:
        shutil.copy(p, root)
    assert main(["realcheck", str(root), "--no-method2"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err == (f"onboard: error: {root} has no flight.tlog, so Method 2 is all "
                                 f"realcheck can run on it, and --no-method2 turns that off: nothing "
                                 f"to check\n")


@pytest.fixture(scope="module")
def pi_2018():
    ds = load_dataset(_need("cuav-2018-08-05"), scale=0.25)
    poses = PoseSource(ds.events)
    params, fit_val = fit_ego_params(ds, poses, height_source="relative")
    return ds, poses, params, fit_val


def test_2018_attitude_ego_beats_identity(pi_2018):
    ds, poses, params, _ = pi_2018
    assert len(ds.images) == 18 and ds.camera.width_px == 410
    # Estimated from the images: a few tenths of a second, and image-up along the airframe's nose.
    assert -0.6 <= params.offset_s <= -0.1, params
    assert min(params.mount_yaw_deg, 360.0 - params.mount_yaw_deg) <= 10.0, params
    scores = [score_pair(ds, poses, k, params) for k in usable_pairs(ds)]
    assert len(scores) == 17
    identity = np.array([s.identity for s in scores])
    attitude = np.array([s.attitude for s in scores])
    assert np.all(np.isfinite(attitude))
    # Measured 0.336 vs 0.248 and 13/17 pairs at scale 0.25.
    assert attitude.mean() > identity.mean() + 0.05
    assert int(np.sum(attitude > identity)) >= 11


def test_2018_attitude_beats_similarity_mode(pi_2018):
    # The QuadPlane banks: the source's roll/pitch-blind similarity barely beats identity here.
    ds, poses, params, _ = pi_2018
    scores = [score_pair(ds, poses, k, params) for k in usable_pairs(ds)]
    assert np.mean([s.attitude for s in scores]) > np.mean([s.similarity for s in scores]) + 0.04


def test_2018_holdout_first_half_fit_scores_second_half(pi_2018):
    ds, poses, _, _ = pi_2018
    pairs = usable_pairs(ds)
    fit_on, test_on = pairs[: len(pairs) // 2], pairs[len(pairs) // 2 :]
    params, _ = fit_ego_params(ds, poses, fit_on, height_source="relative",
                               offsets_s=tuple(np.round(np.arange(-1.0, 1.0001, 0.1), 3)))
    scores = [score_pair(ds, poses, k, params, modes=("identity", "attitude")) for k in test_on]
    assert np.mean([s.attitude for s in scores]) > np.mean([s.identity for s in scores]) + 0.02


def test_2018_log_has_no_rangefinder_and_starts_airborne(pi_2018):
    ds, poses, params, fit_val = pi_2018
    assert available_height_sources(ds.events) == ("relative", "altitude")
    # VFR_HUD altitude minus the first one (the log starts in the air, no HOME_POSITION) is useless.
    alt = EgoParams(params.offset_s, params.mount_yaw_deg, "altitude")
    pose, _ = poses.pose(ds.t_us[0], alt.offset_s, "altitude")
    rel, _ = poses.pose(ds.t_us[0], params.offset_s, "relative")
    assert pose is not None and rel is not None
    assert pose.height_m < 20.0 < 70.0 < rel.height_m


def test_2016_climb_out_attitude_ego_beats_identity():
    ds = load_dataset(_need("cuav-2016-11-12"), scale=0.25)
    # The sync's boot->companion mapping lands ~3.5 s before receipt in this log (its recv-boot
    # differences span 461 s), so the telemetry is taken on receive times here.
    poses = PoseSource(ds.events, clock="recv")
    pairs = usable_pairs(ds)
    assert pairs == [2, 3, 4]  # frames 0 and 1 are 2.44 s apart: no overlap at climb-out speed
    params, _ = fit_ego_params(ds, poses, height_source="relative")
    # The fit searches ±1.5 s.  It lands at -0.40 s (cuav-2018-08-05: -0.32 s); at +0.02 s before
    # the smoother's transitions were shifted (2026-12-23), which this set's 3 pairs cannot decide.
    assert abs(params.offset_s) <= 0.5 and min(params.mount_yaw_deg, 360 - params.mount_yaw_deg) <= 10
    scores = [score_pair(ds, poses, k, params) for k in pairs]
    identity = np.array([s.identity for s in scores])
    attitude = np.array([s.attitude for s in scores])
    assert all(math.isfinite(a) for a in attitude)
    assert attitude.mean() > identity.mean() + 0.05
    assert int(np.sum(attitude > identity)) >= 2


def test_realcheck_of_a_frames_only_set_reports_method_2():
    # cuav-2018-08-24 has no flight.tlog: nothing to check the telemetry against, but the DFT
    # refinement (from the identity) and the background model run, and the report gives them
    import json
    import subprocess
    import sys

    path = REAL / "cuav-2018-08-24"
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (it lives in ../shared next to the project)")
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "realcheck", str(path), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    m2 = doc["method2"]
    assert doc["telemetry"] is None and m2["ego"] == "identity"
    assert m2["pairs"] >= 80 and sum(m2["refinement"].values()) == m2["pairs"]
    assert m2["refinement"].get("refined", 0) >= 0.8 * m2["pairs"]
    assert m2["mssim_after"] >= m2["mssim_before"]
    assert 0.0 <= m2["foreground_fraction"] <= 1.0


def test_height_filter_on_the_real_log_steadies_the_frame_to_frame_ratio():
    """cuav-2018-08-05 climbs and sinks ±4 m around 80 m at up to 2 m/s, relative altitude at
    3.6 Hz: at 8 frames/s the latest sample held is up to 280 ms stale.  Against the whole log
    interpolated (what a post-flight look-up has), the filter's h_cur/h_prev — the ego-motion's
    scale — errs far less."""
    h = streamed_height_figures(read_tlog(_need("cuav-2018-08-05") / "flight.tlog").events)
    assert h["ratio_rms_latest"] > 0.004  # 0.60 %
    assert h["ratio_rms_kalman"] < 0.35 * h["ratio_rms_latest"]  # 0.14 %: 0.23x
    assert h["climb_rejected"] < 0.05 * h["relative_fixes"]  # 10 of 676: the log's vz is sound


def test_a_real_log_with_its_climb_rate_sign_flipped_is_caught():
    """cuav-2016-11-12's autopilot reports vz positive while climbing (NED says down): the check
    sets it aside, and the heights alone still halve the held sample's error (0.89 % against
    1.82 % RMS over its climb-out at 1.7 Hz)."""
    h = streamed_height_figures(read_tlog(_need("cuav-2016-11-12") / "flight.tlog").events)
    assert h["climb_rejected"] > 100  # 147 of 1098 fixes: all but a few of those in the air
    assert h["ratio_rms_kalman"] < 0.6 * h["ratio_rms_latest"]


def test_realcheck_without_relative_altitude_says_so_for_the_live_height():
    assert streamed_height_figures([]) is None
    assert "no relative altitude" in format_streamed_height(None)


# --------------------------------------------------------------------------------------------
# telemetry that cannot be fitted: refused or warned, never reported as figures


def _frames_with_tlog(tmp_path: Path, name: str, tlog: bytes) -> tuple[Path, Path]:
    """The frames of a real set (linked) with another flight.tlog; and the set's camera params."""
    src = _need(name)
    root = tmp_path / name
    root.mkdir()
    for p in src.iterdir():
        if p.suffix.lower() in (".png", ".jpg"):
            (root / p.name).symlink_to(p)
    (root / "flight.tlog").write_bytes(tlog)
    return root, REAL / "camera-params" / "ChameleonArecort_params.json"


def _tlog_until(tmp_path: Path, name: str, end_us: int) -> bytes:
    """The set's tlog up to receive time `end_us`, as a tlog."""
    out = tmp_path / "cut.tlog"
    write_tlog(out, ((t, p) for t, p in iter_tlog_packets(_need(name) / "flight.tlog") if t <= end_us))
    return out.read_bytes()


def test_realcheck_refuses_telemetry_that_ends_before_the_frames(tmp_path):
    # The reviewer's case: the first 30 kB of cuav-2016-11-12's tlog end a minute before the first
    # frame.  Past its end every pose is the last one held, the score no longer depends on the
    # offset, and the fit used to report "offset +1.50 s" (its grid's end) and "mount yaw 260°".
    head = (_need("cuav-2016-11-12") / "flight.tlog").read_bytes()[:30_000]
    root, params = _frames_with_tlog(tmp_path, "cuav-2016-11-12", head)
    with pytest.raises(UserError) as ei:
        realcheck(root, camera_params=params, holdout=False)
    msg = str(ei.value)
    assert "\n" not in msg
    assert "the telemetry covers none of the frames (they start 61.7 s after its end)" in msg
    assert "2016-11-12 23:45:46.66–23:45:47.08 UTC (receive time)" in msg
    assert "the frames span 2016-11-12 23:46:48.76–23:46:53.37 UTC (camera time)" in msg


def test_realcheck_warns_when_the_telemetry_covers_part_of_the_frames(tmp_path):
    # cut 0.5 s after frame 4 (23:46:52.13): the last pair (to 23:46:53.37) is out of reach of a
    # ±0.2 s search, the others are fitted
    end = frame_time_us("raw2016111223465213Z.png") + 500_000
    cut = _tlog_until(tmp_path, "cuav-2016-11-12", end)
    root, params = _frames_with_tlog(tmp_path, "cuav-2016-11-12", cut)
    r = realcheck(root, camera_params=params, holdout=False, height_sources=("relative",),
                  clocks=("recv",), fit_kwargs={"offsets_s": (-0.2, 0.0, 0.2), "mounts_deg": (0.0,),
                                                "rounds": 1})
    assert r.coverage["fraction"] == pytest.approx(0.755, abs=0.01)
    assert r.coverage["reachable_pairs"] == [2, 3]
    assert r.warnings == ("the telemetry covers only 76 % of the frames' 4.6 s: outside it the poses "
                          "are held stale and those pairs' scores mean little (pairs 3-4 beyond it "
                          "at any offset searched)",)
    assert "\n  WARNING: the telemetry covers only 76 %" in format_report(r)


def test_realcheck_warns_when_its_tlog_is_damaged(tmp_path):
    """A damaged flight.tlog (bad CRCs, bytes that frame as no record) changed realcheck's fit and
    scores without a word: the framer counted it all and nothing said it."""
    import random

    log = bytearray((_need("cuav-2016-11-12") / "flight.tlog").read_bytes())
    rnd = random.Random(5)
    for _ in range(400):
        k = rnd.randrange(len(log))
        log[k] ^= 0xFF
    root, params = _frames_with_tlog(tmp_path, "cuav-2016-11-12", bytes(log))
    r = realcheck(root, camera_params=params, holdout=False, height_sources=("relative",),
                  clocks=("recv",), fit_kwargs={"offsets_s": (-0.2, 0.0, 0.2), "mounts_deg": (0.0,),
                                                "rounds": 1})
    [damage] = [w for w in r.warnings if w.startswith("flight.tlog is damaged: ")]
    assert "records with a bad CRC" in damage and "the telemetry in them is missing" in damage
    assert "\n  WARNING: flight.tlog is damaged: " in format_report(r)


def test_realcheck_warns_when_the_offset_lands_at_an_end_of_its_search(tmp_path):
    # cuav-2016-11-12's offset is about -0.4 s (range/recv: -0.02 s): searched over +0.5..+0.7 s
    # only, the fit ends at or past the grid's end, which the report must not pass off as a fit
    root = _need("cuav-2016-11-12")
    r = realcheck(root, holdout=False, height_sources=("relative",), clocks=("recv",),
                  fit_kwargs={"offsets_s": (0.5, 0.6, 0.7), "mounts_deg": (0.0,), "rounds": 1})
    assert r.params.offset_s >= 0.7 and r.coverage["fraction"] == 1.0
    assert [w for w in r.warnings if "is at an end of its search (+0.50..+0.70 s)" in w], r.warnings
    text = format_report(r)
    assert "  WARNING: offset " in text and "a fit at the bound is no fit" in text
    assert "telemetry covers 100 % of the frames' 4.6 s" in text
    # and no "(see hold-out)" pointing at a hold-out that is not there
    assert "  note: offset and mount are estimated from these same images (no hold-out: 3 pairs, it needs 4)" in text


def test_a_file_given_as_the_dataset_is_named_as_not_a_folder(tmp_path):
    # it said "dataset folder not found" for a file that is there
    f = tmp_path / "flight.tlog"
    f.write_bytes(b"")
    with pytest.raises(UserError, match=f"^{f} is not a folder \\(a dataset is a folder of frames and its tlog\\)$"):
        load_dataset(f)


@pytest.mark.parametrize("blob, why", [
    (b"", "no MAVLink messages could be read: the file is empty (0 bytes)"),
    (np.random.default_rng(3).bytes(200_000),
     "no MAVLink messages could be read from its 200000 bytes (0 records, "),
])
def test_realcheck_of_an_unreadable_tlog_says_so_before_the_height_sources(tmp_path, blob, why):
    root, params = _frames_with_tlog(tmp_path, "cuav-2016-11-12", blob)
    with pytest.raises(UserError) as ei:
        realcheck(root, camera_params=params, holdout=False)
    assert str(ei.value).startswith(f"{root / 'flight.tlog'}: {why}")
    assert "height sources" not in str(ei.value)
