"""Method 2 figures on short generated flights (thesis Sec. 4.4.3): masks F1 and registration MSSIM."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from onboard.core.engine import EngineConfig
from onboard.errors import UserError
from onboard.replay import ReplayOptions, replay_recording, write_mask, write_results
from onboard.segmentation_eval import registration_figures, segmentation_figures
from onboard.sim import SimConfig, generate


@pytest.fixture(scope="module")
def hover(tmp_path_factory) -> Path:
    rec = tmp_path_factory.mktemp("hover") / "rec"
    generate(rec, SimConfig(scenario="hover", rig="512x512", seconds=3.0, seed=3))
    return rec


def test_segmentation_figures_of_replayed_masks(hover, tmp_path):
    masks = tmp_path / "masks"
    masks.mkdir()
    replay_recording(hover, ReplayOptions(engine=EngineConfig()),
                     on_result=lambda r: write_mask(masks, r))
    figs = segmentation_figures(hover, masks, warmup=10)
    assert figs["frames"] >= 12 and figs["missing_masks"] == 0
    assert figs["f1"] >= 0.6, figs
    assert figs["precision"] >= 0.5 and figs["recall"] >= 0.5, figs


def test_segmentation_figures_bad_inputs(hover, tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        segmentation_figures(hover, tmp_path / "nope")
    with pytest.raises(UserError, match="masks"):
        segmentation_figures(tmp_path, tmp_path)


def test_registration_figures_rank_the_methods(hover):
    figs = registration_figures(hover, pairs=4)
    m = figs["mean_mssim"]
    assert figs["pairs"] == 4
    assert m["truth"] > 0.9, m
    assert m["tel+dft_gradient"] >= m["telemetry"] - 0.01, m
    assert m["tel+dft_gradient"] > m["identity"] - 0.05, m


def test_registration_figures_hold_two_frames_not_the_flight(hover, tmp_path):
    # every decoded frame was held (~1.1 MB a frame at 752x480) to score the few pairs `pairs`
    # kept: the 3 s flight's 45 frames of 512x512 peaked 12 MB above a 1 s flight's 15 (OpenCV
    # allocates the frames: tracemalloc does not see them, the process's peak RSS does)
    import subprocess
    import sys

    short = tmp_path / "short"
    generate(short, SimConfig(scenario="hover", rig="512x512", seconds=1.0, seed=3))
    script = ("import resource, sys\n"
              "from onboard.segmentation_eval import registration_figures\n"
              "assert registration_figures(sys.argv[1], pairs=2)['pairs'] == 2\n"
              "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n")
    peaks_kb = []
    for rec in (short, hover):
        done = subprocess.run([sys.executable, "-c", script, str(rec)], capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr
        peaks_kb.append(int(done.stdout.split()[-1]))
    assert peaks_kb[1] - peaks_kb[0] < 6_000, peaks_kb


def test_registration_figures_score_a_refining_replay_as_its_own_row(hover, tmp_path):
    # a refining replay reports the refined transform: it is the "results" row, and the
    # "telemetry" row stays the telemetry alone (not the replay's refined transform)
    results = tmp_path / "results.jsonl"
    write_results(results, replay_recording(hover, ReplayOptions(engine=EngineConfig())))
    plain = registration_figures(hover, pairs=4)["mean_mssim"]
    figs = registration_figures(hover, results, pairs=4)
    m = figs["mean_mssim"]
    assert m["telemetry"] == plain["telemetry"] and "results" not in plain
    # the same refinement as the engine ran, but for the tiles the engine slides off the previous
    # frame's objects (1.5e-6 on these four pairs) and the transform rounded for JSON; the
    # telemetry alone is 0.067 below
    assert m["results"] == pytest.approx(m["tel+dft_gradient"], abs=1e-5)
    assert m["results"] > m["telemetry"] + 0.03
    assert figs["failures"]["results"] == 0


# ---------------------------------------------------------------- issue 3 figure checks (../shared)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
IMAGERY = SHARED / "data" / "imagery"
REAL = SHARED / "data" / "real"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found (../shared/data absent): real imagery/frames needed")
    return path


def test_poor_texture_telemetry_dft_beats_features(tmp_path):
    from onboard.segmentation_eval import texture_figures

    # Caliterra (construction site, weak texture).  Seneca at its full 2.5 cm/px is textured enough
    # for SIFT (measured 0.974 vs telemetry+DFT 0.960): not asserted here, reported in the issue.
    figs = texture_figures(_need(IMAGERY / "odm-caliterra-IMG_9354.jpg"), tmp_path, seconds=5.0, pairs=10)
    # a failed feature registration (no homography) counts as no alignment at all (the identity)
    m = figs["mean_mssim_failures_as_identity"]
    assert m["tel+dft_gradient"] > m["telemetry"], m
    for feat in ("orb", "sift"):
        assert m["tel+dft_gradient"] > m[feat], (m, figs["failures"])


def test_rich_texture_telemetry_dft_close_to_best(tmp_path):
    from onboard.segmentation_eval import texture_figures

    figs = texture_figures(_need(IMAGERY / "odm-aukerman-mosaic.png"), tmp_path, seconds=3.0, pairs=5)
    m = figs["mean_mssim"]
    best = max(v for k, v in m.items() if v is not None and k not in ("truth", "identity"))
    assert m["tel+dft_gradient"] >= best - 0.02, m


def test_real_frames_without_telemetry_run(tmp_path):
    from onboard.segmentation_eval import real_figures

    figs = real_figures(_need(REAL / "cuav-2018-08-24"), max_frames=12)
    assert figs["ego"] == "identity" and figs["pairs"] >= 8
    assert figs["mssim_after"] >= figs["mssim_before"] - 0.01, figs
    assert 0.0 <= figs["foreground_fraction"] <= 1.0


def test_real_frames_with_telemetry_learn_for_the_time_between_them():
    # cuav-2018-08-05: 18 real nadir frames 0.7–1 s apart, with no ground truth for what moves;
    # what the model flags there is likely parallax and JPEG residue.  It learns for the time
    # between the frames (α = elapsed/τ ≈ 0.5), as the engine would: measured 0.069 of the
    # pixels (0.067 before the weights were resampled nearest); at α per frame of the reference
    # 15 fps (0.037) it kept 0.27 of them flagged.
    from onboard.segmentation_eval import real_figures

    figs = real_figures(_need(REAL / "cuav-2018-08-05"))
    assert figs["ego"] == "telemetry (attitude)" and figs["pairs"] == 17
    assert figs["mssim_after"] > figs["mssim_before"] + 0.1, figs
    assert figs["foreground_frames"] == 15 and figs["foreground_fraction"] < 0.15, figs


def test_transit_f1_after_warmup(tmp_path):
    # the `onboard bench` transit (512x512 at 8 fps, seed 8): the hardest of the 16 transit
    # flights measured (walkers dressed like the ground, others entering through the exposed
    # strip); 0.87 measured, 0.67 before the model's fast start and learning time (`BackgroundConfig`)
    rec = tmp_path / "transit"
    generate(rec, SimConfig(scenario="transit", rig="512x512", seconds=6.0, seed=8))
    masks = tmp_path / "masks"
    masks.mkdir()
    replay_recording(rec, ReplayOptions(engine=EngineConfig()), on_result=lambda r: write_mask(masks, r))
    figs = segmentation_figures(rec, masks, warmup=30)
    assert figs["frames"] >= 15 and figs["missing_masks"] == 0
    assert figs["f1"] >= 0.8, figs


def test_walkers_seen_from_40_m_are_not_dropped_as_specks(tmp_path):
    # 20 px per walker at 40 m on the 512² rig: a fixed 30-px speck floor dropped all of them
    # (F1 0 on this flight); the floor in square metres of ground keeps them (0.95 measured,
    # precision 1.00, since the renderer low-passes the texture it minifies: 0.83 before; 0.95
    # with the model's fast start and learning time)
    rec = tmp_path / "high"
    generate(rec, SimConfig(scenario="transit", rig="512x512", seconds=6.0, seed=3, height_m=40.0))
    masks = tmp_path / "masks"
    masks.mkdir()
    replay_recording(rec, ReplayOptions(engine=EngineConfig()), on_result=lambda r: write_mask(masks, r))
    figs = segmentation_figures(rec, masks, warmup=30)
    assert figs["frames"] >= 15 and figs["missing_masks"] == 0
    assert figs["f1"] >= 0.7 and figs["recall"] >= 0.8, figs
    # and the ground does not twinkle into false alarms (0.78 with a point-sampled texture)
    assert figs["precision"] >= 0.9, figs


def test_poor_texture_segmentation_beats_the_classical_workflow(tmp_path):
    from onboard.segmentation_eval import texture_figures

    figs = texture_figures(_need(IMAGERY / "odm-seneca-IMG_0474.jpg"), tmp_path, seconds=6.0,
                           pairs=2, segmentation=True)
    seg = figs["segmentation"]
    # pooled over pixels (CDnet's overall F1), measured 0.978 against 0.574 (0.03 when the
    # classical workflow's re-anchor frames were scored as MOG2's start flags them: everything)
    assert seg["f1_pooled"] >= 0.6 and seg["f1_pooled"] >= 1.5 * seg["classical_f1_pooled"], seg
    # per-frame mean: it also counts the frames with nobody in view, which an empty mask gets
    # right, so the classical workflow scores higher there (measured 0.978 against 0.705)
    assert seg["f1"] >= 0.6 and seg["f1"] > seg["classical_f1"], seg


def test_poor_texture_from_30_m_is_1_5_times_the_classical_f1(tmp_path):
    # From 30 m the 2.5 cm/px photo is minified 2.2x (the render low-passes it): the classical
    # workflow's MOG2 on ORB-stabilised frames misses more there, ours 0.94 against 0.42
    # (per frame; pooled 0.94 against 0.18; 0.80 and 0.81 before the model's fast start and
    # learning time), which the 12 m flight above cannot show (0.71 per frame)
    from onboard.baselines import measure_segmentation

    rec = tmp_path / "seneca30"
    generate(rec, SimConfig(scenario="transit", rig="512x512", seconds=6.0, seed=1, height_m=30.0,
                            imagery=_need(IMAGERY / "odm-seneca-IMG_0474.jpg"),
                            texture_m_per_px=0.025))
    seg = measure_segmentation(rec)
    assert seg["f1"] >= 0.6 and seg["f1"] >= 1.5 * seg["classical_f1"], seg
    assert seg["f1_pooled"] >= 1.5 * seg["classical_f1_pooled"], seg


def test_eval_verb_prints_the_registration_table(hover, tmp_path):
    import subprocess
    import sys

    results = tmp_path / "r.jsonl"
    run = [sys.executable, "-m", "onboard.cli"]
    assert subprocess.run(run + ["replay", str(hover), "--out", str(results)],
                          capture_output=True, timeout=300).returncode == 0
    out = subprocess.run(run + ["eval", str(hover), str(results), "--registration"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = {line.split()[0]: line.split()[1] for line in out.stdout.splitlines()[-10:]}
    assert set(rows) == {"identity", "truth", "telemetry", "tel+dft_colour", "tel+dft_gradient",
                         "orb", "orb+dft_gradient", "sift", "sift+dft_gradient", "results"}, out.stdout
    assert float(rows["tel+dft_gradient"]) > float(rows["identity"])
    # five decimals: the methods differ in the fourth on good ground; the replay refined, so its
    # transform scores as telemetry + gradient DFT, far above the telemetry alone
    assert all(len(v.split(".")[1]) == 5 for v in rows.values()), out.stdout
    assert float(rows["results"]) == pytest.approx(float(rows["tel+dft_gradient"]), abs=2e-5)
    assert float(rows["telemetry"]) < float(rows["results"])
    # a recording without ground truth (a real one) gets the same table, without its truth row;
    # it was refused for the missing gt/boxes.csv that only the tracker's figures need
    import shutil

    real = tmp_path / "real"
    shutil.copytree(hover, real, ignore=shutil.ignore_patterns("gt"))
    out = subprocess.run(run + ["eval", str(real), str(results), "--registration"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "no ground truth" in out.stdout.splitlines()[0], out.stdout
    bare = {line.split()[0]: line.split()[1] for line in out.stdout.splitlines()[-9:]}
    assert "truth" not in bare and bare["results"] == rows["results"], out.stdout
    without = subprocess.run(run + ["eval", str(real), str(results)], capture_output=True, text=True,
                             timeout=120)
    assert without.returncode == 2 and "no ground truth" in without.stderr  # nothing to score


def test_eval_json_of_a_flight_with_nobody_in_view_says_null_not_nan(tmp_path):
    # every scored frame empty in the truth and in the masks: the pooled F1 has nothing to score
    # (NaN), which `onboard eval --json` used to crash on (JSON has no NaN)
    import subprocess
    import sys

    import cv2
    import numpy as np

    rec = tmp_path / "rec"
    generate(rec, SimConfig(scenario="hover", rig="512x512", seconds=4.5, seed=3))
    with np.load(rec / "gt" / "masks.npz") as data:
        labels = np.zeros_like(data["labels"])
    np.savez_compressed(rec / "gt" / "masks.npz", labels=labels)
    masks = tmp_path / "masks"
    masks.mkdir()
    for k in range(labels.shape[0]):
        cv2.imwrite(str(masks / f"{k:06d}.png"), np.zeros(labels.shape[1:], np.uint8))
    results = tmp_path / "r.jsonl"
    run = [sys.executable, "-m", "onboard.cli"]
    done = subprocess.run(run + ["replay", str(rec), "--no-segment", "--out", str(results)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    out = subprocess.run(run + ["eval", str(rec), str(results), "--masks", str(masks), "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    seg = json.loads(out.stdout)["segmentation"]
    assert seg["frames"] > 0 and seg["f1_pooled"] is None, seg
    text = subprocess.run(run + ["eval", str(rec), str(results), "--masks", str(masks)],
                          capture_output=True, text=True, timeout=300)
    assert text.returncode == 0 and "f1_pooled —" in text.stdout, text.stdout
    # the classical workflow runs beside the masks; our pooled F1 has nothing to score, so
    # neither has the pooled ratio
    classical = json.loads(out.stdout)["classical"]
    assert classical["frames"] == seg["frames"] and classical["f1_pooled_ratio"] is None, classical
    assert "classical workflow" in text.stdout and "F1 ours / classical" in text.stdout, text.stdout


def test_eval_runs_the_classical_workflow_beside_the_masks(tmp_path):
    # `onboard eval --masks` scores the classical workflow (ORB + RANSAC, full-frame warp, MOG2)
    # on the same frames: the same masks as `onboard bench`'s baseline pass, hence the same F1
    from onboard.baselines import measure_segmentation
    from onboard.evaluate import evaluate

    rec = tmp_path / "rec"
    generate(rec, SimConfig(scenario="transit", rig="512x512", seconds=5.0, seed=2))
    masks = tmp_path / "masks"
    masks.mkdir()
    results = tmp_path / "r.jsonl"
    write_results(results, replay_recording(rec, ReplayOptions(engine=EngineConfig()),
                                            on_result=lambda r: write_mask(masks, r)))
    report = evaluate(rec, results, masks_dir=masks)
    seg, classical = report["segmentation"], report["classical"]
    bench = measure_segmentation(rec)
    assert classical["frames"] == seg["frames"] == bench["scored_frames"] > 0, classical
    assert classical["f1"] == bench["classical_f1"], (classical, bench)
    assert classical["f1_pooled"] == bench["classical_f1_pooled"], (classical, bench)
    assert classical["f1_ratio"] == pytest.approx(seg["f1"] / classical["f1"]), classical
    assert classical["ms_median"] > 0.0 and classical["engine_ms_median"] > 0.0, classical
    assert "classical" not in evaluate(rec, results, masks_dir=masks, classical=False)


def test_results_transforms_after_a_dropped_frame_are_not_scored_as_one_frame_pairs(tmp_path):
    from onboard.segmentation_eval import _results_egos

    h = [1.0, 0, 2.0, 0, 1.0, 0, 0, 0, 1.0]
    rows = [{"frame": 0, "prev_from_cur": None}, {"frame": 1, "prev_from_cur": h},
            {"frame": 3, "prev_from_cur": h}, {"frame": 4, "prev_from_cur": h}]
    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    egos = _results_egos(path)
    assert egos[0] is None and egos[3] is None  # frame 3's transform goes back to frame 1
    assert egos[1][0, 2] == 2.0 and egos[4][0, 2] == 2.0


def test_registration_truth_is_composed_over_a_skipped_frame():
    # frames cut from one texture at x offsets 0, 3, 6, 9: the true prev_from_cur of each frame
    # is T(3, 0) (gt/ego.csv).  Frame 1 was corrupt and skipped, so the sequence pairs (0, 2),
    # whose truth is T(3, 0) T(3, 0) = T(6, 0): an integer shift, warped exactly, MSSIM 1.
    import cv2
    import numpy as np

    from onboard.segmentation_eval import registration_table

    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (64, 120)), (0, 0), 1.5).astype(np.uint8)
    frames = [tex[:, o:o + 96].copy() for o in (0, 6, 9)]   # frames 0, 2, 3
    step = np.array([[1.0, 0, 3.0], [0, 1.0, 0], [0, 0, 1.0]])
    truth = {k: step for k in range(1, 4)}
    out = registration_table(frames, [None] * 3, [None] * 3, truth=truth, indices=(0, 2, 3))
    assert out["pairs"] == 2 and out["failures"]["truth"] == 0, out
    assert out["mean_mssim"]["truth"] == pytest.approx(1.0, abs=1e-9), out
    # a step missing from gt/ego.csv: no truth for the pair, counted as a failure
    out = registration_table(frames, [None] * 3, [None] * 3, truth={1: step, 3: step},
                             indices=(0, 2, 3))
    assert out["failures"]["truth"] == 1 and out["mean_mssim"]["truth"] == pytest.approx(1.0)


def test_segmentation_scores_leave_undefined_ratios_out_of_the_means(tmp_path):
    # five hand-made 8x8 frames (TP, FP, FN) -> (precision, recall, F1), NaN where undefined:
    #   0: 10 fg pixels found exactly    (10, 0, 0)  -> (1, 1, 1)
    #   1: nobody, nothing predicted     (0, 0, 0)   -> (nan, nan, nan)   (was 1, 1, 1)
    #   2: 10 fg pixels, none predicted  (0, 0, 10)  -> (nan, 0, 0)       (was 1, 0, 0)
    #   3: nobody, 5 pixels predicted    (0, 5, 0)   -> (0, nan, 0)       (was 0, 1, 0)
    #   4: 10 fg pixels, 20 predicted    (10, 10, 0) -> (1/2, 1, 2/3)
    # means: precision (1 + 0 + 1/2) / 3 = 1/2, recall (1 + 0 + 1) / 3 = 2/3, F1
    # (1 + 0 + 0 + 2/3) / 4 = 5/12; pooled (20, 15, 10): precision 4/7, recall 2/3, F1 8/13
    import cv2
    import numpy as np

    from onboard.core.similarity import pixel_counts, scores_from_counts, segmentation_scores

    labels = np.zeros((5, 8, 8), np.uint8)
    preds = np.zeros((5, 8, 8), np.uint8)
    for k in (0, 2, 4):
        labels[k].flat[:10] = 1
    preds[0].flat[:10] = 255
    preds[3].flat[30:35] = 255
    preds[4].flat[:20] = 255
    rec = tmp_path / "rec"
    (rec / "gt").mkdir(parents=True)
    np.savez_compressed(rec / "gt" / "masks.npz", labels=labels)
    masks = tmp_path / "masks"
    masks.mkdir()
    for k in range(5):
        cv2.imwrite(str(masks / f"{k:06d}.png"), preds[k])
    assert np.isnan(segmentation_scores(preds[1], labels[1])).all()
    p, r, f = scores_from_counts(pixel_counts(preds[2], labels[2]))
    assert np.isnan(p) and (r, f) == (0.0, 0.0)
    p, r, f = scores_from_counts(pixel_counts(preds[3], labels[3]))
    assert np.isnan(r) and (p, f) == (0.0, 0.0)
    figs = segmentation_figures(rec, masks, warmup=0)
    assert figs["frames"] == 5 and figs["frames_without_gt_foreground"] == 2, figs
    assert figs["precision"] == pytest.approx(1 / 2) and figs["recall"] == pytest.approx(2 / 3)
    assert figs["f1"] == pytest.approx(5 / 12), figs
    assert figs["precision_pooled"] == pytest.approx(4 / 7), figs
    assert figs["recall_pooled"] == pytest.approx(2 / 3), figs
    assert figs["f1_pooled"] == pytest.approx(8 / 13), figs
    # every frame empty in truth and prediction: nothing to average, NaN (JSON null), no warning
    empty = tmp_path / "empty"
    (empty / "gt").mkdir(parents=True)
    np.savez_compressed(empty / "gt" / "masks.npz", labels=np.zeros_like(labels))
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(5):
        cv2.imwrite(str(blank / f"{k:06d}.png"), np.zeros((8, 8), np.uint8))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        figs = segmentation_figures(empty, blank, warmup=0)
    assert figs["frames_without_gt_foreground"] == 5
    assert all(np.isnan(figs[k]) for k in ("precision", "recall", "f1", "f1_pooled")), figs


# ---------------------------------------------------------------- gt/masks.npz as a user may have it


def _labels_rec(tmp_path: Path, write) -> Path:
    """A hand-made truth folder (no frames.csv or camera.toml) whose gt/masks.npz `write` makes."""
    rec = tmp_path / "rec"
    (rec / "gt").mkdir(parents=True)
    write(rec / "gt" / "masks.npz")
    return rec


def _npz(**arrays):
    import numpy as np

    return lambda path: np.savez_compressed(path, **arrays)


def _bytes(data: bytes):
    return lambda path: path.write_bytes(data)


def _cut_npz(path: Path) -> None:
    import numpy as np

    np.savez_compressed(path, labels=np.random.default_rng(0).integers(0, 3, (5, 64, 64), np.uint8))
    path.write_bytes(path.read_bytes()[:3000])  # of 6.3 kB


def _npy_under_npz_name(path: Path) -> None:
    import numpy as np

    with open(path, "wb") as fh:  # np.save would append .npy to the name
        np.save(fh, np.zeros((5, 8, 8), np.uint8))


def _pickled_labels(path: Path) -> None:
    import numpy as np

    np.savez_compressed(path, labels=np.array([None, 1], dtype=object))


def _damaged_member(path: Path) -> None:
    import numpy as np

    np.savez_compressed(path, labels=np.random.default_rng(0).integers(0, 3, (5, 64, 64), np.uint8))
    b = bytearray(path.read_bytes())
    for at in range(200, len(b) - 200, 97):  # inside the deflated labels.npy
        b[at] ^= 0xFF
    path.write_bytes(bytes(b))


MASKS_NPZ_CASES = {
    # each was a traceback (zipfile.BadZipFile, numpy's ValueError about pickled data, TypeError on
    # `with` of an ndarray, IndexError while the shape message was built) or a silent score
    "cut": (_cut_npz, "damaged or cut"),
    "empty file": (_bytes(b""), "is empty"),
    "text": (_bytes(b"hello\n"), r"is not an \.npz .*starts with b'hello"),
    "a .npy": (_npy_under_npz_name, r"single \.npy array"),
    "pickled objects": (_pickled_labels, "holds objects"),
    "damaged inside": (_damaged_member, "damaged or cut"),
    "no labels": (_npz(other=[0, 1]), "no 'labels' array .*other"),
    "2-D labels": (_npz(labels=[[0, 1], [1, 0]]), r"frames×H×W integers.*\(2, 2\)"),
    "4-D labels": (_npz(labels=[[[[0, 1, 2]]]]), r"frames×H×W integers.*\(1, 1, 1, 3\)"),
    "float labels": (_npz(labels=[[[0.5, 0.0]]]), "frames×H×W integers.*float64"),
}


@pytest.mark.parametrize("case", MASKS_NPZ_CASES)
def test_a_masks_npz_that_is_not_labels_is_refused_naming_it(case, tmp_path):
    write, message = MASKS_NPZ_CASES[case]
    rec = _labels_rec(tmp_path, write)
    masks = tmp_path / "masks"
    masks.mkdir()
    with pytest.raises(UserError, match=message) as err:
        segmentation_figures(rec, masks, warmup=0)
    assert "masks.npz" in str(err.value)


@pytest.mark.parametrize("save", ["savez_compressed", "savez", "fortran"])
def test_the_labels_are_read_a_frame_at_a_time(save, tmp_path):
    # the whole array was inflated to score one frame at a time: frames×H×W bytes, 2.2 GB for a
    # 10-minute 752×480 flight at 10 fps
    import tracemalloc

    import numpy as np

    from onboard.segmentation_eval import open_labels

    labels = np.random.default_rng(1).integers(0, 4, (120, 240, 320), np.uint8)  # 9.2 MB
    rec = _labels_rec(tmp_path, lambda path: getattr(np, save.replace("fortran", "savez"))(
        path, labels=np.asfortranarray(labels) if save == "fortran" else labels))
    tracemalloc.start()
    try:
        with open_labels(rec) as lazy:
            assert (lazy.shape, lazy.dtype, len(lazy)) == (labels.shape, labels.dtype, 120)
            assert all(np.array_equal(lazy[k], labels[k]) for k in range(120))
            assert np.array_equal(lazy[7], labels[7]) and np.array_equal(lazy[119], labels[119])  # back, on
            peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    if save != "fortran":  # column-major frames are no run of bytes: read whole, as before
        assert peak < labels.nbytes / 4, peak
    with pytest.raises(IndexError):
        open_labels(rec)[120]


def test_a_mask_of_another_size_than_the_labels_says_both_sizes(tmp_path):
    # the 2-D labels above crashed while this message was built (labels.shape[2]); 4-D ones gave
    # "is 320x256, labels are 320x256"
    import cv2
    import numpy as np

    rec = _labels_rec(tmp_path, _npz(labels=np.zeros((2, 8, 6), np.uint8)))
    masks = tmp_path / "masks"
    masks.mkdir()
    for k in range(2):
        cv2.imwrite(str(masks / f"{k:06d}.png"), np.zeros((8, 12), np.uint8))
    with pytest.raises(UserError, match=r"000000\.png is 12x8, labels are 6x8"):
        segmentation_figures(rec, masks, warmup=0)


# ---------------------------------------------------------------- labels by frames.csv's row


def _renumber(rec: Path, out: Path, shift: int) -> Path:
    """A copy of `rec` whose frames.csv, gt/boxes.csv and gt/ego.csv number the frames from
    `shift` (the times, video and gt/masks.npz as they were)."""
    import csv
    import shutil

    shutil.copytree(rec, out)
    for name in ("frames.csv", "gt/boxes.csv", "gt/ego.csv"):
        with open(out / name, newline="") as fh:
            rows = list(csv.reader(fh))
        for row in rows[1:]:
            row[0] = str(int(row[0]) + shift)
        with open(out / name, "w", newline="") as fh:
            csv.writer(fh).writerows(rows)
    return out


@pytest.fixture(scope="module")
def short_transit(tmp_path_factory) -> Path:
    rec = tmp_path_factory.mktemp("transit") / "rec"
    generate(rec, SimConfig(scenario="transit", rig="320x256", seconds=1.0, seed=3))  # 9 frames
    return rec


def test_a_recording_numbered_from_10_scores_as_numbered_from_0(short_transit, tmp_path):
    # `replay --masks` names each mask by its frame number; labels[k] is frames.csv's k-th
    # frame.  Scored by position against masks named 0.., the flight renumbered from 10 found no
    # mask (f1 0.022 on a 4 s one where a few were 10 frames on), and the classical workflow's
    # labels[frame number] ran past the labels' end: 0 frames scored
    from onboard.baselines import classical_figures, measure_segmentation

    shifted = _renumber(short_transit, tmp_path / "from10", 10)
    figures = {}
    for name, rec in (("from0", short_transit), ("from10", shifted)):
        masks = tmp_path / f"masks_{name}"
        masks.mkdir()
        replay_recording(rec, ReplayOptions(engine=EngineConfig()),
                         on_result=lambda r: write_mask(masks, r))
        figures[name] = (segmentation_figures(rec, masks, warmup=3),
                         classical_figures(rec, warmup=3), measure_segmentation(rec, warmup=3))
    assert sorted(p.name for p in (tmp_path / "masks_from10").iterdir())[0] == "000010.png"
    (ours0, classical0, bench0), (ours10, classical10, bench10) = figures["from0"], figures["from10"]
    assert ours10["missing_masks"] == 0 and ours10["frames"] == ours0["frames"] == 6, ours10
    assert ours0["f1"] > 0.8, ours0  # 0.95 measured: a fair flight to compare on
    assert ours10["f1"] == ours0["f1"] and ours10["f1_pooled"] == ours0["f1_pooled"], ours10
    assert classical10["frames"] == classical0["frames"] == 6, classical10
    assert classical10["f1"] == classical0["f1"], (classical10, classical0)
    assert bench10["scored_frames"] == bench0["scored_frames"] == 6, bench10
    assert bench10["f1"] == bench0["f1"] == ours0["f1"], (bench10, bench0)
    assert bench10["classical_f1"] == bench0["classical_f1"], (bench10, bench0)


def test_labels_for_another_number_of_frames_than_frames_csv_are_refused(short_transit, tmp_path):
    # with fewer labels than frames it said "the recording has 10" of a recording of 36 frames
    import numpy as np

    from onboard.baselines import classical_figures, measure_segmentation

    rec = _renumber(short_transit, tmp_path / "rec", 0)
    with np.load(rec / "gt" / "masks.npz") as data:
        np.savez_compressed(rec / "gt" / "masks.npz", labels=data["labels"][:5])
    masks = tmp_path / "masks"
    masks.mkdir()
    for figures in (lambda: segmentation_figures(rec, masks, warmup=0),
                    lambda: classical_figures(rec, warmup=0),
                    lambda: measure_segmentation(rec, warmup=0)):
        with pytest.raises(UserError, match=r"masks\.npz holds labels of 5 frames, frames\.csv "
                                            r"lists 9"):
            figures()


def test_labels_of_another_size_than_the_camera_are_refused(short_transit, tmp_path):
    # the classical workflow's masks are the frame's size: pixel_counts raised ValueError on them
    import numpy as np

    from onboard.baselines import classical_figures

    rec = _renumber(short_transit, tmp_path / "rec", 0)
    with np.load(rec / "gt" / "masks.npz") as data:
        np.savez_compressed(rec / "gt" / "masks.npz", labels=data["labels"][:, :100])
    with pytest.raises(UserError, match=r"masks\.npz: its labels are 320x100, camera\.toml's "
                                        r"image is 320x256"):
        classical_figures(rec, warmup=0)
