"""Behaviours a mutation review found untested: FrameBudget refuses a headroom above 1."""

import pytest

from onboard.core.budget import FrameBudget


@pytest.mark.parametrize("headroom", [0.0, -0.5, 1.01, 2.0])
def test_a_headroom_outside_0_1_is_refused(headroom):
    """A headroom above 1 plans more compute than a frame period holds: every frame "fits"
    and is late.  (check-config refuses it in [budget]; the replay and the tests build
    FrameBudget directly.)"""
    with pytest.raises(ValueError, match=r"headroom must be in \(0, 1\]"):
        FrameBudget(66_667, headroom=headroom)


def test_a_headroom_of_one_plans_the_whole_period():
    b = FrameBudget(50_000, lookahead_us=10_000, headroom=1.0)
    assert (b.allowance_us, b.throughput_us) == (40_000.0, 50_000.0)
