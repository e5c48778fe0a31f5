"""The frame-budget policy with known compute times: order of shedding, warm-up, recovery, probes."""

import pytest

from onboard.core.budget import SKIP_BACKGROUND, SKIP_REFINE, FrameBudget
from onboard.core.engine import WorkPlan

FULL = WorkPlan()
LEAN = WorkPlan(segment=True, refine=False)
TRACK = WorkPlan(segment=False, refine=False)
PERIOD_US = 66_667  # 15 fps
LOOKAHEAD_US = 20_000


def _kind(plan: WorkPlan) -> str:
    return "full" if plan == FULL else "lean" if plan == LEAN else "track"


def _fly(budget: FrameBudget, cost_ms, frames: int) -> list[str]:
    """Run `frames` frames; cost_ms(kind, i) is what the machine takes.  Returns the kinds chosen."""
    out = []
    for i in range(frames):
        d = budget.plan()
        k = _kind(d.plan)
        out.append(k)
        budget.record(d.plan, int(cost_ms(k, i) * 1000), reason=d.reason)
    return out


def test_allowance_is_the_period_minus_the_lookahead():
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US, headroom=0.9)
    assert b.allowance_us == pytest.approx(0.9 * 46_667)
    assert b.throughput_us == pytest.approx(0.9 * 66_667)
    with pytest.raises(ValueError):
        FrameBudget(PERIOD_US, lookahead_us=PERIOD_US)


def test_a_slow_first_frame_is_a_warm_up_not_an_estimate():
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    # the first full frame builds the background model: 300 ms once, then 30 ms
    kinds = _fly(b, lambda k, i: 300 if i == 0 else {"full": 30, "lean": 20, "track": 5}[k], 40)
    assert kinds == ["full"] * 40
    assert b.stats.warmups == 1 and b.stats.misses == 1


def test_one_spike_does_not_stick():
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    kinds = _fly(b, lambda k, i: 250 if i == 10 else 30, 40)  # another process stole the CPU once
    assert kinds == ["full"] * 40


@pytest.mark.parametrize("spike_frame", [1, 2, 3])
def test_one_spike_among_the_first_samples_does_not_stick(spike_frame):
    # the first measured frames of the live demo: one of them over the allowance (a cold cache,
    # another process) used to shed registration for the next ~17 frames
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    kinds = _fly(b, lambda k, i: 80 if i == spike_frame else 30, 40)
    assert kinds == ["full"] * 40
    assert b.stats.misses == 1


def test_sheds_registration_then_thins_then_tracker_only():
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    d = b.plan()
    assert d.plan == FULL and d.notes == ()
    # full does not fit 42 ms, lean does
    kinds = _fly(b, lambda k, i: {"full": 50, "lean": 35, "track": 5}[k], 12)
    # full: warm-up, then three measured samples (the start-up), all too slow
    assert kinds[:5] == ["full"] * 4 + ["lean"]
    assert set(kinds[5:]) == {"lean"}
    assert b.plan().notes == (SKIP_REFINE,)
    # neither fits the latency allowance, but full still ends before the next frame: every other frame
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    kinds = _fly(b, lambda k, i: {"full": 55, "lean": 50, "track": 5}[k], 30)
    steady = kinds[10:]
    assert all(a != b for a, b in zip(steady, steady[1:])) or steady.count("lean") == 1
    assert steady.count("full") >= 9 and steady.count("lean") <= 1  # lean only as a probe
    assert b.stats.thinned >= 9
    # only the lean background ends before the next frame: thinning with lean
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    kinds = _fly(b, lambda k, i: {"full": 90, "lean": 55, "track": 5}[k], 40)
    steady = kinds[10:]
    assert all(a != b for a, b in zip(steady, steady[1:]))  # background every other frame
    assert steady.count("lean") >= 13 and steady.count("full") <= 2  # full only as a rare probe
    # nothing but the tracker fits: tracker only, and it says so
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    _fly(b, lambda k, i: {"full": 150, "lean": 100, "track": 5}[k], 8)
    d = b.plan()
    assert d.plan == TRACK and d.notes == (SKIP_BACKGROUND,)


def test_recovers_full_work_after_a_contended_stretch():
    """Another process hogs the CPU for 2 s: the budget sheds to tracker-only, then (by probing the
    decayed estimates) comes back to full work within a few seconds and stays there."""
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    busy = {"full": 200, "lean": 120, "track": 8}
    calm = {"full": 35, "lean": 25, "track": 5}
    kinds = _fly(b, lambda k, i: (busy if i < 30 else calm)[k], 150)
    assert "track" in kinds[:30]
    back = next(i for i in range(30, 150) if kinds[i] == "full")
    assert back < 30 + 90  # within 6 s at 15 fps
    assert set(kinds[back:]) == {"full"}


def test_at_twice_the_rate_the_tracker_runs_every_frame_and_probes_are_rare():
    b = FrameBudget(33_333, lookahead_us=LOOKAHEAD_US)  # 30 fps
    kinds = _fly(b, lambda k, i: {"full": 45, "lean": 35, "track": 6}[k], 300)
    steady = kinds[10:]
    assert steady.count("track") / len(steady) > 0.9
    probes = len(steady) - steady.count("track")
    assert 0 < probes < 30  # the background is still probed now and then (about once a second)
    assert b.stats.frames == 300


def test_misses_count_frames_over_the_latency_goal():
    b = FrameBudget(PERIOD_US, lookahead_us=LOOKAHEAD_US)
    for ms in (30, 46, 47, 60, 70):
        b.record(FULL, ms * 1000)
    assert b.stats.misses == 3  # 47, 60, 70 ms > 66.7 - 20 ms
