"""Behaviours a mutation review found untested: the stream requests' timers, rates and targets, driven
through `MavlinkLink.feed` with chosen receive times (no sockets, no waiting)."""

from pymavlink.dialects.v20 import common as mavlink

from onboard.adapters.mavlink import MavlinkLink
from onboard.config import MavlinkConfig

T0 = 1_700_000_000_000_000


class FedLink:
    """A link fed bytes by hand at chosen times; what it sends is decoded into `sent`."""

    def __init__(self, **cfg):
        self.link = MavlinkLink(MavlinkConfig(connection="udpin:127.0.0.1:14550", **cfg),
                                on_message=lambda m, t: None)
        self._rx = mavlink.MAVLink(None)
        self.sent: list = []
        self.link._send_raw = lambda buf: self.sent.extend(self._rx.parse_buffer(buf) or []) or True
        self._codecs: dict = {}

    def hear(self, msg, at_s: float, src=(1, 1)) -> None:
        codec = self._codecs.setdefault(src, mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
        self.link.feed(bytes(msg.pack(codec)), T0 + round(at_s * 1e6))

    def heartbeat(self, at_s: float, src=(1, 1)) -> None:
        self.hear(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                                    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3), at_s, src)

    def ack_all(self, at_s: float, src=(1, 1), to=(1, 100)) -> None:
        for m in self.take():
            if m.get_type() == "COMMAND_LONG":
                self.hear(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_ACCEPTED,
                                                              0, 0, *to), at_s, src)

    def take(self) -> list:
        out, self.sent = self.sent, []
        return out


def _kinds(msgs) -> list[str]:
    return [m.get_type() for m in msgs]


def test_the_streams_are_asked_for_again_every_30_s():
    """In case a reboot went unseen (its time since boot not heard going back): the rates are
    asked for again at the first HEARTBEAT more than 30 s after the last request."""
    f = FedLink()
    f.heartbeat(0.0)
    f.ack_all(0.1)
    for t in (1.0, 10.0, 29.9):
        f.heartbeat(t)
    assert f.take() == []
    f.heartbeat(30.2)
    again = f.take()
    assert _kinds(again) == ["COMMAND_LONG"] * 4
    assert all(m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL for m in again)


def test_the_fallback_waits_one_and_a_half_seconds_for_the_ack():
    """REQUEST_DATA_STREAM (which sets ArduPilot's SRn_* parameters) only once the autopilot has
    not ACKed SET_MESSAGE_INTERVAL for STREAM_FALLBACK_AFTER_US (1.5 s): at a HEARTBEAT 1 s on
    nothing yet, at the one after 1.5 s the fallback, once."""
    f = FedLink()
    f.heartbeat(0.0)
    assert _kinds(f.take()) == ["COMMAND_LONG"] * 4
    f.heartbeat(1.0)
    assert f.take() == []
    f.heartbeat(1.6)
    assert _kinds(f.take()) == ["REQUEST_DATA_STREAM"] * 3
    f.heartbeat(2.6)
    assert f.take() == []


def test_a_rate_under_1_hz_is_asked_for_as_1_hz_not_as_0_which_stops_the_stream():
    """The config takes `gps_hz = 0.5`.  SET_MESSAGE_INTERVAL carries it exactly (2 s); the
    fallback's whole-Hz rate rounds it to 0, and REQUEST_DATA_STREAM at rate 0 is a request to
    *stop* the stream: it is sent as 1 Hz."""
    f = FedLink(gps_hz=0.5, system_time_hz=0.2)
    f.heartbeat(0.0)
    asked = {int(m.param1): m.param2 for m in f.take()}
    assert asked[mavlink.MAVLINK_MSG_ID_GPS_RAW_INT] == 2_000_000
    assert asked[mavlink.MAVLINK_MSG_ID_SYSTEM_TIME] == 5_000_000
    f.heartbeat(2.0)
    streams = {m.req_stream_id: (m.req_message_rate, m.start_stop) for m in f.take()}
    assert streams == {mavlink.MAV_DATA_STREAM_EXTRA1: (100, 1), mavlink.MAV_DATA_STREAM_POSITION: (10, 1),
                       mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (1, 1)}


def test_an_autopilot_that_takes_over_must_ack_for_itself():
    """Another system's autopilot heard first ACKed the intervals; ours (system_id) takes over
    and is asked too.  Its silence gets it the fallback: the other one's ACK says nothing of it."""
    f = FedLink()
    f.heartbeat(0.0, src=(2, 1))
    asked = f.take()
    assert {(m.target_system, m.target_component) for m in asked} == {(2, 1)}
    f.sent = asked
    f.ack_all(0.1, src=(2, 1))
    assert f.link.interval_accepted
    f.heartbeat(0.5)  # ours: takes over
    assert {(m.target_system, m.target_component) for m in f.take()} == {(1, 1)}
    assert not f.link.interval_accepted
    f.heartbeat(2.1)
    fallback = f.take()
    assert _kinds(fallback) == ["REQUEST_DATA_STREAM"] * 3
    assert {(m.target_system, m.target_component) for m in fallback} == {(1, 1)}


def test_an_ack_to_a_ground_station_is_not_ours_whatever_its_component():
    """On a router the autopilot's ACK of a ground station's SET_MESSAGE_INTERVAL (target system
    255, component 0 as some senders fill it) must not stop our fallback."""
    f = FedLink()
    f.heartbeat(0.0)
    f.ack_all(0.1, to=(255, 0))
    assert not f.link.interval_accepted
    f.heartbeat(1.6)
    assert _kinds(f.take()) == ["REQUEST_DATA_STREAM"] * 3
    g = FedLink()
    g.heartbeat(0.0)
    g.ack_all(0.1, to=(0, 0))  # a sender that fills no target: taken as ours
    assert g.link.interval_accepted


def _attitude(boot_ms: int):
    return mavlink.MAVLink_attitude_message(boot_ms, 0.1, 0, 0, 0, 0, 0)


def test_a_reboot_is_seen_against_the_latest_time_since_boot_not_the_first():
    """Up from 0.5 s to 10 min since boot, then back to 1.5 s: a reboot (the streams are asked
    for again at the next HEARTBEAT).  Measured against the first time heard (0.5 s), 1.5 s
    would look like no step back at all."""
    f = FedLink()
    f.heartbeat(0.0)
    f.ack_all(0.05)
    f.hear(_attitude(500), 0.1)
    f.hear(_attitude(600_000), 0.2)
    f.heartbeat(1.0)
    assert f.take() == [] and f.link.reboots_seen == 0
    f.hear(_attitude(1_500), 3.0)
    assert f.link.reboots_seen == 1
    f.heartbeat(3.5)
    assert _kinds(f.take()) == ["COMMAND_LONG"] * 4


def test_a_second_autopilot_of_the_same_system_does_not_take_over():
    """Two autopilot HEARTBEATs of `system_id` (a second flight controller, a companion's own
    autopilot emulation): the first heard stays followed, and the other's ATTITUDE is ignored."""
    f = FedLink()
    f.heartbeat(0.0, src=(1, 1))
    f.heartbeat(0.1, src=(1, 2))
    assert f.link.sources.locked == (1, 1)
    f.hear(_attitude(1_000), 0.2, src=(1, 2))
    assert f.link.stats.telemetry_ignored == 1
    f.take()
    f.heartbeat(1.0, src=(1, 2))
    assert f.take() == []  # not asked for streams either


def test_telemetry_held_before_any_lock_is_bounded():
    """Before the first HEARTBEAT or ATTITUDE, telemetry of unknown origin is held for the
    sender that takes the lock, at most PRE_LOCK_HELD (64) messages; the rest is counted as
    ignored (a router full of others' SYSTEM_TIME must not grow the hold without end)."""
    f = FedLink()
    for k in range(100):
        f.hear(mavlink.MAVLink_system_time_message(0, 1_000 + k), 0.001 * k, src=(1, 1))
    assert len(f.link.sources._held) == 64
    assert f.link.stats.telemetry_ignored == 36
    got = []
    f.link.on_message = lambda m, t: got.append(m.get_type())
    f.heartbeat(0.5)
    f.hear(_attitude(2_000), 0.6)
    assert got.count("SYSTEM_TIME") == 64


def test_ignored_sources_are_named_up_to_eight_then_said_once(caplog):
    import logging

    caplog.set_level(logging.WARNING, logger="onboard.adapters.mavlink")
    f = FedLink()
    f.heartbeat(0.0)
    for sysid in range(2, 14):  # 12 other senders of ATTITUDE
        f.hear(_attitude(1_000), 0.1, src=(sysid, 1))
        f.hear(_attitude(1_100), 0.2, src=(sysid, 1))
    said = [r.getMessage() for r in caplog.records if "ignoring telemetry" in r.getMessage()]
    assert len(said) == 9, said
    assert all("system 1 component 1" in s for s in said[:8])
    assert said[8].endswith("ignoring telemetry from more than 8 other sources; the others are only "
                            "counted (telemetry_ignored)")
    assert f.link.stats.telemetry_ignored == 24


def test_the_signing_timestamp_never_goes_back_below_the_saved_one(tmp_path):
    """A Raspberry Pi has no real-time clock: booted without NTP its clock is behind the last
    run's.  Our signing timestamps continue from the saved one (a peer that heard them would
    refuse lower ones as replays); with a clock ahead, the clock's."""
    import json

    from onboard.adapters.mavlink import SIGNING_EPOCH_S, companion_now_us

    key = bytes(range(32))
    now_ts = (companion_now_us() // 1_000_000 - SIGNING_EPOCH_S) * 100_000
    ahead = now_ts + 3600 * 100_000 * 24  # saved by a run whose clock was a day ahead
    (tmp_path / "signing.json").write_text(json.dumps({"timestamp": ahead, "streams": {}}))
    link = MavlinkLink(MavlinkConfig(connection="udpin:127.0.0.1:14550"), on_message=lambda m, t: None,
                       key=key, state_dir=tmp_path)
    assert link.mav.signing.timestamp == ahead + 1
    (tmp_path / "signing.json").write_text(json.dumps({"timestamp": 5, "streams": {}}))
    link = MavlinkLink(MavlinkConfig(connection="udpin:127.0.0.1:14550"), on_message=lambda m, t: None,
                       key=key, state_dir=tmp_path)
    assert now_ts <= link.mav.signing.timestamp <= now_ts + 200_000


def test_once_the_link_has_been_up_a_taken_port_is_a_loss_retried_not_a_refusal():
    """EndpointRefused (exit 75) is for a port taken at start-up only: later in the flight the
    link keeps retrying (the README's "any loss is retried for as long as the service runs")."""
    import errno

    link = FedLink().link
    taken = OSError(errno.EADDRINUSE, "Address already in use")
    assert "port 14550 on 127.0.0.1 is taken" in link._refused_at_start(taken)
    link._link_up()
    assert link._refused_at_start(taken) is None


def test_link_telemetry_drops_the_oldest_and_counts_them():
    from onboard.adapters.mavlink import LinkTelemetry

    tele = LinkTelemetry(maxlen=2)
    codec = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavlink.MAVLink(None)
    for k in range(3):
        msg = rx.parse_buffer(bytes(_attitude(1_000 + k).pack(codec)))[0]
        tele.on_message(msg, T0 + k)
    assert tele.dropped == 1
    assert [t for t, _ in tele.drain()] == [T0 + 1, T0 + 2]
