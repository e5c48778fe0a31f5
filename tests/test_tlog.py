"""tlog framing and reading: round trips, damage (garbage, truncation, bad CRC), and two real logs."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as apm

from onboard.adapters.tlog import FramingStats, damage_note, iter_tlog_packets, read_tlog, write_tlog
from onboard.core.types import AttitudeSample, ClockSample, PositionSample, RangeSample
from onboard.errors import UserError

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
REAL = SHARED / "data" / "real"
T0 = 1_700_000_000_000_000


def _packets(n: int = 10, *, sysid: int = 1) -> list[tuple[int, bytes]]:
    """n x (ATTITUDE, GLOBAL_POSITION_INT) at 10 Hz, MAVLink 1 and 2 mixed."""
    mav = apm.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = []
    for i in range(n):
        a = mav.attitude_encode(1000 + 100 * i, 0.0, 0.0, 0.01 * i, 0, 0, 0)
        p = mav.global_position_int_encode(1000 + 100 * i, 473_977_420 + i, 85_455_940, 500_000, 12_000, 0, 0, 0, 0)
        out.append((T0 + 100_000 * i, bytes(a.pack(mav, force_mavlink1=(i % 2 == 0)))))
        out.append((T0 + 100_000 * i + 500, bytes(p.pack(mav))))
    return out


def _write(path: Path, records) -> Path:
    write_tlog(path, records)
    return path


def test_round_trip_records_and_events(tmp_path):
    recs = _packets(10)
    path = _write(tmp_path / "a.tlog", recs)
    assert list(iter_tlog_packets(path)) == recs
    t = read_tlog(path)
    assert t.stats.clean and t.stats.records == 20 and t.stats.packets == 20
    assert t.message_counts == {"ATTITUDE": 10, "GLOBAL_POSITION_INT": 10}
    assert len(t.events_of(AttitudeSample)) == 10 and len(t.events_of(PositionSample)) == 10
    assert t.first_recv_us == T0 and t.last_recv_us == T0 + 900_500
    assert t.rate_hz("ATTITUDE") == pytest.approx(10 / 0.9005)
    assert t.system_id == 1


def test_timesync_of_a_recorder_that_asked_is_kept_in_a_tlog(tmp_path):
    """A tlog's recorder (MAVProxy, QGroundControl) sends TIMESYNC requests itself and stamps the
    tlog on its own clock, so the autopilot's reply echoing the recorder's recent ts1 is a
    round-trip sample on the tlog's clock (unlike on the live link, which asks nothing and drops
    every reply); the autopilot's own requests are one-way samples here as everywhere."""
    gcs = apm.MAVLink(None, srcSystem=255, srcComponent=190)
    ap = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    asked_us = T0 + 150_000
    recs = _packets(3) + [
        (asked_us, bytes(gcs.timesync_encode(0, asked_us * 1000).pack(gcs))),  # the recorder's request
        (asked_us + 40_000, bytes(ap.timesync_encode(1_234_000_000, asked_us * 1000).pack(ap))),  # its reply
        (T0 + 250_000, bytes(ap.timesync_encode(0, 1_300_000_123).pack(ap))),  # the autopilot's request
    ]
    t = read_tlog(_write(tmp_path / "ts.tlog", sorted(recs)))
    assert t.message_counts["TIMESYNC"] == 2 and t.system_id == 1
    assert t.events_of(ClockSample) == (ClockSample(asked_us + 20_000, 1_234_000),
                                        ClockSample(T0 + 250_000, 1_300_000))


def test_events_sorted_by_receive_time_stably(tmp_path):
    recs = _packets(3)
    # a ground station wrote the 3rd record with an earlier time, and two records share a time
    recs[2] = (T0 - 5, recs[2][1])
    recs[4] = (recs[3][0], recs[4][1])
    t = read_tlog(_write(tmp_path / "b.tlog", recs))
    times = [e.recv_us for e in t.events]
    assert times == sorted(times) and times[0] == T0 - 5
    same = [e for e in t.events if e.recv_us == recs[3][0]]
    assert [type(e) for e in same] == [PositionSample, AttitudeSample]  # file order kept


def test_truncated_last_record(tmp_path):
    recs = _packets(5)
    path = tmp_path / "c.tlog"
    write_tlog(path, recs)
    data = path.read_bytes()
    path.write_bytes(data[:-7])
    t = read_tlog(path)
    assert t.stats.truncated_tail_bytes == 8 + len(recs[-1][1]) - 7
    assert t.stats.records == 9 and t.stats.bad_crc == 0 and t.stats.skipped_bytes == 0


def test_garbage_between_records_is_skipped_and_counted(tmp_path):
    recs = _packets(6)
    blob = b"".join(struct.pack(">Q", ts) + pkt for ts, pkt in recs[:5])
    # garbage with magic bytes and a plausible timestamp inside, to tempt the resync
    garbage = b"\xfe\x00\xfd\x07" + struct.pack(">Q", T0) + b"\xfd\xff\xff\x00junk"
    blob += garbage + b"".join(struct.pack(">Q", ts) + pkt for ts, pkt in recs[5:])
    path = tmp_path / "d.tlog"
    path.write_bytes(blob)
    stats = FramingStats()
    got = list(iter_tlog_packets(path, stats))
    assert got == recs
    assert stats.skipped_bytes == len(garbage) and stats.resyncs == 1
    t = read_tlog(path)
    assert t.stats.records == 12 and t.stats.skipped_bytes == len(garbage)
    assert t.stats.bad_crc == 0 and t.stats.bad_data == 0 and len(t.events) == 12


def test_corrupt_payload_byte_is_a_bad_crc_not_an_exception(tmp_path):
    recs = _packets(4)
    ts, pkt = recs[3]
    broken = bytearray(pkt)
    broken[12] ^= 0x55
    recs[3] = (ts, bytes(broken))
    t = read_tlog(_write(tmp_path / "e.tlog", recs))
    assert t.stats.bad_crc == 1 and t.stats.records == 8 and len(t.events) == 7


def test_damage_note_names_what_was_lost(tmp_path):
    """Bad CRCs, skipped bytes and a cut tail were counted and said nowhere."""
    clean = read_tlog(_write(tmp_path / "clean.tlog", _packets(4)))
    assert damage_note(clean.stats, "telemetry.tlog") is None
    recs = _packets(6)
    ts, pkt = recs[3]
    recs[3] = (ts, pkt[:12] + bytes([pkt[12] ^ 0x55]) + pkt[13:])
    blob = b"".join(struct.pack(">Q", t) + p for t, p in recs)
    blob = blob[:60] + b"junk" * 5 + blob[60:-7]  # garbage inside, and the last record cut
    path = tmp_path / "damaged.tlog"
    path.write_bytes(blob)
    st = read_tlog(path).stats
    assert st.skipped_bytes and st.bad_crc == 1 and st.truncated_tail_bytes
    note = damage_note(st, "flight.tlog")
    assert note.startswith("note: flight.tlog is damaged: ") and "\n" not in note, note
    assert f"{st.skipped_bytes} bytes not framed as records ({st.resyncs} resync" in note, note
    assert f"1 of {st.records} records with a bad CRC" in note, note
    assert f"a last record cut short ({st.truncated_tail_bytes} bytes at its end)" in note, note
    assert "receive times have no CRC" in note, note
    # a ground station killed mid-write: a cut tail only, and nothing to say of the rest
    cut = tmp_path / "cut.tlog"
    write_tlog(cut, _packets(4))
    cut.write_bytes(cut.read_bytes()[:-5])
    note = damage_note(read_tlog(cut).stats, "telemetry.tlog")
    assert "a last record cut short" in note and "bad CRC" not in note and "no CRC" not in note, note


def test_signed_mavlink2_packets_are_framed(tmp_path):
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = 1
    pkt = bytes(mav.attitude_encode(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav))
    assert pkt[2] & 0x01  # signed flag
    recs = [(T0, pkt), *_packets(2)]
    t = read_tlog(_write(tmp_path / "s.tlog", recs))
    assert t.stats.clean and t.message_counts["ATTITUDE"] == 3


def test_other_systems_give_no_events(tmp_path):
    gcs = apm.MAVLink(None, srcSystem=255, srcComponent=190)
    other = [(T0 + 1, bytes(gcs.heartbeat_encode(6, 8, 0, 0, 0).pack(gcs)))]
    intruder = _packets(2, sysid=7)  # another vehicle's positions must not mix in
    t = read_tlog(_write(tmp_path / "f.tlog", _packets(5) + other + intruder))
    assert t.system_id == 1 and t.other_system_messages == 5
    assert len(t.events) == 10
    assert read_tlog(tmp_path / "f.tlog", system_id=7).system_id == 7
    assert len(read_tlog(tmp_path / "f.tlog", system_id=7).events) == 4


def test_every_systems_messages_are_counted_so_a_replay_can_say_which_vehicle_it_took(tmp_path):
    # a second vehicle sending attitude at twice the rate won the vote, and nothing said so
    gcs = apm.MAVLink(None, srcSystem=255, srcComponent=190)
    other = [(T0 + 1, bytes(gcs.heartbeat_encode(6, 8, 0, 0, 0).pack(gcs)))]
    second = apm.MAVLink(None, srcSystem=2, srcComponent=1)
    fast = [(T0 + 50_000 * i + 7, bytes(second.attitude_encode(1000 + 50 * i, 0, 0, 1.0, 0, 0, 0).pack(second)))
            for i in range(25)]
    path = _write(tmp_path / "two.tlog", _packets(10) + other + fast)
    t = read_tlog(path)
    assert t.system_id == 2  # the vote, as before: the most attitude/position messages
    assert t.vehicle_messages == {1: 20, 2: 25} and t.vehicle_systems == (2, 1)
    assert t.system_messages == {1: 20, 255: 1, 2: 25}
    asked = read_tlog(path, system_id=1)
    assert asked.system_id == 1 and asked.vehicle_messages == t.vehicle_messages
    assert len(asked.events) == 20


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(UserError, match="not found"):
        read_tlog(tmp_path / "nope.tlog")
    (tmp_path / "empty.tlog").write_bytes(b"")
    t = read_tlog(tmp_path / "empty.tlog")
    assert t.events == () and t.first_recv_us is None and t.duration_s == 0.0
    (tmp_path / "junk.tlog").write_bytes(bytes(range(256)) * 4)
    j = read_tlog(tmp_path / "junk.tlog")
    assert j.events == () and j.stats.skipped_bytes + j.stats.truncated_tail_bytes == 1024


def test_a_file_with_no_message_says_why_in_bytes_and_records(tmp_path):
    assert read_tlog(_write(tmp_path / "ok.tlog", _packets(2))).unreadable_reason() is None
    (tmp_path / "empty.tlog").write_bytes(b"")
    assert read_tlog(tmp_path / "empty.tlog").unreadable_reason() == (
        "no MAVLink messages could be read: the file is empty (0 bytes)")
    (tmp_path / "random.tlog").write_bytes(np.random.default_rng(5).bytes(200_000))
    why = read_tlog(tmp_path / "random.tlog").unreadable_reason()
    # random bytes hold ~1500 magic bytes, but no packet with a good CRC: not a raw stream
    assert why.startswith("no MAVLink messages could be read from its 200000 bytes (0 records, ")
    assert "raw MAVLink stream" not in why


def test_a_raw_mavlink_stream_saved_as_tlog_is_named(tmp_path):
    # the packets without the 8-byte timestamps before each: what a serial capture saved as .tlog is
    (tmp_path / "raw.tlog").write_bytes(b"".join(pkt for _, pkt in _packets(10)))
    t = read_tlog(tmp_path / "raw.tlog")
    assert t.events == () and t.raw_stream_packets == 20
    why = t.unreadable_reason()
    assert "looks like a raw MAVLink stream (20 packets parse as one" in why
    assert "without the 8-byte big-endian Unix-microsecond timestamp" in why
    # a raw stream after a few good records is still a tlog with damage, not a raw stream
    (tmp_path / "mixed.tlog").write_bytes((tmp_path / "raw.tlog").read_bytes()
                                          + _write(tmp_path / "a.tlog", _packets(2)).read_bytes())
    assert read_tlog(tmp_path / "mixed.tlog").unreadable_reason() is None


def test_the_real_log_stripped_of_its_timestamps_is_named_a_raw_stream(tmp_path):
    path = REAL / "cuav-2016-11-12" / "flight.tlog"
    if not path.is_file():
        pytest.skip(f"real data not found at {path} (../shared is absent in a fresh clone)")
    (tmp_path / "raw.tlog").write_bytes(b"".join(pkt for _, pkt in iter_tlog_packets(path)))
    why = read_tlog(tmp_path / "raw.tlog").unreadable_reason()
    assert why is not None and "looks like a raw MAVLink stream" in why


# --------------------------------------------------------------------------------------------
# real logs (CanberraUAV, ../shared/data/real)


def _real(name: str):
    path = REAL / name / "flight.tlog"
    if not path.is_file():
        pytest.skip(f"real data not found at {path} (../shared is absent in a fresh clone)")
    return read_tlog(path)


@pytest.fixture(scope="module")
def cuav2016():
    return _real("cuav-2016-11-12")


@pytest.fixture(scope="module")
def cuav2018():
    return _real("cuav-2018-08-05")


def test_real_2016_quadplane_log(cuav2016):
    t = cuav2016
    assert t.stats.clean and t.stats.unknown == 0 and t.stats.records == 32078
    assert t.duration_s == pytest.approx(132.09, abs=0.01)
    assert t.rate_hz("ATTITUDE") == pytest.approx(8.24, abs=0.05)
    assert t.rate_hz("GLOBAL_POSITION_INT") == pytest.approx(8.31, abs=0.05)
    assert t.rate_hz("GPS_RAW_INT") == pytest.approx(8.55, abs=0.05)
    assert t.message_counts.get("DISTANCE_SENSOR", 0) == 0 and t.message_counts["RANGEFINDER"] == 1089
    assert len(t.events_of(RangeSample)) == 1089
    gps = [e for e in t.events_of(PositionSample) if e.source == "gps"]
    assert {e.fix_type for e in gps} == {3, 4} and all(e.boot_us is not None for e in gps)
    fused = [e for e in t.events_of(PositionSample) if e.source == "fused"]
    assert all(-35.37 < e.lat_deg < -35.35 and 149.16 < e.lon_deg < 149.17 for e in fused)
    assert t.system_id == 2 and t.other_system_messages == 588  # two ground stations (254, 255)


def test_real_2018_log_clocks_agree(cuav2018):
    t = cuav2018
    assert t.stats.clean and t.stats.records == 19205
    assert t.rate_hz("ATTITUDE") == pytest.approx(3.26, abs=0.05)
    assert t.rate_hz("GLOBAL_POSITION_INT") == pytest.approx(3.65, abs=0.05)
    assert t.rate_hz("GPS_RAW_INT") == pytest.approx(3.96, abs=0.05)
    assert "HOME_POSITION" not in t.message_counts and t.message_counts["TIMESYNC"] == 19
    clocks = t.events_of(ClockSample)
    assert len(clocks) == t.message_counts["SYSTEM_TIME"] + 19
    # SYSTEM_TIME and the autopilot's TIMESYNC requests see the same clock: the lower envelope of
    # receive - boot agrees within a few milliseconds.
    # (SYSTEM_TIME has millisecond resolution, these TIMESYNC requests carry microseconds.)
    by_ms = [c for c in clocks if c.boot_us % 1000 == 0]
    assert len(by_ms) == t.message_counts["SYSTEM_TIME"]
    st_off = min(c.recv_us - c.boot_us for c in by_ms)
    ts_off = min(c.recv_us - c.boot_us for c in clocks if c.boot_us % 1000 != 0)
    assert abs(st_off - ts_off) < 5_000  # measured: 0.5 ms
    h = [e.relative_alt_m for e in t.events_of(PositionSample) if e.source == "fused"]
    assert max(h) > 70  # the README's ~81 m AGL survey leg


def _stamps(events, clock):
    """(boot, recv, companion stamp) of every sample with an autopilot time, stamped as the sync
    stamps them (observe, then map)."""
    out = []
    for e in events:
        if getattr(e, "boot_us", None) is not None:
            clock.observe(e.recv_us, e.boot_us)
            out.append((e.boot_us, e.recv_us, clock.to_companion(e.boot_us)))
    return np.array(out, dtype=float)


def test_real_2016_log_lags_by_a_draining_backlog_which_the_whole_log_maps(cuav2016):
    # This tlog holds 589 s of autopilot time received over 128 s: the first 435 s arrive within
    # 16 s, and the backlog drains in steps to a prompt link in the last 5 s.  Online the mapper
    # reads the drain as companion clock steps (11) and squeezes the stamps; the whole log's
    # bounded-drift line spaces them as the autopilot sent them.
    from onboard.core.sync import clock_pairs, post_flight_clock
    from onboard.core.timebase import ClockMapper, live_clock_strays

    online = _stamps(cuav2016.events, ClockMapper())
    offline_clock = post_flight_clock(cuav2016.events)
    offline = _stamps(cuav2016.events, offline_clock)
    boot, recv = offline[:, 0], offline[:, 1]
    span = boot.max() - boot.min()
    assert span > 580e6 and recv.max() - recv.min() < 130e6
    assert len(offline_clock.segments) == 1 and len(offline_clock.segments[0]) == 1
    assert offline_clock.resets == 0 and offline_clock.companion_steps_us == 0
    spacing = (offline[:, 2] - boot)  # companion - autopilot time, per sample
    assert np.ptp(spacing) < 1000e-6 * span + 2 * 50_000  # the drift bound, the online tolerance
    assert np.ptp(online[:, 2] - boot) > 100e6  # online: hundreds of seconds squeezed
    # the backlog has drained: the line touches there, the radio's bursts lag up to 0.32 s
    end = boot > boot.max() - 3e6
    late = recv[end] - offline[end, 2]
    assert 0 <= late.min() < 10_000 and late.max() < 400_000 and np.median(late) < 200_000
    # what `onboard replay` without --smooth would note: nearly every sample, up to 462 s off
    n, strays, worst_us = live_clock_strays(clock_pairs(cuav2016.events))
    assert strays > 0.95 * n and worst_us > 400e6


def test_real_2018_log_offline_clock_leaves_the_online_stamps_alone(cuav2018):
    # A healthy link: the online mapping strays at most 26 ms from the whole log's line, within
    # the tolerance, so every sample keeps the stamp it had live.
    from onboard.core.sync import clock_pairs, post_flight_clock
    from onboard.core.timebase import ClockMapper, live_clock_strays

    online = _stamps(cuav2018.events, ClockMapper())
    offline = _stamps(cuav2018.events, post_flight_clock(cuav2018.events))
    assert np.array_equal(online[:, 2], offline[:, 2])
    n, strays, _ = live_clock_strays(clock_pairs(cuav2018.events))
    assert n == len(online) and strays == 0


# --------------------------------------------------------------------------------------------
# property: any damage is accounted for byte by byte, and never raises

_RECS = _packets(4)


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=300), st.integers(0, len(_RECS)), st.integers(0, 40))
def test_damage_is_accounted_for(tmp_path_factory, garbage, where, cut):
    blob = b"".join(struct.pack(">Q", ts) + pkt for ts, pkt in _RECS[:where])
    blob += garbage + b"".join(struct.pack(">Q", ts) + pkt for ts, pkt in _RECS[where:])
    blob = blob[: len(blob) - cut]
    path = tmp_path_factory.mktemp("p") / "x.tlog"
    path.write_bytes(blob)
    stats = FramingStats()
    got = list(iter_tlog_packets(path, stats))
    assert sum(8 + len(p) for _, p in got) + stats.skipped_bytes + stats.truncated_tail_bytes == len(blob)
    read_tlog(path)  # decodes whatever was framed without raising
    if not garbage and not cut:
        assert got == _RECS


# --------------------------------------------------------------------------------------------
# whose telemetry: one (system, component), as the live link locks it


def _heartbeat(sysid: int, compid: int, mav_type: int, autopilot: int, t_us: int) -> tuple[int, bytes]:
    mav = apm.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return t_us, bytes(mav.heartbeat_encode(mav_type, autopilot, 0, 0, 0).pack(mav))


def _gimbal_attitude(n: int, *, compid: int = 154) -> list[tuple[int, bytes]]:
    """A gimbal (or companion) of system 1 sending its own ATTITUDE (yaw 0.3) just before the
    autopilot's, with the same time_boot_ms: mixed in, 25 px of ego-motion error, every frame ok."""
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=compid)
    return [(T0 + 100_000 * i - 1, bytes(mav.attitude_encode(1000 + 100 * i, 0, 0, 0.3, 0, 0, 0).pack(mav)))
            for i in range(n)]


def test_a_gimbal_of_the_vehicles_own_system_is_not_mixed_into_its_attitude(tmp_path):
    recs = (_packets(10) + _gimbal_attitude(10)
            + [_heartbeat(1, 1, apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_ARDUPILOTMEGA, T0 + 5),
               _heartbeat(1, 154, apm.MAV_TYPE_GIMBAL, apm.MAV_AUTOPILOT_INVALID, T0 + 6)])
    t = read_tlog(_write(tmp_path / "g.tlog", sorted(recs, key=lambda r: r[0])))
    assert (t.system_id, t.component_id, t.autopilot) == (1, 1, True)
    yaws = [e.yaw_rad for e in t.events_of(AttitudeSample)]
    assert yaws == pytest.approx([0.01 * i for i in range(10)])  # the autopilot's only
    assert t.ignored_components == {154: (10, apm.MAV_TYPE_GIMBAL)}
    assert t.message_counts["ATTITUDE"] == 10 and t.vehicle_messages == {1: 20}
    # --system-id names the system; its component is locked the same way
    asked = read_tlog(tmp_path / "g.tlog", system_id=1)
    assert asked.component_id == 1 and len(asked.events_of(AttitudeSample)) == 10


def test_an_autopilot_heartbeat_wins_over_a_louder_component(tmp_path):
    # the gimbal sends 30 ATTITUDE, the autopilot 20 attitude/position: the HEARTBEAT decides
    loud = _gimbal_attitude(30, compid=154)
    recs = _packets(10) + loud + [_heartbeat(1, 1, apm.MAV_TYPE_HEXAROTOR, apm.MAV_AUTOPILOT_PX4, T0 + 5)]
    t = read_tlog(_write(tmp_path / "a.tlog", sorted(recs, key=lambda r: r[0])))
    assert (t.component_id, t.autopilot) == (1, True) and t.ignored_components == {154: (30, None)}
    # a component that says it is a peripheral loses to one that says nothing
    recs = _packets(10) + loud + [_heartbeat(1, 154, apm.MAV_TYPE_GIMBAL, apm.MAV_AUTOPILOT_GENERIC, T0 + 5)]
    t = read_tlog(_write(tmp_path / "b.tlog", sorted(recs, key=lambda r: r[0])))
    assert (t.component_id, t.autopilot) == (1, False)


def test_without_any_heartbeat_the_component_with_the_most_telemetry_is_taken(tmp_path):
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=191)  # a companion: positions 30 m off
    companion = [(T0 + 100_000 * i + 900, bytes(mav.global_position_int_encode(
        1000 + 100 * i, 473_980_120, 85_455_940, 500_000, 12_000, 0, 0, 0, 0).pack(mav))) for i in range(3)]
    t = read_tlog(_write(tmp_path / "c.tlog", sorted(_packets(10) + companion, key=lambda r: r[0])))
    assert (t.system_id, t.component_id, t.autopilot) == (1, 1, False)
    assert len(t.events_of(PositionSample)) == 10 and t.ignored_components == {191: (3, None)}


def test_without_any_heartbeat_a_loud_gimbal_does_not_outvote_the_autopilots_positions(tmp_path):
    # a gimbal's 30 ATTITUDE against the autopilot's 10 + 10 attitude/position: the gimbal won the
    # count, all the autopilot's telemetry was dropped, and the recording refused for "no position"
    t = read_tlog(_write(tmp_path / "g.tlog", sorted(_packets(10) + _gimbal_attitude(30), key=lambda r: r[0])))
    assert (t.system_id, t.component_id, t.autopilot) == (1, 1, False)
    assert len(t.events_of(PositionSample)) == 10 and t.ignored_components == {154: (30, None)}


def test_a_tied_vote_between_two_vehicles_is_known(tmp_path):
    t = read_tlog(_write(tmp_path / "t.tlog", sorted(_packets(5, sysid=2) + _packets(5), key=lambda r: r[0])))
    assert t.system_id == 2 and t.tied_systems == (1,)  # the first heard, which nothing says is right
    assert read_tlog(tmp_path / "t.tlog", system_id=1).tied_systems == ()
    assert read_tlog(_write(tmp_path / "u.tlog", _packets(5) + _packets(4, sysid=2))).tied_systems == ()


def test_a_tlog_whose_recorder_clock_was_never_set_is_named(tmp_path):
    # a Pi or an embedded ground station without RTC/NTP: 1970 + 1000 s, called a raw MAVLink
    # stream "without the 8-byte timestamp" the records do have
    recs = [(1_000_000_000 + t - T0, pkt) for t, pkt in _packets(10)]
    t = read_tlog(_write(tmp_path / "1970.tlog", recs))
    why = t.unreadable_reason()
    assert "raw MAVLink stream" not in why, why
    assert ("receive times before 2000 (the first at 1970-01-01 00:16:40 UTC, 1000 s after 1970): "
            "the recorder's clock was not set (20 packets frame as records with them)") in why, why
    # a raw stream is still one
    (tmp_path / "raw.tlog").write_bytes(b"".join(pkt for _, pkt in _packets(10)))
    assert "raw MAVLink stream" in read_tlog(tmp_path / "raw.tlog").unreadable_reason()


def test_a_file_of_another_format_given_as_the_tlog_is_named(tmp_path):
    # a DataFlash .BIN, a ULog, a gzipped or zipped tlog: "2981888 bytes not framed as records"
    import gzip

    tlog = _write(tmp_path / "t.tlog", _packets(10)).read_bytes()
    cases = {"log.bin": (b"\xa3\x95\x80\x80" + bytes(200), "an ArduPilot DataFlash log"),
             "log.ulg": (b"ULog\x01\x12\x35" + bytes(200), "a PX4 ULog"),
             "t.tlog.gz": (gzip.compress(tlog), "gzip-compressed, not a MAVLink tlog: gunzip it first")}
    for name, (data, said) in cases.items():
        (tmp_path / name).write_bytes(data)
        why = read_tlog(tmp_path / name).unreadable_reason()
        assert said in why and "not a MAVLink tlog" in why, (name, why)
    real = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "flights" / "arducopter-log171.bin"
    if real.is_file():
        assert "an ArduPilot DataFlash log" in read_tlog(real).unreadable_reason()
