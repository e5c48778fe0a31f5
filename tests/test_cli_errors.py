"""Bad input to `onboard replay` gives one clear line naming the problem and exit 2, never a traceback."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.adapters.tlog import iter_tlog_packets, write_tlog
from onboard.sim import SimConfig, generate


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "flight"
    generate(out, SimConfig(scenario="hover", seconds=1.0, seed=5, rig="512x512", n_distractors=0))
    return out


def replay(rec: Path, tmp_path: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "onboard.cli", "replay", str(rec), "--out", str(tmp_path / "r.jsonl"),
           "--no-progress", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def broken(flight: Path, tmp_path: Path, change) -> Path:
    rec = tmp_path / "broken"
    shutil.copytree(flight, rec)
    change(rec)
    return rec


def drop_messages(rec: Path, names: set[str]) -> None:
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None)
    keep = []
    for recv_us, pkt in iter_tlog_packets(rec / "telemetry.tlog"):
        msgs = mav.parse_buffer(pkt) or []
        if not any(m.get_type() in names for m in msgs):
            keep.append((recv_us, pkt))
    write_tlog(rec / "telemetry.tlog", keep)


def reorder_frames(rec: Path) -> None:
    lines = (rec / "frames.csv").read_text().splitlines()
    lines[2], lines[3] = lines[3], lines[2]
    (rec / "frames.csv").write_text("\n".join(lines) + "\n")


def shorten_frames(rec: Path) -> None:
    lines = (rec / "frames.csv").read_text().splitlines()
    (rec / "frames.csv").write_text("\n".join(lines[:-3]) + "\n")


def unset_clock(rec: Path) -> None:
    """The tlog of a recorder whose clock was never set (1970 + 1000 s), frames.csv on it too."""
    recs = list(iter_tlog_packets(rec / "telemetry.tlog"))
    shift = recs[0][0] - 1_000_000_000
    write_tlog(rec / "telemetry.tlog", [(t - shift, pkt) for t, pkt in recs])
    lines = (rec / "frames.csv").read_text().splitlines()
    rows = [line.split(",") for line in lines[1:]]
    (rec / "frames.csv").write_text("\n".join(lines[:1] + [f"{k},{int(t) - shift}" for k, t in rows]) + "\n")


CASES = {
    "missing camera.toml": (lambda r: (r / "camera.toml").unlink(), "camera.toml"),
    "missing frames.csv": (lambda r: (r / "frames.csv").unlink(), "frames.csv"),
    "missing telemetry": (lambda r: (r / "telemetry.tlog").unlink(), "telemetry.tlog"),
    "missing video": (lambda r: (r / "video.avi").unlink(), "video"),
    "unreadable video": (lambda r: (r / "video.avi").write_bytes(b"not a video" * 100), "video"),
    "no position": (lambda r: drop_messages(r, {"GLOBAL_POSITION_INT", "GPS_RAW_INT"}), "position"),
    "no attitude": (lambda r: drop_messages(r, {"ATTITUDE"}), "attitude"),
    "frames out of order": (reorder_frames, "frames.csv"),
    "frames.csv shorter than video": (shorten_frames, "frames.csv"),
    "bad camera value": (lambda r: (r / "camera.toml").write_text(
        (r / "camera.toml").read_text().replace("fps = ", "fps = -")), "fps"),
    "tlog clock never set": (unset_clock, "the recorder's clock was not set"),
    "camera aspect ratio": (lambda r: (r / "camera.toml").write_text(
        (r / "camera.toml").read_text().replace("sensor_height_mm = ", "sensor_height_mm = 2.1 #")),
        "camera.toml: the frame's aspect ratio is not the sensor's"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_broken_recording_is_named(flight, tmp_path, case):
    change, word = CASES[case]
    done = replay(broken(flight, tmp_path, change), tmp_path)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    lines = [l for l in done.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("onboard: error:"), done.stderr
    assert word.lower() in lines[0].lower(), lines[0]


@pytest.mark.parametrize("roi,word", [("0,0,0,0", "small"), ("500,500,20,20", "inside"),
                                      ("-5,10,20,20", "inside"), ("nan,1,20,20", "finite"),
                                      ("1,2,3", "X,Y,W,H"), ("10,10,400,400", "larger")])
def test_bad_roi_is_refused(flight, tmp_path, roi, word):
    done = replay(flight, tmp_path, f"--roi={roi}")
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert word.lower() in done.stderr.lower(), done.stderr


def test_roi_frame_outside_recording(flight, tmp_path):
    done = replay(flight, tmp_path, "--roi", "10,10,20,20", "--roi-frame", "999")
    assert done.returncode == 2 and "roi-frame" in done.stderr


@pytest.mark.parametrize("which", ["--out", "--masks"])
def test_unwritable_output_is_refused_before_the_replay(flight, tmp_path, which):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    cmd = [sys.executable, "-m", "onboard.cli", "replay", str(flight), "--no-progress", "--out",
           str(blocker / "r.jsonl") if which == "--out" else str(tmp_path / "r.jsonl")]
    if which == "--masks":
        cmd += ["--masks", str(blocker / "masks")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    lines = [l for l in done.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and str(blocker) in lines[0], done.stderr
    assert "frames ->" not in done.stdout  # refused before replaying, not after
    assert not (tmp_path / "r.jsonl").exists()


@pytest.mark.parametrize("target", ["video", "frames.csv", "a frame", "the log"])
def test_a_replay_does_not_write_over_what_it_reads(flight, tmp_path, target):
    # --out is replaced without a question: --out flight.mcap turned a log into JSON lines
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(flight, rec)
    source, out, flag = rec, None, "--out"
    if target == "video":
        out = next(rec.glob("video.*"))
    elif target == "frames.csv":
        out = rec / "frames.csv"
    elif target == "a frame":  # masks are NNNNNN.png, as frames/ holds its images
        out, flag = rec / "frames", "--masks"
        out.mkdir(exist_ok=True)
        (out / "000000.png").write_bytes(b"an image")
    else:
        source = out = tmp_path / "flight.mcap"
        out.write_bytes(b"\x89MCAP0\r\n a log")
    before = {p: p.read_bytes() for p in (*rec.rglob("*"), out) if p.is_file()}
    args = [flag, str(out)] if flag == "--out" else ["--out", str(tmp_path / "r.jsonl"), flag, str(out)]
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "replay", str(source), "--no-progress",
                           *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and "elsewhere" in done.stderr, done.stderr
    assert {p: p.read_bytes() for p in before} == before


def test_a_refused_output_leaves_no_folders_behind(tmp_path):
    """The check before the replay makes the output's folders to try them, and takes them away
    again: a replay refused for another reason leaves nothing."""
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "replay", str(tmp_path / "nope"),
                           "--out", str(tmp_path / "a" / "b" / "r.jsonl"), "--masks",
                           str(tmp_path / "c" / "m")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "not a folder" in done.stderr, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_mask_that_cannot_be_written_is_an_error_not_a_lost_file(tmp_path):
    from onboard.core.types import FrameResult
    from onboard.errors import UserError
    from onboard.replay import write_mask

    result = FrameResult(frame=3, t_us=0, prev_from_cur=None, track=None, score=None, window=None,
                         objects=(), ms=1.0, status="ok", mask=np.zeros((4, 4), np.uint8))
    write_mask(tmp_path / "new" / "masks", result)  # the folder made with the first mask
    assert (tmp_path / "new" / "masks" / "000003.png").is_file()
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(UserError, match="cannot write the mask"):
        write_mask(blocker / "masks", result)


def test_a_homography_at_any_scale_or_with_a_large_shift_is_a_results_line():
    """Singular is judged by the singular values' ratio, not the determinant: a homography
    means the same at any scale, and a shift of thousands of pixels is still one."""
    from onboard.replay import _result_row_problem

    for h in ([1e-5, 0, 0, 0, 1e-5, 0, 0, 0, 1e-5], [1, 0, 5000, 0, 1, -8000, 0, 0, 1],
              [0.9, -0.1, 30, 0.1, 0.9, -12, 1e-4, 0, 1]):
        assert _result_row_problem({"frame": 0, "prev_from_cur": h}) is None, h


def test_a_replay_onto_a_full_disk_is_one_line(flight, tmp_path):
    # the results were written after the whole replay and a full disk was a traceback (an
    # OSError from write or close names no file, so the CLI's net let it through)
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "replay", str(flight), "--out",
                           "/dev/full", "--no-segment", "--no-progress"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip() == "onboard: error: cannot write /dev/full: No space left on device"


def test_results_that_cannot_be_written_whole_keep_the_previous_file(tmp_path):
    """A disk that fills mid-file left results cut mid-line; now the previous file stays and
    nothing is left beside it."""
    import errno
    import os

    from onboard.core.types import FrameResult
    from onboard.errors import UserError
    from onboard.replay import read_results, write_results

    def result(k: int) -> FrameResult:
        return FrameResult(frame=k, t_us=k, prev_from_cur=None, track=None, score=None, window=None,
                           objects=(), ms=1.0, status="ok")

    out = tmp_path / "r.jsonl"
    write_results(out, [result(0), result(1)])
    before = out.read_bytes()
    assert [r["frame"] for r in read_results(out)] == [0, 1]

    def filling():
        yield result(0)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # what write() raises on a full disk

    with pytest.raises(UserError, match=f"cannot write {out}: No space left on device"):
        write_results(out, filling())
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.jsonl"]
    # a symlink is written through, not replaced by a file
    link = tmp_path / "link.jsonl"
    link.symlink_to(out)
    write_results(link, [result(5)])
    assert link.is_symlink() and [r["frame"] for r in read_results(out)] == [5]


def test_a_mask_on_a_full_disk_is_an_error_not_an_empty_file(tmp_path):
    """cv2.imwrite returns True for a small PNG on a full disk (the failing fclose goes
    unchecked) and the masks were 0-byte files; /dev/full fails the same way."""
    from onboard.core.types import FrameResult
    from onboard.errors import UserError
    from onboard.replay import write_mask

    masks = tmp_path / "masks"
    masks.mkdir()
    (masks / "000003.png").symlink_to("/dev/full")
    result = FrameResult(frame=3, t_us=0, prev_from_cur=None, track=None, score=None, window=None,
                         objects=(), ms=1.0, status="ok", mask=np.zeros((4, 4), np.uint8))
    with pytest.raises(UserError, match="cannot write the mask .*000003.png: No space left on device"):
        write_mask(masks, result)
    (masks / "000003.png").unlink()
    write_mask(masks, result)  # and a mask that can be written is a PNG of it
    import cv2

    assert np.array_equal(cv2.imread(str(masks / "000003.png"), cv2.IMREAD_UNCHANGED), result.mask)


def test_replay_masks_onto_a_full_disk_fail_the_replay(flight, tmp_path):
    # it said "N frames -> … (0 degraded)", rc 0, with every mask 0 bytes
    masks = tmp_path / "masks"
    masks.mkdir()
    n = len((flight / "frames.csv").read_text().splitlines()) - 1
    for k in range(n):
        (masks / f"{k:06d}.png").symlink_to("/dev/full")
    done = replay(flight, tmp_path, "--masks", str(masks))
    assert done.returncode == 2, done.stdout + done.stderr
    line = one_error_line(done)
    assert "cannot write the mask" in line and "No space left on device" in line, line


def test_fault_suite_refuses_an_unwritable_report_before_it_runs(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "faults", "--report",
                           str(blocker / "report.md")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "fault:" not in done.stderr  # no fault was run
    assert done.stderr.strip() == f"onboard: error: cannot write {blocker / 'report.md'}: {blocker} is not a folder"


def test_a_file_error_elsewhere_is_one_line_naming_the_file(tmp_path):
    """The CLI's net for the verbs' other reads and writes: an OSError with a file name is one
    line that names it, not a traceback."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "sim", str(blocker / "flight"),
                           "--seconds", "1"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = [l for l in done.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("onboard: error: ") and str(blocker) in lines[0], lines


def test_sims_next_commands_run_as_printed(tmp_path):
    import shlex

    out = tmp_path / "flight"
    # long enough for frames after eval's 30-frame warm-up, so that the masks are in the commands
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "sim", str(out), "--seconds", "4",
                           "--rig", "320x256"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    nxt = done.stdout.strip().splitlines()[-1]
    assert "--masks" in nxt, nxt
    commands = nxt.split("`")[1::2]
    assert nxt.startswith("next: ") and [c.split()[:2] for c in commands] == [
        ["onboard", "replay"], ["onboard", "eval"]], nxt
    for command in commands:
        argv = shlex.split(command)
        ran = subprocess.run([sys.executable, "-m", "onboard.cli", *argv[1:]], capture_output=True,
                             text=True, timeout=300)
        assert ran.returncode == 0, (command, ran.stderr)
    assert "PASCAL" in ran.stdout and "segmentation" in ran.stdout and "warm-up)" in ran.stdout


def test_good_recording_replays(flight, tmp_path):
    done = replay(flight, tmp_path, "--roi", "200,200,20,12")
    assert done.returncode == 0, done.stderr
    assert len((tmp_path / "r.jsonl").read_text().splitlines()) == 8


def test_roi_gt_tracks_from_the_ground_truths_box(flight, tmp_path):
    import json

    from onboard.evaluate import load_ground_truth, operator_pick

    done = replay(flight, tmp_path, "--roi", "gt", "--no-segment")
    assert done.returncode == 0, done.stderr
    frame, box = operator_pick(flight)
    assert f"frame {frame}," in done.stdout
    rows = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert rows[frame]["track"] == pytest.approx(box.as_list(), abs=2.0)  # selected there, then tracked
    # on a later frame, the box of that frame
    later = max(load_ground_truth(flight).boxes)
    done = replay(flight, tmp_path, "--roi", "gt", "--roi-frame", str(later), "--no-segment")
    assert done.returncode == 0, done.stderr
    assert f"frame {later}," in done.stdout


def test_eval_says_how_to_select_a_target_when_the_results_have_none(flight, tmp_path):
    assert replay(flight, tmp_path, "--no-segment").returncode == 0
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(flight),
                           str(tmp_path / "r.jsonl")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    tracker = next(line for line in done.stdout.splitlines() if line.strip().startswith("tracker"))
    assert "no target was selected" in tracker and "--roi gt" in tracker, tracker


@pytest.mark.parametrize("which", ["results", "--baseline"])
def test_eval_refuses_results_of_another_recording(flight, tmp_path, which):
    import json

    def rows(n):
        return "".join(json.dumps({"frame": k, "t_us": 1_000 * k, "prev_from_cur": None,
                                   "track": None, "score": None, "window": None, "objects": [],
                                   "ms": 1.0, "status": "ok"}) + "\n" for k in range(n))

    (tmp_path / "other.jsonl").write_text(rows(40))
    (tmp_path / "own.jsonl").write_text(rows(8))
    args = ([str(tmp_path / "other.jsonl")] if which == "results" else
            [str(tmp_path / "own.jsonl"), "--baseline", str(tmp_path / "other.jsonl")])
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(flight), *args],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    assert "frame 8 is not in" in done.stderr and "another recording" in done.stderr, done.stderr


@pytest.mark.parametrize("case,word", [
    ("empty", "has no results lines"), ("twice", "frame 1 follows frame 2"),
    ("binary", "not text"), ("a folder", "is a folder"), ("recording missing", "does not exist"),
    ("recording is a log", "not a recording folder")])
def test_eval_refuses_what_it_cannot_score_in_one_line(flight, tmp_path, case, word):
    # an empty file was scored as 0 frames, a frame appended twice out of order was scored with
    # no motion between (relabel composes none backward), a binary file raised UnicodeDecodeError
    rec, results = flight, tmp_path / "r.jsonl"
    line = '{{"frame": {}, "prev_from_cur": null, "track": null, "objects": [], "status": "ok"}}\n'
    results.write_text({"twice": line.format(0) + line.format(1) + line.format(2) + line.format(1),
                        "empty": ""}.get(case, line.format(0)))
    if case == "binary":
        results.write_bytes(b"\x00\x9f\x92\x96" * 64)
    elif case == "a folder":
        results = flight
    elif case == "recording missing":
        rec = tmp_path / "nope"
    elif case == "recording is a log":
        rec = tmp_path / "flight.mcap"
        rec.write_bytes(b"\x89MCAP0\r\n")
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(rec), str(results)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = [l for l in done.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and word in lines[0], done.stderr


def test_eval_says_when_the_results_cover_part_of_the_recording(flight, tmp_path):
    assert replay(flight, tmp_path, "--no-segment").returncode == 0
    rows = (tmp_path / "r.jsonl").read_text().splitlines()
    (tmp_path / "part.jsonl").write_text("\n".join(rows[:5]) + "\n")
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(flight),
                           str(tmp_path / "part.jsonl")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert f": 5 of its {len(rows)} frames (" in done.stdout.splitlines()[0], done.stdout


@pytest.mark.parametrize("args,word", [(("--roi", ""), "--roi is empty"),
                                       (("--roi", "gt", "--roi-frame", "500"), "in view in frames"),
                                       (("--bogus",), "usage: onboard replay"),
                                       (("--roi", "-50,-50,10,10"), "is not inside the")])
def test_replay_flags_that_did_nothing_or_said_too_little(flight, tmp_path, args, word):
    # --roi "" (an unset shell variable) replayed with no target and rc 0; an unknown flag
    # printed the list of verbs rather than replay's usage; a box left of the image was "expected
    # one argument" (argparse took it for an option)
    done = replay(flight, tmp_path, *args)
    assert done.returncode == 2, done.stdout + done.stderr
    assert word in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert not (tmp_path / "r.jsonl").exists()


@pytest.mark.parametrize("line,word", [('{"t_us": 1}', "'frame'"), ('{"frame": "7"}', "'frame'"),
                                       ("[1, 2]", "JSON object"),
                                       ('{"frame": 1, "track": [1, 2, 3]}', "'track'"),
                                       ('{"frame": 1, "prev_from_cur": [1, 0, 0]}', "'prev_from_cur'"),
                                       ('{"frame": 1, "objects": [[1, 2]]}', "'objects'"),
                                       # json.loads takes NaN and Infinity: a traceback in the
                                       # window figures, or a NaN track scored as a lost one
                                       ('{"frame": 1, "prev_from_cur": [NaN, 0, 0, 0, 1, 0, 0, 0, 1]}',
                                        "'prev_from_cur' must be null or 9 finite numbers"),
                                       ('{"frame": 1, "prev_from_cur": [1, 0, Infinity, 0, 1, 0, 0, 0, 1]}',
                                        "'prev_from_cur' must be null or 9 finite numbers"),
                                       ('{"frame": 1, "track": [1, NaN, 3, 4]}',
                                        "'track' must be null or 4 finite numbers"),
                                       ('{"frame": 1, "objects": [[1, 2, -Infinity, 4]]}', "'objects'"),
                                       # LinAlgError: Singular matrix, from inverting it
                                       ('{"frame": 1, "prev_from_cur": [0, 0, 0, 0, 0, 0, 0, 0, 0]}',
                                        "is singular"),
                                       ('{"frame": 1, "prev_from_cur": [1, 0, 0, 0, 1, 0, 0, 0, 0]}',
                                        "is singular")])
def test_eval_names_a_results_line_that_breaks_the_schema(flight, tmp_path, line, word):
    good = '{"frame": 0, "prev_from_cur": null, "track": null, "objects": [], "status": "ok"}'
    (tmp_path / "bad.jsonl").write_text(good + "\n" + line + "\n")
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(flight),
                           str(tmp_path / "bad.jsonl")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    assert "bad.jsonl:2: not a results line" in done.stderr and word in done.stderr, done.stderr


def test_eval_counts_frames_without_a_mask_file(tmp_path):
    """A masks folder that misses frames (the wrong folder, a replay cut short) says so on the
    segmentation line instead of a blank one."""
    rec = tmp_path / "seg"
    generate(rec, SimConfig(scenario="hover", seconds=4.5, seed=5, rig="512x512", n_distractors=0))
    assert replay(rec, tmp_path, "--no-segment").returncode == 0
    (tmp_path / "none").mkdir()
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(rec),
                           str(tmp_path / "r.jsonl"), "--masks", str(tmp_path / "none")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    line = next(l for l in done.stdout.splitlines() if l.strip().startswith("segmentation"))
    assert "0 frames after a 30-frame warm-up; 6 without a mask file, not scored" in line, line
    # a photo in the folder was read as grey and scored as a mask
    import cv2
    import numpy as np

    (tmp_path / "photos").mkdir()
    photo = np.random.default_rng(1).integers(0, 256, (512, 512, 3), dtype=np.uint8)
    for k, image in ((30, photo), (31, photo[:, :, 0])):
        cv2.imwrite(str(tmp_path / "photos" / f"{k:06d}.png"), image)
        done = subprocess.run([sys.executable, "-m", "onboard.cli", "eval", str(rec),
                               str(tmp_path / "r.jsonl"), "--masks", str(tmp_path / "photos")],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 2 and "000030.png is not a mask: " in done.stderr, done.stderr
        assert ("3 channels" if k == 30 else "neither 0 nor 255") in done.stderr, done.stderr
        (tmp_path / "photos" / "000030.png").unlink()
        if k == 30:
            cv2.imwrite(str(tmp_path / "photos" / "000030.png"), photo[:, :, 0])


def test_sim_names_its_flags_and_keeps_the_flight_a_typo_would_replace(tmp_path):
    out = tmp_path / "flight"
    generate(out, SimConfig(scenario="hover", seconds=1.0, seed=5, rig="320x256", n_distractors=0))
    before = sorted(p.name for p in out.iterdir())
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "sim", str(out), "--overwrite",
                           "--height-m", "0"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--height-m must be in [2, 200]" in done.stderr, done.stderr
    assert sorted(p.name for p in out.iterdir()) == before  # --overwrite had removed it first
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "sim", str(out), "--overwrite",
                           "--seconds", "1", "--rig", "320x256"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    # 9 frames: eval scores no mask of them, so the next steps do not ask for masks
    assert "--masks" not in done.stdout and "30-frame warm-up" in done.stdout, done.stdout


@pytest.mark.parametrize("where,word", [("no gt", "ground truth"), ("frame 999", "not in view"),
                                        ("mcap", "recording folder")])
def test_roi_gt_without_a_box_is_refused(flight, tmp_path, where, word):
    rec, extra = flight, ()
    if where == "no gt":
        rec = broken(flight, tmp_path, lambda r: shutil.rmtree(r / "gt"))
    elif where == "frame 999":
        extra = ("--roi-frame", "999")
    else:
        rec = tmp_path / "flight.mcap"
    done = replay(rec, tmp_path, "--roi", "gt", *extra)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    assert word in done.stderr, done.stderr


def test_replay_without_flags_is_the_engine_default():
    """An MCAP replay applies only the flags that differ from EngineConfig(), so the CLI's no-flag
    configuration must be exactly the engine's default (else a plain replay would not be exact)."""
    from onboard.cli import build_parser, engine_config_from_args
    from onboard.core.engine import EngineConfig

    args = build_parser().parse_args(["replay", "flight.mcap", "--out", "r.jsonl"])
    assert engine_config_from_args(args) == EngineConfig()


def test_replay_turns_the_attitude_rates_on_or_off_or_leaves_them_to_the_log():
    from onboard.cli import build_parser, engine_config_from_args

    for flag, rates, told in (("--no-attitude-rates", False, False), ("--attitude-rates", True, True),
                              (None, True, None)):
        argv = ["replay", "flight.mcap", "--out", "r.jsonl"] + ([flag] if flag else [])
        args = build_parser().parse_args(argv)
        assert engine_config_from_args(args).sync.attitude_rates is rates
        assert args.attitude_rates is told  # None: an MCAP log's own record decides


# ------------------------------------------------------------------ new-user review: more verbs


def onboard(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "onboard.cli", *argv], capture_output=True,
                          text=True, timeout=timeout)


def one_error_line(done: subprocess.CompletedProcess) -> str:
    """The one line a refused command says on stderr (exit 2, no traceback)."""
    assert done.returncode == 2, done.stdout + done.stderr
    lines = [l for l in done.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("onboard: error: "), done.stderr
    return lines[0]


def test_fault_report_in_a_new_folder_is_written(tmp_path, capsys):
    """check_writable tries the report's folders and takes them away again: the suite makes them
    when it writes (it ran its faults, then failed "No such file or directory", table lost)."""
    from onboard.cli import main

    report = tmp_path / "new" / "deeper" / "faults.md"
    assert main(["faults", "--only", "bad-rois", "--report", str(report)]) == 0
    assert "| abuse | bad ROIs" in report.read_text()
    assert "1 of 1 faults handled" in capsys.readouterr().out


def test_fault_table_is_printed_before_the_report_is_written(tmp_path, capsys, monkeypatch):
    import errno
    from pathlib import Path as P

    from onboard.cli import main

    report = tmp_path / "faults.md"
    real_write = P.write_text

    def disk_full(self, *a, **k):
        if self == report:
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real_write(self, *a, **k)

    monkeypatch.setattr(P, "write_text", disk_full)
    assert main(["faults", "--only", "bad-rois", "--report", str(report)]) == 2
    out, err = capsys.readouterr()
    assert "| abuse | bad ROIs" in out and "1 of 1 faults handled" in out  # the run is not lost
    assert f"{report}: No space left on device" in err


@pytest.mark.parametrize("only,words", [
    ("bogus", ["--only bogus: no fault's name contains it", "gps-dropout", "sigkill"]),
    ("gps,bogus,typo", ["--only bogus, typo: no fault's name contains them"]),
    ("soak", ["soak: with --long only"]),
    (",", ["--only names no fault"]),  # an unset variable: it would have run the whole suite
])
def test_fault_suite_refuses_a_name_no_fault_has(only, words):
    """A typo ran nothing, said "0 of 0 faults handled as intended" and exited 0: CI green."""
    done = onboard("faults", "--only", only)
    line = one_error_line(done)
    assert "fault:" not in done.stderr and done.stdout == ""  # no fault was run
    for word in words:
        assert word in line, line


@pytest.mark.parametrize("argv,word", [
    (["--seconds", "0"], "--seconds must be in [0.25, 600] (the figures time the frames after a "
                         "flight's first: 2 frames at 8 fps at least), got 0"),
    (["--seconds", "-2"], "--seconds must be in [0.25, 600] "),
    (["--seconds", "nan"], "got nan"),
    (["--seconds", "0.1", "--no-segment"], "--seconds must be in [0.14, 600] with --no-segment "),
    (["--seconds", "0.2"], "--seconds must be in [0.25, 600] "),  # tracking's 3 frames, 1 at 8 fps
])
def test_bench_refuses_a_flight_with_no_frames_to_time(argv, word):
    """--seconds 0 was SimConfig's ValueError, --seconds 0.1 an IndexError after the flight."""
    line = one_error_line(onboard("bench", *argv))
    assert word in line, line


def test_bench_runs_at_its_shortest_flight(tmp_path):
    from onboard.bench import check_seconds, min_seconds
    from onboard.errors import UserError

    for segment in (False, True):
        shortest = min_seconds(segment=segment)
        check_seconds(shortest, segment=segment)  # the bound the message gives works …
        with pytest.raises(UserError):
            check_seconds(shortest - 0.01, segment=segment)  # … and is the least that does
    done = onboard("bench", "--seconds", f"{min_seconds(segment=False):g}", "--no-segment")
    assert done.returncode == 0, done.stderr
    assert "over 1 frames" in done.stdout, done.stdout


def test_sim_refuses_more_distractors_than_the_labels_hold(tmp_path):
    """gt/masks.npz labels are uint8 (id + 1): 255 distractors was an OverflowError that left
    video.avi and an empty gt/ behind, which blocked the rerun without --overwrite."""
    out = tmp_path / "sx"
    line = one_error_line(onboard("sim", str(out), "--distractors", "255", "--seconds", "1"))
    assert "--distractors must be in [0, 254]" in line and "got 255" in line, line
    assert not out.exists()
    # a flight already there stays as it was: the flags are checked before --overwrite
    generate(out, SimConfig(scenario="hover", seconds=0.5, seed=5, rig="320x256", n_distractors=0))
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    one_error_line(onboard("sim", str(out), "--overwrite", "--distractors", "1000"))
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # the most the labels hold works: the target and 254 others, labels 1..255
    most = tmp_path / "most"
    done = onboard("sim", str(most), "--distractors", "254", "--seconds", "0.5", "--rig", "320x256")
    assert done.returncode == 0, done.stderr
    assert "255 pedestrians" in done.stdout, done.stdout


def test_sim_names_seed_when_it_is_negative(tmp_path):
    line = one_error_line(onboard("sim", str(tmp_path / "s"), "--seed", "-1"))
    assert line == "onboard: error: --seed must be a whole number >= 0, got -1"
    assert not (tmp_path / "s").exists()


def test_a_reader_that_closes_early_ends_the_verb_quietly(flight, tmp_path):
    """`onboard eval REC REC/results.jsonl | head -1` was a BrokenPipeError traceback."""
    assert replay(flight, tmp_path, "--no-segment").returncode == 0
    proc = subprocess.Popen([sys.executable, "-m", "onboard.cli", "eval", str(flight),
                             str(tmp_path / "r.jsonl")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the verb prints its first line
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=120) == 141, err  # as a shell reports a program SIGPIPE ended
    assert err == ""
    # a replay whose note, said before its first frame, meets the closed pipe still writes its
    # results (`| true` took them along)
    out = tmp_path / "noted.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "onboard.cli", "replay", str(flight), "--out", str(out),
                             "--no-progress", "--no-segment", "--time-offset-s", "0.001"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=120) == 141 and err == "", err
    assert len(out.read_text().splitlines()) == len(rows_of(tmp_path / "r.jsonl"))
    # the same verb into a reader that stays prints it all and exits 0
    done = onboard("eval", str(flight), str(tmp_path / "r.jsonl"))
    assert done.returncode == 0 and "recording" in done.stdout, done.stderr


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full")
def test_a_stdout_that_cannot_be_written_is_one_error_line(flight, tmp_path):
    """`onboard replay … > /dev/full` was an OSError traceback that named no file."""
    replay_args = ["replay", str(flight), "--out", str(tmp_path / "r.jsonl"), "--no-progress", "--no-segment"]
    # the last with a note said before its first frame: that print failing took the results along
    for verb in (replay_args, ["eval", str(flight), str(tmp_path / "r.jsonl"), "--no-classical"],
                 [*replay_args, "--time-offset-s", "0.001"]):
        if verb[0] == "replay":
            (tmp_path / "r.jsonl").unlink(missing_ok=True)
        with open("/dev/full", "w") as full:
            done = subprocess.run([sys.executable, "-m", "onboard.cli", *verb], stdout=full,
                                  stderr=subprocess.PIPE, text=True, timeout=120)
        assert (done.returncode, done.stderr) == (
            1, "onboard: error: cannot write to standard output: No space left on device\n"), verb
        assert len((tmp_path / "r.jsonl").read_text().splitlines()) > 0  # its own file is written


def test_a_broken_pipe_that_is_not_stdout_is_not_hidden(monkeypatch):
    """Only stdout's reader going away is quiet: a socket's broken pipe stays a traceback."""
    import argparse

    from onboard import cli

    def verb(args):
        raise BrokenPipeError(32, "Broken pipe")

    parser = argparse.ArgumentParser()
    parser.set_defaults(func=verb)
    parser.verb_parsers = {}
    monkeypatch.setattr(cli, "build_parser", lambda verb=None: parser)
    with pytest.raises(BrokenPipeError):
        cli.main([])


def renumber_from_one(rec: Path) -> None:
    """frames.csv numbered from 1, as an ffmpeg %06d export numbers its frames."""
    lines = (rec / "frames.csv").read_text().splitlines()
    rows = [line.split(",") for line in lines[1:] if line.strip()]
    (rec / "frames.csv").write_text(
        lines[0] + "\n" + "".join(f"{int(f) + 1},{t}\n" for f, t in rows))


def test_roi_frame_is_the_recordings_own_frame_number(flight, tmp_path):
    import json

    rec = broken(flight, tmp_path, renumber_from_one)
    box = next(line for line in (flight / "gt" / "boxes.csv").read_text().splitlines()[1:]
               if line.split(",")[1] == "0")  # frame,id,x,y,w,h: the target on frame 0
    roi = ",".join(box.split(",")[2:6])
    n = len((flight / "frames.csv").read_text().splitlines()) - 1
    for extra, picked in (((), 1), (("--roi-frame", str(n)), n)):
        done = replay(rec, tmp_path, "--roi", roi, *extra)
        assert done.returncode == 0, done.stderr
        rows = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
        assert rows[0]["frame"] == 1
        # the target starts on the frame the ROI was drawn on (before: never, and no word of it)
        tracked = [r["frame"] for r in rows if r["track"] is not None]
        assert tracked and tracked[0] == picked, (extra, tracked)
    done = replay(rec, tmp_path, "--roi", roi, "--roi-frame", "0")
    assert done.returncode == 2 and f"1..{n}" in done.stderr, done.stderr


def test_masks_without_the_background_model_are_refused(flight, tmp_path):
    done = replay(flight, tmp_path, "--no-segment", "--masks", str(tmp_path / "m"))
    assert done.returncode == 2 and "--no-segment" in done.stderr, done.stderr
    assert not (tmp_path / "m").exists()


# ------------------------------------------------------------ the camera's clock, the vehicle, the budget


@pytest.fixture(scope="module")
def yawing(tmp_path_factory) -> Path:
    """A turning flight: a clock offset or another vehicle's attitude shows in its ego-motion."""
    out = tmp_path_factory.mktemp("yaw") / "flight"
    generate(out, SimConfig(scenario="hover-yaw", seconds=1.5, seed=5, rig="320x256", n_distractors=0))
    return out


def rows_of(path: Path) -> list[dict]:
    import json

    return [{k: v for k, v in json.loads(line).items() if k != "ms"}
            for line in path.read_text().splitlines()]


def camera_clock(rec: Path, offset_us: int) -> None:
    """frames.csv stamped by a camera clock `offset_us` behind the tlog's (tlog = camera + offset)."""
    lines = (rec / "frames.csv").read_text().splitlines()
    rows = [line.split(",") for line in lines[1:] if line.strip()]
    (rec / "frames.csv").write_text(lines[0] + "\n" + "".join(f"{f},{int(t) - offset_us}\n" for f, t in rows))


def test_a_camera_clock_offset_is_given_and_said(yawing, tmp_path):
    # 300 ms off the tlog's clock replayed as "ok" with an ego-motion 11 px off; with the offset
    # realcheck reports (tlog = camera + 0.3 s) the replay is the one on the tlog's own clock
    assert replay(yawing, tmp_path, "--no-segment").returncode == 0
    truth = rows_of(tmp_path / "r.jsonl")
    rec = broken(yawing, tmp_path, lambda r: camera_clock(r, 300_000))
    assert replay(rec, tmp_path, "--no-segment").returncode == 0
    assert [r["prev_from_cur"] for r in rows_of(tmp_path / "r.jsonl")] != [r["prev_from_cur"] for r in truth]
    done = replay(rec, tmp_path, "--no-segment", "--time-offset-s", "0.3")
    assert done.returncode == 0, done.stderr
    # every field equal, t_us included: the results' times are on the tlog's clock, as live
    assert rows_of(tmp_path / "r.jsonl") == truth
    lines = done.stdout.splitlines()
    assert lines[0].startswith("note: frame times are frames.csv's t_us +0.300000 s (--time-offset-s"), lines
    # said before the replay's first frame, not after the whole replay: the summary comes last
    assert lines[-1].startswith(f"{len(truth)} frames -> "), lines


@pytest.mark.parametrize("args,word", [
    (("--time-offset-s", "nan"), "--time-offset-s must be a finite number"),
    (("--system-id", "0"), "--system-id must be a MAVLink system id 1..255"),
    (("--no-budget",), "--no-budget is for an MCAP log"),
])
def test_replay_flags_a_recording_cannot_honour_are_refused(flight, tmp_path, args, word):
    done = replay(flight, tmp_path, *args)
    assert done.returncode == 2, done.stdout + done.stderr
    assert one_error_line(done).startswith(f"onboard: error: {word}"), done.stderr
    assert not (tmp_path / "r.jsonl").exists()


@pytest.mark.parametrize("args,word", [
    (("--time-offset-s", "0.3"), "--time-offset-s is for a recording folder"),
    (("--system-id", "1"), "--system-id is for a recording folder"),
    (("--no-budget", "--no-segment"), "--no-budget gives every frame the background model"),
])
def test_replay_flags_an_mcap_log_cannot_honour_are_refused(tmp_path, args, word):
    log = tmp_path / "flight.mcap"
    log.write_bytes(b"\x89MCAP0\r\n")  # refused before the log is read
    done = replay(log, tmp_path, *args)
    assert done.returncode == 2, done.stdout + done.stderr
    assert one_error_line(done).startswith(f"onboard: error: {word}"), done.stderr
    assert not (tmp_path / "r.jsonl").exists()


def second_vehicle(rec: Path) -> None:
    """A second vehicle (system 2) on the ground station: its own positions, and attitude at twice
    the rate of ours (so it wins the vote), turning the other way."""
    from pymavlink.dialects.v20 import common

    rx, tx = common.MAVLink(None), common.MAVLink(None, srcSystem=2, srcComponent=1)
    records = []
    for recv_us, pkt in iter_tlog_packets(rec / "telemetry.tlog"):
        records.append((recv_us, pkt))
        for m in rx.parse_buffer(pkt) or []:
            if m.get_type() == "GLOBAL_POSITION_INT":
                g = tx.global_position_int_encode(m.time_boot_ms, m.lat + 50, m.lon, m.alt,
                                                  m.relative_alt, m.vx, m.vy, m.vz, m.hdg)
                records.append((recv_us + 1, bytes(g.pack(tx))))
            elif m.get_type() == "ATTITUDE":
                for k in (0, 1):
                    a = tx.attitude_encode(m.time_boot_ms + 2 * k, m.roll, m.pitch, 1.0 - m.yaw, 0, 0,
                                           -m.yawspeed)
                    records.append((recv_us + 2000 * k + 1, bytes(a.pack(tx))))
    write_tlog(rec / "telemetry.tlog", records)


def test_the_vehicle_of_a_tlog_with_two_is_said_and_can_be_picked(yawing, tmp_path):
    # the second vehicle won the vote and its ego-motion was used without a word
    assert replay(yawing, tmp_path, "--no-segment").returncode == 0
    truth = rows_of(tmp_path / "r.jsonl")
    rec = broken(yawing, tmp_path, second_vehicle)
    done = replay(rec, tmp_path, "--no-segment")
    assert done.returncode == 0, done.stderr
    assert "note: telemetry.tlog holds the attitude/position of 2 systems: used system 2 (" in done.stdout
    assert rows_of(tmp_path / "r.jsonl") != truth
    done = replay(rec, tmp_path, "--no-segment", "--system-id", "1")
    assert done.returncode == 0, done.stderr
    assert rows_of(tmp_path / "r.jsonl") == truth
    assert "used system 1 (" in done.stdout and "--system-id), not 2 (" in done.stdout, done.stdout
    done = replay(rec, tmp_path, "--no-segment", "--system-id", "3")
    assert done.returncode == 2, done.stdout + done.stderr
    line = one_error_line(done)
    assert "--system-id 3: telemetry.tlog holds no message of system 3" in line, line
    assert "vehicle telemetry: 2 (" in line and "), 1 (" in line, line
