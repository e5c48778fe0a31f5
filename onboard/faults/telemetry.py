"""Telemetry faults on the flight rig, in simulated time: GPS dropout and glitch, all telemetry
lost for a while, packet disorder, autopilot reboot, companion clock steps."""

from __future__ import annotations

import dataclasses
import random
from typing import Iterable

from pymavlink.dialects.v20 import common as mavlink

from onboard.faults.flight import CAMERA, M_PER_DEG_LAT, FlightRun, HoverFlight, Packet, fly, retime
from onboard.faults.report import FaultRow


# --------------------------------------------------------------------------------------------
# Telemetry faults (flight rig, simulated time)

SLOW_CAMERA = dataclasses.replace(CAMERA, fps=5.0)  # long outages: staleness is in time, not frames


def _window(run: FlightRun, a_s: float, b_s: float) -> list[int]:
    return [k for k, t in enumerate(run.frame_times_s) if a_s <= t < b_s]


def _flagged(run: FlightRun, ks: Iterable[int]) -> int:
    return sum(run.results[k].status != "ok" for k in ks)


def _recovery_s(run: FlightRun, end_s: float, tol_px: float = 0.5) -> float | None:
    """Time from the fault's end to the first frame from which every frame is ok and within tol."""
    good_from = None
    for k in range(len(run.results) - 1, -1, -1):
        e = run.ego_error_px[k]
        if run.results[k].status == "ok" and e is not None and e <= tol_px:
            good_from = k
        else:
            break
    if good_from is None:
        return None
    return max(0.0, run.frame_times_s[good_from] - end_s)


def _max_err(run: FlightRun, ks: Iterable[int]) -> float:
    vals = [run.ego_error_px[k] for k in ks if run.ego_error_px[k] is not None]
    return max(vals) if vals else float("nan")


def fault_gps_dropout(outage_s: float = 10.0) -> FaultRow:
    f = HoverFlight(camera=SLOW_CAMERA)
    a, b, total = 2.0, 2.0 + outage_s, outage_s + 6.0
    pk = [p for p in f.packets(total)
          if not (p.kind == "GLOBAL_POSITION_INT" and f.t0_us + a * 1e6 <= p.recv_us < f.t0_us + b * 1e6)]
    run = fly(f, pk, total)
    during = _window(run, a + 1.0, b)  # positions are stale after 1 s (sync.stale_position_us)
    flagged = _flagged(run, during)
    rec = _recovery_s(run, b)
    ok = flagged == len(during) and rec is not None and rec <= 1.0 and _flagged(run, _window(run, 0, a)) == 0
    sample = next((run.results[k].status for k in during), "")
    return FaultRow("telemetry", f"GPS dropout {outage_s:g} s",
                    f"{flagged}/{len(during)} outage frames flagged ({sample!r}); ego-motion predicted "
                    f"by the position filter (max error {_max_err(run, during):.2f} px); recovered "
                    f"{rec if rec is None else f'{rec:.1f}'} s after the fix returned",
                    "no frame; positions only", ok,
                    {"frames_flagged": flagged, "outage_frames": len(during), "recovery_s": rec,
                     "max_ego_error_px": _max_err(run, during)})


def fault_telemetry_gap(gap_s: float = 1.85) -> FaultRow:
    """Every stream stops for `gap_s` (an autopilot reboot, a radio or router dropout), ending
    between two frames: the first fresh pose is paired with the previous frame's held one, and
    the whole gap's motion lands on that frame.  Telemetry-only ego-motion (no segmentation), so
    the image refinement does not hide a wrong pair."""
    from onboard.core.engine import EngineConfig

    f = HoverFlight(camera=SLOW_CAMERA, speed_m_s=2.0)
    a, b, total = 2.0, 2.0 + gap_s, 6.0
    pk = [p for p in f.packets(total) if not f.t0_us + a * 1e6 <= p.recv_us < f.t0_us + b * 1e6]
    run = fly(f, pk, total, engine_config=dataclasses.replace(EngineConfig(), segment=False))
    ks = _window(run, a, b + 1.0)
    bad = [k for k in ks if run.ego_error_px[k] is not None and run.ego_error_px[k] > 1.0]
    unflagged_bad = [k for k in bad if run.results[k].status == "ok"]
    rec = _recovery_s(run, b)
    ok = not unflagged_bad and rec is not None and rec <= 1.0
    first = next((run.results[k].status for k in ks if "previous frame's stale pose" in run.results[k].status), "")
    return FaultRow("telemetry", f"all telemetry lost for {gap_s:g} s (reboot, radio dropout)",
                    f"{_flagged(run, ks)} frames flagged; {len(bad)} with > 1 px ego error (max "
                    f"{_max_err(run, ks):.1f} px), {len(unflagged_bad)} of them unflagged; the first "
                    f"after it: {first[:70]!r}; recovered {rec if rec is None else f'{rec:.1f}'} s after",
                    "telemetry of the gap", ok,
                    {"frames_over_1px": len(bad), "unflagged_over_1px": len(unflagged_bad),
                     "max_ego_error_px": _max_err(run, ks), "recovery_s": rec,
                     "first_after": first})


def fault_gps_glitch(jump_m: float = 30.0, dur_s: float = 1.0) -> FaultRow:
    f = HoverFlight()
    a, b, total = 2.0, 2.0 + dur_s, 5.0
    mav = mavlink.MAVLink(None)
    pk = [retime(mav, p, lat_shift_deg=jump_m / M_PER_DEG_LAT)
          if p.kind == "GLOBAL_POSITION_INT" and f.t0_us + a * 1e6 <= p.recv_us < f.t0_us + b * 1e6 else p
          for p in f.packets(total)]
    run = fly(f, pk, total)
    ks = _window(run, a, b + 1.5)
    bad = [k for k in ks if run.ego_error_px[k] is not None and run.ego_error_px[k] > 1.0]
    unflagged_bad = [k for k in bad if run.results[k].status == "ok"]
    rec = _recovery_s(run, b)
    ok = not unflagged_bad and rec is not None and rec <= 2.0
    statuses = sorted({run.results[k].status for k in ks if run.results[k].status != "ok"})
    return FaultRow("telemetry", f"GPS glitch {jump_m:g} m for {dur_s:g} s",
                    f"{_flagged(run, ks)} frames flagged ({'; '.join(statuses)[:90]!r}); max ego error "
                    f"{_max_err(run, ks):.1f} px, {len(unflagged_bad)} frames > 1 px unflagged; "
                    f"recovered {rec if rec is None else f'{rec:.1f}'} s after",
                    f"{len(bad)} frames with > 1 px ego error", ok,
                    {"frames_over_1px": len(bad), "unflagged_over_1px": len(unflagged_bad),
                     "max_ego_error_px": _max_err(run, ks), "recovery_s": rec})


def fault_packet_disorder(seed: int = 0) -> FaultRow:
    """Reordered within 30 ms, 5 % duplicated, 5 % delayed 200 ms (arrive late, out of order)."""
    f = HoverFlight()
    total = 5.0
    rnd = random.Random(seed)
    pk = f.packets(total)
    out: list[Packet] = []
    for p in pk:
        q = Packet(p.recv_us + rnd.randint(0, 30_000), p.data, p.kind)
        if rnd.random() < 0.05:
            q = Packet(q.recv_us + 200_000, q.data, q.kind)
        out.append(q)
        if rnd.random() < 0.05:
            out.append(Packet(q.recv_us + rnd.randint(0, 20_000), p.data, p.kind))
    out.sort(key=lambda p: p.recv_us)
    run = fly(f, out, total)
    ks = range(1, len(run.results))
    flagged = _flagged(run, ks)
    err = _max_err(run, ks)
    ok = err < 0.5 and run.decoder_errors == 0
    return FaultRow("telemetry", "packets reordered (30 ms), 5 % duplicated, 5 % delayed 200 ms",
                    f"every frame processed, {flagged} flagged; max ego error {err:.2f} px",
                    "nothing", ok, {"frames_flagged": flagged, "max_ego_error_px": err,
                                    "duplicates": len(out) - len(pk)})


def fault_autopilot_reboot(at_s: float = 2.0) -> FaultRow:
    f = HoverFlight()
    total = at_s + 3.0
    mav = mavlink.MAVLink(None)
    shift = -(f.boot0_us + int(at_s * 1e6)) + 1_000_000  # boot clock restarts at 1 s
    pk = [retime(mav, p, boot_shift_us=shift) if p.recv_us >= f.t0_us + at_s * 1e6 else p
          for p in f.packets(total)]
    run = fly(f, pk, total)
    ks = _window(run, at_s, total)
    rec = _recovery_s(run, at_s)
    err = _max_err(run, ks)
    ok = rec is not None and rec <= 1.5 and err < 1.0
    return FaultRow("telemetry", "autopilot reboot (time_boot_ms restarts)",
                    f"clock mapper restarted ({run.clock_resets} reset), {_flagged(run, ks)} frames "
                    f"flagged, max ego error {err:.2f} px, recovered {rec if rec is None else f'{rec:.1f}'} s after",
                    "nothing", ok, {"clock_resets": run.clock_resets, "max_ego_error_px": err,
                                    "recovery_s": rec})


def fault_clock_step(step_s: float = 2.0, at_s: float = 2.0) -> FaultRow:
    """The companion clock jumps (NTP/GPS time arriving): receive times and frame times move alike."""
    f = HoverFlight()
    total = at_s + 3.0
    step_us = int(step_s * 1e6)
    cut = f.t0_us + int(at_s * 1e6)
    pk = [Packet(p.recv_us + step_us, p.data, p.kind) if p.recv_us >= cut else p for p in f.packets(total)]
    run = fly(f, pk, total, frame_shift_us=lambda t: step_us if t >= at_s else 0)
    ks = _window(run, at_s, total)
    rec = _recovery_s(run, at_s)
    err = _max_err(run, [k for k in ks if run.frame_times_s[k] > at_s + 0.01])
    ok = rec is not None and rec <= 1.5
    return FaultRow("telemetry", f"companion clock step {step_s:+g} s",
                    f"clock mapper reset {run.clock_resets}x, {_flagged(run, ks)} frames flagged, max ego "
                    f"error after the step {err:.2f} px, recovered {rec if rec is None else f'{rec:.1f}'} s after",
                    "nothing", ok, {"clock_resets": run.clock_resets, "max_ego_error_px": err, "recovery_s": rec})
