"""Frame-budget policy: what work the next frame may do so the tracker is never delayed.

Theory of operation
-------------------
The live service processes the *newest* frame only (older ones are dropped, never queued).  Before each
frame it asks :meth:`FrameBudget.plan` for a :class:`~onboard.core.engine.WorkPlan` and afterwards
reports the measured compute time with :meth:`FrameBudget.record`.  The budget keeps exponential
running means of the compute time of three kinds of frame — full (background + registration),
background without registration, and tracker only — and picks, in this order, the first that fits
``headroom × period``:

1. full work;
2. background without the DFT registration refinement (``refine=False``);
3. background on every other frame only (thinning), tracker-only frames in between;
4. tracker only (``segment=False``) — the tracker itself is never skipped or delayed.

Until a kind has been measured it is assumed to fit (optimism costs at most one late frame, after
which the estimate is real).  Each plan comes with the notes that go into the frame's ``status``
("background skipped (budget)", "registration skipped (budget)"), so every result says what was left
out.  Pure: the caller measures the time; nothing here reads a clock.
"""

from __future__ import annotations

from dataclasses import dataclass

from .engine import WorkPlan

SKIP_BACKGROUND = "background skipped (budget)"
SKIP_REFINE = "registration skipped (budget)"


@dataclass(frozen=True, slots=True)
class BudgetDecision:
    plan: WorkPlan
    notes: tuple[str, ...]


@dataclass(slots=True)
class BudgetStats:
    frames: int = 0
    misses: int = 0  # frames whose compute took longer than one period
    full: int = 0
    no_refine: int = 0
    tracker_only: int = 0


class FrameBudget:
    """Chooses a WorkPlan per frame from running compute-time estimates (all in microseconds)."""

    def __init__(self, period_us: int, *, headroom: float = 0.9, ema_alpha: float = 0.2) -> None:
        if period_us <= 0:
            raise ValueError(f"period_us must be positive, got {period_us}")
        if not 0.0 < headroom <= 1.0:
            raise ValueError(f"headroom must be in (0, 1], got {headroom}")
        if not 0.0 < ema_alpha <= 1.0:
            raise ValueError(f"ema_alpha must be in (0, 1], got {ema_alpha}")
        self.period_us = int(period_us)
        self.headroom = float(headroom)
        self.alpha = float(ema_alpha)
        self.est_us: dict[tuple[bool, bool], float] = {}  # (segment, refine) -> mean compute time
        self.stats = BudgetStats()
        self._since_segment = 0

    @property
    def allowance_us(self) -> float:
        return self.headroom * self.period_us

    def _fits(self, plan: WorkPlan, allowance_us: float) -> bool:
        est = self.est_us.get((plan.segment, plan.refine and plan.segment))
        return est is None or est <= allowance_us

    def plan(self, base: WorkPlan = WorkPlan()) -> BudgetDecision:
        """The plan for the next frame.  `base` is what the config allows at most."""
        allow = self.allowance_us
        if not base.segment:
            return BudgetDecision(WorkPlan(segment=False, refine=False), ())
        full = WorkPlan(segment=True, refine=base.refine)
        if self._fits(full, allow):
            return BudgetDecision(full, ())
        lean = WorkPlan(segment=True, refine=False)
        lean_notes = (SKIP_REFINE,) if base.refine else ()
        if self._fits(lean, allow):
            return BudgetDecision(lean, lean_notes)
        tracker_only = WorkPlan(segment=False, refine=False)
        # thinning: a background frame then a tracker-only frame fit two periods together
        track_est = self.est_us.get((False, False), 0.0)
        lean_est = self.est_us.get((True, False), float("inf"))
        if lean_est + track_est <= 2.0 * allow and self._since_segment >= 1:
            return BudgetDecision(lean, lean_notes)
        return BudgetDecision(tracker_only, (SKIP_BACKGROUND,))

    def record(self, plan: WorkPlan, compute_us: int) -> None:
        """Report what a frame cost; updates the estimate for its kind and the miss counter."""
        key = (plan.segment, plan.refine and plan.segment)
        old = self.est_us.get(key)
        self.est_us[key] = float(compute_us) if old is None else old + self.alpha * (compute_us - old)
        self.stats.frames += 1
        if compute_us > self.period_us:
            self.stats.misses += 1
        if not plan.segment:
            self.stats.tracker_only += 1
            self._since_segment += 1
        else:
            self._since_segment = 0
            if key[1]:
                self.stats.full += 1
            else:
                self.stats.no_refine += 1
