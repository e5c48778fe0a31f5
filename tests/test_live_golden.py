"""Golden replay of a *live* flight: the service's MCAP log, replayed by `onboard replay`, gives the
live results exactly (all fields but `ms`), and a log cut anywhere loses at most its last chunk."""

import json
import struct
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.adapters.mcap_replay import iter_engine_inputs, read_flight_mcap
from onboard.core.types import SelectTarget
from onboard.sim import SimConfig, generate
from onboard.sim.live import run_live

MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK = 0x06


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    root = tmp_path_factory.mktemp("live")
    generate(root / "flight", SimConfig(scenario="hover-yaw", seconds=4.0, seed=3))
    return run_live(root / "flight", root, select_after_s=0.5)


def _without_ms(rows):
    return [{k: v for k, v in r.items() if k not in ("ms", "pose", "latency_ms")} for r in rows]


def test_live_run_selected_the_target_through_the_camera_component(live):
    sel = live.selection
    assert sel is not None and sel.ack_result == mavlink.MAV_RESULT_ACCEPTED
    assert live.summary.commands_accepted == 1
    results = read_flight_mcap(live.mcap_path).results
    assert len(results) == live.summary.frames >= 40
    # from the first frame the engine saw after the command (a loaded machine may still have had
    # frames queued before it: see test_live_load)
    first = next(r["frame"] for r in results if r["track"] is not None)
    assert sel.shown_frame < first <= sel.shown_frame + 6
    tracked = [r for r in results if r["frame"] >= first]
    assert len(tracked) >= 20 and all(r["track"] is not None for r in tracked)
    # every delivered frame is either a result or counted as dropped
    assert len(live.deliveries) == live.summary.frames + live.summary.dropped_frames
    assert live.autopilot.sent > 500 and live.autopilot.stream_requests >= 1


def test_cli_replay_of_the_live_log_is_exact(live, tmp_path):
    out = tmp_path / "r.jsonl"
    proc = subprocess.run([sys.executable, "-m", "onboard.cli", "replay", str(live.mcap_path), "--out", str(out),
                           "--no-progress"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    replayed = [json.loads(line) for line in out.read_text().splitlines()]
    logged = list(read_flight_mcap(live.mcap_path).results)
    assert len(replayed) == len(logged) == live.summary.frames
    assert _without_ms(replayed) == _without_ms(logged)
    # each logged result says its latency (capture -> published), which includes the lookahead
    lookahead_ms = live.summary.lookahead_ms
    from onboard.core.sync import SyncConfig

    assert lookahead_ms == SyncConfig().lookahead_us / 1000
    assert all(r["latency_ms"] >= lookahead_ms for r in logged)


def test_post_flight_replay_of_the_live_log_runs_every_frame(live, tmp_path):
    """`--smooth` holds each logged frame back until the telemetry of the 2 s after it is in: every
    frame still gets one result, in order, and the ego-motion moves.  (Statuses may differ: a
    frame that live found its attitude stale can have the samples after it post-flight.)"""
    out = tmp_path / "s.jsonl"
    proc = subprocess.run([sys.executable, "-m", "onboard.cli", "replay", str(live.mcap_path), "--out", str(out),
                           "--no-progress", "--smooth"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    smoothed = [json.loads(line) for line in out.read_text().splitlines()]
    logged = list(read_flight_mcap(live.mcap_path).results)
    assert [r["frame"] for r in smoothed] == [r["frame"] for r in logged]
    moved = sum(r["prev_from_cur"] != s["prev_from_cur"] for r, s in zip(logged, smoothed))
    assert moved >= len(logged) // 2


def test_the_selection_is_stamped_with_the_previewed_frame_and_logged(live):
    """The operator drew on a preview; the command carries no frame index; the service stamps it with
    the last preview it sent, the MCAP keeps that, and the engine started the tracker there."""
    selects = [c for c in iter_engine_inputs(live.mcap_path) if isinstance(c, SelectTarget)]
    assert len(selects) == 1 and live.summary.selections_on_past_frames == 1
    assert selects[0].frame_index == live.selection.shown_frame  # the frame of the preview used
    assert live.summary.previews_sent >= 4  # ~3 fps over 4 s
    results = {r["frame"]: r for r in read_flight_mcap(live.mcap_path).results}
    assert results[live.selection.shown_frame]["track"] is None  # picked on it, started later


def _chunk_ends(data: bytes) -> list[int]:
    """Byte offsets right after each Chunk record (MCAP: opcode u8, length u64 LE, body)."""
    assert data.startswith(MAGIC)
    pos, ends = len(MAGIC), []
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        pos += 9 + length
        if op == OP_CHUNK:
            ends.append(pos)
        if op == 0x02:  # footer
            break
    return ends


def test_truncated_live_log_loses_at_most_the_last_chunk(live, tmp_path):
    data = live.mcap_path.read_bytes()
    ends = _chunk_ends(data)
    assert len(ends) >= 3
    full = _without_ms(read_flight_mcap(live.mcap_path).results)
    kept_at_end = {}
    for e in ends:
        cut = tmp_path / "end.mcap"
        cut.write_bytes(data[:e])
        kept_at_end[e] = len(read_flight_mcap(cut).results)
    for frac in (0.3, 0.55, 0.8):
        offset = int(len(data) * frac)
        cut = tmp_path / f"cut-{frac}.mcap"
        cut.write_bytes(data[:offset])
        flight = read_flight_mcap(cut)
        got = _without_ms(flight.results)
        assert not flight.complete
        assert got == full[:len(got)]  # a prefix, never a damaged result
        done = [e for e in ends if e <= offset]
        expected = kept_at_end[done[-1]] if done else 0
        assert len(got) == expected  # everything in complete chunks, only the open chunk lost
