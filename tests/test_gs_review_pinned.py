"""Pinned behaviour of the post-flight review that the mutation round found untested
(groundstation/review.py).  Hand-built flights: no log, no browser."""

from __future__ import annotations

from pathlib import Path

from groundstation.review import ReviewFlight


def _result(frame: int, status: str = "ok", ms: float = 5.0) -> dict:
    return {"frame": frame, "t_us": frame * 100_000, "track": None, "score": None, "window": None,
            "objects": [], "objects_dropped": 0, "ms": ms, "status": status, "height_m": None,
            "yaw_deg": None, "lat_deg": None, "lon_deg": None, "budget_flags": [], "latency_ms": None}


def test_a_frame_whose_plan_skipped_one_step_counts_as_budget_skipped():
    # the plan alone says it (an onboard whose status did not note the skip)
    f = ReviewFlight(Path("x.mcap"), [_result(0), _result(1), _result(2)], None,
                     plans={0: {"segment": True, "refine": True}, 1: {"segment": False, "refine": True},
                            2: {"segment": False, "refine": False}})
    assert f.series()["budget_skipped"] == [0, 1, 1]


def test_a_status_budget_note_counts_as_budget_skipped_without_a_plan():
    f = ReviewFlight(Path("x.mcap"), [_result(0), _result(1, "background skipped (budget)")], None)
    assert f.series()["budget_skipped"] == [0, 1]


def test_the_same_word_said_again_after_a_gap_is_a_second_mark():
    lost = "tracker: lost: low score for too long"
    results = [_result(0, lost), _result(1, lost), _result(2), _result(3), _result(4, lost)]
    marks = ReviewFlight(Path("x.mcap"), results, None).marks()["outcomes"]
    assert [(m["kind"], m["frame"], m["pos"], m["frames"]) for m in marks] == [
        ("lost", 0, 0, 2), ("lost", 4, 4, 1)]
