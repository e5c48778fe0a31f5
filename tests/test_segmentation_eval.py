"""Method 2 figures on short generated flights (thesis Sec. 4.4.3): masks F1 and registration MSSIM."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.core.engine import EngineConfig
from onboard.errors import UserError
from onboard.replay import ReplayOptions, replay_recording, write_mask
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
