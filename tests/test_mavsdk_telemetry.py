"""`[mavlink] source = "mavsdk"`: the telemetry through MAVSDK (mavsdk 4.x, the native binding) from a
real MAVLink autopilot peer (pymavlink, UDP on 127.0.0.1): attitude with its body rates, position."""

from __future__ import annotations

import asyncio
import math
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from onboard.adapters.mavlink import MavsdkTelemetry, mavsdk_telemetry_problem
from onboard.core.types import AttitudeSample, PositionSample
from onboard.sim.live import free_udp_port

MAVSDK_PROBLEM = mavsdk_telemetry_problem()  # the native binding, as test_mavsdk_interop requires it
pytestmark = pytest.mark.skipif(MAVSDK_PROBLEM is not None, reason=MAVSDK_PROBLEM or "")

ROLL, PITCH, YAW = 0.10, -0.05, 1.00           # rad
RATES = (0.02, -0.03, 0.40)                     # rad/s, body
LAT, LON, ALT_M, REL_M = 47.3977, 8.5456, 488.0, 12.0
VELOCITY_NED = (1.5, -0.5, 0.25)                # m/s


def _autopilot(port: int, stop: threading.Event) -> None:
    """A multirotor's MAVLink at 50 Hz: HEARTBEAT (1 Hz), ATTITUDE, GLOBAL_POSITION_INT (10 Hz)."""
    link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                      dialect="common")
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        boot_ms = int((time.monotonic() - t0) * 1e3)
        if k % 50 == 0:
            link.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink.MAV_STATE_ACTIVE)
        link.mav.attitude_send(boot_ms, ROLL, PITCH, YAW, *RATES)
        if k % 5 == 0:
            vx, vy, vz = (round(v * 100) for v in VELOCITY_NED)  # cm/s
            link.mav.global_position_int_send(boot_ms, int(LAT * 1e7), int(LON * 1e7), int(ALT_M * 1e3),
                                              int(REL_M * 1e3), vx, vy, vz, int(math.degrees(YAW) * 100))
        k += 1
        time.sleep(0.02)
    link.close()


def test_mavsdk_telemetry_gives_the_attitude_with_its_body_rates_and_the_position():
    port = free_udp_port()
    stop = threading.Event()
    peer = threading.Thread(target=_autopilot, args=(port, stop), daemon=True)
    peer.start()

    async def collect() -> tuple[list[AttitudeSample], list[PositionSample]]:
        attitudes, positions = [], []
        source = MavsdkTelemetry(f"udpin://127.0.0.1:{port}", timeout_s=10.0)

        async def read() -> None:
            async for _, event in source:
                (attitudes if isinstance(event, AttitudeSample) else positions).append(event)
                if len(attitudes) >= 40 and len(positions) >= 5:
                    return

        await asyncio.wait_for(read(), timeout=30.0)
        return attitudes, positions

    try:
        attitudes, positions = asyncio.run(collect())
    finally:
        stop.set()
        peer.join(5)
    a = attitudes[-1]
    assert (a.roll_rad, a.pitch_rad, a.yaw_rad) == pytest.approx((ROLL, PITCH, YAW), abs=1e-5)
    # the autopilot's time of each ATTITUDE (time_boot_ms), for the clock mapping
    boots = [s.boot_us for s in attitudes]
    assert all(b is not None and b % 1000 == 0 for b in boots) and boots == sorted(boots)
    assert 15_000 <= (boots[-1] - boots[0]) / (len(boots) - 1) <= 30_000  # the peer's 50 Hz
    assert all(p.boot_us is None for p in positions)  # MAVSDK's Position has no time
    # both streams come from the same ATTITUDE: nearly every Euler sample finds its rates
    paired = [s.body_rates_rad_s for s in attitudes if s.body_rates_rad_s is not None]
    assert len(paired) >= 0.8 * len(attitudes)
    assert paired[-1] == pytest.approx(RATES, abs=1e-6)
    print("attitude samples", len(attitudes), "with rates", len(paired))
    p = positions[-1]
    assert (p.lat_deg, p.lon_deg) == pytest.approx((LAT, LON), abs=1e-6)
    assert p.relative_alt_m == pytest.approx(REL_M, abs=1e-3)
    # and the velocity MAVSDK hands over separately, paired back (the height filter's climb rate)
    assert (p.vn_m_s, p.ve_m_s, p.vd_m_s) == pytest.approx(VELOCITY_NED, abs=1e-6)
    assert sum(q.vd_m_s is not None for q in positions) >= 0.8 * len(positions)


def test_an_update_takes_its_partner_received_with_it_before_or_after():
    source = MavsdkTelemetry("udpin://127.0.0.1:1", pair_us=5_000)
    # MAVSDK's order: the angles, then the same ATTITUDE's rates 0.1-0.5 ms later
    assert source.euler_received(1_000_000, 10.0, 0.0, 90.0) == []
    [a] = source.rates_received(1_000_400, 0.1, 0.2, 0.3)
    assert a.recv_us == 1_000_000 and a.body_rates_rad_s == (0.1, 0.2, 0.3) and a.boot_us is None
    assert a.yaw_rad == pytest.approx(math.pi / 2) and a.roll_rad == pytest.approx(math.radians(10.0))
    # the other order pairs too
    assert source.rates_received(1_020_000, 0.4, 0.5, 0.6) == []
    [b] = source.euler_received(1_020_300, 10.0, 0.0, 90.0, boot_us=55_000_000)
    assert b.body_rates_rad_s == (0.4, 0.5, 0.6) and b.boot_us == 55_000_000
    # angles whose rates never come go out alone: after the wait, or with the next angles
    assert source.euler_received(1_040_000, 10.0, 0.0, 90.0) == []
    assert source.attitude.flush(1_042_000) == []  # still waiting
    [c] = source.attitude.flush(1_045_000)
    assert c.recv_us == 1_040_000 and c.body_rates_rad_s is None
    source.euler_received(1_060_000, 10.0, 0.0, 90.0)
    [d] = source.euler_received(1_080_000, 11.0, 0.0, 90.0)
    assert d.recv_us == 1_060_000 and d.body_rates_rad_s is None
    # rates too old for the angles are not theirs; a corrupt rate pairs as none
    [e] = source.rates_received(1_090_000, 0.1, 0.2, 0.3)  # releases the 1_080_000 angles alone
    assert e.recv_us == 1_080_000 and e.body_rates_rad_s is None
    assert source.euler_received(1_100_000, 10.0, 0.0, 90.0) == []
    [f] = source.rates_received(1_100_100, float("nan"), 0.2, 0.3)
    assert f.body_rates_rad_s is None
    # a position and its velocity pair the same way, by themselves
    assert source.position_received(1_100_200, 47.0, 8.0, 500.0, 12.0) == []
    [g] = source.velocity_received(1_100_300, 1.0, 2.0, -0.5)
    assert (g.lat_deg, g.relative_alt_m, g.vn_m_s, g.ve_m_s, g.vd_m_s) == (47.0, 12.0, 1.0, 2.0, -0.5)
    assert g.boot_us is None and g.source == "fused"


def _run_service_for(cfg, seconds: float):
    """The live service for `seconds`; -> (the Service, its summary)."""
    from onboard.service import run_service

    services = []

    async def main():
        stop = asyncio.Event()
        task = asyncio.create_task(run_service(cfg, stop=stop, started=services.append))
        await asyncio.sleep(seconds)
        stop.set()
        return await asyncio.wait_for(task, 60)

    summary = asyncio.run(main())
    return services[0], summary


def _service_config(tmp_path, mavsdk_url: str):
    from test_service import _video

    from onboard.config import config_from_dict

    _video(tmp_path / "video.avi")
    return config_from_dict({
        "mavlink": {"connection": f"udpin:127.0.0.1:{free_udp_port()}", "request_streams": False,
                    "source": "mavsdk", "mavsdk_url": mavsdk_url},
        "camera": {"source": str(tmp_path / "video.avi"), "width": 160, "height": 120, "fps": 15.0,
                   "loop": True},
        "log": {"state_dir": str(tmp_path / "state"), "results_jsonl": str(tmp_path / "results.jsonl")},
    }, base_dir=str(tmp_path))


def test_the_service_runs_on_mavsdk_telemetry_from_a_real_autopilot_peer(tmp_path, compiled_kernels):
    import json

    port = free_udp_port()
    stop = threading.Event()
    peer = threading.Thread(target=_autopilot, args=(port, stop), daemon=True)
    peer.start()
    try:
        service, summary = _run_service_for(_service_config(tmp_path, f"udpin://127.0.0.1:{port}"), 6.0)
    finally:
        stop.set()
        peer.join(5)
    assert service.mavsdk_failures == 0
    assert summary.frames > 20 and summary.telemetry_events > 100
    rows = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    # from MAVSDK's discovery on (a second or two in, later on a loaded machine) every frame has
    # its ego-motion from the attitude and position
    first = next(i for i, r in enumerate(rows) if r["prev_from_cur"] is not None)
    after = rows[first:]
    assert len(after) >= 20 and all(r["prev_from_cur"] is not None for r in after)
    # (a loaded machine may add the budget's notes, never a telemetry one)
    assert not any(w in r["status"] for r in after for w in ("attitude", "position", "height"))
    print("frames", len(rows), "from the first with ego-motion", len(after), "statuses",
          sorted({r["status"] for r in rows}))
    # the flight log holds MAVSDK's telemetry (it held none: a log of no use to a replay), and its
    # replay gives the live results again
    from onboard.adapters.mcap_replay import read_flight_mcap, replay_mcap_file, result_mismatches
    from onboard.replay import ReplayOptions

    from mcap.reader import make_reader

    [log_file] = summary.log_files
    flight = read_flight_mcap(log_file)
    with open(log_file, "rb") as f:
        logged = sum(1 for _ in make_reader(f).iter_messages(topics=["/engine/telemetry"]))
    assert logged == summary.telemetry_events > 100
    replayed = replay_mcap_file(log_file, ReplayOptions())
    assert sum(r.prev_from_cur is not None for r in replayed) == len(after)
    assert result_mismatches(replayed, list(flight.results)) == []


def test_a_mavsdk_link_that_fails_is_retried_and_the_service_keeps_running(tmp_path, compiled_kernels, caplog):
    # a serial device that is not there: MAVSDK refuses the connection at once
    service, summary = _run_service_for(_service_config(tmp_path, "serial:///dev/teletrack-none:57600"), 3.0)
    assert service.mavsdk_failures >= 1
    assert summary.frames > 10  # the camera and the engine went on, with the telemetry stale
    assert "mavsdk telemetry on serial:///dev/teletrack-none:57600" in caplog.text
    import json

    rows = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert rows and all(r["prev_from_cur"] is None and r["status"] != "ok" for r in rows)
    print("statuses", sorted({r["status"] for r in rows}))
