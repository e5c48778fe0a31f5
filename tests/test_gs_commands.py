"""Commands from the page to the vehicle: server-side validation, MAVLink 2 signing, COMMAND_ACK.

The vehicle side is the real sans-I/O CameraComponent behind a UDP socket on 127.0.0.1
(tests/gs_loopback.py)."""

from __future__ import annotations

import asyncio
import http.client
import json
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from pymavlink.dialects.v20 import common as mavlink

from groundstation.cli import open_live_station
from groundstation.commands import (SUPERSEDED, CommandError, CommandSender, parse_key, validate_point,
                                    validate_rectangle)
from gs_loopback import LoopbackOnboard, StationThread
from onboard.config import key_from_file_bytes
from onboard.core.types import CameraModel, SelectTarget, StopTracking

KEY = bytes(range(32))
TRACKING_COMMANDS = (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_CMD_CAMERA_TRACK_POINT,
                     mavlink.MAV_CMD_CAMERA_STOP_TRACKING)


def _tracking_acks(onboard) -> list:
    return [a for a in onboard.acks_out if a[0] in TRACKING_COMMANDS]
CAMERA = CameraModel(width_px=752, height_px=480, fx_px=584.0, fy_px=584.0, cx_px=375.5, cy_px=239.5)


# ------------------------------------------------------------------------------------ pure


@pytest.mark.parametrize("args, why", [
    ((0.1, 0.1, 0.1, 0.3), "empty"),
    ((0.1, 0.2, 0.3, 0.2), "empty"),
    ((float("nan"), 0.1, 0.2, 0.2), "finite"),
    ((0.1, float("inf"), 0.2, 0.2), "finite"),
    ((-0.01, 0.1, 0.2, 0.2), "inside 0..1"),
    ((0.1, 0.1, 1.2, 0.2), "inside 0..1"),
    (("0.1", 0.1, 0.2, 0.2), "number"),
    ((None, 0.1, 0.2, 0.2), "number"),
    ((True, 0.1, 0.2, 0.2), "number"),
])
def test_rectangle_validation_refuses(args, why):
    with pytest.raises(CommandError, match=why):
        validate_rectangle(*args)


def test_rectangle_corners_are_ordered_and_point_checked():
    assert validate_rectangle(0.6, 0.7, 0.4, 0.2) == (0.4, 0.2, 0.6, 0.7)
    assert validate_point(0.5, 0.25, 0.02) == (0.5, 0.25, 0.02)
    with pytest.raises(CommandError, match="inside 0..1"):
        validate_point(0.5, 1.5)


def test_keys():
    assert parse_key(KEY.hex()) == KEY
    # a key file: 64 hex digits (whitespace allowed) or 32 raw bytes, read by the service's rule
    assert key_from_file_bytes((KEY.hex() + "\n").encode()) == KEY
    assert key_from_file_bytes(KEY) == KEY
    assert key_from_file_bytes(b"abc") is None
    with pytest.raises(CommandError, match="64 hex"):
        parse_key("abc")
    with pytest.raises(CommandError, match="32 bytes"):
        parse_key("00" * 16)


def test_signed_command_carries_a_valid_signature():
    sender = CommandSender(target_system=3, key=KEY, initial_timestamp=1000, link_id=4)
    data = sender.command_long(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, (0.1, 0.2, 0.3, 0.4))
    assert data[0] == 0xFD and data[2] & mavlink.MAVLINK_IFLAG_SIGNED
    good = mavlink.MAVLink(None)
    good.signing.secret_key = KEY
    msg = good.parse_buffer(data)[0]
    assert (msg.command, msg.target_system, msg.target_component) == (
        mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 3, 100)
    assert (msg.param1, msg.param2, msg.param3, msg.param4) == pytest.approx((0.1, 0.2, 0.3, 0.4))
    wrong = mavlink.MAVLink(None)
    wrong.signing.secret_key = bytes(32)
    with pytest.raises(mavlink.MAVError, match="signature"):
        wrong.parse_buffer(data)


def test_unsigned_reply_is_rejected_when_signing():
    sender = CommandSender(target_system=1, key=KEY, initial_timestamp=1000)
    plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=100)
    ack = mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0, 0, 0, 0, 0)
    assert sender.parse(ack.pack(plain)) == []
    assert sender.rejected == 1


def test_every_packet_carries_the_next_sequence_number():
    """pymavlink's `pack` leaves `mav.seq` as it is (only `MAVLink.send` advances it): every
    heartbeat, request and command went out as seq 0.  Now each packet has the next number, round
    past 255 to 0, signed packets too (the signature covers the sequence number)."""
    plain, signed = CommandSender(target_system=1), CommandSender(target_system=1, key=KEY, initial_timestamp=1000)
    for sender, key in ((plain, None), (signed, KEY)):
        rx = mavlink.MAVLink(None)
        rx.signing.secret_key = key
        kinds = (sender.heartbeat, lambda: sender.request_message(259),
                 lambda: sender.set_message_interval(263, 200_000),
                 lambda: sender.command_long(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, ()))
        seqs = [rx.parse_char(bytearray(kinds[i % 4]())).get_seq() for i in range(600)]  # past 255, twice
        assert seqs == [i % 256 for i in range(600)], seqs[:8]
        assert rx.total_receive_errors == 0
    assert signed.mav.signing.timestamp > 1000


# ------------------------------------------------------------------------------------ over UDP


def test_a_receiver_counts_no_loss_in_the_stations_packets():
    """What seq 0 on every packet did to a receiver: pymavlink's mavutil (as MAVProxy, mavlink-router
    and an autopilot's link statistics) counted 255 packets lost for each one received from the
    station.  The station's own traffic (heartbeat, requests, commands and their re-sends) over
    UDP to a mavutil connection: consecutive numbers, no loss counted."""
    from pymavlink import mavutil

    vehicle = mavutil.mavlink_connection("udpin:127.0.0.1:0")  # answers no command
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0),
                                     vehicle=f"udpout:127.0.0.1:{vehicle.port.getsockname()[1]}"))
    st.sender.ack_timeout_s = 0.1
    try:
        for _ in range(3):
            status, r = _post(st.server.port, "/api/stop", {})
            assert status == 200 and r["result"] == "timeout" and r["attempts"] == 3, r
        seqs = []
        deadline = time.monotonic() + 5
        while len(seqs) < 12 and time.monotonic() < deadline:
            m = vehicle.recv_match(blocking=True, timeout=0.5)
            if m is not None and m.get_srcSystem() == 255:
                seqs.append(m.get_seq())
        assert len(seqs) >= 12, seqs  # 3 from the link's first turn, 9 for the three stops
        assert seqs == [(seqs[0] + i) % 256 for i in range(len(seqs))], seqs
        assert vehicle.mav_loss == 0
    finally:
        loop.call(st.close())
        loop.stop()
        vehicle.close()


def _command_long(vehicle: socket.socket, codec, command: int, param1: float):
    """The next COMMAND_LONG `command` with `param1` the vehicle's socket receives, and from where
    (heartbeats and requests in between are skipped)."""
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        data, addr = vehicle.recvfrom(4096)
        for m in codec.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_LONG" and m.command == command and m.param1 == pytest.approx(param1):
                return m, addr
    raise AssertionError(f"command {command} (param1 {param1}) never reached the vehicle")


def test_a_second_box_before_the_first_is_acked_answers_the_first_superseded():
    """The operator draws a box, then another before the vehicle ACKed the first: the first
    request got no answer at all (the sender cancelled the first's wait, the web server took the
    CancelledError for its own and closed the connection), and the page saw a network error.  Now
    the first answers at once with "superseded" and the vehicle's ACK answers the second.  The
    vehicle is a plain UDP socket on 127.0.0.1 that ACKs only when the test says so."""
    rect = mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(5)
    codec = mavlink.MAVLink(None)
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0),
                                     vehicle=f"udpout:127.0.0.1:{vehicle.getsockname()[1]}"))
    st.sender.ack_timeout_s = 5.0  # no re-send of the first while the test draws the second
    port = st.server.port
    first_box = {"x1": 0.1, "y1": 0.1, "x2": 0.2, "y2": 0.2}
    second_box = {"x1": 0.5, "y1": 0.5, "x2": 0.6, "y2": 0.6}
    try:
        with ThreadPoolExecutor(2) as pool:
            first = pool.submit(_post, port, "/api/track/rectangle", first_box)
            first_msg, _ = _command_long(vehicle, codec, rect, 0.1)  # out, and unanswered
            second = pool.submit(_post, port, "/api/track/rectangle", second_box)
            status, r = first.result(timeout=5)
            assert status == 200, r
            assert r["result"] == SUPERSEDED and not r["accepted"] and r["attempts"] == 1, r
            assert r["params"] == pytest.approx([0.1, 0.1, 0.2, 0.2])
            msg, station = _command_long(vehicle, codec, rect, 0.5)
            # each box carries its own number in param6, which our camera echoes in result_param2
            assert first_msg.param6 >= 1 and msg.param6 == first_msg.param6 + 1
            camera = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_CAMERA)
            # the first box's answer, late: DENIED, and not the second box's (it was taken for it)
            vehicle.sendto(mavlink.MAVLink_command_ack_message(
                rect, mavlink.MAV_RESULT_DENIED, 0, int(first_msg.param6), 255, 190).pack(camera), station)
            time.sleep(0.3)
            assert not second.done()
            vehicle.sendto(mavlink.MAVLink_command_ack_message(
                rect, mavlink.MAV_RESULT_ACCEPTED, 0, int(msg.param6), 255, 190).pack(camera), station)
            status, r = second.result(timeout=5)
            assert status == 200 and r["result"] == "accepted" and r["accepted"], r
        # the page's line is the second box's: the first's answer did not overwrite it
        s = _state(port)
        assert s["command"]["result"] == "accepted"
        assert s["command"]["params"] == pytest.approx([0.5, 0.5, 0.6, 0.6])
    finally:
        loop.call(st.close())
        loop.stop()
        vehicle.close()


def _post(port: int, path: str, body, content_type: str = "application/json"):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        c.request("POST", path, body=data, headers={"Content-Type": content_type})
        r = c.getresponse()
        return r.status, json.loads(r.read() or b"{}")
    finally:
        c.close()


def _state(port: int) -> dict:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        c.request("GET", "/api/state")
        return json.loads(c.getresponse().read())
    finally:
        c.close()


@pytest.fixture
def link():
    """Ground station (signed) + the onboard camera component responder."""
    loop = StationThread()
    objs = {}

    async def up(ground_key, onboard_key):
        onboard = LoopbackOnboard([], CAMERA, ground_port=9, key=onboard_key)
        await onboard.open()
        duties = asyncio.create_task(onboard._duties())
        st = await open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0),
                                     vehicle=f"udpout:127.0.0.1:{onboard.mav_port}", key=ground_key)
        st.sender.ack_timeout_s = 0.3
        objs.update(onboard=onboard, st=st, duties=duties)
        return onboard, st

    try:
        yield lambda ground_key=KEY, onboard_key=KEY: loop.call(up(ground_key, onboard_key))
    finally:
        async def down():
            objs["duties"].cancel()
            await objs["st"].close()
            objs["onboard"].close()
        if objs:
            loop.call(down())
        loop.stop()


def test_rectangle_point_stop_are_acked_signed(link):
    onboard, st = link()
    port = st.server.port
    status, r = _post(port, "/api/track/rectangle", {"x1": 0.5, "y1": 0.5, "x2": 0.55, "y2": 0.56})
    assert status == 200 and r["result"] == "accepted" and r["accepted"]
    cmd = onboard._pending[-1]
    assert isinstance(cmd, SelectTarget)
    # normalised edges -> pixel-centre box (camera_component: x_px = x_norm * W - 0.5)
    assert (cmd.box.x_px, cmd.box.y_px) == pytest.approx((0.5 * 752 - 0.5, 0.5 * 480 - 0.5))
    assert (cmd.box.w_px, cmd.box.h_px) == pytest.approx((0.05 * 752, 0.06 * 480))
    status, r = _post(port, "/api/track/point", {"x": 0.3, "y": 0.4, "radius": 0.02})
    assert status == 200 and r["result"] == "accepted"
    status, r = _post(port, "/api/stop", {})
    assert status == 200 and r["result"] == "accepted"
    assert isinstance(onboard._pending[-1], StopTracking)
    # too large for the tracker: once the camera has said its size the station refuses it with
    # the onboard's own reason (the component's DENIED would say only "denied"), sending nothing
    _wait_for_image_size(port)
    acks = len(_tracking_acks(onboard))
    status, r = _post(port, "/api/track/rectangle", {"x1": 0.0, "y1": 0.0, "x2": 0.9, "y2": 0.9})
    assert status == 400 and "larger than the trackable size" in r["error"], r
    assert len(_tracking_acks(onboard)) == acks
    # what the station cannot foresee (here a camera with a lower limit) the component DENIEs,
    # and the page is told so
    onboard.component.max_roi_fraction = 0.08
    status, r = _post(port, "/api/track/rectangle", {"x1": 0.0, "y1": 0.0, "x2": 0.1, "y2": 0.1})
    assert status == 200 and r["result"] == "denied"
    assert onboard.rejected == 0 and onboard.mav.signing.goodsig_count >= 4
    assert st.sender.mav.signing.goodsig_count >= 4  # the acks came back signed too
    # the link also learned the camera's size and streams its tracking status; a status sent
    # before the stop reached the component may still be the latest (measured: 'active' on a
    # loaded CI run), so wait for the one after it
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        s = _state(port)
        if s["image_size"] and s["camera_tracking"] and s["camera_tracking"]["status"] == "idle":
            break
        time.sleep(0.05)
    assert s["image_size"] == [752, 480]
    assert s["camera_tracking"]["status"] == "idle"
    assert s["command"]["name"] == "track_rectangle" and s["command"]["result"] == "denied"
    assert s["commands"] == {"enabled": True, "signing": True}
    # and why: the component's STATUSTEXT after its DENIED reaches the page (it said "denied" alone)
    deadline = time.monotonic() + 5
    while _state(port)["command"].get("reason") is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "rectangle denied: larger than the trackable size" in _state(port)["command"]["reason"]


def _wait_for_image_size(port: int) -> None:
    deadline = time.monotonic() + 5
    while _state(port)["image_size"] is None:
        assert time.monotonic() < deadline, "the camera never said its image size"
        time.sleep(0.02)


def test_a_click_selects_the_smallest_box_or_the_one_touching_the_edge(link):
    # the API's default radius is 0 (a click): the onboard's 4 px minimum box, which used to be
    # refused by rounding ("too small (4.0x4.0 px)"); a click near the edge, refused too, now
    # selects the box of the size asked for, shifted inside the image
    onboard, st = link()
    port = st.server.port
    for body in ({"x": 0.5, "y": 0.5}, {"x": 0.5, "y": 0.5, "radius": 0.003}, {"x": 0.5, "y": 0.5, "radius": 0.0}):
        status, r = _post(port, "/api/track/point", body)
        assert status == 200 and r["result"] == "accepted", (body, r)
        box = onboard._pending[-1].box
        side = max(4.0, 2 * body.get("radius", 0.0) * 752)
        assert (box.w_px, box.h_px) == pytest.approx((side, side), abs=1e-3)
        assert (box.cx_px, box.cy_px) == pytest.approx((0.5 * 752 - 0.5, 0.5 * 480 - 0.5), abs=1e-3)
    status, r = _post(port, "/api/track/point", {"x": 0.01, "y": 0.5, "radius": 0.02})  # the page's click
    assert status == 200 and r["result"] == "accepted", r
    box = onboard._pending[-1].box
    assert box.x_px + 0.5 == pytest.approx(0.0, abs=1e-3) and box.w_px == pytest.approx(0.04 * 752, abs=1e-3)
    status, r = _post(port, "/api/track/point", {"x": 1.0, "y": 1.0})
    assert status == 200 and r["result"] == "accepted", r
    box = onboard._pending[-1].box
    assert (box.x_px + 0.5 + box.w_px, box.y_px + 0.5 + box.h_px) == pytest.approx((752, 480), abs=1e-3)
    # a point whose box cannot be tracked is refused with the reason, before it is sent
    _wait_for_image_size(port)
    acks = len(_tracking_acks(onboard))
    status, r = _post(port, "/api/track/point", {"x": 0.5, "y": 0.5, "radius": 0.3})
    assert status == 400 and r["error"].startswith("track point refused: larger than the trackable size"), r
    assert len(_tracking_acks(onboard)) == acks and len(onboard._pending) == 5


def test_the_page_names_the_preview_it_drew_on(link):
    from test_camera_component import ground_has_had

    onboard, st = link()
    ground_has_had(onboard.component, 12, previews=(3, 7))
    body = {"x1": 0.5, "y1": 0.5, "x2": 0.55, "y2": 0.56}
    status, r = _post(st.server.port, "/api/track/rectangle", {**body, "frame": 3})
    assert status == 200 and r["result"] == "accepted"
    assert onboard._pending[-1].frame_index == 3  # not the newer preview 7
    status, r = _post(st.server.port, "/api/track/point", {"x": 0.3, "y": 0.4, "radius": 0.02, "frame": 0})
    assert status == 200 and r["result"] == "accepted" and onboard._pending[-1].frame_index == 0
    status, r = _post(st.server.port, "/api/track/rectangle", body)  # not said: the last preview
    assert status == 200 and onboard._pending[-1].frame_index == 7
    for bad in (-1, 2.5, "3", True):
        status, r = _post(st.server.port, "/api/track/rectangle", {**body, "frame": bad})
        assert status == 400 and "frame" in r["error"], bad
    assert len(onboard._pending) == 3 and onboard.component.stats.selections_stamped == 2


def test_a_command_keeps_the_page_and_the_frame_it_was_drawn_on(link):
    # the state named no sender: a second page's box showed on the first as its own "accepted"
    # (the page says "(another page)"; test_gs_browser); and the frame is what the engine's word
    # on the pick is matched with (link_model.picked_frame)
    from test_camera_component import ground_has_had

    onboard, st = link()
    ground_has_had(onboard.component, 12, previews=(3, 7))
    body = {"x1": 0.5, "y1": 0.5, "x2": 0.55, "y2": 0.56}
    status, r = _post(st.server.port, "/api/track/rectangle", {**body, "frame": 3, "page": "tab-a"})
    assert status == 200 and r["result"] == "accepted", r
    c = _state(st.server.port)["command"]
    assert (c["name"], c["page"], c["result"]) == ("track_rectangle", "tab-a", "accepted")
    assert st.model.command.shown_frame == 3
    status, r = _post(st.server.port, "/api/stop", {"page": "tab-b"})
    assert status == 200 and _state(st.server.port)["command"]["page"] == "tab-b"
    assert st.model.command.shown_frame is None
    status, r = _post(st.server.port, "/api/track/rectangle", body)  # an older page: not said
    assert status == 200 and _state(st.server.port)["command"]["page"] is None
    for bad in ("", "x" * 65, 7, ["tab"]):
        status, r = _post(st.server.port, "/api/track/rectangle", {**body, "page": bad})
        assert status == 400 and r["error"].startswith("page must be a page's name"), (bad, r)
    assert len(onboard._pending) == 3


def test_wrong_key_times_out_and_nothing_reaches_the_engine(link):
    onboard, st = link(ground_key=bytes(32))
    status, r = _post(st.server.port, "/api/track/rectangle", {"x1": 0.5, "y1": 0.5, "x2": 0.55, "y2": 0.56})
    assert status == 200 and r["result"] == "timeout" and r["attempts"] == 3
    assert onboard._pending == [] and onboard.rejected >= 3


@pytest.mark.parametrize("path, body, status, why", [
    ("/api/track/rectangle", {"x1": 0.1, "y1": 0.1, "x2": 0.1, "y2": 0.3}, 400, "empty"),
    ("/api/track/rectangle", b'{"x1": NaN, "y1": 0.1, "x2": 0.2, "y2": 0.3}', 400, "finite"),
    ("/api/track/rectangle", b'{"x1": 1e999, "y1": 0.1, "x2": 0.2, "y2": 0.3}', 400, "finite"),
    ("/api/track/rectangle", {"x1": 0.1, "y1": 0.1, "x2": 1.5, "y2": 0.3}, 400, "inside 0..1"),
    ("/api/track/rectangle", {"x1": 0.1, "y1": 0.1}, 400, "number"),
    ("/api/track/rectangle", [0.1, 0.1, 0.2, 0.2], 400, "object"),
    ("/api/track/point", {"x": -1, "y": 0.5}, 400, "inside 0..1"),
    ("/api/track/rectangle", b"not json", 400, "JSON"),
])
def test_page_commands_are_validated_server_side(link, path, body, status, why):
    onboard, st = link()
    got, r = _post(st.server.port, path, body)
    assert got == status and why in r["error"]
    assert onboard._pending == [] and _tracking_acks(onboard) == []


def _raw_post(port: int, path: str, body: bytes = b"", headers: dict | None = None):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.request("POST", path, body=body, headers=headers or {})
        r = c.getresponse()
        return r.status, json.loads(r.read() or b"{}")
    finally:
        c.close()


def test_commands_need_json_content_type(link):
    onboard, st = link()
    port = st.server.port
    got, r = _post(port, "/api/stop", b"{}", content_type="application/x-www-form-urlencoded")
    assert got == 415 and _tracking_acks(onboard) == []
    # a stop with no body (what a cross-site form or a bare `curl -X POST` sends) was accepted
    for headers in ({}, {"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"},
                    {"Content-Type": "multipart/form-data; boundary=x"}):
        got, r = _raw_post(port, "/api/stop", b"", headers)
        assert got == 415 and "application/json" in r["error"], (headers, got, r)
    for path in ("/api/track/point", "/api/track/rectangle"):
        got, r = _raw_post(port, path, b'{"x": 0.5, "y": 0.5}', {"Content-Type": "text/plain"})
        assert got == 415, path
    assert _tracking_acks(onboard) == [] and onboard._pending == []
    # the page's own stop: JSON, `{}` or empty
    got, r = _raw_post(port, "/api/stop", b"", {"Content-Type": "application/json"})
    assert got == 200 and r["result"] == "accepted"
    got, r = _raw_post(port, "/api/stop", b"{}", {"Content-Type": "application/json; charset=utf-8",
                                                  "Origin": f"http://127.0.0.1:{port}"})
    assert got == 200 and r["result"] == "accepted"


@pytest.mark.parametrize("origin", ["http://evil.example", "http://127.0.0.1:1", "https://127.0.0.1:{port}",
                                    "http://localhost:{port}", "null", "http://127.0.0.1:{port}.evil.example"])
def test_commands_from_another_origin_are_refused(link, origin):
    # a page elsewhere can POST JSON-less requests cross-site (and JSON ones under a permissive
    # preflight); its browser always names it in Origin
    onboard, st = link()
    port = st.server.port
    for path, body in (("/api/stop", b"{}"), ("/api/track/point", b'{"x": 0.5, "y": 0.5}')):
        got, r = _raw_post(port, path, body, {"Content-Type": "application/json",
                                              "Origin": origin.format(port=port)})
        assert got == 403 and "cross-origin" in r["error"], (path, got, r)
    assert _tracking_acks(onboard) == [] and onboard._pending == []


def test_vehicle_telemetry_over_the_link_reaches_the_page(link):
    onboard, st = link()
    port = st.server.port
    deadline = time.monotonic() + 5
    while onboard.peer is None and time.monotonic() < deadline:  # the station's heartbeat opens the path
        time.sleep(0.02)
    autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    autopilot.signing.secret_key = KEY
    autopilot.signing.sign_outgoing = True
    autopilot.signing.timestamp = onboard.mav.signing.timestamp
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)  # another vehicle: ignored
    msgs = [mavlink.MAVLink_global_position_int_message(0, 473977420, 85455940, 500000, 23456, 0, 0, 0, 27000),
            mavlink.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 0, 0, 0, 0, 9),
            mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 16100, -1, 64, 0, 0, 0, 0, 0, 0)]
    for m in msgs:
        onboard.mav_transport.sendto(m.pack(autopilot), onboard.peer)
    onboard.mav_transport.sendto(
        mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 9000, -1, 5, 0, 0, 0, 0, 0, 0).pack(other), onboard.peer)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        v = _state(port)["vehicle"]
        if v["battery_pct"] is not None and v["gps_fix"] is not None and v["altitude_m"] is not None:
            break
        time.sleep(0.05)
    assert v["altitude_m"] == pytest.approx(23.456) and v["yaw_deg"] == pytest.approx(270.0)
    assert (v["gps_fix"], v["satellites"]) == (3, 9)
    assert (v["battery_pct"], v["battery_v"]) == (64.0, pytest.approx(16.1))
    assert v["lat_deg"] == pytest.approx(47.397742)
