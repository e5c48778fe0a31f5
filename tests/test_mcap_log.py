"""MCAP logger: standard readers decode it, one-second durability, rotation, disk floor, close."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from onboard.adapters.mcap_log import McapLogger, decode_jpeg, frame_for_engine_and_log
from onboard.adapters.mcap_replay import ReplayFrame, flight_files, iter_engine_inputs, read_flight_mcap
from onboard.core.types import AttitudeSample, Box, CameraModel, Frame, FrameResult, Pose, SelectTarget

CAMERA = CameraModel(width_px=64, height_px=48, fx_px=60.0, fy_px=60.0, cx_px=31.5, cy_px=23.5)


def _att(t_us: int) -> AttitudeSample:
    return AttitudeSample(recv_us=t_us, boot_us=t_us - 1000, roll_rad=0.01, pitch_rad=-0.02, yaw_rad=t_us * 1e-7)


def _image(seed: int, gray: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (48, 64) if gray else (48, 64, 3), dtype=np.uint8)


def test_frame_for_engine_and_log_is_what_replay_decodes():
    for gray in (False, True):
        raw = _image(1, gray)
        engine_image, jpeg = frame_for_engine_and_log(raw)
        assert engine_image.shape == raw.shape and engine_image.dtype == np.uint8
        assert np.array_equal(decode_jpeg(jpeg), engine_image)
        assert not np.array_equal(engine_image, raw)  # JPEG is lossy: why the engine gets the decode


def test_standard_reader_decodes_foxglove_topics():
    buf = io.BytesIO()
    log = McapLogger(buf, camera=CAMERA, config={"a": 1})
    image, jpeg = frame_for_engine_and_log(_image(2))
    log.log_telemetry(_att(1_000_000))
    log.log_command(SelectTarget(Box(10, 10, 8, 8)), 1_000_500)
    log.log_frame(Frame(0, 1_001_000, image), jpeg)
    pose = Pose(t_us=1_001_000, north_m=0, east_m=0, height_m=12.0, roll_rad=0, pitch_rad=0, yaw_rad=0.1)
    r = FrameResult(0, 1_001_000, None, Box(10, 10, 8, 8), 0.9, Box(5, 5, 16, 16), (Box(1, 1, 2, 2),), 3.0, "ok", pose)
    log.log_result(r, lat_deg=47.0, lon_deg=8.0, alt_m=500.0)
    log.close()
    reader = make_reader(io.BytesIO(buf.getvalue()), decoder_factories=[DecoderFactory()])
    got = {}
    for schema, channel, message, decoded in reader.iter_decoded_messages(
        topics=["/camera/image", "/results/annotations", "/vehicle/location"]
    ):
        got[channel.topic] = (message, decoded)
    img_msg, img = got["/camera/image"]
    # decoded from the schema stored in the file (a dynamic class), so compare by type name
    assert img.DESCRIPTOR.full_name == CompressedImage.DESCRIPTOR.full_name
    assert img.format == "jpeg" and img.data == jpeg
    assert img.timestamp.seconds == 1 and img.timestamp.nanos == 1_000_000
    assert img_msg.sequence == 2  # third engine input
    assert len(got["/results/annotations"][1].points) == 3
    assert got["/vehicle/location"][1].latitude == 47.0
    atts = {a.name: a.data for a in reader.iter_attachments()}
    assert json.loads(atts["camera.json"])["fx_px"] == 60.0
    assert json.loads(atts["config.json"]) == {"a": 1}
    res = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/results"])]
    assert res[0]["track"] == [10, 10, 8, 8] and res[0]["pose"]["height_m"] == 12.0
    assert log.state.state == "closed" and log.state.inputs == 3 and log.state.dropped == 0


def test_power_cut_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "cut.mcap"
    log = McapLogger(path, camera=CAMERA, chunk_size=1 << 20)  # big chunks: only the 1 s flush closes them
    n = 350  # 3.5 s of 100 Hz attitude
    for k in range(n):
        log.log_telemetry(_att(10_000_000 + k * 10_000))
    # no close(): the power goes; what is on disk is what was flushed
    on_disk = path.read_bytes()
    (tmp_path / "copy.mcap").write_bytes(on_disk)
    items = list(iter_engine_inputs(tmp_path / "copy.mcap"))
    assert 250 <= len(items) < n  # lost ≤ 1 s (100 samples) + the sample that triggered no flush
    assert items == [_att(10_000_000 + k * 10_000) for k in range(len(items))]
    log.close()
    assert len(list(iter_engine_inputs(path))) == n


def test_rotation_keeps_sequence_across_files(tmp_path):
    path = tmp_path / "flight.mcap"
    log = McapLogger(path, camera=CAMERA, rotate_bytes=20_000, chunk_size=2048)
    for k in range(30):
        t = 1_000_000 + k * 100_000
        image, jpeg = frame_for_engine_and_log(_image(k))
        log.log_telemetry(_att(t))
        log.log_frame(Frame(k, t + 50, image), jpeg)
    log.close()
    assert len(log.state.files) >= 3
    flight = read_flight_mcap(path)  # follows NAME_001.mcap …
    assert len(flight.files) == len(log.state.files) and flight.camera == CAMERA
    assert flight.input_count == 60 and flight.complete
    frames = [i.frame.index for i in iter_engine_inputs(path) if isinstance(i, ReplayFrame)]
    assert frames == list(range(30))


def test_disk_floor_stops_logging_with_alarm(tmp_path):
    free = [10**9]
    log = McapLogger(tmp_path / "f.mcap", min_free_bytes=10**8, free_bytes=lambda: free[0])
    for k in range(100):
        if k == 40:
            free[0] = 10**7  # disk almost full
        log.log_telemetry(_att(k * 100_000))
    st = log.state
    assert st.alarm and st.state.startswith("stopped: free disk space")
    assert 40 <= st.inputs - st.dropped <= 51 and st.dropped >= 49
    log.close()  # still clean
    assert read_flight_mcap(tmp_path / "f.mcap").complete  # finished when it stopped


def test_log_after_close_is_counted_and_alarmed():
    log = McapLogger(io.BytesIO())
    log.close()
    log.close()
    log.log_telemetry(_att(1))
    assert log.state.dropped == 1 and log.state.alarm


def test_annotations_use_foxglove_pixel_origin():
    """Foxglove's ImageAnnotations put (0, 0) at the top-left corner of the top-left pixel, the
    project's boxes at that pixel's centre: drawn unshifted, every box sat half a pixel up and left
    of the target in Foxglove (the ground station's page already shifted its own)."""
    buf = io.BytesIO()
    log = McapLogger(buf, camera=CAMERA)
    r = FrameResult(0, 1_000_000, None, Box(10, 20, 8, 4), 0.9, None, (), 3.0, "ok")
    log.log_result(r)
    log.close()
    reader = make_reader(io.BytesIO(buf.getvalue()), decoder_factories=[DecoderFactory()])
    (_, _, _, ann), = reader.iter_decoded_messages(topics=["/results/annotations"])
    corners = [(p.x, p.y) for p in ann.points[0].points]
    assert corners == [(10.5, 20.5), (18.5, 20.5), (18.5, 24.5), (10.5, 24.5)]


def _frames_log(path, n: int, seed: int = 0, **kw) -> McapLogger:
    log = McapLogger(path, camera=CAMERA, chunk_size=2048, **kw)
    for k in range(n):
        image, jpeg = frame_for_engine_and_log(_image(seed + k))
        log.log_frame(Frame(k, 1_000_000 + k * 100_000, image), jpeg)
    log.close()
    return log


def test_never_overwrite_takes_a_free_name_and_keeps_its_rotations(tmp_path):
    """The service named its log by the second and opened it "wb": a companion with no real-time
    clock that booted to the same saved time wrote over an earlier flight (and its rotations)."""
    path = tmp_path / "flight-20250101-000000.mcap"
    first = _frames_log(path, 30, rotate_bytes=20_000, never_overwrite=True)
    assert first.state.files[0] == str(path) and len(first.state.files) >= 3
    before = {f: (tmp_path / f).read_bytes() for f in first.state.files}
    second = _frames_log(path, 30, seed=100, rotate_bytes=20_000, never_overwrite=True)
    assert all(Path(f).read_bytes() == b for f, b in before.items())  # the first flight is whole
    second_path = tmp_path / "flight-20250101-000000-2.mcap"
    assert second.state.files[0] == str(second_path)
    assert second.state.files[1] == str(tmp_path / "flight-20250101-000000-2_001.mcap")
    # the replay follows each flight's own rotations, not the other's
    assert [str(f) for f in flight_files(path)] == list(first.state.files)
    assert [str(f) for f in flight_files(second_path)] == list(second.state.files)
    frames = [i.frame.index for i in iter_engine_inputs(second_path) if isinstance(i, ReplayFrame)]
    assert frames == list(range(30))
    # a rotation left behind without its first file still blocks the name
    (tmp_path / "orphan_001.mcap").write_bytes(b"x")
    third = _frames_log(tmp_path / "orphan.mcap", 1, never_overwrite=True)
    assert third.state.files == (str(tmp_path / "orphan-2.mcap"),)
    assert (tmp_path / "orphan_001.mcap").read_bytes() == b"x"


def test_a_log_that_stops_says_so_once_naming_why_the_file_and_the_floor(tmp_path, caplog):
    """The log stopping (below the floor at the start or mid-flight, a write error) was said
    nowhere but in the downlink's STATUS: the journal stayed silent while tracking went on."""
    import logging

    caplog.set_level(logging.WARNING, logger="onboard.adapters.mcap_log")

    def said():
        return [r.getMessage() for r in caplog.records if r.name == "onboard.adapters.mcap_log"]

    McapLogger(tmp_path / "a.mcap", min_free_bytes=10**8, free_bytes=lambda: 10**6,
               floor_name="[log] min_free_mb = 100").log_telemetry(_att(1))
    assert said() == ["flight log stopped: free disk space 1 MB below floor 100 MB (the floor is "
                      "[log] min_free_mb = 100), before its first file; tracking goes on, later "
                      "inputs are not logged"]
    caplog.clear()
    free = [10**9]
    log = McapLogger(tmp_path / "b.mcap", min_free_bytes=10**8, free_bytes=lambda: free[0],
                     floor_name="[log] min_free_mb = 100")
    for k in range(60):
        if k == 20:
            free[0] = 10**7
        log.log_telemetry(_att(k * 100_000))
    log.close()
    assert said() == [f"flight log stopped: free disk space 10 MB below floor 100 MB (the floor is "
                      f"[log] min_free_mb = 100), after {tmp_path / 'b.mcap'}; tracking goes on, "
                      f"later inputs are not logged"]
    caplog.clear()

    class Full(io.BytesIO):
        def write(self, b):
            if self.tell() > 2000:
                raise OSError(28, "No space left on device")
            return super().write(b)

    log = McapLogger(Full(), flush_interval_us=1)
    for k in range(50):
        log.log_telemetry(_att(k * 1000))
    log.close()
    assert log.state.state == "stopped: write error: [Errno 28] No space left on device"
    assert said() == ["flight log stopped: write error: [Errno 28] No space left on device, after "
                      "<stream>; tracking goes on, later inputs are not logged"], said()


def test_a_write_error_finishing_a_rotated_file_stops_the_log_as_it_says(tmp_path):
    # the rotation's finish failed (EIO): the warning, the alarm and the state said "stopped",
    # and the next file was opened and logged on, 0 inputs dropped
    log = McapLogger(tmp_path / "f.mcap", rotate_us=1_000_000, free_bytes=lambda: 10**12)
    for k in range(5):
        log.log_telemetry(_att(k * 100_000))
    out, flush, failed = log._out, log._out.flush, []

    def flaky():
        if not failed:
            failed.append(True)
            raise OSError(5, "Input/output error")
        return flush()

    out.flush = flaky
    for k in range(5, 40):
        log.log_telemetry(_att(k * 100_000))
    st = log.state
    assert st.state.startswith("stopped: write error") and st.alarm, st
    assert [Path(f).name for f in st.files] == ["f.mcap"] and st.dropped == 30, st
    log.close()
