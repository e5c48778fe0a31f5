"""The MAVLink link over real UDP sockets on 127.0.0.1: stamping, stream requests, signing."""

import asyncio
import contextlib
import logging
import socket
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.adapters.mavlink import STARTUP_TAKEN_TRIES, EndpointRefused, MavlinkLink, companion_now_us
from onboard.config import MavlinkConfig
from onboard.errors import UserError

KEY = bytes(range(32))
PEERS: list = []


def teardown_function():
    while PEERS:
        PEERS.pop().sock.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Peer:
    """A plain UDP peer with its own pymavlink codec (optionally signing)."""

    def __init__(self, port: int, *, key: bytes | None = None, sysid: int = 255, compid: int = 190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.addr = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink.MAVLink(None)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = (companion_now_us() // 1_000_000 - 1420070400) * 100_000
        self.sent: list[bytes] = []
        PEERS.append(self)

    def send(self, msg) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.addr)
        self.sent.append(buf)
        return buf

    def resend(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.addr)

    def received(self) -> list:
        out = []
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return out
            out += self.rx.parse_buffer(data) or []


def _stop_cmd():
    return mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0, 0, 0, 0, 0, 0, 0, 0)


async def _until(pred, timeout_s=3.0):
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.01)


async def _cancel(task):
    task.cancel()
    try:
        await task
    except asyncio.CancelledError:
        pass


def _run_link(port, got, **kw):
    cfg = MavlinkConfig(connection=f"udpin:127.0.0.1:{port}", **kw.pop("cfg", {}))
    return MavlinkLink(cfg, on_message=lambda m, t: got.append((m, t)), **kw)


@contextlib.asynccontextmanager
async def _running_link(**kw):
    """A link on a free udpin port, running and connected: (its port, the messages it
    dispatched, the link); cancelled on the way out."""
    port, got = _free_port(), []
    link = _run_link(port, got, **kw)
    task = asyncio.create_task(link.run())
    try:
        await link.connected.wait()
        yield port, got, link
    finally:
        await _cancel(task)


def test_stamps_once_on_receipt_and_requests_streams():
    async def main():
        async with _running_link() as (port, got, link):
            ap = Peer(port, sysid=1, compid=1)
            before = companion_now_us()
            ap.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      0, 0, 4, 3))
            ap.send(mavlink.MAVLink_attitude_message(1234, 0.1, -0.2, 1.5, 0, 0, 0))
            await _until(lambda: len(got) == 2)
            after = companion_now_us()
            await asyncio.sleep(0.05)
        assert all(before <= t <= after for _, t in got)
        assert got[1][0].get_type() == "ATTITUDE"
        reqs = [m for m in ap.received() if m.get_type() == "COMMAND_LONG"]
        asked = {int(m.param1): m.param2 for m in reqs if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert asked[mavlink.MAVLINK_MSG_ID_ATTITUDE] == 10_000  # 100 Hz
        assert asked[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == 100_000  # 10 Hz
        assert {mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME} <= set(asked)
        assert all((m.target_system, m.target_component) == (1, 1) for m in reqs)

    asyncio.run(main())


@pytest.mark.parametrize("acks", [True, False, "to a ground station"])
def test_the_deprecated_stream_request_goes_only_to_an_autopilot_that_did_not_accept_the_intervals(
        acks, monkeypatch):
    """REQUEST_DATA_STREAM went out with every SET_MESSAGE_INTERVAL, and on ArduPilot it sets the
    port's SRn_* parameters, the integrator's own rates.  Now only to an autopilot that has not
    ACKed SET_MESSAGE_INTERVAL ACCEPTED by a HEARTBEAT some time after it was asked."""
    import onboard.adapters.mavlink as link_module

    monkeypatch.setattr(link_module, "STREAM_FALLBACK_AFTER_US", 200_000)

    async def main():
        async with _running_link() as (port, got, link):
            ap = Peer(port, sysid=1, compid=1)
            ap.send(_autopilot_heartbeat())
            asked: list = []
            await _until(lambda: asked.extend(ap.received()) or any(
                m.get_type() == "COMMAND_LONG" for m in asked))
            if acks:
                # the answer to our requests, or (on a router) to a ground station's (255, 190)
                to = (1, 100) if acks is True else (255, 190)
                for m in asked:
                    if m.get_type() == "COMMAND_LONG":
                        ap.send(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_ACCEPTED,
                                                                    0, 0, *to))
                if acks is True:
                    await _until(lambda: link.interval_accepted)
            await asyncio.sleep(0.6)  # past the fallback's wait (0.2 s here), with room for a loaded CI
            for _ in range(2):
                ap.send(_autopilot_heartbeat())
                await asyncio.sleep(0.1)
            asked += ap.received()
        return [m.get_type() for m in asked]

    kinds = asyncio.run(main())
    assert kinds.count("COMMAND_LONG") == 4
    assert kinds.count("REQUEST_DATA_STREAM") == (0 if acks is True else 3), kinds


def test_signing_refuses_unsigned_wrong_key_and_replay_across_restart(tmp_path):
    async def main():
        port = _free_port()
        got: list = []
        link = _run_link(port, got, key=KEY, state_dir=tmp_path)
        task = asyncio.create_task(link.run())
        await link.connected.wait()
        good, unsigned, wrong = Peer(port, key=KEY), Peer(port), Peer(port, key=bytes(32))
        signed_buf = good.send(_stop_cmd())
        await _until(lambda: len(got) == 1)
        unsigned.send(_stop_cmd())
        wrong.send(_stop_cmd())
        good.resend(signed_buf)  # replay
        unsigned.send(mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0))  # telemetry may be unsigned
        await _until(lambda: len(got) == 2)
        await asyncio.sleep(0.1)
        s = link.stats
        assert (s.refused_unsigned, s.refused_bad_signature, s.refused_replay) == (1, 1, 1)
        assert [m.get_type() for m, _ in got] == ["COMMAND_LONG", "ATTITUDE"]
        # what we send back is signed with our key
        link.send(mavlink.MAVLink_heartbeat_message(30, 8, 0, 0, 4, 3))
        await asyncio.sleep(0.05)
        good.rx.signing.secret_key = KEY
        assert any(m.get_type() == "HEARTBEAT" for m in good.received())
        assert good.rx.signing.goodsig_count >= 1
        await _cancel(task)
        assert (tmp_path / "signing.json").exists()

        # restart: the same packet is still a replay; a fresh signed one is accepted
        got2: list = []
        link2 = _run_link(port, got2, key=KEY, state_dir=tmp_path)
        task2 = asyncio.create_task(link2.run())
        await link2.connected.wait()
        good.resend(signed_buf)
        good.send(_stop_cmd())
        await _until(lambda: len(got2) == 1)
        await asyncio.sleep(0.05)
        await _cancel(task2)
        assert link2.stats.refused_replay == 1
        assert link2.mav.signing.timestamp > link.mav.signing.timestamp - 1

    asyncio.run(main())


def test_a_udpin_port_another_process_holds_at_start_up_is_a_configuration_error(caplog):
    """Two services (or the service and a router) on one udpin port: the second used to log one
    'lost: Address already in use' and run on for good without telemetry.  Now a few tries
    `reconnect_s` apart (a previous instance may still be closing it), then a UserError naming the
    port, which `onboard run` prints as one line with exit status 2."""
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the other process
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]

    async def main():
        link = _run_link(port, [], cfg={"reconnect_s": 0.05})
        with pytest.raises(EndpointRefused) as caught:
            await asyncio.wait_for(link.run(), 3.0)
        return link, caught.value

    try:
        link, err = asyncio.run(main())
    finally:
        holder.close()
    assert isinstance(err, UserError) and not link.ever_up
    assert link.stats.connects == STARTUP_TAKEN_TRIES
    msg = str(err)
    assert "\n" not in msg
    assert msg.startswith(f"[mavlink] connection udpin:127.0.0.1:{port}: port {port} on 127.0.0.1 is taken "), msg
    assert "another process owns this port" in msg
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert warnings == [f"mavlink udpin:127.0.0.1:{port}: port {port} on 127.0.0.1 is taken ([Errno 98] "
                        f"Address already in use); trying {STARTUP_TAKEN_TRIES - 1} more times, then giving up"]


def test_a_udpin_port_freed_during_the_start_up_tries_is_taken():
    """The transient case: the port's holder (a previous instance stopping) lets go within the
    tries; the link comes up and stays up."""
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]

    async def main():
        got: list = []
        link = _run_link(port, got, cfg={"reconnect_s": 0.05})
        task = asyncio.create_task(link.run())
        await asyncio.sleep(0.08)
        assert not link.connected.is_set()
        holder.close()
        await asyncio.wait_for(link.connected.wait(), 2.0)
        Peer(port).send(mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0))
        await _until(lambda: len(got) == 1)
        assert not task.done()
        await _cancel(task)
        assert link.ever_up

    try:
        asyncio.run(main())
    finally:
        holder.close()


def test_a_udpout_host_name_is_looked_up_once_off_the_loop(monkeypatch):
    """`udpout:NAME:PORT`: each datagram went out as `sendto(buf, (NAME, port))`, which looks the
    name up again on the event loop's own thread (a DNS that hangs would have stalled the camera
    and the commands).  Now the link looks it up once per connection, on a thread of its own,
    and sends to the number: here a name only the patched resolver knows."""
    real_getaddrinfo = socket.getaddrinfo
    lookups = []

    def getaddrinfo(host, *args, **kwargs):
        if host == "autopilot.test":
            lookups.append(host)
            host = "127.0.0.1"
        return real_getaddrinfo(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)

    async def main():
        ap = Peer(_free_port())  # the autopilot's end, listening
        port = ap.sock.getsockname()[1]
        link = MavlinkLink(MavlinkConfig(connection=f"udpout:autopilot.test:{port}"),
                           on_message=lambda m, t: None)
        task = asyncio.create_task(link.run())
        await asyncio.wait_for(link.connected.wait(), 3)
        for _ in range(5):
            link.send(_stop_cmd())
        got = []
        await _until(lambda: got.extend(m for m in ap.received() if m.get_type() == "COMMAND_LONG")
                     or len(got) >= 5)
        await _cancel(task)
        assert len(got) == 5 and lookups == ["autopilot.test"], (len(got), lookups)

    asyncio.run(main())


def _ipv6_loopback_problem() -> str | None:
    """Why a UDP socket cannot be opened on ::1 here (IPv6 off in the kernel or the sandbox)."""
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
            s.bind(("::1", 0))
    except OSError as exc:
        return f"no IPv6 loopback (::1) on this machine: {exc}"
    return None


needs_ipv6 = pytest.mark.skipif(_ipv6_loopback_problem() is not None, reason=str(_ipv6_loopback_problem()))


def _v6_received(sock: socket.socket, codec) -> list:
    out = []
    while True:
        try:
            data, _ = sock.recvfrom(4096)
        except BlockingIOError:
            return out
        out += codec.parse_buffer(data) or []


@needs_ipv6
@pytest.mark.parametrize("host", ["[::1]", "::1", "gcs6.test"])
def test_udpout_to_an_ipv6_peer_delivers(host, monkeypatch):
    """`udpout:` to an IPv6 peer: the socket was bound to 0.0.0.0 (AF_INET), which cannot send
    to ::1; asyncio hands that failure to `error_received`, which said nothing, so `send()`
    returned True and `stats.sent` counted every heartbeat while none left.  `[::1]:PORT` was
    looked up with its brackets ("Name or service not known", for ever).  Now the socket is
    opened in the family of the address looked up, for an address as for a name that has only
    IPv6 ones (a ground station's AAAA name; a dual-stack name gives its IPv4 address, below)."""
    real_getaddrinfo = socket.getaddrinfo

    def getaddrinfo(name, *args, **kwargs):
        if name == "gcs6.test":
            return real_getaddrinfo("::1", *args, **kwargs)
        return real_getaddrinfo(name, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    gcs = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    gcs.bind(("::1", 0))
    gcs.setblocking(False)
    port = gcs.getsockname()[1]

    async def main():
        link = MavlinkLink(MavlinkConfig(connection=f"udpout:{host}:{port}"), on_message=lambda m, t: None)
        task = asyncio.create_task(link.run())
        await asyncio.wait_for(link.connected.wait(), 3)
        sent = [link.send(_stop_cmd()) for _ in range(5)]
        got: list = []
        codec = mavlink.MAVLink(None)
        await _until(lambda: got.extend(m for m in _v6_received(gcs, codec) if m.get_type() == "COMMAND_LONG")
                     or len(got) >= 5)
        await _cancel(task)
        return link, sent, got

    try:
        link, sent, got = asyncio.run(main())
    finally:
        gcs.close()
    assert sent == [True] * 5 and len(got) == 5
    assert (link.stats.sent, link.stats.send_errors) == (5, 0)


@needs_ipv6
def test_udpin_on_an_ipv6_address_answers_its_peers():
    """`udpin:[::1]:PORT` binds an IPv6 socket (the brackets are not the address) and answers a
    peer heard on it, whose address is IPv6's four-tuple."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as probe:
        probe.bind(("::1", 0))
        port = probe.getsockname()[1]
    gcs = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    gcs.bind(("::1", 0))
    gcs.setblocking(False)

    async def main():
        got: list = []
        link = MavlinkLink(MavlinkConfig(connection=f"udpin:[::1]:{port}"),
                           on_message=lambda m, t: got.append(m))
        task = asyncio.create_task(link.run())
        await asyncio.wait_for(link.connected.wait(), 3)
        gcs.sendto(bytes(_heartbeat().pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=190))), ("::1", port))
        await _until(lambda: len(got) == 1)
        sent = link.send(mavlink.MAVLink_heartbeat_message(30, 8, 0, 0, 4, 3))
        heard: list = []
        codec = mavlink.MAVLink(None)
        await _until(lambda: heard.extend(_v6_received(gcs, codec)) or heard)
        peers = [a[:2] for a in link._peers]
        await _cancel(task)
        return link, sent, heard, peers

    gcs_addr = gcs.getsockname()[:2]
    try:
        link, sent, heard, peers = asyncio.run(main())
    finally:
        gcs.close()
    assert sent and [m.get_type() for m in heard] == ["HEARTBEAT"]
    assert peers == [gcs_addr] and link.stats.send_errors == 0


def test_a_datagram_the_system_refuses_is_counted_and_said_once_not_sent(caplog):
    """asyncio reports a `sendto` that fails to the protocol's `error_received`, not to the
    caller: it was logged at debug level and the datagram counted as sent.  Now it is counted in
    `send_errors`, `send()` returns False, and the first one is said as a warning.  Here a
    broadcast address, which a socket without SO_BROADCAST may not send to (EACCES)."""
    caplog.set_level(logging.DEBUG, logger="onboard.adapters.mavlink")
    connection = f"udpout:255.255.255.255:{_free_port()}"

    async def main():
        link = MavlinkLink(MavlinkConfig(connection=connection), on_message=lambda m, t: None)
        task = asyncio.create_task(link.run())
        await asyncio.wait_for(link.connected.wait(), 3)
        sent = [link.send(_stop_cmd()) for _ in range(3)]
        await asyncio.sleep(0.05)
        await _cancel(task)
        return link, sent

    link, sent = asyncio.run(main())
    assert sent == [False] * 3
    s = link.stats
    assert (s.sent, s.send_errors, s.send_dropped) == (0, 3, 0)
    said = _warnings(caplog)
    assert len(said) == 1, said
    assert said[0].startswith(f"mavlink {connection}: a datagram could not be sent (") and "send_errors" in said[0]


def test_signing_state_that_cannot_be_saved_is_said_once_and_tried_again(tmp_path, monkeypatch, caplog):
    """A state directory that cannot be written (a read-only or missing mount; here a file where
    the directory should be, which stops root too): the first OSError ended the periodic saver
    for the rest of the flight ("Task exception was never retrieved"), and the save on the way
    out raised out of the cancelled link, so the service's stop became an ExceptionGroup.  Now it
    is said once, the saver goes on and saves once the directory can be written, and a stop while
    it cannot is a plain cancellation."""
    import shutil

    import onboard.adapters.mavlink as link_module

    monkeypatch.setattr(link_module, "SIGNING_SAVE_EVERY_S", 0.02)
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")
    blocked = tmp_path / "state"
    blocked.write_text("not a directory")
    state_dir = blocked / "mavlink"

    def signing_warnings():
        return [w for w in _warnings(caplog) if w.startswith(f"signing state {state_dir / 'signing.json'}")]

    async def main():
        async with _running_link(key=KEY, state_dir=state_dir) as (_port, _got, link):
            await asyncio.sleep(0.2)  # some ten saves, each failing
            said_while_blocked = signing_warnings()
            blocked.unlink()  # the directory can be written now: the next save makes it
            await _until(lambda: (state_dir / "signing.json").exists())
            # and cannot again at the stop: the save on the way out fails
            shutil.rmtree(blocked)
            blocked.write_text("not a directory")
        return link, said_while_blocked

    link, said_while_blocked = asyncio.run(main())  # the stop raised OSError
    assert len(said_while_blocked) == 1, said_while_blocked
    assert "cannot be saved" in said_while_blocked[0] and "Not a directory" in said_while_blocked[0]
    assert any(r.getMessage().startswith(f"signing state {state_dir / 'signing.json'}: back after ")
               for r in caplog.records)
    assert len(signing_warnings()) == 2  # the failure at the stop: a new run of failures, said
    assert not link.signing.save()  # still blocked: False, not an exception


def _heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)


@pytest.mark.parametrize("signed", [True, False])
def test_only_a_sender_of_a_valid_frame_becomes_a_udp_peer(tmp_path, signed):
    """Any datagram made its sender a peer, before it was decoded or its signature checked: 200
    sockets sending one garbage byte to a signed service each got its heartbeats (an amplifier).
    Now a sender is a peer once a valid MAVLink frame came from it; with signing on, not one whose
    signature failed (a wrong key, a replay).  An unsigned frame still counts: an unsigned
    ground station must discover the camera (tests/test_mavsdk_interop.py), unsigned telemetry
    is accepted."""
    async def main():
        async with _running_link(**({"key": KEY, "state_dir": tmp_path} if signed else {})) as (port, got, link):
            garbage = [Peer(port) for _ in range(20)]
            for g in garbage:
                g.sock.sendto(b"\x00", g.addr)
            half = Peer(port)  # a frame cut short: its CRC cannot check
            half.sock.sendto(bytes(_heartbeat().pack(half.mav))[:-3], half.addr)
            bad_crc = Peer(port)
            buf = bytearray(_heartbeat().pack(bad_crc.mav))
            buf[-1] ^= 0xFF
            bad_crc.resend(bytes(buf))
            good = Peer(port, key=KEY if signed else None)
            unsigned, wrong, replay = Peer(port), Peer(port, key=bytes(32)), Peer(port)
            good_buf = good.send(_heartbeat())
            unsigned.send(_heartbeat())
            wrong.send(_heartbeat())
            await _until(lambda: len(got) >= 3)
            replay.resend(good_buf)  # someone else replaying the good peer's frame
            await asyncio.sleep(0.1)
            assert link.send(mavlink.MAVLink_heartbeat_message(30, 8, 0, 0, 4, 3))
            await asyncio.sleep(0.1)
            heard = {id(p) for p in PEERS if any(m.get_type() == "HEARTBEAT" for m in p.received())}
            peers = set(link._peers)
        expected = [good, unsigned] if signed else [good, unsigned, wrong, replay]
        assert heard == {id(p) for p in expected}
        assert peers == {p.sock.getsockname() for p in expected}

    asyncio.run(main())


def test_udp_peers_that_went_quiet_are_pruned(monkeypatch):
    import onboard.adapters.mavlink as link_module

    monkeypatch.setattr(link_module, "UDP_PEER_TIMEOUT_US", 300_000)

    async def main():
        async with _running_link() as (port, got, link):
            quiet, talking = Peer(port), Peer(port)
            quiet.send(_heartbeat())
            talking.send(_heartbeat())
            await _until(lambda: len(got) == 2)
            assert len(link._peers) == 2
            await asyncio.sleep(0.2)
            talking.send(_heartbeat())
            await asyncio.sleep(0.15)  # quiet's last frame is now over 0.3 s old, talking's 0.15 s
            assert link.send(_heartbeat())
            await asyncio.sleep(0.05)
            peers = set(link._peers)
            quiet_heard, talking_heard = quiet.received(), talking.received()
            await asyncio.sleep(0.3)
            alone = link.send(_heartbeat())
        assert peers == {talking.sock.getsockname()}  # pruned, not only skipped
        assert not quiet_heard and talking_heard
        assert not alone and link._peers == {}

    asyncio.run(main())


def _autopilot_heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             0, 0, 4, 3)


def _attitude(roll_rad=0.1):
    return mavlink.MAVLink_attitude_message(1234, roll_rad, -0.2, 1.5, 0, 0, 0)


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]


def _stream_targets(peer):
    return {(m.target_system, m.target_component) for m in peer.received()
            if m.get_type() in ("COMMAND_LONG", "REQUEST_DATA_STREAM")}


def test_an_autopilot_of_another_system_than_system_id_is_said_once(caplog):
    """An autopilot whose system id is not `[mavlink] system_id` (1 by default): the camera
    heartbeats as (1, 100), so QGroundControl shows a vehicle of its own, and a command to
    (2, 100) was dropped without a word.  Now one warning, at its first HEARTBEAT, naming both ids
    and the key; its telemetry is still taken (it is the only autopilot) and its streams asked."""
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")

    async def main():
        async with _running_link() as (port, got, link):
            ap = Peer(port, sysid=2, compid=1)
            for _ in range(3):
                ap.send(_autopilot_heartbeat())
            ap.send(_attitude())
            await _until(lambda: len(got) == 4)
            await asyncio.sleep(0.05)
        return got, _stream_targets(ap)

    got, asked = asyncio.run(main())
    said = [w for w in _warnings(caplog) if "system_id" in w]
    assert len(said) == 1, _warnings(caplog)
    assert ("the autopilot is system 2, but [mavlink] system_id = 1" in said[0]
            and "set [mavlink] system_id = 2" in said[0] and "not answered" in said[0]), said[0]
    assert got[-1][0].get_type() == "ATTITUDE" and asked == {(2, 1)}


def test_telemetry_only_from_the_autopilot_locked_onto(caplog):
    """A router joins a second vehicle and a gimbal that sends ATTITUDE: their telemetry went
    into the ego-motion with ours.  Now only the autopilot locked onto is dispatched (so only it
    reaches the flight log); the rest is counted and said once per source, not per message.  The
    second vehicle's HEARTBEAT neither takes the lock nor gets the stream requests."""
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")

    async def main():
        async with _running_link() as (port, got, link):
            ours, other = Peer(port, sysid=1, compid=1), Peer(port, sysid=2, compid=1)
            gimbal = Peer(port, sysid=1, compid=mavlink.MAV_COMP_ID_GIMBAL)
            gcs = Peer(port)
            ours.send(_autopilot_heartbeat())
            await _until(lambda: len(got) >= 1)
            other.send(_autopilot_heartbeat())
            gimbal.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_AUTOPILOT_INVALID,
                                                          0, 0, 4, 3))
            for _ in range(5):
                other.send(_attitude(0.9))
                gimbal.send(_attitude(0.7))
                other.send(mavlink.MAVLink_global_position_int_message(1, 410000000, -815000000, 312000,
                                                                       12000, 0, 0, 0, 0))
                ours.send(_attitude(0.1))
            gcs.send(_stop_cmd())  # commands come from anyone: not telemetry
            await _until(lambda: len(got) >= 1 + 2 + 5 + 1)
            await asyncio.sleep(0.05)
        return link, got, _stream_targets(ours)

    link, got, asked = asyncio.run(main())
    attitudes = [m for m, _ in got if m.get_type() == "ATTITUDE"]
    assert len(attitudes) == 5 and all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1
                                       and m.roll == pytest.approx(0.1) for m in attitudes)
    assert not [m for m, _ in got if m.get_type() == "GLOBAL_POSITION_INT"]
    assert [m.get_type() for m, _ in got].count("COMMAND_LONG") == 1
    assert link.stats.telemetry_ignored == 15
    ignored = [w for w in _warnings(caplog) if "ignoring telemetry" in w]
    assert len(ignored) == 2, ignored
    assert any("from system 2 component 1 (ATTITUDE first)" in w for w in ignored)
    assert any(f"from system 1 component {mavlink.MAV_COMP_ID_GIMBAL} (ATTITUDE first)" in w for w in ignored)
    assert all("the autopilot followed, system 1 component 1" in w for w in ignored)
    assert not [w for w in _warnings(caplog) if "system_id" in w]  # ours is system 1: nothing to say
    assert asked == {(1, 1)}  # what every peer of the udpin link heard: asked of ours alone


def test_before_any_heartbeat_the_first_sender_of_attitude_is_followed_until_an_autopilot_is_heard(caplog):
    """Before an autopilot's HEARTBEAT (1 Hz; ATTITUDE comes at up to 100) the first sender of
    attitude is taken for the vehicle; a ground station that said what it is cannot be it, and a
    gimbal followed so far is dropped once its HEARTBEAT says what it is.  When an autopilot's
    HEARTBEAT comes it takes over, and the sender followed so far is ignored."""
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")

    async def main():
        async with _running_link() as (port, got, link):
            gcs, first, second, ap = (Peer(port, sysid=255, compid=190), Peer(port, sysid=1, compid=1),
                                      Peer(port, sysid=7, compid=1), Peer(port, sysid=1, compid=2))
            gcs.send(_heartbeat())
            await _until(lambda: len(got) >= 1)
            gcs.send(_attitude(0.5))  # a ground station's: never the vehicle
            gcs.send(mavlink.MAVLink_system_time_message(1_760_000_000_000_000, 5000))  # whose? not known yet
            await asyncio.sleep(0.05)
            gimbal = Peer(port, sysid=1, compid=mavlink.MAV_COMP_ID_GIMBAL)
            gimbal.send(_attitude(0.7))
            gimbal.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_AUTOPILOT_INVALID,
                                                          0, 0, 4, 3))
            await _until(lambda: len(got) >= 3)
            gimbal.send(_attitude(0.7))
            first.send(_attitude(0.1))
            await _until(lambda: len(got) >= 4)
            second.send(_attitude(0.2))
            first.send(_attitude(0.1))
            await _until(lambda: len(got) >= 5)
            ap.send(_autopilot_heartbeat())
            await _until(lambda: len(got) >= 6)
            first.send(_attitude(0.1))
            ap.send(_attitude(0.3))
            await _until(lambda: len(got) >= 7)
            await asyncio.sleep(0.05)
        return link, got

    link, got = asyncio.run(main())
    rolls = [(m.get_srcSystem(), m.get_srcComponent(), round(m.roll, 3)) for m, _ in got if m.get_type() == "ATTITUDE"]
    assert rolls == [(1, mavlink.MAV_COMP_ID_GIMBAL, 0.7), (1, 1, 0.1), (1, 1, 0.1), (1, 2, 0.3)]
    assert link.stats.telemetry_ignored == 5
    assert link.sources.locked == (1, 2)
    assert any("following the autopilot system 1 component 2 (its HEARTBEAT); the telemetry of "
               "system 1 component 1 is ignored from now on" in w for w in _warnings(caplog))


def test_the_autopilots_telemetry_before_the_lock_is_held_for_it_not_dropped():
    """Before the first ATTITUDE or HEARTBEAT, the autopilot's HOME_POSITION, SYSTEM_TIME and
    VFR_HUD were dropped (and counted as "from other senders"): ArduPilot sends HOME_POSITION
    when home is set or asked, and without it the height was measured from the first altitude
    for the rest of the flight.  Held, and released in order to the sender that takes the lock;
    another sender's held telemetry is ignored then."""
    async def main():
        async with _running_link() as (port, got, link):
            ap, other = Peer(port, sysid=1, compid=1), Peer(port, sysid=3, compid=1)
            ap.send(mavlink.MAVLink_home_position_message(473_977_000, 85_456_000, 488_000, 0, 0, 0,
                                                          [1, 0, 0, 0], 0, 0, 0))
            other.send(mavlink.MAVLink_system_time_message(1_760_000_000_000_000, 4000))
            ap.send(mavlink.MAVLink_system_time_message(1_760_000_000_000_000, 5000))
            await asyncio.sleep(0.1)
            assert got == []  # held: no lock yet
            ap.send(_attitude())
            await _until(lambda: len(got) >= 3)
            await asyncio.sleep(0.05)
        return link, got

    link, got = asyncio.run(main())
    assert [m.get_type() for m, _ in got] == ["HOME_POSITION", "SYSTEM_TIME", "ATTITUDE"]
    assert all(m.get_srcSystem() == 1 for m, _ in got)
    assert [t for _, t in got] == sorted(t for _, t in got)  # their own receive times, in order
    assert link.stats.telemetry_ignored == 1  # system 3's SYSTEM_TIME


def test_an_autopilot_of_system_id_takes_over_from_another_vehicle_heard_first(caplog):
    """Two vehicles on one router, the other one's HEARTBEAT heard first: the link followed it
    (and would have for the whole flight).  An autopilot of our own `system_id` takes over, and
    is asked for the streams."""
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")

    async def main():
        async with _running_link() as (port, got, link):
            other, ours = Peer(port, sysid=2, compid=1), Peer(port, sysid=1, compid=1)
            other.send(_autopilot_heartbeat())
            await _until(lambda: len(got) >= 1)
            ours.send(_autopilot_heartbeat())
            await _until(lambda: len(got) >= 2)
            other.send(_autopilot_heartbeat())  # heard again: stays ignored
            other.send(_attitude(0.9))
            ours.send(_attitude(0.1))
            await _until(lambda: len(got) >= 4)
            await asyncio.sleep(0.05)
        return link, got, _stream_targets(ours)

    link, got, asked_ours = asyncio.run(main())
    assert [(m.get_srcSystem(), m.get_type()) for m, _ in got][-1] == (1, "ATTITUDE")
    assert link.sources.locked == (1, 1) and link.stats.telemetry_ignored == 1
    assert asked_ours == {(1, 1)}


def _try_serial(device, *, tries: int) -> None:
    """Run a serial link on `device` until it has tried to open it `tries` times."""
    async def main():
        link = MavlinkLink(MavlinkConfig(connection=f"serial:{device}", reconnect_s=0.05),
                           on_message=lambda m, t: None)
        task = asyncio.create_task(link.run())
        await _until(lambda: link.stats.connects >= tries)
        await _cancel(task)

    asyncio.run(main())


def test_a_serial_port_that_never_opened_is_not_lost_but_cannot_be_opened(tmp_path, caplog):
    """`mavlink serial:/dev/ttyAMA0 lost: ... No such file or directory`: the port had never been
    open.  A port that does not open says "cannot open"."""
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")
    device = tmp_path / "ttyAMA0"

    _try_serial(device, tries=3)
    said = _warnings(caplog)
    assert said and all(" lost" not in w for w in said), said
    assert said[0].startswith(f"mavlink serial:{device} cannot open: ") and "No such file or directory" in said[0]
    assert "dialout" not in said[0]


def test_a_serial_port_refused_for_its_permissions_names_the_fix(tmp_path):
    """A serial console holding the port (root:tty, 620) or a user not in `dialout`: Permission
    denied, with nothing said about what to do.  The line names both.  A real tty with a serial
    console's mode, opened by an unprivileged process (a fork that dropped to `nobody` when the
    tests run as root)."""
    import json
    import os
    import pwd

    import serial  # noqa: F401  (imported before the fork: the child cannot read the venv as nobody)

    master, slave = os.openpty()
    name = os.ttyname(slave)
    os.close(slave)
    os.chmod(name, 0o620 if os.geteuid() == 0 else 0o000)
    if os.geteuid() == 0:
        try:
            nobody = pwd.getpwnam("nobody")
        except KeyError:
            pytest.skip("no user nobody to open the port as")
    rd, wr = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: an unprivileged process trying the port
        status = 1
        try:
            os.close(rd)
            if os.geteuid() == 0:
                os.setgroups([])
                os.setgid(nobody.pw_gid)
                os.setuid(nobody.pw_uid)
            lines: list[str] = []

            class Keep(logging.Handler):
                def emit(self, record):
                    lines.append(record.getMessage())

            logger = logging.getLogger("onboard.adapters.mavlink")
            logger.addHandler(Keep())
            logger.setLevel(logging.WARNING)

            _try_serial(name, tries=2)
            os.write(wr, json.dumps(lines).encode())
            status = 0
        finally:
            os._exit(status)
    os.close(wr)
    with os.fdopen(rd) as f:
        out = f.read()
    _, status = os.waitpid(pid, 0)
    os.close(master)
    assert status == 0 and out, out
    said = json.loads(out)
    assert len(said) == 1, said
    line = said[0]
    assert line.startswith(f"mavlink serial:{name} cannot open: ") and "Permission denied" in line, line
    assert "`dialout` group" in line and "serial console" in line
    assert f"serial-getty@{Path(name).name}" in line


def test_a_name_with_ipv4_and_ipv6_addresses_is_reached_on_ipv4(monkeypatch):
    """`localhost` on a dual-stack Debian answers ::1 first; the ground stations (QGroundControl,
    MAVProxy, ours) listen on IPv4 by default, so a name's IPv4 address is the one used."""
    from onboard.adapters.lookup import NameLookup

    real_getaddrinfo = socket.getaddrinfo

    def getaddrinfo(name, *args, **kwargs):
        if name == "dual.test":  # AAAA first, as glibc sorts a dual-stack answer
            return real_getaddrinfo("::1", *args, **kwargs) + real_getaddrinfo("127.0.0.1", *args, **kwargs)
        if name == "only6.test":
            return real_getaddrinfo("::1", *args, **kwargs)
        return real_getaddrinfo(name, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)

    async def main():
        look_up = NameLookup()
        return await look_up(("dual.test", 14550)), await look_up(("only6.test", 14550))

    assert asyncio.run(main()) == (("127.0.0.1", 14550), ("::1", 14550))


def test_a_rebooted_autopilot_is_asked_for_its_streams_again_at_its_next_heartbeat(monkeypatch, caplog):
    """A reboot forgets the rates SET_MESSAGE_INTERVAL set: ArduCopter comes back at its port's
    default (4 Hz of ATTITUDE), and the link asked again only when its 30 s timer fired, so frames
    stayed degraded ("stale attitude", "attitude gap") that long.  Now a step back of the followed
    autopilot's time_boot_ms is a reboot: the requests go out at its next HEARTBEAT (1 Hz, real
    time here), and as it has ACKed nothing since, the REQUEST_DATA_STREAM fallback follows too.
    A packet 200 ms out of order is no reboot."""
    import onboard.adapters.mavlink as link_module

    monkeypatch.setattr(link_module, "STREAM_FALLBACK_AFTER_US", 200_000)
    caplog.set_level(logging.INFO, logger="onboard.adapters.mavlink")
    hb = _autopilot_heartbeat

    async def main():
        async with _running_link() as (port, got, link):
            ap = Peer(port, sysid=1, compid=1)
            heard: list = []  # (companion time it arrived, message) of what the autopilot was sent

            def listen():
                now = companion_now_us()
                heard.extend((now, m) for m in ap.received())

            async def fly(seconds, boot_ms, hz, *, heartbeat_at=()):
                """ATTITUDE at `hz` from `boot_ms` on, HEARTBEATs `heartbeat_at` s in, for `seconds`."""
                t0, due = asyncio.get_running_loop().time(), sorted(heartbeat_at)
                while (el := asyncio.get_running_loop().time() - t0) < seconds:
                    if due and el >= due[0]:
                        due.pop(0)
                        ap.send(hb())
                    ap.send(mavlink.MAVLink_attitude_message(boot_ms + int(el * 1000), 0.1, 0, 0, 0, 0, 0))
                    await asyncio.sleep(1 / hz)
                    listen()
                    for _, m in heard[-20:]:  # ACK every SET_MESSAGE_INTERVAL at once, as ArduPilot does
                        if m.get_type() == "COMMAND_LONG" and not getattr(m, "_acked", False):
                            m._acked = True
                            ap.send(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_ACCEPTED,
                                                                        0, 0, 1, 100))

            ap.send(hb())
            await fly(1.05, 600_000, 50, heartbeat_at=(1.0,))  # up 10 min, 50 Hz as asked
            await _until(lambda: link.interval_accepted)
            ap.send(mavlink.MAVLink_attitude_message(600_850, 0.1, 0, 0, 0, 0, 0))  # 200 ms late: disorder
            ap.send(hb())  # which, were it taken for a reboot, would have the streams asked for now
            await asyncio.sleep(0.1)
            listen()
            before = [m for _, m in heard if m.get_type() == "COMMAND_LONG"]
            # the reboot: 0.3 s of silence, then 4 Hz ATTITUDE from boot, a HEARTBEAT each second
            await asyncio.sleep(0.3)
            rebooted_at = companion_now_us()
            await fly(2.3, 1_500, 4, heartbeat_at=(0.5, 1.5))
            listen()
            await asyncio.sleep(0.05)
            listen()
        return link, before, heard, rebooted_at

    link, before, heard, rebooted_at = asyncio.run(main())
    assert len(before) == 4  # the first HEARTBEAT's requests only: the late packet was no reboot
    again = [(t, m) for t, m in heard if m.get_type() == "COMMAND_LONG" and t > rebooted_at]
    assert len(again) == 4, [m.get_type() for _, m in heard]
    assert {int(m.param1) for _, m in again} == {int(m.param1) for m in before}
    assert all((m.target_system, m.target_component) == (1, 1) for _, m in again)
    assert again[0][0] - rebooted_at < 2_000_000  # its next HEARTBEAT, not 30 s on
    assert link.reboots_seen == 1
    assert any("rebooted" in r.getMessage() for r in caplog.records)


def test_a_rebooted_autopilot_that_acks_nothing_gets_the_fallback_again(monkeypatch):
    """After a reboot `interval_accepted` is reset: an autopilot that does not ACK the new
    SET_MESSAGE_INTERVAL gets REQUEST_DATA_STREAM (the old `interval_accepted`, from before the
    reboot, kept the fallback from ever going out)."""
    import onboard.adapters.mavlink as link_module

    monkeypatch.setattr(link_module, "STREAM_FALLBACK_AFTER_US", 200_000)

    async def main():
        async with _running_link() as (port, got, link):
            ap = Peer(port, sysid=1, compid=1)
            ap.send(_autopilot_heartbeat())
            ap.send(mavlink.MAVLink_attitude_message(600_000, 0.1, 0, 0, 0, 0, 0))
            asked: list = []
            await _until(lambda: asked.extend(ap.received()) or len(asked) >= 4)
            for m in asked:  # the first requests are ACKed
                ap.send(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 1, 100))
            await _until(lambda: link.interval_accepted)
            ap.send(mavlink.MAVLink_system_time_message(0, 2_000))  # rebooted: 2 s since boot
            await asyncio.sleep(0.1)
            ap.send(_autopilot_heartbeat())  # asks again, acked by no one
            await asyncio.sleep(0.6)  # past the fallback's wait (0.2 s here), with room for a loaded CI
            ap.send(_autopilot_heartbeat())
            await asyncio.sleep(0.1)
            asked.extend(ap.received())
        return link, [m.get_type() for m in asked]

    link, kinds = asyncio.run(main())
    assert kinds == ["COMMAND_LONG"] * 8 + ["REQUEST_DATA_STREAM"] * 3, kinds
    assert link.reboots_seen == 1 and not link.interval_accepted


def test_the_live_link_takes_the_autopilots_timesync_requests_not_replies():
    """Nothing in the service sends TIMESYNC, so a reply on the link (an autopilot behind a router
    answering a ground station's request, echoing its Unix-ns clock 100 ms ago) is not ours: the
    old decode took it as our round trip and moved the clock mapping by 50 ms, every frame "ok".
    The autopilot's own requests (its clock since boot) are still samples."""
    from onboard.adapters.mavlink import LinkTelemetry
    from onboard.core.types import ClockSample

    async def main():
        tele = LinkTelemetry()
        port = _free_port()
        link = MavlinkLink(MavlinkConfig(connection=f"udpin:127.0.0.1:{port}"), on_message=tele.on_message)
        task = asyncio.create_task(link.run())
        try:
            await link.connected.wait()
            ap = Peer(port, sysid=1, compid=1)
            ap.send(_autopilot_heartbeat())
            gcs_sent_ns = (companion_now_us() - 100_000) * 1000
            ap.send(mavlink.MAVLink_timesync_message(42_000_000_000, gcs_sent_ns))  # a reply to the GCS
            ap.send(mavlink.MAVLink_timesync_message(0, 42_050_000_000))  # the autopilot's request
            ap.send(_attitude())
            await _until(lambda: link.stats.messages_in >= 4)
            await asyncio.sleep(0.05)
        finally:
            await _cancel(task)
        return tele.drain()

    events = [e for _, e in asyncio.run(main())]
    clocks = [e for e in events if isinstance(e, ClockSample)]
    assert len(clocks) == 1 and clocks[0].boot_us == 42_050_000
    assert len(events) == 2  # and the ATTITUDE


def test_a_rate_no_request_can_carry_does_not_end_the_other_requests(monkeypatch, caplog):
    """`attitude_hz = 100000` (which the config now refuses) raised struct.error in the
    REQUEST_DATA_STREAM fallback (a uint16 rate): a traceback from the loop's callback, and
    POSITION and EXTENDED_STATUS were never asked for.  The rate is capped at what the field
    holds; a value that is no rate at all (NaN) is said once and only that stream is skipped."""
    import onboard.adapters.mavlink as link_module

    monkeypatch.setattr(link_module, "STREAM_FALLBACK_AFTER_US", 200_000)

    async def main(cfg):
        async with _running_link(cfg=cfg) as (port, got, link):
            ap = Peer(port, sysid=1, compid=1)
            ap.send(_autopilot_heartbeat())
            await asyncio.sleep(0.6)  # past the fallback's wait (0.2 s here); nothing is ACKed
            ap.send(_autopilot_heartbeat())
            await asyncio.sleep(0.2)
            return ap.received()

    asked = asyncio.run(main({"attitude_hz": 100_000.0}))
    streams = {m.req_stream_id: m.req_message_rate for m in asked if m.get_type() == "REQUEST_DATA_STREAM"}
    assert streams == {mavlink.MAV_DATA_STREAM_EXTRA1: 65535, mavlink.MAV_DATA_STREAM_POSITION: 10,
                       mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: 5}, asked
    caplog.set_level(logging.WARNING, logger="onboard.adapters.mavlink")
    asked = asyncio.run(main({"attitude_hz": float("nan")}))
    kinds = [m.get_type() for m in asked]
    assert kinds.count("COMMAND_LONG") == 3 and kinds.count("REQUEST_DATA_STREAM") == 2, kinds
    bad = [r.getMessage() for r in caplog.records if "attitude_hz" in r.getMessage()]
    assert len(bad) == 1 and "[mavlink] attitude_hz = nan is not a rate in Hz" in bad[0], bad
