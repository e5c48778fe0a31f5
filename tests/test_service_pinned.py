"""Behaviours a mutation review found untested: the service's pure helpers (VehicleFix, the stop line's
percentiles and log words, sd_notify's abstract socket, a results line cut short)."""

import json
import math
import os
import socket

from onboard.core.settings import SyncConfig
from onboard.core.types import FrameResult, PositionSample
from onboard.service import JsonlSink, VehicleFix, _pct, describe_log, sd_notify


def _fix(recv_us, lat, source="fused", alt=500.0):
    return PositionSample(recv_us, None, lat, 8.0, alt, 10.0, source, fix_type=3)


def test_a_fix_received_out_of_order_does_not_replace_a_newer_one():
    """On a router two copies of GLOBAL_POSITION_INT can arrive out of order: the downlink
    shows the newest fix, not the last one to arrive."""
    v = VehicleFix(SyncConfig())
    v.feed([_fix(2_000_000, 47.5), _fix(1_000_000, 47.0)])
    assert v.at(2_100_000) == (47.5, 8.0, 500.0)
    v.feed([_fix(2_000_000, 47.6)])  # the same time: the later one
    assert v.at(2_100_000)[0] == 47.6


def test_an_unknown_altitude_is_none_not_nan():
    """The downlink's and the log's JSON have no NaN: an unknown altitude goes out as null."""
    v = VehicleFix(SyncConfig())
    v.feed([_fix(1_000_000, 47.0, alt=float("nan"))])
    assert v.at(1_000_000) == (47.0, 8.0, None)


def test_the_position_source_of_the_sync_is_the_one_shown():
    """[sync] position_source = "gps": the ground is shown the GPS fix, as the engine uses it,
    even while a fused one is fresh; "fused": never the GPS one."""
    fixes = [_fix(1_000_000, 47.0, "fused"), _fix(1_000_000, 46.0, "gps")]
    gps = VehicleFix(SyncConfig(position_source="gps"))
    gps.feed(fixes)
    assert gps.at(1_100_000)[0] == 46.0
    fused = VehicleFix(SyncConfig(position_source="fused"))
    fused.feed([fixes[1]])
    assert fused.at(1_100_000) is None


def test_the_stop_lines_percentiles_stay_within_the_values():
    """p99 of few frames is at most the slowest frame (an extrapolating quantile said 197 ms for
    frames of 0 and 100 ms)."""
    assert _pct([0.0, 100.0], 99) == 99.0
    assert _pct([0.0, 100.0], 50) == 50.0
    assert _pct([10.0, 20.0, 30.0], 99) <= 30.0
    assert _pct([], 50) is None and _pct([7.0], 99) == 7.0
    values = [float(v) for v in range(1, 101)]
    assert _pct(values, 50) == 50.5 and math.isclose(_pct(values, 99), 99.01)


def test_a_log_stopped_after_its_only_file_names_it_without_a_count():
    assert describe_log(("a.mcap",), mcap=True, state="stopped: disk full") == "log stopped: disk full after a.mcap"
    assert describe_log(("a.mcap", "b.mcap"), mcap=True, state="stopped: disk full") == (
        "log stopped: disk full after b.mcap (2 files)")
    assert describe_log(("a.mcap", "b.mcap"), mcap=True) == "log a.mcap and 1 more file"
    assert describe_log(("a.mcap", "b.mcap", "c.mcap"), mcap=True) == "log a.mcap and 2 more files"


def test_sd_notify_reaches_an_abstract_socket():
    """systemd's NOTIFY_SOCKET may be "@name", Linux's abstract namespace (a leading NUL)."""
    name = f"teletrack-pinned-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind("\0" + name)
        srv.settimeout(2)
        assert sd_notify("READY=1", env={"NOTIFY_SOCKET": "@" + name}) is True
        assert srv.recv(100) == b"READY=1"


def test_after_a_line_cut_short_the_next_line_starts_on_a_line_of_its_own(tmp_path):
    """A card that takes half a line and then recovers: the half line stays one bad line, the
    next result is a whole JSON line (glued to the half, both were lost)."""
    path = tmp_path / "results.jsonl"
    sink = JsonlSink(path)
    real = sink._f

    class HalfOnce:
        calls = 0

        def write(self, data):
            HalfOnce.calls += 1
            if HalfOnce.calls == 1:
                return real.write(data[: len(data) // 2])
            return real.write(data)

        def close(self):
            real.close()

    sink._f = HalfOnce()
    for k in range(2):
        sink.send(FrameResult(frame=k, t_us=1 + k, prev_from_cur=None, track=None, score=None,
                              window=None, objects=(), ms=1.0, status="ok"))
    sink.close()
    lines = path.read_bytes().split(b"\n")
    assert sink.dropped_lines == 1
    assert len(lines) == 3 and lines[2] == b""
    assert json.loads(lines[1])["frame"] == 1
