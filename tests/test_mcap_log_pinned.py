"""Behaviours a mutation review found untested: rotation by data time, never writing over, the location's altitude."""

from __future__ import annotations

import io
import math

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log
from onboard.adapters.mcap_replay import ReplayFrame, iter_engine_inputs, read_flight_mcap
from onboard.core.types import Box, Frame, FrameResult
from test_mcap_log import CAMERA, _att, _image


def test_rotation_by_data_time_starts_a_file_each_interval(tmp_path):
    path = tmp_path / "flight.mcap"
    log = McapLogger(path, camera=CAMERA, rotate_us=1_000_000)
    n = 350  # 3.5 s of 100 Hz attitude
    for k in range(n):
        log.log_telemetry(_att(10_000_000 + k * 10_000))
    log.close()
    assert [p.rsplit("/", 1)[1] for p in log.state.files] == [
        "flight.mcap", "flight_001.mcap", "flight_002.mcap", "flight_003.mcap"]
    flight = read_flight_mcap(path)
    assert flight.complete and flight.input_count == n
    assert list(iter_engine_inputs(path)) == [_att(10_000_000 + k * 10_000) for k in range(n)]


def test_never_overwrite_stops_rather_than_write_over_a_rotation_name_taken_meanwhile(tmp_path):
    path = tmp_path / "flight.mcap"
    log = McapLogger(path, camera=CAMERA, rotate_bytes=20_000, chunk_size=2048, never_overwrite=True)
    other = tmp_path / "flight_001.mcap"  # another process took the rotation's name after the open
    other.write_bytes(b"another flight")
    for k in range(30):
        image, jpeg = frame_for_engine_and_log(_image(k))
        log.log_frame(Frame(k, 1_000_000 + k * 100_000, image), jpeg)
    log.close()
    assert other.read_bytes() == b"another flight"
    st = log.state
    assert st.alarm and st.state.startswith("stopped: write error") and st.dropped > 0
    assert st.files == (str(path),)
    frames = [i.frame.index for i in iter_engine_inputs([path]) if isinstance(i, ReplayFrame)]
    assert frames == list(range(len(frames))) and frames  # the first file is whole


def test_an_unknown_altitude_is_logged_as_nan_not_sea_level():
    buf = io.BytesIO()
    log = McapLogger(buf, camera=CAMERA)
    r = FrameResult(0, 1_000_000, None, Box(10, 20, 8, 4), 0.9, None, (), 3.0, "ok")
    log.log_result(r, lat_deg=47.0, lon_deg=8.0)  # no altitude known
    log.log_result(FrameResult(1, 1_100_000, None, None, 0.0, None, (), 3.0, "ok"),
                   lat_deg=47.0, lon_deg=8.0, alt_m=0.0)
    log.close()
    reader = make_reader(io.BytesIO(buf.getvalue()), decoder_factories=[DecoderFactory()])
    alts = [d.altitude for _, _, _, d in reader.iter_decoded_messages(topics=["/vehicle/location"])]
    assert len(alts) == 2 and math.isnan(alts[0]) and alts[1] == 0.0
