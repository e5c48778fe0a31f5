"""Frame-budget policy: what work the next frame may do so the tracker is never delayed.

Theory of operation
-------------------
The live service processes the *newest* frame only (older ones are dropped, never queued), and only
once the telemetry up to ``capture + lookahead`` is in (so attitude is interpolated around the capture
time, ``SyncConfig.lookahead_us``).  Latency goal: a frame's result is out within one frame period of
its capture, so the compute a frame may take is ``headroom × (period − lookahead)`` — the *allowance*.

Before each frame the service asks :meth:`FrameBudget.plan` for a
:class:`~onboard.core.engine.WorkPlan` and afterwards reports the measured compute time with
:meth:`FrameBudget.record`.  Three kinds of frame are measured — full (background + DFT registration),
lean (background without registration, ``refine=False``) and tracker only — and the first that fits
is chosen, in this order:

1. full work, if its estimate fits the allowance;
2. lean work, if its estimate fits the allowance;
3. thinning: background (full if it fits, else lean) on every other frame only, tracker-only frames
   in between, when a background frame still ends before the next frame is due
   (``estimate ≤ headroom × period``: nothing is dropped, half the frames keep the latency goal);
4. tracker only (``segment=False``) — the tracker itself is never skipped or delayed.

Estimates must recover from one slow frame (engine warm-up, a CPU spike from another process):

* the first sample of each kind is a warm-up (allocations, first background frame) and is not used;
* the estimate is the median of the last `window` samples of that kind, so one spike does not stick;
  a kind keeps its work until it has `startup_samples` (3) measured samples, so one spike among the
  very first does not stick either (measured: with a decision on the first sample alone, 2 of 7
  demo runs shed registration for frames 3-19 after one early frame over the allowance);
* an estimate not refreshed for `stale_half_life_frames` frames starts to decay with that
  half-life, so a kind that was too slow once is tried again (probed) after a while: an estimate k
  times the allowance is re-probed about half_life·(1 + log2 k) frames after it was measured (never
  sooner than one half-life, so a kind just over the allowance costs at most one late frame per
  half-life).  A probe replaces the stale samples (they describe another load); one that is still
  too slow costs one late frame and refreshes the estimate.

Until a kind has `startup_samples` measured samples it is assumed to fit (optimism costs at most
that many late frames, once).  Each
plan comes with the notes that go into the frame's ``status`` ("background skipped (budget)",
"registration skipped (budget)"), so every result says what was left out.  A *miss* is a frame whose
compute exceeded the latency allowance without headroom (``period − lookahead``).  Pure: the caller
measures the time; nothing here reads a clock.
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass, field

from .types import WorkPlan

SKIP_BACKGROUND = "background skipped (budget)"
SKIP_REFINE = "registration skipped (budget)"

Kind = tuple[bool, bool]  # (segment, refine)
FULL: Kind = (True, True)
LEAN: Kind = (True, False)
TRACKER: Kind = (False, False)


@dataclass(frozen=True, slots=True)
class BudgetDecision:
    plan: WorkPlan
    notes: tuple[str, ...]
    reason: str = ""  # why this plan: "fits", "thinning", "tracker only", "config"


@dataclass(slots=True)
class BudgetStats:
    frames: int = 0
    misses: int = 0  # frames whose compute exceeded period − lookahead (latency goal missed)
    full: int = 0
    no_refine: int = 0
    tracker_only: int = 0
    thinned: int = 0  # background frames chosen by thinning
    warmups: int = 0  # samples not used for the estimates


@dataclass(slots=True)
class _KindEstimate:
    samples: deque = field(default_factory=lambda: deque(maxlen=5))
    seen: int = 0
    last_frame: int = -1  # frame counter when last measured


def _kind(plan: WorkPlan) -> Kind:
    return (plan.segment, plan.refine and plan.segment)


class FrameBudget:
    """Chooses a WorkPlan per frame from robust compute-time estimates (all in microseconds)."""

    def __init__(self, period_us: int, *, lookahead_us: int = 0, headroom: float = 0.9,
                 ema_alpha: float | None = None, window: int = 5, warmup_samples: int = 1,
                 stale_half_life_frames: float = 15.0, startup_samples: int = 3) -> None:
        if period_us <= 0:
            raise ValueError(f"period_us must be positive, got {period_us}")
        if not 0 <= lookahead_us < period_us:
            raise ValueError(f"lookahead_us must be in [0, period_us), got {lookahead_us}")
        if not 0.0 < headroom <= 1.0:
            raise ValueError(f"headroom must be in (0, 1], got {headroom}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if warmup_samples < 0:
            raise ValueError(f"warmup_samples must be >= 0, got {warmup_samples}")
        if not stale_half_life_frames > 0:
            raise ValueError(f"stale_half_life_frames must be positive, got {stale_half_life_frames}")
        if not 1 <= startup_samples <= window:
            raise ValueError(f"startup_samples must be in [1, window], got {startup_samples}")
        # ema_alpha is accepted for config compatibility; the median window replaced the running mean
        self.period_us = int(period_us)
        self.lookahead_us = int(lookahead_us)
        self.headroom = float(headroom)
        self.window = int(window)
        self.warmup_samples = int(warmup_samples)
        self.half_life_frames = float(stale_half_life_frames)
        self.startup_samples = int(startup_samples)
        self._kinds: dict[Kind, _KindEstimate] = {k: _KindEstimate(deque(maxlen=self.window))
                                                  for k in (FULL, LEAN, TRACKER)}
        self.stats = BudgetStats()
        self._frame = 0
        self._since_segment = 0

    # ------------------------------------------------------------------------------- estimates

    @property
    def allowance_us(self) -> float:
        """Compute a frame may take and still meet the latency goal (with headroom)."""
        return self.headroom * (self.period_us - self.lookahead_us)

    @property
    def throughput_us(self) -> float:
        """Compute a frame may take and still end before the next frame is due (with headroom)."""
        return self.headroom * self.period_us

    def estimate_us(self, plan: WorkPlan) -> float | None:
        """The current (decayed) estimate for this kind of frame; None until measured."""
        k = self._kinds[_kind(plan)]
        if not k.samples:
            return None
        stale = max(0.0, self._frame - 1 - k.last_frame - self.half_life_frames)
        return statistics.median(k.samples) * 0.5 ** (stale / self.half_life_frames)

    def _fits(self, kind: Kind, allowance_us: float) -> bool:
        if self._kinds[kind].seen < self.warmup_samples + self.startup_samples:
            return True  # still starting up: one early spike must not decide (see module doc)
        est = self.estimate_us(WorkPlan(*kind))
        return est is None or est <= allowance_us

    # ------------------------------------------------------------------------------- policy

    def plan(self, base: WorkPlan = WorkPlan()) -> BudgetDecision:
        """The plan for the next frame.  `base` is what the config allows at most."""
        if not base.segment:
            return BudgetDecision(WorkPlan(segment=False, refine=False), (), "config")
        full = FULL if base.refine else LEAN
        lean_notes = (SKIP_REFINE,) if base.refine else ()
        allow = self.allowance_us
        if self._fits(full, allow):
            return BudgetDecision(WorkPlan(*full), (), "fits")
        if full != LEAN and self._fits(LEAN, allow):
            return BudgetDecision(WorkPlan(*LEAN), lean_notes, "fits")
        if self._since_segment >= 1:
            for kind, notes in ((full, ()), (LEAN, lean_notes)):
                if self._fits(kind, self.throughput_us):
                    return BudgetDecision(WorkPlan(*kind), notes, "thinning")
        return BudgetDecision(WorkPlan(segment=False, refine=False), (SKIP_BACKGROUND,), "tracker only")

    def record(self, plan: WorkPlan, compute_us: int, *, reason: str = "") -> None:
        """Report what a frame cost; updates the estimate for its kind and the counters."""
        key = _kind(plan)
        k = self._kinds[key]
        k.seen += 1
        if k.seen <= self.warmup_samples:
            self.stats.warmups += 1
        else:
            if k.samples and self._frame - 1 - k.last_frame >= self.window:
                k.samples.clear()  # a probe after a pause: the old samples describe another load
            k.samples.append(float(compute_us))
            k.last_frame = self._frame
        self._frame += 1
        self.stats.frames += 1
        if compute_us > self.period_us - self.lookahead_us:
            self.stats.misses += 1
        if reason == "thinning":
            self.stats.thinned += 1
        if not plan.segment:
            self.stats.tracker_only += 1
            self._since_segment += 1
        else:
            self._since_segment = 0
            if key[1]:
                self.stats.full += 1
            else:
                self.stats.no_refine += 1


def status_with_notes(engine_status: str, notes: tuple[str, ...] | list[str]) -> str:
    """The status the live service publishes: the engine's own, then the service's notes (budget,
    dropped frames) that the engine did not already give.  Replay applies the logged notes the same
    way, so both give the same text."""
    extra = [n for n in notes if n not in engine_status]
    if not extra:
        return engine_status
    return "; ".join(([] if engine_status == "ok" else [engine_status]) + extra)
