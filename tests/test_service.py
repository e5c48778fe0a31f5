"""The live service end to end on loopback, against a MAVLink client that is not ours (MAVProxy),
and systemd notification."""

import asyncio
import hashlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.config import config_from_dict
from onboard.service import Watchdog, run_service, sd_notify

PASSPHRASE = "teletrack-test"
KEY_HEX = hashlib.sha256(PASSPHRASE.encode()).hexdigest()  # MAVProxy's passphrase -> key rule


# (the frame-budget policy has its own tests: tests/test_budget.py)


# ------------------------------------------------------------------------------------ sd_notify


def test_sd_notify_datagrams(tmp_path):
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(path)
        srv.settimeout(2)
        env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}
        wd = Watchdog(env)
        wd.frame_done(10_000_000)
        wd.frame_done(10_100_000)  # within half the watchdog period: no ping
        wd.frame_done(11_100_000)
        msgs = [srv.recv(100).decode() for _ in range(3)]
    assert msgs[0].startswith("READY=1") and msgs[1:] == ["WATCHDOG=1", "WATCHDOG=1"]
    assert sd_notify("READY=1", env={}) is False


# ------------------------------------------------------------------------------------ live, MAVProxy


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _video(path: Path, n: int = 30, w: int = 160, h: int = 120) -> None:
    rng = np.random.default_rng(0)
    ground = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    ground = cv2.GaussianBlur(ground, (5, 5), 0)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (w, h))
    for k in range(n):
        img = ground.copy()
        cv2.rectangle(img, (40 + k, 50), (52 + k, 58), (255, 255, 255), -1)
        out.write(img)
    out.release()


MAVPROXY = shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) or shutil.which("mavproxy.py")


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install MAVProxy)")
def test_mavproxy_discovers_camera_and_drives_tracking_with_signed_commands(tmp_path):
    _video(tmp_path / "video.avi")
    svc_port, gcs_port, dl_port = _free_port(), _free_port(), _free_port()
    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the downlink's receiver
    ground.bind(("127.0.0.1", dl_port))
    ground.settimeout(0.5)
    cfg = config_from_dict({
        "mavlink": {"connection": f"udpin:127.0.0.1:{svc_port}", "signing_key": KEY_HEX,
                    "request_streams": False},
        "camera": {"source": str(tmp_path / "video.avi"), "width": 160, "height": 120, "fps": 15.0,
                   "loop": True},
        "downlink": {"enabled": True, "port": dl_port},
        "log": {"state_dir": str(tmp_path / "state"), "results_jsonl": str(tmp_path / "results.jsonl")},
        "sync": {"attitude_rates": False},
    }, base_dir=str(tmp_path))
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", gcs_port))
    gcs.setblocking(False)
    rx = mavlink.MAVLink(None)  # MAVProxy forwards our signed packets; the GCS just reads them
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    proc = subprocess.Popen(
        [sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{svc_port}", f"--out=udpout:127.0.0.1:{gcs_port}",
         "--non-interactive", "--no-state", "--default-modules=signing", f"--cmd=signing key {PASSPHRASE}"],
        cwd=tmp_path, env={**os.environ, "MAVLINK20": "1"}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen: dict[str, list] = {}
    services = []

    async def main():
        stop = asyncio.Event()
        svc_task = asyncio.create_task(run_service(cfg, stop=stop, started=services.append))
        mavproxy_addr = None

        async def pump(until, timeout_s):
            nonlocal mavproxy_addr
            async with asyncio.timeout(timeout_s):
                while not until():
                    try:
                        data, addr = gcs.recvfrom(65536)
                    except BlockingIOError:
                        await asyncio.sleep(0.01)
                        continue
                    mavproxy_addr = addr
                    for m in rx.parse_buffer(data) or []:
                        if m.get_srcComponent() == 100 or m.get_type() == "COMMAND_ACK":
                            seen.setdefault(m.get_type(), []).append(m)

        def send(msg):
            buf = bytes(msg.pack(tx))
            tx.seq = (tx.seq + 1) % 256
            gcs.sendto(buf, mavproxy_addr)

        def cmd(command, *p):
            p = list(p) + [0.0] * (7 - len(p))
            send(mavlink.MAVLink_command_long_message(1, 100, command, 0, *p))

        try:
            # discovery: a camera heartbeat from (1, 100) through MAVProxy (its start takes seconds)
            await pump(lambda: any(h.type == mavlink.MAV_TYPE_CAMERA for h in seen.get("HEARTBEAT", [])), 40)
            cmd(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION)
            cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS, 100_000)
            cmd(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 40 / 160, 50 / 120, 53 / 160, 59 / 120)
            await pump(lambda: len(seen.get("COMMAND_ACK", [])) >= 3 and "CAMERA_INFORMATION" in seen and any(
                s.tracking_mode == mavlink.CAMERA_TRACKING_MODE_RECTANGLE
                for s in seen.get("CAMERA_TRACKING_IMAGE_STATUS", [])), 15)
            # unsigned, straight to the service (around MAVProxy): refused and counted, no ack
            direct = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
            buf = bytes(mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0,
                                                             0, 0, 0, 0, 0, 0, 0).pack(direct))
            gcs.sendto(buf, ("127.0.0.1", svc_port))
            n_status = len(seen["CAMERA_TRACKING_IMAGE_STATUS"])
            await pump(lambda: len(seen["CAMERA_TRACKING_IMAGE_STATUS"]) >= n_status + 5, 10)
            # and frames processed: the worker loads the engine and warms the kernels up first
            # (a few seconds; MAVProxy's start used to cover it), and a fresh checkout compiles them
            await pump(lambda: services[0].frames >= 3, 90)
        finally:
            stop.set()
        return await asyncio.wait_for(svc_task, 20)

    try:
        summary = asyncio.run(main())
        print("summary", summary)  # figures for the report (pytest -s)
    finally:
        proc.terminate()
        proc.wait(10)
        gcs.close()
    try:
        datagram = ground.recv(65536)
    finally:
        ground.close()
    assert len(datagram) > 0  # results went down the ground link too
    logs = list((tmp_path / "logs").glob("flight-*.mcap"))
    assert logs  # and into the MCAP log, with the engine it ran, for an exact replay
    from onboard.adapters.mcap_replay import engine_config_from_log, read_flight_mcap

    logged = read_flight_mcap(logs[0]).config
    assert logged["engine_record"] == "complete" and logged["sync"]["attitude_rates"] is False
    assert logged["sync"]["stale_attitude_us"] == 100_000  # a field the TOML left to its default
    assert engine_config_from_log(logged).sync.attitude_rates is False
    acks = {a.command: a.result for a in seen["COMMAND_ACK"]}
    assert acks[mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE] == mavlink.MAV_RESULT_ACCEPTED
    assert acks[mavlink.MAV_CMD_REQUEST_MESSAGE] == mavlink.MAV_RESULT_ACCEPTED
    assert mavlink.MAV_CMD_CAMERA_STOP_TRACKING not in acks  # the unsigned one got no answer
    info = seen["CAMERA_INFORMATION"][0]
    assert info.flags & mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_RECTANGLE
    st = [s for s in seen["CAMERA_TRACKING_IMAGE_STATUS"] if s.tracking_mode == mavlink.CAMERA_TRACKING_MODE_RECTANGLE]
    assert st[-1].tracking_status in (mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR)
    assert np.isnan(st[-1].point_x)
    link = services[0].link
    assert link.stats.refused_unsigned == 1 and link.mav.signing.goodsig_count >= 3
    assert summary.first_heartbeat_s is not None and summary.first_heartbeat_s < 3.0
    assert summary.frames > 0 and summary.latency_p50_ms is not None and summary.commands_accepted >= 3
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert len(lines) == summary.frames
    assert (tmp_path / "state" / "signing.json").exists()


# ------------------------------------------------------------------------------------ journal, no autopilot


class _NoCamera:
    """A frame source that gives no frame: these tests are about the link side."""

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


def _quiet_config(tmp_path, port, **sections):
    return config_from_dict({
        "mavlink": {"connection": f"udpin:127.0.0.1:{port}", "request_streams": False},
        "camera": {"source": str(tmp_path / "none.avi"), "width": 160, "height": 120, "fps": 15.0},
        "log": {"mcap": False, "state_dir": str(tmp_path / "state")},
        **sections,
    }, base_dir=str(tmp_path))


def test_the_journal_says_when_attitude_telemetry_stops_and_when_it_is_back(tmp_path, caplog, compiled_kernels):
    """No autopilot, or telemetry that stops: a warning once (not only "stale attitude" in each
    frame's status), at most one reminder per reminder period, and a line when it is back."""
    import logging
    import time

    caplog.set_level(logging.INFO, logger="onboard.service")
    port = _free_port()
    services = []

    def started(service):
        service.telemetry_quiet_us = 300_000  # 3 s in flight
        service.telemetry_reminder_us = 700_000  # 1 min in flight
        services.append(service)

    def said(text, level="WARNING"):
        return [r.getMessage() for r in caplog.records if r.levelname == level and text in r.getMessage()]

    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    async def attitude_for(seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            ap.sendto(mavlink.MAVLink_attitude_message(int(time.monotonic() * 1e3) % 2**32, 0.1, 0.0, 1.0,
                                                       0, 0, 0).pack(mav), ("127.0.0.1", port))
            await asyncio.sleep(0.02)

    async def until(pred, timeout_s):
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.01)

    async def main():
        stop = asyncio.Event()
        task = asyncio.create_task(run_service(_quiet_config(tmp_path, port), stop=stop, started=started,
                                               frame_source=lambda slot: _NoCamera(),
                                               engine_factory=lambda camera: object()))
        try:
            await until(lambda: said("no attitude telemetry"), 3.0)  # none since the start
            await attitude_for(0.4)
            await until(lambda: said("attitude telemetry on", "INFO"), 1.0)
            n_back = len(said("is back", "INFO"))
            await until(lambda: len(said("no attitude telemetry")) == 2, 2.0)  # stopped again
            await asyncio.sleep(1.0)  # ~50 duty ticks: one reminder, not a line a tick
        finally:
            stop.set()
            await asyncio.wait_for(task, 20)
        return n_back

    try:
        n_back = asyncio.run(main())
    finally:
        ap.close()
    quiet = said("no attitude telemetry")
    assert re.fullmatch(rf"no attitude telemetry on mavlink udpin:127\.0\.0\.1:{port} for 0\.\d s \(none "
                        r"since the start\): frames report stale attitude", quiet[0]), quiet
    assert "none since the start" not in quiet[1]
    assert n_back == 1 and said("is back", "INFO")[0].startswith(
        f"attitude telemetry on mavlink udpin:127.0.0.1:{port} is back (none for "), said("is back", "INFO")
    assert 1 <= len(said("still no attitude telemetry")) <= 2  # reminders: the 0.7 s period, not 20 ms


def test_the_journal_warns_of_quiet_telemetry_after_the_clock_stepped_back(tmp_path, caplog):
    """NTP stepped the clock back 10 min, then the autopilot went quiet: the last ATTITUDE's receive
    time stood 10 min ahead, and the warning came 10 min late."""
    import logging

    from onboard.core.types import AttitudeSample
    from onboard.service import Service

    caplog.set_level(logging.INFO, logger="onboard.service")
    service = Service(_quiet_config(tmp_path, _free_port()))
    t_us = service.start_us + 1_000_000
    service._queue_input(t_us, None, [AttitudeSample(t_us, None, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))])
    stepped = t_us - 600_000_000
    for k in range(41):  # 4 s of 0.1 s duty ticks after the step
        service._watch_telemetry(stepped + k * 100_000)
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and " for 3.0 s: frames report stale attitude" in warned[0], warned


def test_a_ground_host_that_does_not_resolve_leaves_the_service_running(tmp_path, monkeypatch, caplog):
    """`[downlink] host` that does not resolve: the service ran into an ExceptionGroup
    (socket.gaierror) and exited; now it runs without the downlink and says why."""
    import logging

    real_getaddrinfo = socket.getaddrinfo

    def getaddrinfo(host, *args, **kwargs):  # the resolver, without depending on this host's DNS
        if host == "nosuchhost.invalid":
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return real_getaddrinfo(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    caplog.set_level(logging.INFO, logger="onboard")
    port = _free_port()
    services = []

    async def main():
        stop = asyncio.Event()
        task = asyncio.create_task(run_service(
            _quiet_config(tmp_path, port, downlink={"enabled": True, "host": "nosuchhost.invalid", "port": 14600}),
            stop=stop, started=services.append, frame_source=lambda slot: _NoCamera(),
            engine_factory=lambda camera: object()))
        async with asyncio.timeout(5):
            while not (services and services[0].link.connected.is_set()
                       and services[0].downlink.state != "starting"):
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        assert not task.done()  # running, without the ground
        stop.set()
        return await asyncio.wait_for(task, 20)

    summary = asyncio.run(main())
    why = "host nosuchhost.invalid does not resolve (Name or service not known)"
    assert summary.downlink_state == f"down: {why}"
    warnings = [r.getMessage() for r in caplog.records
                if r.levelname == "WARNING" and r.name == "onboard.adapters.downlink"]
    assert len(warnings) == 1 and f"downlink to nosuchhost.invalid:14600 down: {why}" in warnings[0], warnings


def test_the_stop_line_rounds_to_one_decimal_and_names_the_log():
    from onboard.service import ServiceSummary
    from onboard.service_cli import stop_line

    fields = dict(frames=932, budget_misses=227, dropped_frames=79, latency_p50_ms=25.973499999999998,
                  latency_p99_ms=63.335480000000004, compute_p50_ms=12.0, background_skipped=0,
                  commands_accepted=0, commands_denied=0, commands_refused_signing=0, heartbeats_sent=5,
                  status_sent=0, telemetry_events=0, first_heartbeat_s=0.5,
                  log_files=("/var/log/teletrack/flight-20250101-000000.mcap",), downlink_state="up")
    assert stop_line(ServiceSummary(**fields)) == (
        "stopped: 932 frames, 227 budget misses, 79 dropped, latency p50 26.0 ms p99 63.3 ms, "
        "log /var/log/teletrack/flight-20250101-000000.mcap")
    none = {**fields, "frames": 0, "latency_p50_ms": None, "latency_p99_ms": None, "log_files": (),
            "downlink_state": "down: host g.invalid does not resolve (Name or service not known)"}
    assert stop_line(ServiceSummary(**none)) == (
        "stopped: 0 frames, 227 budget misses, 79 dropped, latency p50 n/a p99 n/a, "
        "downlink down: host g.invalid does not resolve (Name or service not known), "
        "no MCAP log ([log] mcap = false)")
    ignored = {**fields, "telemetry_ignored": 12}
    assert "79 dropped, latency p50 26.0 ms p99 63.3 ms, 12 telemetry messages not from the " \
           "autopilot followed, log " in stop_line(ServiceSummary(**ignored))
    refused = {**fields, "link_send_errors": 3, "results_lines_dropped": 2}
    assert "3 MAVLink datagrams refused by the system, 2 results_jsonl lines not written, log " \
        in stop_line(ServiceSummary(**refused))
    reopened = {**fields, "corrupt_frames": 4, "camera_read_failures": 3}
    assert "4 corrupt frames not processed, 3 camera reads failed (reopened), log " \
        in stop_line(ServiceSummary(**reopened))


@pytest.mark.parametrize("camera, expected", [
    ({"focal_length_mm": 4.4, "sensor_width_mm": 6.17, "sensor_height_mm": 4.55}, (4.4, 6.17, 4.55)),
    ({}, (3.5, 3.68, 2.76)),  # the section's defaults are a lens and a sensor too
    ({"fx": 200.0, "fy": 200.0, "focal_length_mm": 4.4}, None),  # in pixels: no lens, no sensor
])
def test_camera_information_reports_the_configured_lens_and_sensor(tmp_path, camera, expected):
    """CAMERA_INFORMATION said NaN for focal length and sensor size although [camera] gave them:
    the service built its camera component without them."""
    from onboard.service import Service

    cfg = config_from_dict({
        "mavlink": {"connection": f"udpin:127.0.0.1:{_free_port()}", "request_streams": False},
        "camera": {"source": "none.avi", "width": 160, "height": 120, "fps": 15.0, **camera},
        "log": {"mcap": False, "state_dir": str(tmp_path / "state")},
    }, base_dir=str(tmp_path))
    svc = Service(cfg, engine_factory=lambda camera: object())
    try:
        info = svc.component.camera_information(svc.start_us)
        info = mavlink.MAVLink(None).decode(bytearray(info.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=100))))
    finally:
        svc._executor.shutdown(wait=False)
    got = (info.focal_length, info.sensor_size_h, info.sensor_size_v)
    if expected is None:
        assert all(np.isnan(v) for v in got), got
    else:
        assert got == pytest.approx(expected), got
    assert (info.resolution_h, info.resolution_v) == (160, 120)


# ------------------------------------------------------------------------------------ outputs


def _result(frame: int, *, track=None, score=0.9):
    from onboard.core.types import Box, FrameResult

    return FrameResult(frame, 1_000_000 + frame * 66_667, None, track or Box(10, 10, 8, 8), score,
                       None, (), 3.0, "ok")


def _strict(line: str) -> dict:
    """json.loads that refuses NaN/Infinity, as JSON does (Python's json takes them)."""
    def refuse(word):
        raise ValueError(f"not JSON: {word}")

    return json.loads(line, parse_constant=refuse)


def test_results_jsonl_is_appended_to_by_a_restart(tmp_path):
    """`[log] results_jsonl` was opened "w" at every start: a watchdog restart mid-flight wiped
    the lines written before it.  A restart's lines follow on (frame numbers from 0 again), and a
    line a power cut left unfinished does not swallow the next run's first line."""
    from onboard.service import JsonlSink

    path = tmp_path / "results.jsonl"
    first = JsonlSink(path)
    for k in range(3):
        first.send(_result(k), latency_ms=40.0)
    first.close()
    with open(path, "a", encoding="utf-8") as f:
        f.write('{"frame": 3, "t_us"')  # the power went mid-line
    again = JsonlSink(path)
    again.send(_result(0), latency_ms=41.5)
    again.close()
    lines = path.read_text().splitlines()
    assert [_strict(ln)["frame"] for ln in lines[:3]] == [0, 1, 2] and lines[3] == '{"frame": 3, "t_us"'
    assert _strict(lines[4]) == {**_result(0).to_json_dict(), "latency_ms": 41.5}


def test_a_nan_in_a_result_is_written_as_null_not_as_invalid_json(tmp_path):
    """The results file's writer had no allow_nan=False: a NaN box or score went out as a bare
    NaN, which is not JSON (`onboard replay` refuses to write one); allow_nan=False alone would
    have raised and ended the service.  The demo's results-live.jsonl is written the same way."""
    from onboard.core.types import Box
    from onboard.demo import _write_jsonl
    from onboard.service import JsonlSink

    bad = _result(0, track=Box(float("nan"), 10, 8, 8), score=float("nan"))
    path = tmp_path / "results.jsonl"
    sink = JsonlSink(path)
    sink.send(bad, latency_ms=float("inf"))
    sink.close()
    d = _strict(path.read_text())
    assert d["track"] == [None, 10, 8, 8] and d["score"] is None and d["latency_ms"] is None
    _write_jsonl(tmp_path / "demo.jsonl", [{**bad.to_json_dict(), "latency_ms": 40.0, "pose": {"height_m": 1.0}}])
    assert _strict((tmp_path / "demo.jsonl").read_text()) == {**d, "latency_ms": 40.0}  # and no pose
    # and a replay's results.jsonl, which raised on it after the whole replay
    from onboard.replay import write_results

    write_results(tmp_path / "replayed.jsonl", [bad])
    assert _strict((tmp_path / "replayed.jsonl").read_text()) == {
        k: v for k, v in d.items() if k != "latency_ms"}


def test_the_flight_log_never_writes_over_an_earlier_flight(tmp_path):
    """Log names are flight-YYYYmmdd-HHMMSS.mcap: a companion without a real-time clock boots to
    the same saved time (and a restart can come within the second), and the file was opened "wb"
    over the earlier flight's."""
    import time

    from onboard.adapters.mavlink import companion_now_us
    from onboard.service import Service

    logs = tmp_path / "logs"
    logs.mkdir()
    now_s = companion_now_us() / 1e6
    earlier = [logs / f"flight-{time.strftime('%Y%m%d-%H%M%S', time.gmtime(now_s + d))}.mcap" for d in (0, 1)]
    for f in earlier:  # this second's name and the next's: the service is built within them
        f.write_bytes(b"an earlier flight")
    cfg = config_from_dict({
        "mavlink": {"connection": f"udpin:127.0.0.1:{_free_port()}", "request_streams": False},
        "camera": {"source": "none.avi", "width": 160, "height": 120, "fps": 15.0},
        "log": {"dir": str(logs), "state_dir": str(tmp_path / "state")},
    }, base_dir=str(tmp_path))
    svc = Service(cfg, engine_factory=lambda camera: object())
    try:
        svc.log.close()
    finally:
        svc._executor.shutdown(wait=False)
    written = Path(svc.log.state.files[0])
    assert written.parent == logs and written not in earlier and written.stem.endswith("-2")
    assert all(f.read_bytes() == b"an earlier flight" for f in earlier)


def test_live_results_carry_latency_and_the_vehicle_position(tmp_path, compiled_kernels):
    """The live service against a simulated autopilot (ATTITUDE 50 Hz, GLOBAL_POSITION_INT 10 Hz)
    and camera, with the downlink, `[log] results_jsonl` and the MCAP log on.  The results file
    had no `latency_ms` (written before the latency was known); the downlink's lat_deg/lon_deg
    were always null and /vehicle/location never written, though the fixes went through the
    service to the engine."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from onboard.adapters.mavlink import companion_now_us
    from onboard.adapters.mcap_replay import read_flight_mcap
    from onboard.faults.flight import CAMERA, HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG, HoverFlight
    from onboard.faults.live_rig import LiveAutopilot, SyntheticCamera
    from onboard.results_jsonl import results_line
    from onboard.wire import ResultMessage, WireDecoder

    port, dl_port = _free_port(), _free_port()
    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ground.bind(("127.0.0.1", dl_port))
    ground.setblocking(False)
    ap_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cfg = config_from_dict({
        "mavlink": {"connection": f"udpin:127.0.0.1:{port}", "request_streams": False},
        "camera": {"width": CAMERA.width_px, "height": CAMERA.height_px, "fx": CAMERA.fx_px, "fps": CAMERA.fps},
        "downlink": {"enabled": True, "port": dl_port},
        "log": {"dir": str(tmp_path / "logs"), "state_dir": str(tmp_path / "state"),
                "results_jsonl": str(tmp_path / "results.jsonl")},
    }, base_dir=str(tmp_path))
    decoder = WireDecoder()
    down: list[ResultMessage] = []
    services = []

    def drain_ground():
        while True:
            try:
                data = ground.recv(65536)
            except BlockingIOError:
                return
            down.extend(m for m in decoder.feed(data) if isinstance(m, ResultMessage))

    async def main():
        flight = HoverFlight(t0_us=companion_now_us())
        ap = LiveAutopilot(flight, lambda b: ap_sock.sendto(b, ("127.0.0.1", port)))
        stop = asyncio.Event()
        svc = asyncio.create_task(run_service(
            cfg, stop=stop, started=services.append,
            frame_source=lambda slot: SyntheticCamera(slot, flight, seconds=120.0)))
        ap_task = asyncio.create_task(ap.run())
        try:
            async with asyncio.timeout(90):
                while not (services and services[0].frames >= 25):
                    drain_ground()
                    await asyncio.sleep(0.02)
        finally:
            stop.set()
            ap_task.cancel()
        summary = await asyncio.wait_for(svc, 30)
        await asyncio.sleep(0.1)
        drain_ground()
        return summary

    try:
        summary = asyncio.run(main())
    finally:
        ground.close()
        ap_sock.close()
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert len(lines) == summary.frames
    rows = [_strict(ln) for ln in lines]
    assert all(r["latency_ms"] > 0 for r in rows)
    # the same lines as the demo writes from the MCAP's /results: one latency, one writer
    logged = read_flight_mcap(summary.log_files[0]).results
    assert lines == [results_line(r) for r in logged]

    located = [m for m in down if m.lat_deg is not None]
    assert down and len(located) >= len(down) // 2 and all(m.lat_deg is not None for m in down[-5:])
    assert all(m.lat_deg == pytest.approx(HOME_LAT_DEG, abs=1e-3) and m.lon_deg == pytest.approx(HOME_LON_DEG)
               for m in located)
    with open(summary.log_files[0], "rb") as f:
        fixes = [d for _, _, _, d in make_reader(f, decoder_factories=[DecoderFactory()])
                 .iter_decoded_messages(topics=["/vehicle/location"])]
    assert len(fixes) >= len(logged) // 2
    assert all(fx.latitude == pytest.approx(HOME_LAT_DEG, abs=1e-3) and fx.longitude == pytest.approx(HOME_LON_DEG)
               and fx.altitude == pytest.approx(HOME_ALT_M + 12.0) for fx in fixes)


def test_the_vehicle_position_follows_the_syncs_choice_of_fix():
    """GLOBAL_POSITION_INT first, GPS_RAW_INT while it is stale; no fix (fix type, 0/0) and a
    fix older than the stale limit are not a position."""
    from onboard.core.settings import SyncConfig
    from onboard.core.types import PositionSample
    from onboard.service import VehicleFix

    def fix(recv_us, lat, source="fused", fix_type=3, lon=8.0):
        return PositionSample(recv_us, None, lat, lon, 500.0, 10.0, source, fix_type=fix_type)

    v = VehicleFix(SyncConfig())  # stale_position_us 1 s
    assert v.at(0) is None
    v.feed([fix(1_000_000, 47.0), fix(1_100_000, 47.5, "gps"), fix(1_200_000, 0.0, lon=0.0),
            fix(1_300_000, 46.0, fix_type=1)])
    assert v.at(1_500_000) == (47.0, 8.0, 500.0)  # the fused one: neither the 0/0 nor the 2D fix
    assert v.at(2_050_000) == (47.5, 8.0, 500.0)  # fused stale: raw GPS
    assert v.at(2_200_000) is None
    assert VehicleFix(SyncConfig(position_source="gps")).at(0) is None


def test_results_jsonl_may_be_a_pipe(tmp_path):
    """A results file that is a FIFO (a consumer reading the lines live): the append mode's
    tell() raised at start-up, the unit restarted it every 2 s, and each start left a stub MCAP.
    check-config does not open it to try (a FIFO without a reader blocks the open)."""
    import threading

    from onboard.config import folder_problems
    from onboard.service import JsonlSink

    fifo = tmp_path / "results.fifo"
    os.mkfifo(fifo)
    cfg = config_from_dict({"log": {"dir": str(tmp_path / "logs"), "results_jsonl": str(fifo)}},
                           base_dir=str(tmp_path))
    assert folder_problems(cfg) == []
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    sink = JsonlSink(fifo)
    sink.send(_result(0), latency_ms=40.0)
    sink.close()
    reader.join(10)
    assert _strict(got[0].decode()) == {**_result(0).to_json_dict(), "latency_ms": 40.0}


class _FrameBurst:
    """A frame source of `n` small frames at `fps` (the first stamped `first_ahead_us` ahead of the
    clock), then the end of the source, as a file camera ends."""

    def __init__(self, slot, n: int = 20, fps: float = 30.0, first_ahead_us: int = 0,
                 size: tuple[int, int] = (160, 120)) -> None:
        import threading

        self.slot, self.n, self.fps, self.first_ahead_us = slot, n, fps, first_ahead_us
        self.size = size  # (width, height) of the frames, the config's 160x120 unless told
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        import time

        from onboard.adapters.mavlink import companion_now_us
        from onboard.core.types import Frame

        rng = np.random.default_rng(1)
        try:
            for k in range(self.n):
                if self._stop.is_set():
                    break
                image = rng.integers(0, 255, (self.size[1], self.size[0], 3), dtype=np.uint8)
                self.slot.put(Frame(k, companion_now_us() + (self.first_ahead_us if k == 0 else 0), image))
                time.sleep(1.0 / self.fps)
        finally:
            self.slot.close()


def _run_burst(cfg, **burst):
    services = []

    async def main():
        stop = asyncio.Event()
        return await asyncio.wait_for(run_service(cfg, stop=stop, started=services.append,
                                                  frame_source=lambda slot: _FrameBurst(slot, **burst)), 20)

    return asyncio.run(main()), services[0]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full on this system")
def test_a_results_file_on_a_full_disk_drops_its_lines_and_the_flight_goes_on(tmp_path, caplog, compiled_kernels):
    """`[log] results_jsonl` on a full card (or one remounted read-only): the write's OSError ended
    the service, and a restarted unit again at its first line.  The lines are dropped, counted in
    the stop line and said once in the journal; every frame is still processed."""
    import logging

    from onboard.service_cli import stop_line

    caplog.set_level(logging.INFO, logger="onboard")
    summary, _ = _run_burst(_quiet_config(tmp_path, _free_port(), log={
        "mcap": False, "state_dir": str(tmp_path / "state"), "results_jsonl": "/dev/full"}))
    # (a frame put while the worker still warms up may be replaced by the next: dropped, counted)
    assert summary.frames + summary.dropped_frames == 20 and summary.frames >= 10
    assert summary.results_lines_dropped == summary.frames
    said = [r.getMessage() for r in caplog.records if "results file /dev/full" in r.getMessage()]
    assert len(said) == 1 and "No space left on device" in said[0], said
    assert f"{summary.frames} results_jsonl lines not written" in stop_line(summary)


def test_a_results_file_filling_up_is_said_once_with_its_first_reason(tmp_path, caplog):
    """A card filling up cuts one line short ("written in part"), then refuses the next (ENOSPC):
    two journal lines for one run of failures, where the README says once."""
    import errno
    import logging

    from onboard.core.types import FrameResult
    from onboard.service import JsonlSink

    class Filling:
        def __init__(self):
            self.calls = 0

        def write(self, data):
            self.calls += 1
            if self.calls == 1:
                return len(data) // 2
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            pass

    caplog.set_level(logging.INFO, logger="onboard")
    sink = JsonlSink(tmp_path / "results.jsonl")
    sink._f.close()
    sink._f = Filling()
    result = FrameResult(frame=0, t_us=1, prev_from_cur=None, track=None, score=None, window=None,
                         objects=(), ms=1.0, status="ok")
    for _ in range(3):
        sink.send(result)
    said = [r.getMessage() for r in caplog.records if "results file" in r.getMessage()]
    assert sink.dropped_lines == 3 and len(said) == 1 and "written in part" in said[0], said


def test_a_frame_stamped_ahead_by_a_clock_step_is_not_waited_for(tmp_path, compiled_kernels):
    """The wall clock stepped back (NTP, chrony, a GPS time source) between a frame's capture and
    its processing: the service waited out the step (here 60 s) for telemetry "still to come"
    before it took the frame; it waits at most the lookahead."""
    import time

    t0 = time.monotonic()
    summary, _ = _run_burst(_quiet_config(tmp_path, _free_port()), first_ahead_us=60_000_000)
    assert summary.frames >= 1 and time.monotonic() - t0 < 15.0


def test_the_watchdog_is_fed_after_the_clock_steps_back(tmp_path):
    """A backward step of the clock left the last ping "in the future": no WATCHDOG=1 until the
    clock caught up, and systemd killed the unit after WatchdogSec."""
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(path)
        srv.settimeout(2)
        wd = Watchdog({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
        wd.frame_done(1_000_000_000)
        wd.frame_done(1_000_000_000 - 600_000_000)  # ten minutes back
        wd.frame_done(1_000_000_000 - 600_000_000 + 1_100_000)
        msgs = [srv.recv(100).decode() for _ in range(3)]
    assert msgs[0].startswith("READY=1") and msgs[1:] == ["WATCHDOG=1", "WATCHDOG=1"]
    assert wd.pings == 3


def test_a_camera_whose_capture_ends_mid_flight_exits_for_a_restart(tmp_path, compiled_kernels):
    """The capture thread ended (an OpenCV exception it could not recover from) and the service
    took it for the end of a file: a clean exit, which systemd's Restart=on-failure does not
    restart, and the flight went on without the service.  Only a file played to its end
    (`CameraReader.file_ended`) ends the service cleanly; anything else is EX_TEMPFAIL."""
    from onboard.service import CameraEnded

    class _DyingCapture(_FrameBurst):
        file_ended = False

        class stats:
            last_error = "retrieve() raised cv2.error: unsupported format"
            read_failures = 2  # the reads that failed before it (each reopened the camera)

    services = []

    async def main():
        stop = asyncio.Event()
        return await asyncio.wait_for(run_service(
            _quiet_config(tmp_path, _free_port()), stop=stop, started=services.append,
            frame_source=lambda slot: _DyingCapture(slot, n=5)), 20)

    with pytest.raises(CameraEnded) as ei:
        asyncio.run(main())
    assert ei.value.exit_status == os.EX_TEMPFAIL
    assert str(ei.value) == (f"camera {tmp_path / 'none.avi'}: the capture ended (retrieve() raised "
                             "cv2.error: unsupported format); exiting for a restart")
    assert services[0].frames + services[0].slot.dropped == 5 and services[0].frames >= 1
    # counted in the stop line too: only the journal's once-a-minute warning said so
    assert services[0].summary().camera_read_failures == 2


def test_a_first_start_compiles_the_kernels_in_a_child_process(tmp_path):
    """A start that compiled numba's kernels in the service kept ~145 MB more resident for the
    rest of its run (VmRSS 490-496 MB against 345-368 MB).  With an empty kernel cache the
    service's warm-up now has a child compile them: the service itself compiles nothing, and
    loads them from the cache the child wrote."""
    cache = tmp_path / "numba"
    cache.mkdir()
    script = (
        "from numba.core import event\n"
        "from onboard.core.settings import EngineConfig\n"
        "from onboard.core.types import CameraModel\n"
        "from onboard.kernel_warm_up import WarmUpChild\n"
        "from onboard.service import warm_up_compute\n"
        "with event.install_recorder('numba:compile') as rec:\n"
        "    warm_up_compute(CameraModel(160, 120, 150.0, 150.0, 79.5, 59.5), EngineConfig(),\n"
        "                    child=WarmUpChild())\n"
        "print('compiled here', len(rec.buffer))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "compiled here 0", done.stdout + done.stderr
    assert list(cache.rglob("*.nbc"))  # written by the child


def test_a_stopped_warm_up_child_is_a_stop_not_a_failure():
    """systemd signals the whole unit on a stop: the child's SIGTERM read as a failed warm-up, a
    warning and then a compile in the service's own process.  A stop before the child starts
    keeps it from starting."""
    import signal
    import threading
    import time

    from onboard.core.settings import EngineConfig
    from onboard.core.types import CameraModel
    from onboard.kernel_warm_up import WarmUpChild, WarmUpStopped

    camera = CameraModel(160, 120, 150.0, 150.0, 79.5, 59.5)
    early = WarmUpChild()
    early.stop()
    with pytest.raises(WarmUpStopped):
        early.run(camera, EngineConfig())
    child = WarmUpChild()
    got: list = []

    def run():
        try:
            got.append(child.run(camera, EngineConfig()))
        except WarmUpStopped as exc:
            got.append(exc)

    worker = threading.Thread(target=run)
    worker.start()
    deadline = time.monotonic() + 10
    while child._proc is None and time.monotonic() < deadline:
        time.sleep(0.005)
    child._proc.send_signal(signal.SIGTERM)  # as systemd's stop does, before the service's own
    worker.join(30)
    assert len(got) == 1 and isinstance(got[0], WarmUpStopped), got


def test_each_frame_says_when_the_telemetry_is_another_systems_autopilot(tmp_path, compiled_kernels):
    """[mavlink] system_id 2, the autopilot system 1 (a second vehicle on a router heard before
    ours, or the key set wrong): the link follows it, and its poses were used with every frame
    "ok" and one journal warning.  Each frame now says whose telemetry it is."""
    from onboard.faults import UdpAutopilotLink, run_live

    run = run_live(tmp_path, UdpAutopilotLink(), seconds=2.0, mav={"system_id": 2})
    assert len(run.results) >= 10
    note = "telemetry from system 1, not [mavlink] system_id 2"
    posed = [r for r in run.results if r.pose is not None]  # once its telemetry came, that is
    assert len(posed) >= 10 and all(note in r.status for r in posed), [r.status for r in posed[:5]]
    assert run.results[-1].status == note  # nothing else wrong with the frame


def test_a_stopped_flight_log_is_said_as_stopped_in_the_stop_line():
    """A log stopped before its first file (below `[log] min_free_mb` at the start) read "no
    MCAP log ([log] mcap = false)" with mcap = true, and one stopped mid-flight "log FILE", as if
    the file held the whole flight."""
    from onboard.service import ServiceSummary, describe_log
    from onboard.service_cli import stop_line

    fields = dict(frames=10, budget_misses=0, dropped_frames=0, latency_p50_ms=20.0, latency_p99_ms=30.0,
                  compute_p50_ms=12.0, background_skipped=0, commands_accepted=0, commands_denied=0,
                  commands_refused_signing=0, heartbeats_sent=5, status_sent=0, telemetry_events=0,
                  first_heartbeat_s=0.5, mcap=True)
    floor = "stopped: free disk space 2 MB below floor 200 MB"
    assert stop_line(ServiceSummary(**fields, log_state=floor)).endswith(
        ", log stopped: free disk space 2 MB below floor 200 MB before its first file")
    assert stop_line(ServiceSummary(**fields, log_state=floor, log_files=("/l/a.mcap", "/l/a_001.mcap"))).endswith(
        ", log stopped: free disk space 2 MB below floor 200 MB after /l/a_001.mcap (2 files)")
    assert stop_line(ServiceSummary(**fields, log_state="closed", log_files=("/l/a.mcap",))).endswith(", log /l/a.mcap")
    assert describe_log((), mcap=True, state=floor) == (
        "log stopped: free disk space 2 MB below floor 200 MB before its first file")  # the start line
    assert describe_log((), mcap=True, state="recording") == "log on"


def test_frames_of_another_size_than_the_config_are_said_and_counted(tmp_path, caplog, compiled_kernels):
    """A source giving 320x240 to a config of 160x120: every frame was "corrupt frame: size ..." in
    its result, while the journal stayed silent and the 100-frame and stop lines looked healthy.
    One warning naming both sizes and the keys (repeats held back, as retries are), and a count."""
    import logging

    from onboard.service_cli import stop_line

    caplog.set_level(logging.INFO, logger="onboard.service")
    summary, _ = _run_burst(_quiet_config(tmp_path, _free_port()), size=(320, 240), n=115, fps=50.0)
    assert summary.frames >= 100 and summary.corrupt_frames == summary.frames
    said = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "not processed" in r.getMessage()]
    assert said == [f"camera {tmp_path / 'none.avi'}: frames not processed: size 320x240 is not the camera's "
                    "160x120 ([camera] width = 160, height = 120): set them to the source's 320x240, or have "
                    "the source scale its frames to 160x120 (GStreamer: videoscale ! "
                    "video/x-raw,width=160,height=120); each such frame is counted, and its result says so"], said
    assert f", {summary.frames} corrupt frames not processed, " in stop_line(summary)
    periodic = [r.getMessage() for r in caplog.records if r.getMessage().startswith("100 frames, ")]
    assert len(periodic) == 1 and ", 100 corrupt (not processed)" in periodic[0], periodic
