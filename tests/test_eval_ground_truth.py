"""A malformed gt/boxes.csv or gt/ego.csv is one line naming the file and the line, never a
traceback, and a box that is not one (NaN, inf, negative size) is refused, not scored."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.errors import UserError
from onboard.evaluate import load_ground_truth
from onboard.sim import SimConfig, generate


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gt") / "flight"
    generate(out, SimConfig(scenario="hover", rig="320x256", seconds=1.0, seed=5))  # 9 frames
    return out


def _copy(flight: Path, tmp_path: Path) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(flight, rec)
    return rec


def _line(name: str, number: int, text: str):
    """Line `number` (1 = the header) of gt/`name` replaced by `text`."""
    def change(rec: Path) -> None:
        path = rec / "gt" / name
        lines = path.read_text().splitlines()
        lines[number - 1] = text
        path.write_text("\n".join(lines) + "\n")
    return change


def _text(name: str, data: bytes):
    return lambda rec: (rec / "gt" / name).write_bytes(data)


def _stray_quote_in_a_long_file(rec: Path) -> None:
    # the quote takes the rest of the file into one field: csv.Error "field larger than field
    # limit (131072)" once it is long enough
    path = rec / "gt" / "boxes.csv"
    lines = path.read_text().splitlines()
    lines[1:1] = [f"{k},9,1,2,3,4,0" for k in range(100, 20100)]
    lines[3] = '"' + lines[3]
    path.write_text("\n".join(lines) + "\n")


def _ids_from_one(rec: Path) -> None:
    # DESIGN's masks read "i = object i": a third-party gt numbered its objects from 1, and eval
    # scored it as the target never in view (PASCAL 0 %, every track a false one, exit 0)
    path = rec / "gt" / "boxes.csv"
    head, *rows = path.read_text().splitlines()
    rows = [",".join([f, str(int(i) + 1), *rest]) for f, i, *rest in (r.split(",") for r in rows)]
    path.write_text("\n".join([head, *rows]) + "\n")


EGO_ROW = "1," + ",".join(["1.0", "0.0", "0.0", "0.0", "1.0", "0.0", "0.0", "0.0"])  # h8 follows

CASES = {
    # each was a traceback (ValueError, TypeError, KeyError 'h0', _csv.Error) or a silent score
    "a word for x": (_line("boxes.csv", 3, "0,0,abc,1,2,3,1"), r"boxes\.csv line 3: .*numbers"),
    "a short row": (_line("boxes.csv", 3, "0,0,1,2"), r"boxes\.csv line 3: 4 fields"),
    "visible 1.0": (_line("boxes.csv", 3, "0,0,1,2,3,4,1.0"), r"boxes\.csv line 3: .*integers"),
    "visible 2": (_line("boxes.csv", 3, "0,0,1,2,3,4,2"), r"boxes\.csv line 3: visible must be 0 or 1"),
    "a blank frame": (_line("boxes.csv", 3, ",0,1,2,3,4,1"), r"boxes\.csv line 3: .*integers"),
    "a NaN width": (_line("boxes.csv", 2, "0,0,170,105,nan,16,1"), r"boxes\.csv line 2: .*finite"),
    "an infinite x": (_line("boxes.csv", 2, "0,0,inf,105,10,16,1"), r"boxes\.csv line 2: .*finite"),
    "a negative size": (_line("boxes.csv", 2, "0,0,170,105,-10,-16,1"),
                        r"boxes\.csv line 2: .*w, h >= 0"),
    "a second target row": (_line("boxes.csv", 3, "0,0,1,2,3,4,1"),
                            r"boxes\.csv line 3: a second row for object 0 in frame 0"),
    "a header without h": (_line("boxes.csv", 1, "frame,id,x,y,w,visible"),
                           r"boxes\.csv: header .*\(h missing\)"),
    "a stray quote": (_line("boxes.csv", 4, '"8,3,81.478,25.503,10.832,15.445,1'),
                      r"boxes\.csv line 4: a quote opens a field .*stray quote"),
    "a stray quote in a long file": (_stray_quote_in_a_long_file,
                                     r"boxes\.csv line 4: not CSV \(field larger .*stray quote"),
    "not UTF-8": (_text("boxes.csv", b"frame,id,x,y,w,h,visible\n0,0,1,2,3,4,1 # caf\xe9\n"),
                  r"boxes\.csv is not UTF-8"),
    "an empty boxes.csv": (_text("boxes.csv", b""), r"boxes\.csv is empty"),
    "ids from 1": (_ids_from_one, r"boxes\.csv: no rows for object 0, the target \(ids 1\.\.\d listed\)"),
    "ego without h0..h8": (_text("ego.csv", b"frame,a,b\n1,2,3\n"), r"ego\.csv: header .*h0,h1"),
    "ego short row": (_line("ego.csv", 3, "0,h1"), r"ego\.csv line 3: 2 fields"),
    "ego a word": (_line("ego.csv", 3, EGO_ROW + ",abc"), r"ego\.csv line 3: .*numbers"),
    "ego inf": (_line("ego.csv", 3, EGO_ROW + ",inf"), r"ego\.csv line 3: h0\.\.h8 must be finite"),
    "ego a frame twice": (_line("ego.csv", 3, EGO_ROW.replace("1,", "0,", 1) + ",1.0"),
                          r"ego\.csv line 3: a second row for frame 0"),
}


@pytest.mark.parametrize("case", CASES)
def test_malformed_ground_truth_is_refused_naming_the_file_and_line(case, flight, tmp_path):
    change, message = CASES[case]
    rec = _copy(flight, tmp_path)
    change(rec)
    with pytest.raises(UserError, match=message):
        load_ground_truth(rec)


def test_eval_and_replay_roi_gt_say_it_in_one_line(flight, tmp_path):
    rec = _copy(flight, tmp_path)
    _line("boxes.csv", 3, "0,0,abc,1,2,3,1")(rec)
    run = [sys.executable, "-m", "onboard.cli"]
    results = tmp_path / "r.jsonl"
    replay = subprocess.run(run + ["replay", str(rec), "--roi", "gt", "--no-progress",
                                   "--out", str(results)], capture_output=True, text=True, timeout=120)
    assert replay.returncode == 2 and "Traceback" not in replay.stderr, replay.stderr
    assert replay.stderr.strip() == (f"onboard: error: {rec / 'gt' / 'boxes.csv'} line 3: frame, id "
                                     f"and visible must be integers and x, y, w, h numbers (pixels), "
                                     f"got '0,0,abc,1,2,3,1'"), replay.stderr
    done = subprocess.run(run + ["replay", str(flight), "--no-segment", "--no-progress",
                                 "--out", str(results)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    _line("ego.csv", 3, "0,h1")(rec)
    _line("boxes.csv", 3, (flight / "gt" / "boxes.csv").read_text().splitlines()[2])(rec)
    out = subprocess.run(run + ["eval", str(rec), str(results)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert "ego.csv line 3: 2 fields" in out.stderr and len(out.stderr.splitlines()) == 1, out.stderr


def test_a_bom_and_spaces_in_the_header_read_as_the_plain_file(flight, tmp_path):
    # Excel's "CSV UTF-8" starts with a BOM: it was "header must be frame,id,x,y,w,h,visible"
    rec = _copy(flight, tmp_path)
    for name in ("boxes.csv", "ego.csv"):
        path = rec / "gt" / name
        lines = path.read_text().splitlines()
        lines[0] = ", ".join(lines[0].split(","))
        path.write_bytes(b"\xef\xbb\xbf" + ("\r\n".join(lines) + "\r\n").encode())
    plain, read = load_ground_truth(flight), load_ground_truth(rec)
    assert read.boxes == plain.boxes and read.frames == plain.frames == 9
    assert read.ego.keys() == plain.ego.keys() and len(read.ego) == 9
    assert all(np.array_equal(read.ego[k], plain.ego[k]) for k in plain.ego)


def test_one_ego_loader_for_eval_and_the_registration_table(flight, tmp_path):
    # segmentation_eval.load_gt_ego was a copy of eval's loop, with its tracebacks
    from onboard.segmentation_eval import load_gt_ego

    truth = load_gt_ego(flight)
    assert truth.keys() == load_ground_truth(flight).ego.keys()
    assert all(np.array_equal(truth[k], load_ground_truth(flight).ego[k]) for k in truth)
    assert load_gt_ego(tmp_path) == {}  # no gt/ego.csv: no truth row
    rec = _copy(flight, tmp_path)
    _line("ego.csv", 3, EGO_ROW + ",nan")(rec)
    with pytest.raises(UserError, match=r"ego\.csv line 3: h0\.\.h8 must be finite"):
        load_gt_ego(rec)
