"""`onboard demo`: the live path end to end on loopback (a short flight), its figures, flight reuse."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from onboard.core.types import Box
from onboard.demo import config_hash
from onboard.evaluate import GroundTruth, relabel
from onboard.sim import SimConfig


def _demo(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "onboard.cli", "demo", "--out", str(out), "--seconds", "3",
                           "--select-after", "0.5", *extra], capture_output=True, text=True, timeout=120)


def test_demo_flies_live_and_reuses_the_flight(tmp_path):
    first = _demo(tmp_path, "--json")
    assert first.returncode == 0, first.stderr
    assert first.stdout.startswith("generated 3 s 'hover-yaw'")
    report = json.loads(first.stdout[first.stdout.index("\n{") + 1:])
    svc = report["service"]
    assert svc["frames"] > 20 and svc["commands_accepted"] == 1
    assert report["selection"]["ack_result"] == 0
    # this process also renders the flight and scores it, so its peak RSS is reported, not bounded:
    # the service's own bound is checked on an `onboard run` process (test_service_process.py)
    assert svc["first_heartbeat_s"] < 3.0 and report["peak_rss_mb"] > 0
    assert Path(report["mcap"]).is_file() and Path(report["mcap"]).name.startswith("flight-")
    assert report["frames"] == svc["frames"]
    assert report["ego_px"]["frames"] == svc["frames"] - 1 and report["ego_px"]["median"] < 20.0
    assert report["tracker"]["frames"] > 10 and report["baseline_tracker"]["frames"] > 10
    assert report["window"]["C"] > report["window"]["C_uncorrected"]  # the correction helps
    second = _demo(tmp_path)
    assert second.returncode == 0, second.stderr
    assert second.stdout.startswith("reusing 3 s 'hover-yaw'")
    assert "MCAP log:" in second.stdout and "PASCAL" in second.stdout
    # it ends with what to do next, on the log it wrote
    nxt = second.stdout.strip().splitlines()[-1]
    log = second.stdout.split("MCAP log: ")[1].split()[0]
    assert nxt.startswith("next: `groundstation review ") and f"`onboard replay {log} " in nxt, nxt
    assert Path(log).is_file()


def test_demo_rejects_bad_input_in_one_line(tmp_path):
    proc = _demo(tmp_path, "--speed", "9")
    assert proc.returncode == 2 and proc.stderr.strip() == "onboard: error: --speed must be in [0.1, 4], got 9"


def test_config_hash_follows_the_config():
    a = SimConfig(seconds=3.0, seed=1)
    assert config_hash(a) == config_hash(SimConfig(seconds=3.0, seed=1))
    assert config_hash(a) != config_hash(SimConfig(seconds=3.0, seed=2))


def test_relabel_composes_the_true_ego_motion_over_dropped_frames():
    def shift(dx):
        h = np.eye(3)
        h[0, 2] = dx
        return h

    gt = GroundTruth(boxes={k: Box(float(k), 0, 10, 10) for k in range(6)},
                     ego={k: shift(k) for k in range(6)}, frames=6)
    results = [{"frame": 0}, {"frame": 1}, {"frame": 4}, {"frame": 5}]  # 2 and 3 were dropped
    live, live_gt = relabel(results, gt)
    assert [r["frame"] for r in live] == [0, 1, 2, 3]
    assert live_gt.boxes[2] == gt.boxes[4]
    assert live_gt.ego[2][0, 2] == 2 + 3 + 4  # current pixel -> frame 1 goes through 3 and 2
    assert live_gt.ego[3][0, 2] == 5


def test_demo_names_a_bad_seed_or_selection_time(tmp_path):
    """--seed -1 was numpy's traceback; --select-after -1 (or past the flight) was accepted and
    the operator waited for a frame that never came."""
    for flags, said in ((["--seed", "-1"], "--seed must be a whole number >= 0, got -1"),
                        (["--select-after", "-1"],
                         "--select-after must be in [0, 3) (seconds into the --seconds 3 flight), got -1"),
                        (["--select-after", "3"], "--select-after must be in [0, 3)"),
                        (["--seconds", "0"], "--seconds must be in (0, 600], got 0")):
        proc = _demo(tmp_path, *flags)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        lines = proc.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"onboard: error: {said}"), proc.stderr
    assert not (tmp_path / "flight").exists()  # refused before the flight is generated
