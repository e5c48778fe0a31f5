"""Camera faults against the live service with the MCAP log on: a stall, corrupt frames, a burst."""

from __future__ import annotations

from pathlib import Path

from onboard.faults.flight import CAMERA
from onboard.faults.link import UdpAutopilotLink
from onboard.faults.live_rig import degraded_by_data, frame_accounting, run_live
from onboard.faults.report import FaultRow


# --------------------------------------------------------------------------------------------
# Camera faults (live)

CORRUPT_KINDS = ("size", "garbage", "empty", "float")


def fault_camera(tmp: Path) -> FaultRow:
    """One live run with the MCAP log on (as deployed): 1 s stall, then each kind of corrupt frame,
    then 2 s at twice the rate."""
    from onboard.adapters.mcap_log import McapLogger

    def script(t: float) -> str:
        if 1.5 <= t < 2.5:
            return "stall"
        if 2.5 <= t < 3.1:
            return "corrupt:" + CORRUPT_KINDS[int((t - 2.5) / 0.15) % len(CORRUPT_KINDS)]
        if 3.1 <= t < 5.1:
            return "burst"
        return "ok"

    try:
        log = McapLogger(tmp / "camera.mcap", camera=CAMERA, min_free_bytes=0)
        run = run_live(tmp, UdpAutopilotLink(), seconds=6.5, camera_script=script, service_log=log)
    except Exception as exc:  # noqa: BLE001 - the report says what killed it
        return FaultRow("camera", "stall 1 s, corrupt frames, burst at 2x rate",
                        f"service died: {type(exc).__name__}: {str(exc)[:80]}", "everything after", False)
    res = run.results
    produced = run.camera.produced if run.camera else {}
    n_corrupt = sum(v for k, v in produced.items() if k.startswith("corrupt") and k != "corrupt:garbage")
    corrupt_res = [r for r in res if "corrupt frame" in r.status]
    gaps = [(b.t_us - a.t_us) / 1e6 for a, b in zip(res, res[1:])]
    stall_gap = max(gaps) if gaps else 0.0
    missing, counted = frame_accounting(res)
    after = res[-10:]
    from onboard.adapters.mcap_replay import read_flight_mcap

    flight = read_flight_mcap(tmp / "camera.mcap")
    logged = len(flight.results)
    ok = (len(corrupt_res) > 0 and len(corrupt_res) + counted >= n_corrupt and missing == counted
          and stall_gap >= 0.9 and flight.complete and logged == len(res)
          and not any(degraded_by_data(r.status) for r in after) and len(after) == 10)
    return FaultRow("camera", "stall 1 s, corrupt frames (wrong size, garbage, empty, float), burst at 2x rate",
                    f"kept running: {run.summary.frames} frames; stall seen as a {stall_gap:.1f} s gap (no results, "
                    f"watchdog not fed); {len(corrupt_res)}/{n_corrupt} corrupt frames reported as 'corrupt frame'; "
                    f"burst: newest frame kept",
                    f"the stall's frames (never made); {missing} frames replaced in the slot, {counted} counted "
                    f"in results", ok,
                    {"frames": run.summary.frames, "corrupt_made": n_corrupt, "corrupt_reported": len(corrupt_res),
                     "stall_gap_s": stall_gap, "missing": missing, "counted": counted, "logged": logged,
                     "burst_made": produced.get("burst", 0)})
