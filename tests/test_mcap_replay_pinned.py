"""Behaviours a mutation review found untested: the MCAP replay's ROI frame, commands, sequence and image
checks, result comparison, a damaged summary and a damaged chunk of the last results."""

from __future__ import annotations

import dataclasses
import io
import json
import struct

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.records import Message
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log
from onboard.adapters.mcap_replay import (
    ReplayFrame,
    iter_engine_inputs,
    read_flight_mcap,
    replay_mcap_file,
    result_mismatches,
)
from onboard.core.types import Box, Frame, FrameResult, SelectTarget
from onboard.errors import UserError
from onboard.replay import ReplayOptions
from test_mcap_replay import CAMERA, _chunks_with_records, _flight_inputs, _run_live, logged_flight


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return logged_flight(tmp_path_factory.mktemp("pinned") / "flight.mcap")


def test_a_replay_roi_on_the_logs_first_frame_is_taken(flight):
    path, live = flight
    box = Box(60.0, 40.0, 20.0, 20.0)
    replayed = replay_mcap_file(path, ReplayOptions(roi=box, roi_frame=live[0].frame))
    assert replayed[0].frame == live[0].frame and replayed[0].track is not None


def test_a_replay_roi_on_a_frame_dropped_live_is_applied_to_the_next(tmp_path):
    # frame 8 never reached the engine live (the camera dropped it): the log has no entry for it
    items = [it for it in _flight_inputs() if not (it[0] == "frame" and it[1][0] == 8)]
    path = tmp_path / "dropped.mcap"
    live, logger = _run_live(items, path)
    logger.close()
    assert 8 not in [r.frame for r in live]
    replayed = replay_mcap_file(path, ReplayOptions(roi=Box(60.0, 40.0, 20.0, 20.0), roi_frame=8))
    nine = next(r for r in replayed if r.frame == 9)
    assert nine.track is not None and "picked on frame 8" in nine.status, nine.status


def test_a_logged_selection_keeps_the_frame_it_was_picked_on(tmp_path):
    path = tmp_path / "cmd.mcap"
    log = McapLogger(path, camera=CAMERA)
    log.log_command(SelectTarget(Box(10.0, 12.0, 8.0, 6.0), frame_index=7), 1_000_000)
    log.log_command(SelectTarget(Box(1.0, 2.0, 3.0, 4.0)), 1_100_000)
    log.close()
    assert list(iter_engine_inputs(path)) == [SelectTarget(Box(10.0, 12.0, 8.0, 6.0), frame_index=7),
                                              SelectTarget(Box(1.0, 2.0, 3.0, 4.0), frame_index=None)]


def _raw_log(path, messages):
    """An MCAP with the logger's input channels and `messages` (topic, sequence, bytes) as given."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        w.add_attachment(0, 0, "camera.json", "application/json",
                         json.dumps(dataclasses.asdict(CAMERA)).encode())
        js = w.register_schema("teletrack.json", "jsonschema", b'{"type": "object"}')
        ch = {"/camera/image": w.register_channel("/camera/image", "protobuf", register_schema(w, CompressedImage)),
              "/camera/frame": w.register_channel("/camera/frame", "json", js),
              "/engine/telemetry": w.register_channel("/engine/telemetry", "json", js)}
        for k, (topic, seq, data) in enumerate(messages):
            t = (1_000_000 + 1000 * k) * 1000
            w.add_message(ch[topic], log_time=t, data=data, publish_time=t, sequence=seq)
        w.finish()
    return path


def _att_json(t_us: int) -> bytes:
    return json.dumps({"type": "AttitudeSample", "recv_us": t_us, "boot_us": None, "roll_rad": 0.0,
                       "pitch_rad": 0.0, "yaw_rad": 0.0, "body_rates_rad_s": None}).encode()


def test_two_inputs_with_one_sequence_number_are_refused(tmp_path):
    path = _raw_log(tmp_path / "dup.mcap", [("/engine/telemetry", 0, _att_json(1_000_000)),
                                            ("/engine/telemetry", 1, _att_json(1_001_000)),
                                            ("/engine/telemetry", 1, _att_json(1_002_000))])
    with pytest.raises(UserError, match="MCAP log inputs out of order: sequence 1 after 1"):
        list(iter_engine_inputs(path))


def test_a_frame_whose_image_is_lost_is_not_given_another_frames_image(tmp_path):
    # frame 0's record and frame 1's image lost (a damaged log): frame 1 must not come back with
    # frame 0's pixels
    _, jpeg = frame_for_engine_and_log(np.full((CAMERA.height_px, CAMERA.width_px, 3), 77, np.uint8))
    img = CompressedImage(frame_id="camera", data=jpeg, format="jpeg").SerializeToString()
    info = {"index": 1, "t_us": 1_100_000, "crc32": None, "plan": None, "notes": [], "corrupt": None}
    path = _raw_log(tmp_path / "lost.mcap", [("/camera/image", 0, img),
                                             ("/camera/frame", 1, json.dumps(info).encode()),
                                             ("/engine/telemetry", 2, _att_json(1_200_000))])
    items = list(iter_engine_inputs(path))
    assert not [i for i in items if isinstance(i, ReplayFrame)]
    assert len(items) == 1


def test_a_frame_whose_pixels_are_not_what_the_live_engine_saw_is_flagged(tmp_path):
    rng = np.random.default_rng(3)
    raw = rng.integers(0, 255, (CAMERA.height_px, CAMERA.width_px, 3), dtype=np.uint8)
    decoded, jpeg = frame_for_engine_and_log(raw)
    path = tmp_path / "crc.mcap"
    log = McapLogger(path, camera=CAMERA)
    log.log_frame(Frame(0, 1_000_000, decoded), jpeg)  # as the service does: the decoded image
    log.log_frame(Frame(1, 1_100_000, raw), jpeg)  # a CRC of other pixels than the JPEG decodes to
    log.close()
    frames = [i for i in iter_engine_inputs(path) if isinstance(i, ReplayFrame)]
    assert [(f.frame.index, f.pixels_match) for f in frames] == [(0, True), (1, False)]


def test_a_live_results_latency_is_not_a_mismatch_and_a_missing_result_is(tmp_path):
    path = tmp_path / "lat.mcap"
    log = McapLogger(path, camera=CAMERA)
    results = [FrameResult(k, 1_000_000 + 100_000 * k, None, Box(10, 20, 8, 4), 0.9, None, (), 3.0, "ok")
               for k in range(3)]
    for r in results:
        log.log_result(r, latency_ms=42.5)  # the live service logs each result's latency
    log.close()
    logged = list(read_flight_mcap(path).results)
    assert all(row["latency_ms"] == 42.5 for row in logged)
    assert result_mismatches(results, logged) == []
    assert result_mismatches(results[:2], logged) == ["2 replayed results, 3 logged"]


def _footer(data: bytes) -> tuple[int, int]:
    """(summary_start, summary_offset_start) of a finished MCAP."""
    return struct.unpack_from("<QQ", data, len(data) - 8 - 29 + 9)


@pytest.mark.parametrize("damage", ["offset", "length"])
def test_a_log_whose_summary_is_damaged_is_read_whole_in_sequence(flight, tmp_path, damage):
    # the summary is an index of the data section, not the data: damaged, the data section is
    # read in sequence, all of it, and nothing was lost
    path, live = flight
    data = bytearray(path.read_bytes())
    summary_start, _ = _footer(bytes(data))
    pos = summary_start
    while data[pos] != 0x08:  # the first ChunkIndex record of the summary
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    if damage == "offset":  # its chunk_start_offset off by one: the summary's CRC no longer matches
        data[pos + 9 + 16] ^= 0x01
    else:  # its record length runs past the file: the summary does not parse
        data[pos + 6] ^= 0x40
    damaged = tmp_path / "summary.mcap"
    damaged.write_bytes(bytes(data))
    whole, got = read_flight_mcap(path), read_flight_mcap(damaged)
    assert got.complete and got.damage == () and got.cut_short == ()
    assert got.input_count == whole.input_count and got.results == whole.results
    replayed = replay_mcap_file(damaged, ReplayOptions())
    assert [r.frame for r in replayed] == [r.frame for r in live]


def test_frames_after_a_damaged_chunk_of_the_last_results_are_still_replayed(tmp_path):
    # the service logs a result after later inputs (it publishes it when done), so the last
    # results can sit in a chunk of their own; damaged, the frames they were of (processed live)
    # were taken for frames "logged as the service stopped" and left out of the replay
    from onboard.core.types import AttitudeSample

    path = tmp_path / "lag.mcap"
    log = McapLogger(path, camera=CAMERA, config={"engine": {"ego_mode": "attitude"}}, chunk_size=4096)
    rng = np.random.default_rng(5)
    t0 = 1_760_000_000_000_000
    prev = None
    for k in range(6):
        image, jpeg = frame_for_engine_and_log(
            rng.integers(0, 255, (CAMERA.height_px, CAMERA.width_px, 3), dtype=np.uint8))
        log.log_frame(Frame(k, t0 + 100_000 * k, image), jpeg)
        if prev is not None:
            log.log_result(prev)
        prev = FrameResult(k, t0 + 100_000 * k, None, None, 0.0, None, (), 3.0, "ok")
    for j in range(40):  # a burst of telemetry closes the chunk before the last result
        log.log_telemetry(AttitudeSample(t0 + 500_000 + 100 * j, None, 0.0, 0.0, 0.0))
    log.flush()
    log.log_result(prev)  # frame 5's result, in the last chunk
    log.close()
    data = path.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    topic = {cid: ch.topic for cid, ch in summary.channels.items()}
    chunks = _chunks_with_records(data)
    offset, last = chunks[-1]
    assert {topic[r.channel_id] for r in last if isinstance(r, Message)} <= {"/results", "/results/annotations"}
    length = next(ci.chunk_length for ci in summary.chunk_indexes if ci.chunk_start_offset == offset)
    bad = bytearray(data)
    for i in range(offset + 60, offset + length - 4):
        bad[i] ^= 0xA5
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(bad))
    got = read_flight_mcap(damaged)
    assert len(got.damage) == 1 and got.result_frames == (0, 4)
    notes: list[str] = []
    replayed = replay_mcap_file(damaged, ReplayOptions(), on_note=notes.append)
    assert [r.frame for r in replayed] == [0, 1, 2, 3, 4, 5]
    assert not [x for x in notes if "logged as the service stopped" in x], notes
