"""Ground-station receiver over real UDP sockets on 127.0.0.1, observed through the HTTP state endpoint:
loss, reordering, duplicates, garbage, preview reassembly, link-loss alarm and its recovery; and the
vehicle link's sending: a name looked up and retried, an IPv6 vehicle (on ::1), a refused send."""

from __future__ import annotations

import http.client
import json
import random
import socket
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import pytest
from pymavlink.dialects.v20 import common as mavlink

from groundstation.cli import open_live_station
from gs_loopback import StationThread
from onboard.wire import (PreviewMessage, ResultMessage, StatusMessage, encode_preview, encode_result,
                          encode_status)


def _result(frame: int, *, status: str = "ok", track=(100.0, 80.0, 24.0, 16.0)) -> ResultMessage:
    return ResultMessage(frame=frame, t_us=1_000_000 + frame * 66_666, prev_from_cur=None, track=track,
                         score=0.8, window=(88.0, 72.0, 48.0, 32.0), objects=((10.0, 10.0, 5.0, 5.0),),
                         ms=12.5, status=status, height_m=12.0, yaw_rad=0.5, latency_ms=40.0)


@pytest.fixture
def station():
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0)))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        yield loop, st, sock
    finally:
        sock.close()
        loop.call(st.close())
        loop.stop()


def _get(st, path: str):
    c = http.client.HTTPConnection("127.0.0.1", st.server.port, timeout=5)
    try:
        c.request("GET", path)
        r = c.getresponse()
        return r.status, r.read(), dict(r.getheaders())
    finally:
        c.close()


def _state(st) -> dict:
    status, body, _ = _get(st, "/api/state")
    assert status == 200
    return json.loads(body)


def _wait(st, pred, timeout_s: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        s = _state(st)
        if pred(s) or time.monotonic() > deadline:
            return s
        time.sleep(0.02)


def test_loss_reorder_duplicates_and_garbage(station):
    _, st, sock = station
    addr = ("127.0.0.1", st.downlink.port)
    rng = random.Random(5)
    seqs = list(range(100))
    lost = {7, 8, 30, 55, 56, 57, 90}
    sent = [s for s in seqs if s not in lost]
    # reorder: swap a few neighbours (seq 20 arrives after 21, etc.)
    for i in (20, 40, 70):
        j = sent.index(i)
        sent[j], sent[j + 1] = sent[j + 1], sent[j]
    dups = [12, 33, 64, 64]
    garbage = [b"", b"TT", bytes(rng.getrandbits(8) for _ in range(300)), b"\x00" * 1300]
    good = encode_result(_result(3), 3)
    corrupt = bytearray(good)
    corrupt[20] ^= 0xFF  # CRC no longer matches
    garbage += [bytes(corrupt), good[:-1]]
    for s in sent:
        sock.sendto(encode_result(_result(s), s), addr)
        if s in dups:
            sock.sendto(encode_result(_result(s), s), addr)
            if s == 64:
                sock.sendto(encode_result(_result(s), s), addr)
        if s == 50:
            for g in garbage:
                if g:
                    sock.sendto(g, addr)
    sock.sendto(encode_status(StatusMessage(t_us=5, fps=14.8, budget_misses=3, dropped_frames=2,
                                            log_state="recording", log_alarm=False), 100), addr)
    n_datagrams = len(sent) + 4 + len([g for g in garbage if g]) + 1
    s = _wait(st, lambda s: s["link"]["received"] >= n_datagrams)
    link = s["link"]
    assert link["received"] == n_datagrams
    assert s["results_received"] == len(sent)
    assert link["lost_datagrams"] == len(lost)
    assert link["duplicates"] == 4
    assert link["bad"] == len([g for g in garbage if g])
    assert link["reordered"] == 3
    assert link["loss"] == pytest.approx(len(lost) / 101, abs=1e-3)
    assert s["result"]["frame"] == 99  # the newest frame stays on screen despite reordering
    assert s["result"]["track"] == [100.0, 80.0, 24.0, 16.0]
    assert s["onboard"]["budget_misses"] == 3 and s["onboard"]["fps"] == pytest.approx(14.8)
    assert not link["lost"] and [a["kind"] for a in s["alarms"]] == []


def test_preview_reassembly_survives_lost_fragments(station):
    _, st, sock = station
    addr = ("127.0.0.1", st.downlink.port)
    rng = random.Random(1)
    first = bytes(rng.getrandbits(8) for _ in range(5000))
    second = bytes(rng.getrandbits(8) for _ in range(7000))
    f1 = encode_preview(PreviewMessage(1, 10, first), 0)
    f2 = encode_preview(PreviewMessage(2, 20, second), len(f1))
    for d in f1[1:]:  # fragment 0 of frame 1 lost: frame 1 never completes
        sock.sendto(d, addr)
    for d in reversed(f2):  # frame 2's fragments arrive in reverse order, one twice
        sock.sendto(d, addr)
    sock.sendto(f2[1], addr)
    s = _wait(st, lambda s: s["preview"] is not None)
    assert s["preview"]["frame"] == 2
    status, body, headers = _get(st, "/api/preview.jpg")
    assert status == 200 and body == second and headers["X-Frame-Index"] == "2"
    assert zlib.crc32(body) == zlib.crc32(second)
    assert s["link"]["previews_incomplete"] == 1


def test_link_loss_alarm_and_recovery(station):
    _, st, sock = station
    addr = ("127.0.0.1", st.downlink.port)
    s = _state(st)
    assert [a["kind"] for a in s["alarms"]] == ["link"]  # nothing heard yet
    for seq in range(5):
        sock.sendto(encode_result(_result(seq), seq), addr)
        time.sleep(0.02)
    last_sent = time.monotonic()
    s = _wait(st, lambda s: not s["link"]["lost"])
    assert s["alarms"] == [] and s["link"]["age_s"] < 1.5
    # silence: the alarm must come within 2 s of the last packet
    s = _wait(st, lambda s: s["link"]["lost"], timeout_s=2.0)
    assert s["link"]["lost"], f"no link alarm 2 s after the last packet: {s['link']}"
    assert time.monotonic() - last_sent <= 2.0 + 0.5  # (the poll itself may take a moment)
    # lost means an age over 1.5 s; the state reports it rounded to the millisecond, so a link
    # lost at 1.5004 s reads 1.5 (seen once in CI)
    assert "LINK LOST" in s["alarms"][0]["text"] and s["link"]["age_s"] >= 1.5
    # recovery by itself with the next packet (same sender, next sequence number)
    sock.sendto(encode_result(_result(5, status="stale attitude (180 ms)"), 5), addr)
    s = _wait(st, lambda s: not s["link"]["lost"])
    assert not s["link"]["lost"]
    assert [a["kind"] for a in s["alarms"]] == ["degraded"]
    assert "stale attitude" in s["alarms"][0]["text"]
    assert s["link"]["lost_datagrams"] == 0


def test_a_vehicle_host_name_is_looked_up_off_the_loop_and_retried(monkeypatch, capsys):
    """`--vehicle udpout:NAME:PORT`: each datagram went to (NAME, port), looked up again on the
    loop's thread, and a name that did not resolve (yet) dropped every heartbeat and command
    without a word.  Now the name is looked up off the loop, said once while it does not resolve,
    retried, and the vehicle hears the station as soon as it does."""
    real_getaddrinfo = socket.getaddrinfo
    dns_up = []

    def getaddrinfo(host, *args, **kwargs):
        if host == "vehicle.test":
            if not dns_up:
                raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
            host = "127.0.0.1"
        return real_getaddrinfo(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(5)
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0),
                                     vehicle=f"udpout:vehicle.test:{vehicle.getsockname()[1]}"))
    try:
        time.sleep(1.5)  # a retry or two while the name does not resolve
        warned = [l for l in capsys.readouterr().err.splitlines() if "vehicle.test" in l]
        assert warned == [f"groundstation: warning: --vehicle udpout:vehicle.test:{vehicle.getsockname()[1]}: "
                          "host vehicle.test does not resolve (Name or service not known); nothing goes "
                          "to the vehicle until it does (retrying every 1 s)"], warned
        dns_up.append(True)
        data, _ = vehicle.recvfrom(4096)  # the station's heartbeat, once the name resolves
        assert data[0] in (0xFD, 0xFE)
        assert "groundstation: --vehicle vehicle.test resolves now (127.0.0.1)" in capsys.readouterr().err
    finally:
        vehicle.close()
        loop.call(st.close())
        loop.stop()


def _ipv6_loopback_problem() -> str | None:
    """Why this host has no usable IPv6 loopback (a container with IPv6 off), or None."""
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as a, \
                socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as b:
            a.bind(("::1", 0))
            b.settimeout(1)
            b.bind(("::1", 0))
            a.sendto(b"x", b.getsockname())
            b.recvfrom(16)
    except OSError as exc:
        return f"no usable IPv6 loopback ::1 here ({exc.strerror or exc})"
    return None


def _post_stop(st):
    c = http.client.HTTPConnection("127.0.0.1", st.server.port, timeout=10)
    try:
        c.request("POST", "/api/stop", body=b"{}", headers={"Content-Type": "application/json"})
        r = c.getresponse()
        return r.status, json.loads(r.read())
    finally:
        c.close()


@pytest.mark.parametrize("host", ["[::1]", "vehicle6.test"], ids=["ipv6-number", "name-resolving-to-ipv6"])
def test_udpout_to_an_ipv6_vehicle_reaches_it_and_hears_its_ack(host, monkeypatch):
    """`--vehicle udpout:[::1]:P`, or a name with only IPv6 addresses (a vehicle's mDNS/AAAA name;
    one with both is reached on IPv4, `lookup.NameLookup`): the socket was always IPv4 (bound to 0.0.0.0),
    every datagram to the IPv6 peer failed inside asyncio, unsaid, while `sent` counted it.  Now the
    socket is of the peer's family (a name's reopened once it resolves): the heartbeat arrives, and a
    command is ACKed by the vehicle over the same path."""
    why = _ipv6_loopback_problem()
    if why is not None:
        pytest.skip(why)
    real_getaddrinfo = socket.getaddrinfo

    def getaddrinfo(name, *args, **kwargs):  # this host's resolver knows no AAAA name
        return real_getaddrinfo("::1" if name == "vehicle6.test" else name, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    vehicle = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    vehicle.bind(("::1", 0))
    vehicle.settimeout(5)
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0),
                                     vehicle=f"udpout:{host}:{vehicle.getsockname()[1]}"))
    st.sender.ack_timeout_s = 5.0  # answered by the test, not re-sent meanwhile
    codec = mavlink.MAVLink(None)
    try:
        data, _ = vehicle.recvfrom(4096)  # the station's heartbeat (it used to time out here)
        assert [m.get_type() for m in codec.parse_buffer(data)] == ["HEARTBEAT"]
        with ThreadPoolExecutor(1) as pool:
            stop = pool.submit(_post_stop, st)
            while True:  # the stop among the heartbeats and requests
                data, station = vehicle.recvfrom(4096)
                if any(m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_CAMERA_STOP_TRACKING
                       for m in codec.parse_buffer(data) or []):
                    break
            camera = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_CAMERA)
            vehicle.sendto(mavlink.MAVLink_command_ack_message(
                mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 190).pack(camera),
                station)
            status, r = stop.result(timeout=10)
        assert status == 200 and r["result"] == "accepted", r
        assert st.link.transport.get_extra_info("socket").family == socket.AF_INET6
        assert st.link.sent >= 2 and st.link.send_errors == 0
    finally:
        vehicle.close()
        loop.call(st.close())
        loop.stop()


def test_a_datagram_the_socket_refuses_is_counted_not_sent_and_said_once(capsys):
    """asyncio hands a send the socket refuses to the protocol's `error_received`, which passed:
    `sent` counted the datagram and the station looked as if it spoke to the vehicle.  Here the
    kernel refuses every one for real (a broadcast address, from a socket without SO_BROADCAST):
    none is counted as sent, each is counted as an error, and stderr says so once, not once per
    heartbeat and command."""
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0),
                                     vehicle="udpout:255.255.255.255:14550"))
    st.sender.ack_timeout_s = 0.1
    try:
        for _ in range(2):
            status, r = _post_stop(st)
            assert status == 200 and r["result"] == "timeout" and r["attempts"] == 3, r
        link = st.link
        assert link.sent == 0
        assert link.send_errors >= 3 + 6  # the link's first turn, then two stops sent three times each
        assert link.send_problem
        assert link.transmit(st.sender.heartbeat()) is False
        warned = [line for line in capsys.readouterr().err.splitlines() if "255.255.255.255" in line]
        assert warned == [f"groundstation: warning: --vehicle udpout:255.255.255.255:14550: cannot send to "
                          f"255.255.255.255:14550 ({link.send_problem}); such datagrams are dropped and "
                          f"counted, and this is said only once"], warned
    finally:
        loop.call(st.close())
        loop.stop()


def test_an_ipv6_endpoint_is_written_with_its_brackets():
    """The start line printed `vehicle udpout:::1:14555` for `--vehicle udpout:[::1]:14555`."""
    from groundstation.receiver import Endpoint, endpoint_text

    assert endpoint_text(Endpoint.parse("udpout:[::1]:14555")) == "udpout:[::1]:14555"
    assert endpoint_text(Endpoint.parse("udpin:0.0.0.0:14550")) == "udpin:0.0.0.0:14550"
