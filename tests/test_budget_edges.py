"""What test_budget.py left unpinned (found by mutating the core): the status words of a plan
the config (not the budget) limited, the merge of the budget's notes into the engine's status,
the thinning counter, and the exact edges of "fits" and "miss"."""

from onboard.core.budget import SKIP_BACKGROUND, SKIP_REFINE, FrameBudget, status_with_notes
from onboard.core.engine import WorkPlan

FULL = WorkPlan()
LEAN = WorkPlan(segment=True, refine=False)
TRACK = WorkPlan(segment=False, refine=False)


def _fly(budget, cost_ms, frames, base=WorkPlan()):
    out = []
    for i in range(frames):
        d = budget.plan(base)
        out.append(d)
        kind = "full" if d.plan == FULL else "lean" if d.plan == LEAN else "track"
        budget.record(d.plan, int(cost_ms[kind] * 1000), reason=d.reason)
    return out


def test_what_the_config_left_out_is_not_said_to_be_skipped_by_the_budget():
    b = FrameBudget(66_667, lookahead_us=20_000)
    d = b.plan(TRACK)
    assert (d.plan, d.notes, d.reason) == (TRACK, (), "config")
    # the config allows no registration and lean does not fit: thinning or tracker-only, but
    # never "registration skipped (budget)" (the budget skipped none)
    decisions = _fly(b, {"full": 90, "lean": 55, "track": 5}, 30, base=LEAN)
    assert all(SKIP_REFINE not in d.notes for d in decisions)
    assert {d.plan for d in decisions} == {LEAN, TRACK}
    assert all(d.notes == ((SKIP_BACKGROUND,) if d.plan == TRACK else ()) for d in decisions)


def test_the_budget_notes_join_the_engine_status_once_and_replace_ok():
    assert status_with_notes("ok", ()) == "ok"
    assert status_with_notes("ok", (SKIP_REFINE,)) == "registration skipped (budget)"
    assert status_with_notes("ok", (SKIP_BACKGROUND, "2 frames dropped")) == \
        "background skipped (budget); 2 frames dropped"
    assert status_with_notes("stale height (900 ms)", (SKIP_BACKGROUND,)) == \
        "stale height (900 ms); background skipped (budget)"
    # the engine already said it (replay applies the logged notes again): not twice
    said = "no ego-motion; background skipped (budget)"
    assert status_with_notes(said, (SKIP_BACKGROUND,)) == said


def test_thinned_counts_only_the_background_frames_chosen_by_thinning():
    b = FrameBudget(66_667, lookahead_us=20_000)
    _fly(b, {"full": 30, "lean": 20, "track": 5}, 40)
    assert b.stats.thinned == 0 and b.stats.full == 40
    b = FrameBudget(66_667, lookahead_us=20_000)
    decisions = _fly(b, {"full": 55, "lean": 50, "track": 5}, 30)
    assert b.stats.thinned == sum(d.reason == "thinning" for d in decisions) > 0
    assert b.stats.thinned < sum(d.plan.segment for d in decisions)  # the start-up ones "fit"


def test_an_estimate_equal_to_the_allowance_fits_and_a_frame_of_exactly_it_is_no_miss():
    b = FrameBudget(50_000, lookahead_us=10_000, headroom=1.0)  # allowance exactly 40 ms
    kinds = [d.plan for d in _fly(b, {"full": 40, "lean": 30, "track": 5}, 20)]
    assert kinds == [FULL] * 20
    assert b.stats.misses == 0
    b.record(FULL, 40_001)
    assert b.stats.misses == 1
