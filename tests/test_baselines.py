"""Classical baseline: feature homography + full-frame warp + MOG2 (thesis Sec. 4.4.3)."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.baselines import ClassicalWorkflow, feature_homography, synthetic_sequence, texture
from onboard.core.similarity import segmentation_scores

WORLD = texture(700, 700, seed=11)


@pytest.mark.parametrize("method", ["orb", "sift"])
def test_feature_homography_recovers_similarity_on_rich_texture(method):
    seq = synthetic_sequence(WORLD, n_frames=2, size_px=(256, 256), velocity_px=(5.0, -3.0),
                             yaw_rate_rad=0.02, n_walkers=0, noise_std=1.0)
    h = feature_homography(seq.frames[0], seq.frames[1], method)
    assert h is not None
    pts = np.array([[20.0, 20.0, 1.0], [230.0, 40.0, 1.0], [128.0, 200.0, 1.0]])
    a, b = pts @ h.T, pts @ seq.prev_from_cur[1].T
    err = np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1)
    assert err.max() < 1.0


def test_feature_homography_fails_on_flat_ground():
    flat = np.full((128, 128, 3), 100, np.uint8)
    assert feature_homography(flat, flat, "orb") is None


def test_classical_workflow_segments_walkers_on_rich_texture():
    seq = synthetic_sequence(WORLD, n_frames=40, size_px=(192, 192), velocity_px=(1.0, 0.5))
    wf = ClassicalWorkflow("orb")
    scores = []
    for k, frame in enumerate(seq.frames):
        mask = wf.step(frame)
        assert mask.shape == frame.shape[:2] and set(np.unique(mask)) <= {0, 255}
        if k >= 30:
            scores.append(segmentation_scores(mask, seq.labels[k]))
    assert np.mean(scores, axis=0)[1] > 0.1   # it finds some of them (weak: MOG2 history 20)


def test_a_re_anchor_starts_mog2_again_without_flagging_the_whole_frame():
    # 6 px per frame leaves the reference frame's 60 % overlap within a dozen frames of 192 px
    seq = synthetic_sequence(WORLD, n_frames=30, size_px=(192, 192), velocity_px=(6.0, 0.0))
    wf = ClassicalWorkflow("orb")
    restarts = []
    start = wf._restart

    def counted():
        restarts.append(len(fractions))
        start()

    wf._restart = counted
    fractions = []
    for frame in seq.frames:
        fractions.append(float(np.mean(wf.step(frame) > 0)))
    assert len(restarts) >= 2 and restarts[0] == 0, restarts
    # MOG2 flags every pixel of the frame that starts it; that frame detects nothing instead
    assert all(fractions[k] == 0.0 for k in restarts), (restarts, fractions)
    assert max(fractions) < 0.5, fractions


def test_bench_verb_reports_every_figure_as_a_ratio():
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "onboard.cli", "bench", "--seconds", "2",
                          "--repeats", "1", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    # stdout is the report alone; each stage says on stderr that it started
    assert [line.split(":")[1].strip() for line in out.stderr.splitlines()
            if line.startswith("bench: ")] == ["sync + ego + tracker", "segmentation at 512x512",
                                                "segmentation at 752x480"], out.stderr
    assert 0 < report["tracking_752x480"]["budget_ratio"]
    for rig in ("512x512", "752x480"):
        seg = report[f"segmentation_{rig}"]
        assert seg["frames"] > 5 and seg["repeats"] == 1
        assert seg["total_median_ms"] > seg["refine_median_ms"] > 0
        assert seg["ratio_vs_orb"] == seg["total_median_ms"] / seg["classical_orb_median_ms"]
        assert seg["floor_ms"] > 0
    bad = subprocess.run([sys.executable, "-m", "onboard.cli", "bench", "--repeats", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--repeats" in bad.stderr
