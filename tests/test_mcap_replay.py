"""Golden replay: live engine + MCAP log, then replay from the log gives the same results; a log cut
at any byte still replays up to its last complete chunk."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from onboard.adapters.mavlink_decode import MavlinkStreamDecoder, event_from_message
from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log
from onboard.adapters.mcap_replay import (
    ReplayFrame,
    iter_engine_inputs,
    read_flight_mcap,
    replay_mcap,
    result_mismatches,
)
from onboard.adapters.recording import CorruptFrame
from onboard.core.engine import Engine, EngineConfig, WorkPlan
from onboard.core.types import AttitudeSample, Box, CameraModel, Frame, SelectTarget, StopTracking

CAMERA = CameraModel.from_sensor(
    width_px=160, height_px=120, focal_length_mm=3.5, sensor_width_mm=4.8, sensor_height_mm=3.6, fps=10.0
)
T0_US = 1_760_000_000_000_000
LAT0, LON0 = 47.3977, 8.5456


def _textured(rng: np.random.Generator) -> np.ndarray:
    """Ground texture: smooth random blobs (so JPEG keeps structure) plus a moving bright square."""
    small = rng.integers(0, 255, (15, 20, 3), dtype=np.uint8)
    import cv2

    return cv2.resize(small, (CAMERA.width_px, CAMERA.height_px), interpolation=cv2.INTER_CUBIC)


def _flight_inputs(n_frames: int = 12, seed: int = 1):
    """A live input stream: MAVLink packet bytes (ATTITUDE 50 Hz, GLOBAL_POSITION_INT 10 Hz,
    SYSTEM_TIME 1 Hz) interleaved with frames at 10 fps, one SelectTarget, one StopTracking, one
    corrupt frame and one frame with a reduced budget plan."""
    rng = np.random.default_rng(seed)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    boot0_ms = 5_000
    items = []
    base = _textured(rng)
    for step in range(n_frames * 5 + 1):  # 20 ms steps
        t_us = T0_US + step * 20_000
        boot_ms = boot0_ms + step * 20
        yaw = 0.2 + 0.01 * step
        pkts = [mav.attitude_encode(boot_ms, 0.01, -0.02, yaw, 0.0, 0.0, 0.5).pack(mav)]
        if step % 5 == 0:
            north = 0.05 * step
            lat = int(round((LAT0 + north / 111_320.0) * 1e7))
            pkts.append(
                mav.global_position_int_encode(boot_ms, lat, int(LON0 * 1e7), 500_000, 15_000, 250, 0, 0, 0).pack(mav)
            )
        if step % 50 == 0:
            pkts.append(mav.system_time_encode(t_us, boot_ms).pack(mav))
        blob = b"".join(pkts)
        # the serial reader hands over arbitrary chunks: split one read mid-packet
        if step == 7:
            items += [("mav", blob[:11], t_us), ("mav", blob[11:], t_us + 300)]
        else:
            items.append(("mav", blob, t_us))
        if step % 5 == 2:
            k = step // 5
            img = np.roll(base, shift=(k, 2 * k), axis=(0, 1)).copy()
            img[40:55, 60 + 2 * k : 75 + 2 * k] = 250
            if k == 3:
                items.append(("cmd", SelectTarget(Box(60.0 + 2 * k, 40.0, 15.0, 15.0)), t_us + 1000))
            if k == 9:
                items.append(("cmd", StopTracking(), t_us + 1000))
            if k == 6:
                items.append(("corrupt", (k, t_us + 5_000, "corrupt frame: truncated JPEG"), t_us + 5_000))
            else:
                plan = WorkPlan(segment=False) if k == 4 else None
                items.append(("frame", (k, img, plan), t_us + 5_000))
    return items


def _run_live(items, out, *, config: dict | None = None,
              budget_notes: bool = False) -> tuple[list, McapLogger]:
    """What the service does: log each input right before feeding it, then log the result.
    `budget_notes`: a reduced plan is logged with the budget's notes, and the live status carries
    them, as the service publishes it (`status_with_notes`)."""
    from onboard.core.budget import SKIP_BACKGROUND, SKIP_REFINE, status_with_notes

    engine = Engine(CAMERA, EngineConfig())
    decoder = MavlinkStreamDecoder()
    logger = McapLogger(out, camera=CAMERA, config=config or {"engine": {"ego_mode": "attitude"}},
                        chunk_size=4096)
    results = []
    for kind, payload, t_us in items:
        if kind == "mav":
            logger.log_mavlink(payload, t_us)
            for m, t in decoder.feed(payload, t_us):
                ev = event_from_message(m, t)
                if ev is not None:
                    engine.feed(ev)
            continue
        if kind == "cmd":
            logger.log_command(payload, t_us)
            engine.feed(payload)
            continue
        if kind == "corrupt":
            logger.log_corrupt_frame(*payload)
            out_results = [engine.report_corrupt_frame(*payload)]
        else:
            index, raw, plan = payload
            image, jpeg = frame_for_engine_and_log(raw)
            frame = Frame(index=index, t_us=t_us, image=image)
            notes: tuple[str, ...] = ()
            if budget_notes and plan is not None:
                notes = (SKIP_BACKGROUND,) if not plan.segment else (SKIP_REFINE,) if not plan.refine else ()
            logger.log_frame(frame, jpeg, plan=plan, notes=notes)
            out_results = [engine.process_frame(frame, plan)] if plan else engine.feed(frame)
            out_results = [dataclasses.replace(r, status=status_with_notes(r.status, notes))
                           for r in out_results]
        for r in out_results:
            r = dataclasses.replace(r, ms=1.5)
            logger.log_result(r, lat_deg=LAT0, lon_deg=LON0)
            results.append(r)
    return results, logger


def _engine_factory(camera, config):
    assert config == {"engine": {"ego_mode": "attitude"}}
    return Engine(camera, EngineConfig())


def logged_flight(path: Path) -> tuple[Path, list]:
    """The live engine over `_flight_inputs`, logged to `path`: (path, its live results)."""
    live, logger = _run_live(_flight_inputs(), path)
    logger.close()
    return path, live


@pytest.fixture(scope="module")
def golden(tmp_path_factory):
    return logged_flight(tmp_path_factory.mktemp("flight") / "flight.mcap")


def test_replay_reproduces_live_results(golden):
    path, live = golden
    replayed = replay_mcap(path, engine_factory=_engine_factory)
    flight = read_flight_mcap(path)
    assert flight.complete and flight.camera == CAMERA
    assert len(live) == 12 and len(flight.results) == 12
    # the stream is not trivial: poses, a tracked target, a reduced plan and a corrupt frame
    assert sum(r.prev_from_cur is not None for r in live) >= 8
    assert sum(r.track is not None for r in live) >= 3
    assert any("corrupt" in r.status for r in live)
    live_d = [{k: v for k, v in r.to_json_dict().items() if k != "ms"} for r in live]
    rep_d = [{k: v for k, v in r.to_json_dict().items() if k != "ms"} for r in replayed]
    assert rep_d == live_d
    assert result_mismatches(replayed, list(flight.results)) == []
    assert [r.pose for r in replayed] == [r.pose for r in live]


def test_inputs_come_back_in_live_order(golden):
    path, _ = golden
    items = list(iter_engine_inputs(path))
    frames = [i for i in items if isinstance(i, ReplayFrame)]
    assert [f.frame.index for f in frames] == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11]
    assert all(f.pixels_match for f in frames)
    assert [f.plan for f in frames if f.plan] == [{"segment": False, "refine": True}]
    assert [type(i) for i in items if isinstance(i, (SelectTarget, StopTracking, CorruptFrame))] == [
        SelectTarget, CorruptFrame, StopTracking,
    ]
    # the packet split across two reads decodes once, at the second read
    att = [i for i in items if isinstance(i, AttitudeSample)]
    assert len(att) == 12 * 5 + 1
    assert att[7].recv_us == T0_US + 7 * 20_000 + 300


def test_mismatch_is_reported(golden):
    path, live = golden
    flight = read_flight_mcap(path)
    wrong = [dataclasses.replace(live[2], status="tampered")] + live[3:]
    problems = result_mismatches(wrong, list(flight.results)[2:])
    assert problems == ["frame 2: status differ"]


def _chunk_ends_and_inputs(data: bytes) -> list[tuple[int, int]]:
    """(end offset, input seqs complete so far) for every chunk of a complete log."""
    reader = make_reader(io.BytesIO(data))
    out = []
    for ci in sorted(reader.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset):
        rec = next(StreamReader(io.BytesIO(data[ci.chunk_start_offset :]), skip_magic=True, emit_chunks=True).records)
        assert isinstance(rec, Chunk)
        seqs = {m.sequence for m in breakup_chunk(rec) if isinstance(m, Message) and m.channel_id in INPUT_CH}
        out.append((ci.chunk_start_offset + ci.chunk_length, seqs))
    return out


INPUT_CH: set[int] = set()


def test_truncated_log_replays_up_to_last_complete_chunk(golden, tmp_path):
    path, _ = golden
    data = path.read_bytes()
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    INPUT_CH.clear()
    INPUT_CH.update(
        cid for cid, ch in summary.channels.items()
        if ch.topic in ("/camera/frame", "/mavlink/raw", "/engine/telemetry", "/operator/command")
    )
    chunks = _chunk_ends_and_inputs(data)
    assert len(chunks) >= 8
    total = read_flight_mcap(path).input_count
    cut_file = tmp_path / "cut.mcap"
    rng = np.random.default_rng(0)
    offsets = sorted(set(rng.integers(0, len(data), 60).tolist()) | {0, 7, 8, 30, len(data) - 1})
    for off in offsets:
        cut_file.write_bytes(data[:off])
        flight = read_flight_mcap(cut_file)  # never raises
        n_inputs = sum(1 for _ in iter_engine_inputs(cut_file))
        complete = set().union(*[s for end, s in chunks if end <= off]) if off else set()
        assert not flight.complete
        assert flight.input_count >= len(complete), off
        assert flight.input_count <= total
        assert n_inputs >= 0
    # a cut just before the footer loses nothing
    cut_file.write_bytes(data[: chunks[-1][0]])
    assert read_flight_mcap(cut_file).input_count == total
    assert math.isclose(len(read_flight_mcap(cut_file).results), 12)


def test_replay_of_truncated_log_matches_live_prefix(golden, tmp_path):
    path, live = golden
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    replayed = replay_mcap(cut, engine_factory=_engine_factory)
    assert 3 <= len(replayed) < len(live)
    strip = lambda r: {k: v for k, v in r.to_json_dict().items() if k != "ms"}  # noqa: E731
    assert [strip(r) for r in replayed] == [strip(r) for r in live[: len(replayed)]]


def test_a_file_that_is_no_mcap_is_named_as_such(tmp_path):
    from onboard.errors import UserError

    not_mcap = tmp_path / "flight.mcap"
    not_mcap.write_bytes(b"RIFF....AVI LIST" * 64)  # a video renamed, say
    with pytest.raises(UserError, match="is not an MCAP file"):
        read_flight_mcap(not_mcap)


def test_a_cut_log_says_so_in_the_replays_notes(golden, tmp_path):
    """A truncated log replays what was intact, and the replay says that the tail was lost (it
    printed the frames alone, as if the flight had ended there); one cut before its camera record
    is an error that says why, not 'no camera.json attachment'."""
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.errors import UserError
    from onboard.replay import ReplayOptions

    path, live = golden
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    notes: list[str] = []
    replayed = replay_mcap_file(cut, ReplayOptions(), on_note=notes.append)
    assert 3 <= len(replayed) < len(live)
    cut_notes = [n for n in notes if "cut short" in n]
    assert len(cut_notes) == 1, notes
    assert f"{len(replayed)} frames, the last frame {replayed[-1].frame}" in cut_notes[0]
    notes.clear()
    replay_mcap_file(path, ReplayOptions(), on_note=notes.append)
    assert not [n for n in notes if "cut short" in n]  # the whole log: no such note
    cut.write_bytes(data[:5])  # inside the opening magic
    with pytest.raises(UserError, match="cut short before its camera.json"):
        replay_mcap_file(cut, ReplayOptions())


def test_missing_log_is_a_user_error(tmp_path):
    from onboard.errors import UserError

    with pytest.raises(UserError, match="no such MCAP log"):
        read_flight_mcap(tmp_path / "nope.mcap")


def test_post_flight_order_holds_each_frame_until_the_telemetry_after_it_is_in():
    """`onboard replay FLIGHT.mcap --smooth`: the smoother needs the fixes after a frame, so each
    frame (and a command behind it) waits until the telemetry received up to its capture time +
    the lookahead has gone by; telemetry keeps its order, frames and commands theirs."""
    from onboard.adapters.mcap_replay import _telemetry_ahead

    def att(t_us):
        return AttitudeSample(t_us, None, 0.0, 0.0, 0.0)

    def frame(i, t_us):
        return ReplayFrame(Frame(i, t_us, np.zeros((2, 2), np.uint8)), None, True)

    select = SelectTarget(Box(0, 0, 1, 1), frame_index=1)
    logged = [att(0), frame(0, 10), att(20), frame(1, 30), select, att(40), CorruptFrame(2, 50, "bad"),
              att(60), att(80), att(100), frame(3, 110), att(120)]
    got = [item for item, _ in _telemetry_ahead(((x, None) for x in logged), lookahead_us=30)]

    def name(x):
        if isinstance(x, AttitudeSample):
            return f"a{x.recv_us}"
        if isinstance(x, ReplayFrame):
            return f"f{x.frame.index}"
        return "sel" if isinstance(x, SelectTarget) else f"c{x.index}"

    # frame 0 (10 + 30 = 40) goes in before the first packet after 40; the command follows frame 1
    assert [name(x) for x in got] == ["a0", "a20", "a40", "f0", "a60", "f1", "sel", "a80", "c2",
                                      "a100", "a120", "f3"]


def test_a_decoded_attitude_keeps_its_body_rates_through_the_log(tmp_path):
    # MAVSDK's telemetry is logged as decoded events (/engine/telemetry): the rates come back as
    # the tuple the sync reads, and an event without them stays without
    path = tmp_path / "rates.mcap"
    with open(path, "wb") as f:
        log = McapLogger(f, camera=CAMERA, config={})
        log.log_telemetry(AttitudeSample(1_000_000, None, 0.1, -0.2, 0.3, (0.01, -0.02, 0.5)))
        log.log_telemetry(AttitudeSample(1_010_000, None, 0.1, -0.2, 0.3))
        log.close()
    att = [i for i in iter_engine_inputs(path) if isinstance(i, AttitudeSample)]
    assert att == [AttitudeSample(1_000_000, None, 0.1, -0.2, 0.3, (0.01, -0.02, 0.5)),
                   AttitudeSample(1_010_000, None, 0.1, -0.2, 0.3)]


def _logged_config(tmp_path, config: dict) -> dict:
    """`config` written as a log's config.json and read back by the replay's reader."""
    path = tmp_path / "config.mcap"
    with open(path, "wb") as f:
        log = McapLogger(f, camera=CAMERA, config=config)
        log.close()
    return read_flight_mcap(path).config


def test_a_log_records_every_engine_setting_and_its_replay_runs_them_whatever_the_defaults(tmp_path):
    from onboard.adapters.mcap_log import engine_record
    from onboard.adapters.mcap_replay import engine_config_from_log
    from onboard.config import engine_sections
    from onboard.core.settings import BackgroundConfig, SyncConfig, TrackerConfig

    flown = EngineConfig(gps_error_m=4.0, sync=SyncConfig(attitude_gyro_fit_us=300_000),
                         tracker=TrackerConfig(scales=(0.9, 1.0, 1.1)),
                         background=BackgroundConfig(learning_rate=0.05))
    config = _logged_config(tmp_path, {"mavlink": "udpin:0.0.0.0:14550", **engine_record(flown)})
    notes: list[str] = []
    assert engine_sections(engine_config_from_log(config, on_note=notes.append)) == engine_sections(flown)
    assert notes == []
    # a default that changes later does not change the replay: every field is in the record
    assert config["sync"]["attitude_rates"] is True and config["background"]["learning_rate"] == 0.05
    # and a CLI flag still changes only its own field
    over = EngineConfig(sync=SyncConfig(attitude_rates=False))
    replayed = engine_config_from_log(config, over)
    assert replayed.sync.attitude_rates is False and replayed.sync.attitude_gyro_fit_us == 300_000
    assert replayed.gps_error_m == 4.0


def test_a_flag_given_at_todays_default_still_wins_on_a_log(tmp_path):
    """`--ego attitude` on a flight flown with similarity replayed it with similarity: only what
    differed from EngineConfig() counted, so a log could not be switched back to the defaults."""
    from onboard.adapters.mcap_log import engine_record
    from onboard.adapters.mcap_replay import engine_config_from_log
    from onboard.cli import build_parser, engine_config_from_args, engine_given
    from onboard.core.settings import SyncConfig

    flown = EngineConfig(ego_mode="similarity", segment=False, sync=SyncConfig(height="latest"))
    config = _logged_config(tmp_path, {"mavlink": "udpin:0.0.0.0:14550", **engine_record(flown)})

    def replayed(*flags):
        args = build_parser().parse_args(["replay", "f.mcap", "--out", "r.jsonl", *flags])
        return engine_config_from_log(config, engine_config_from_args(args), given=engine_given(args))

    plain = replayed()
    assert (plain.ego_mode, plain.segment, plain.sync.height) == ("similarity", False, "latest")
    back = replayed("--ego", "attitude", "--segment", "--height", "kalman")
    assert (back.ego_mode, back.segment, back.sync.height) == ("attitude", True, "kalman")
    assert back.sync.attitude == flown.sync.attitude  # what was not given stays as flown


def test_a_log_from_before_the_complete_record_replays_without_the_attitude_rates(tmp_path):
    from onboard.adapters.mcap_replay import engine_config_from_log
    from onboard.core.settings import SyncConfig

    # what the service logged before: the TOML's own keys, or no core section at all
    for old in ({"mavlink": "udpin:0.0.0.0:14550", "camera": "0"},
                {"mavlink": "udpin:0.0.0.0:14550", "sync": {"attitude_fit_us": 100_000}}):
        config = _logged_config(tmp_path, old)
        notes: list[str] = []
        replayed = engine_config_from_log(config, on_note=notes.append)
        assert replayed.sync.attitude_rates is False
        assert len(notes) == 1 and "--attitude-rates" in notes[0]
        assert replayed.sync.attitude_fit_us == old.get("sync", {}).get("attitude_fit_us", 150_000)
        # a CLI sync flag keeps the log's other sync settings (it replaced the whole section)
        smoothed = engine_config_from_log(config, EngineConfig(sync=SyncConfig(smooth=True)))
        assert smoothed.sync.smooth and smoothed.sync.attitude_rates is False
        assert smoothed.sync.attitude_fit_us == replayed.sync.attitude_fit_us
        # a log from the one build that had the rates but not the record: --attitude-rates
        notes.clear()
        assert engine_config_from_log(config, attitude_rates=True, on_note=notes.append).sync.attitude_rates
        assert notes == []
    # an old log whose TOML set the flag keeps it
    config = _logged_config(tmp_path, {"sync": {"attitude_rates": True}})
    assert engine_config_from_log(config).sync.attitude_rates is True


def _chunks_with_records(data: bytes) -> list[tuple[int, list]]:
    """(start offset, records) for every chunk of a complete log, in file order."""
    reader = make_reader(io.BytesIO(data))
    out = []
    for ci in sorted(reader.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset):
        rec = next(StreamReader(io.BytesIO(data[ci.chunk_start_offset :]), skip_magic=True, emit_chunks=True).records)
        out.append((ci.chunk_start_offset, breakup_chunk(rec)))
    return out


@pytest.mark.parametrize("which", ["frames", "image only"])
def test_a_damaged_chunk_is_skipped_named_and_the_chunks_after_it_replay(golden, tmp_path, which):
    """A log with its footer and summary and 200 bytes flipped inside one chunk in the middle: that
    chunk is skipped and named with what it held, every other chunk's frames replay (the reader
    stopped at the damage and said the log was cut short, losing the half after it).  An image in
    the damaged chunk whose frame record is in the next one is a lost frame too, and is counted."""
    import json

    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.replay import ReplayOptions

    path, live = golden
    data = path.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    topic = {cid: ch.topic for cid, ch in summary.channels.items()}
    chunks = _chunks_with_records(data)

    def topics(records):
        return {topic[r.channel_id] for r in records if isinstance(r, Message)}

    middle = [n for n, (_, recs) in enumerate(chunks) if len(chunks) // 4 <= n < len(chunks) * 3 // 4
              and (topics(recs) == {"/camera/image"} if which == "image only" else "/camera/frame" in topics(recs))]
    n = middle[0]
    offset, lost_records = chunks[n]
    frame_of = {r.sequence: json.loads(r.data)["index"] for _, recs in chunks for r in recs
                if isinstance(r, Message) and topic[r.channel_id] == "/camera/frame"}
    lost = {frame_of[r.sequence] for r in lost_records
            if isinstance(r, Message) and topic[r.channel_id] in ("/camera/frame", "/camera/image")}
    assert lost
    bad = bytearray(data)
    for i in range(offset + 100, offset + 300):  # inside the chunk's compressed records
        bad[i] ^= 0xA5
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(bad))

    flight = read_flight_mcap(damaged)
    assert flight.complete and flight.camera == CAMERA and not flight.cut_short
    assert len(flight.damage) == 1
    assert f"chunk {n + 1} of {len(chunks)} at byte offset {offset} is damaged" in flight.damage[0]
    assert f"{len(lost)} camera frame" in flight.damage[0]
    lost_inputs = {r.sequence for r in lost_records if isinstance(r, Message)
                   and topic[r.channel_id] in ("/camera/frame", "/mavlink/raw", "/operator/command")}
    assert flight.input_count == read_flight_mcap(path).input_count - len(lost_inputs)
    # every other chunk's frames come back, with their own indices (the gap shows)
    kept = [i.frame.index if isinstance(i, ReplayFrame) else i.index for i in iter_engine_inputs(damaged)
            if isinstance(i, (ReplayFrame, CorruptFrame))]
    assert kept == [r.frame for r in live if r.frame not in lost]

    notes: list[str] = []
    replayed = replay_mcap_file(damaged, ReplayOptions(), on_note=notes.append)
    assert [r.frame for r in replayed] == kept
    # the first frame after the gap says so (its motion spans the lost frames); no other does
    marked = [r for r in replayed if "lost with a damaged chunk" in r.status]
    after_gap = min(r.frame for r in replayed if r.frame > max(lost))
    assert [r.frame for r in marked] == [after_gap], [(r.frame, r.status) for r in marked]
    assert f"{len(lost)} frame{'s' if len(lost) > 1 else ''} before it lost" in marked[0].status
    assert not [x for x in notes if "cut short" in x], notes
    assert [x for x in notes if f"chunk {n + 1} of {len(chunks)}" in x and "skipped" in x], notes
    strip = lambda r: {k: v for k, v in r.to_json_dict().items() if k != "ms"}  # noqa: E731
    again = replay_mcap_file(damaged, ReplayOptions())  # deterministic
    assert [strip(r) for r in again] == [strip(r) for r in replayed]
    # up to the damage the replay is the intact log's
    whole = [strip(r) for r in replay_mcap_file(path, ReplayOptions()) if r.frame < min(lost)]
    assert [strip(r) for r in replayed[: len(whole)]] == whole


def test_a_log_cut_before_its_first_frame_is_an_error_not_an_empty_replay(golden, tmp_path):
    """Cut to 5000 bytes (the attachments and a telemetry-only chunk): the replay had 'no frames',
    exited 0 and wrote an empty results file; now it is an error that says why, and writes nothing."""
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.cli import main
    from onboard.errors import UserError
    from onboard.replay import ReplayOptions

    path, _ = golden
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:5000])
    flight = read_flight_mcap(cut)
    assert flight.camera == CAMERA and flight.input_count > 0  # telemetry came, frames did not
    assert not [i for i in iter_engine_inputs(cut) if isinstance(i, (ReplayFrame, CorruptFrame))]
    with pytest.raises(UserError, match="no camera frames in the MCAP log .* cut short"):
        replay_mcap_file(cut, ReplayOptions())
    out = tmp_path / "results.jsonl"
    assert main(["replay", str(cut), "--out", str(out), "--no-progress"]) == 2
    assert not out.exists()


def test_a_frame_logged_as_the_service_stopped_is_not_replayed(tmp_path):
    """The service logs a frame before it processes it; stopped in between, the log has a frame
    with no result, and the replay gave one result more than the flight had (1726 against 1725
    live on a loopback run).  A finished log's frames after its last result are left out, said."""
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.replay import ReplayOptions

    path = tmp_path / "stopped.mcap"
    live, logger = _run_live(_flight_inputs(), path)
    frame = Frame(index=12, t_us=live[-1].t_us + 100_000, image=np.zeros((CAMERA.height_px,
                                                                           CAMERA.width_px, 3), np.uint8))
    logger.log_frame(frame, frame_for_engine_and_log(frame.image)[1])  # then SIGTERM: no result
    logger.close()
    notes: list[str] = []
    replayed = replay_mcap_file(path, ReplayOptions(), on_note=notes.append)
    assert [r.frame for r in replayed] == [r.frame for r in live]
    assert any("1 frame logged as the service stopped (frame 12)" in n for n in notes), notes


def test_a_replay_roi_on_a_frame_the_log_has_not_is_refused_or_carried_to_the_next(golden):
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.errors import UserError
    from onboard.replay import ReplayOptions

    path, live = golden
    frames = [r.frame for r in live]
    box = Box(60.0, 40.0, 20.0, 20.0)
    with pytest.raises(UserError, match=f"{frames[0]}..{frames[-1]}"):
        replay_mcap_file(path, ReplayOptions(roi=box, roi_frame=frames[-1] + 1))
    # the corrupt frame of the golden flight: the selection waits for the next frame, and says so
    corrupt = next(r.frame for r in live if "corrupt" in r.status)
    replayed = replay_mcap_file(path, ReplayOptions(roi=box, roi_frame=corrupt))
    after = next(r for r in replayed if r.frame > corrupt)
    assert after.track is not None and f"picked on frame {corrupt}" in after.status, after.status


@pytest.fixture(scope="module")
def budgeted(tmp_path_factory):
    """A flight whose frame 4 the live budget left without the background model (its plan and the
    budget's note logged, as the service logs them), with the complete engine record."""
    from onboard.adapters.mcap_log import engine_record
    from onboard.service import single_thread_compute

    single_thread_compute()  # as live and as the replay: OpenCV's threads vary the background model
    path = tmp_path_factory.mktemp("budget") / "flight.mcap"
    live, logger = _run_live(_flight_inputs(), path, config=engine_record(EngineConfig()),
                             budget_notes=True)
    logger.close()
    return path, live


def test_no_budget_gives_every_frame_the_full_work_and_says_the_results_differ(budgeted, tmp_path):
    """--segment left the frames the live budget skipped without the background model: the logged
    plan was always re-applied.  --no-budget is the careful post-flight pass; a plain replay stays
    exact."""
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.cli import main
    from onboard.replay import ReplayOptions

    path, live = budgeted
    skipped = next(r.frame for r in live if "background skipped (budget)" in r.status)

    def run(**kw):
        masks, notes = {}, []
        out = replay_mcap_file(path, ReplayOptions(**kw), on_note=notes.append,
                               on_result=lambda r: masks.__setitem__(r.frame, r.mask))
        return out, masks, notes

    plain, masks, notes = run()
    assert result_mismatches(plain, list(read_flight_mcap(path).results)) == []
    assert masks[skipped] is None and not [n for n in notes if "--no-budget" in n]
    full, masks, notes = run(ignore_budget=True)
    by_frame = {r.frame: r for r in full}
    assert masks[skipped] is not None and all(m is not None for f, m in masks.items()
                                              if "corrupt" not in by_frame[f].status)
    assert "background skipped" not in by_frame[skipped].status  # it was not: a false note
    assert result_mismatches(full, list(read_flight_mcap(path).results)) != []
    assert notes == ["--no-budget: every frame got the full work; the live frame budget had left "
                     "some out on 1 frame, so the results are not expected to equal the live ones"]
    # the command line says it with the replay's other notes
    out = tmp_path / "r.jsonl"
    assert main(["replay", str(path), "--out", str(out), "--no-progress", "--no-budget"]) == 0
    assert len(out.read_text().splitlines()) == len(live)


def test_no_segment_on_a_log_leaves_out_the_live_budgets_notes_on_the_work_it_does_not_do(budgeted, tmp_path):
    """--no-segment on a log said "background skipped (budget)" on the frames the live budget
    had skipped and "ok" on the others, with the same work done on all: 63 of 65 degraded."""
    from onboard.cli import main

    path, live = budgeted
    assert any("background skipped (budget)" in r.status for r in live)
    out = tmp_path / "r.jsonl"
    assert main(["replay", str(path), "--out", str(out), "--no-progress", "--no-segment"]) == 0
    statuses = [json.loads(line)["status"] for line in out.read_text().splitlines()]
    assert len(statuses) == len(live)
    assert not [s for s in statuses if "skipped (budget)" in s], statuses


def test_a_replay_roi_says_when_the_logs_own_operator_command_replaces_it(golden):
    """--roi on a log: the log's own selection at frame 3 replaced the replay-time target, as it
    did live; the track jumped to the operator's target and nothing said so."""
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.replay import ReplayOptions

    path, live = golden
    notes: list[str] = []
    replayed = replay_mcap_file(path, ReplayOptions(roi=Box(20.0, 20.0, 20.0, 20.0), roi_frame=1),
                                on_note=notes.append)
    assert replayed[3].track == live[3].track  # the operator's target, from frame 3 on
    said = [n for n in notes if "--roi" in n]
    assert said == ["the log's own operator target selection replaced the --roi target at frame 3 "
                    "(1 more operator command after it): the replay-time target holds only until "
                    "the log's next command"], notes
    notes.clear()
    replay_mcap_file(path, ReplayOptions(roi=Box(20.0, 20.0, 20.0, 20.0), roi_frame=10),
                     on_note=notes.append)
    assert not [n for n in notes if "--roi" in n]  # no operator command after frame 10


# --------------------------------------------------------------------------------------------
# `onboard replay --out`: written as the replay goes (it held every result until the end)


def _without_ms_lines(path) -> list[dict]:
    from onboard.replay import read_results

    return [{k: v for k, v in row.items() if k != "ms"} for row in read_results(path)]


def test_the_logged_results_are_read_for_their_frames_only(golden):
    """The replay read every logged /results row and held them all through the replay (~5 KB a
    frame); it needs only their count and frame range."""
    path, live = golden
    whole = read_flight_mcap(path)
    light = read_flight_mcap(path, keep_results=False)
    assert light.results == () and len(whole.results) == len(live) == 12
    assert light.result_count == whole.result_count == 12
    assert light.result_frames == whole.result_frames == (live[0].frame, live[-1].frame)
    assert light.input_count == whole.input_count
    assert (light.complete, light.damage, light.lost_frames_us) == (whole.complete, whole.damage,
                                                                    whole.lost_frames_us)


def test_a_replay_writes_each_result_as_it_comes_and_keeps_none(golden, tmp_path):
    """The results file grows with each result while the replay runs (PATH.part, flushed line by
    line) and PATH is what it was until the replay is done; the replay returns no list."""
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.replay import ReplayOptions, ResultsFile, write_results

    path, live = golden
    out = tmp_path / "results.jsonl"
    out.write_text("the previous replay\n")
    part = tmp_path / "results.jsonl.part"
    masks = tmp_path / "masks"
    seen: list[tuple[int, int, str]] = []  # (lines in the part file, masks on disk, results file)
    with ResultsFile(out, masks=masks) as sink:
        def on_result(r):
            sink.add(r)
            seen.append((len(part.read_text().splitlines()), len(list(masks.glob("*.png")))
                         if masks.exists() else 0, out.read_text()))

        kept = replay_mcap_file(path, ReplayOptions(), on_result=on_result, keep_results=False)
    assert kept == []
    assert [n for n, _, _ in seen] == list(range(1, len(live) + 1))
    assert seen[-1][1] > 0 and all(a <= b for (_, a, _), (_, b, _) in zip(seen, seen[1:]))
    assert {text for _, _, text in seen} == {"the previous replay\n"}
    assert not part.exists() and (sink.count, json.loads(out.read_text().splitlines()[-1])["frame"]) == (len(live), live[-1].frame)
    # the same file as the replay's list written whole (but "ms", a measured time)
    whole = tmp_path / "whole.jsonl"
    write_results(whole, replay_mcap_file(path, ReplayOptions()))
    assert _without_ms_lines(out) == _without_ms_lines(whole)
    assert sink.degraded == sum(r.status != "ok" for r in live)


def test_a_replay_that_fails_midway_keeps_the_previous_file_through_a_symlink_too(golden, tmp_path):
    """A mask that cannot be written stops the replay at its frame: the results file is the
    previous one and nothing is left beside it; so is a symlink's file, and the link stays (the
    streamed replay wrote through the link as it went, and left a half file there)."""
    from onboard.cli import main

    path, live = golden
    masks = tmp_path / "masks"
    masks.mkdir()
    with_mask = [r.frame for r in live if "corrupt" not in r.status and r.frame != 4]
    stop = with_mask[-3]  # a frame with a mask, results before and after it
    (masks / f"{stop:06d}.png").symlink_to("/dev/full")
    out = tmp_path / "r.jsonl"
    out.write_text("the previous replay\n")
    assert main(["replay", str(path), "--out", str(out), "--masks", str(masks), "--no-progress"]) == 2
    assert out.read_text() == "the previous replay\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["masks", "r.jsonl"]
    through = tmp_path / "through.jsonl"
    through.write_text("the previous replay\n")
    link = tmp_path / "link.jsonl"
    link.symlink_to(through)
    assert main(["replay", str(path), "--out", str(link), "--masks", str(masks), "--no-progress"]) == 2
    assert through.read_text() == "the previous replay\n" and link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.jsonl", "masks", "r.jsonl", "through.jsonl"]
    assert main(["replay", str(path), "--out", str(link), "--no-progress"]) == 0
    assert link.is_symlink() and [row["frame"] for row in _without_ms_lines(through)] == [
        r.frame for r in live]


def test_the_replay_verb_writes_the_replays_results_and_counts_them(golden, tmp_path, capsys):
    """`onboard replay LOG --out` (streamed) gives the lines the replay's list gives, and the
    summary line counts the frames, the degraded and the skipped ones as before."""
    from onboard.adapters.mcap_replay import replay_mcap_file
    from onboard.cli import main
    from onboard.core.types import frame_was_skipped
    from onboard.replay import ReplayOptions, write_results

    path, live = golden
    out = tmp_path / "deep" / "r.jsonl"  # its folder made as it writes
    assert main(["replay", str(path), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out.splitlines()
    replayed = replay_mcap_file(path, ReplayOptions())
    whole = tmp_path / "whole.jsonl"
    write_results(whole, replayed)
    assert _without_ms_lines(out) == _without_ms_lines(whole)
    skipped = [r.frame for r in replayed if frame_was_skipped(r.status)]
    degraded = sum(r.status != "ok" for r in replayed)
    summary = [k for k, line in enumerate(printed) if " frames -> " in line]
    assert skipped and len(summary) == 1 and printed[summary[0]] == (
        f"{len(replayed)} frames -> {out} ({degraded} degraded; {len(skipped)} skipped, corrupt or "
        f"an engine error: frame {', '.join(map(str, skipped))})")
    # what the replay knows of the log before its first frame is said before it
    assert printed[0].startswith("the log predates the complete engine record"), printed
    assert sorted(p.name for p in out.parent.iterdir()) == ["r.jsonl"]


def test_an_interrupted_replay_leaves_no_part_file_nor_the_folders_made_for_it(tmp_path):
    from onboard.core.types import FrameResult
    from onboard.replay import ResultsFile

    result = FrameResult(frame=0, t_us=0, prev_from_cur=None, track=None, score=None, window=None,
                         objects=(), ms=1.0, status="ok")
    out = tmp_path / "a" / "b" / "r.jsonl"
    with pytest.raises(KeyboardInterrupt):
        with ResultsFile(out, make_folders=True) as sink:
            sink.add(result)
            assert (out.parent / "r.jsonl.part").is_file()
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_a_log_decodes_timesync_replies_as_the_build_that_wrote_it(tmp_path):
    """Since 2026-12-25 the live link takes no TIMESYNC reply (it sends no request: behind a
    router, a ground station's answered request moved the clock map).  A log says so in its
    config; a log without the key was written by a build that took them, and its replay must
    still take them to give that flight's results."""
    from onboard.adapters.mcap_log import engine_record
    from onboard.adapters.mcap_replay import iter_engine_inputs
    from onboard.core.types import ClockSample

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t_us = 1_760_000_000_000_000
    reply = mav.timesync_encode(42_000_000_000, (t_us - 100_000) * 1000).pack(mav)  # echoes 100 ms ago
    request = mav.timesync_encode(0, 42_050_000_000).pack(mav)  # the autopilot's own clock
    clocks = {}
    for name, config in (("new", engine_record(EngineConfig())), ("old", {"engine": {}})):
        path = tmp_path / f"{name}.mcap"
        logger = McapLogger(path, camera=CAMERA, config=config)
        logger.log_mavlink(reply, t_us)
        logger.log_mavlink(request, t_us + 1_000)
        logger.close()
        clocks[name] = [e.boot_us for e in iter_engine_inputs(path) if isinstance(e, ClockSample)]
    assert clocks["new"] == [42_050_000]  # the request only, as the live link decodes now
    assert clocks["old"] == [42_000_000, 42_050_000]  # the reply too, as the old link did
