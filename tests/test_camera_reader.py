"""The OpenCV camera reader: a device is asked for the configured mode, and a frame is stamped at
its capture (the V4L2 buffer timestamp) rather than when the capture thread got round to it.

There is no camera on the test machine, so a stand-in with ``cv2.VideoCapture``'s interface plays
a V4L2 device: it "exposes" a frame, lets it wait in the driver's queue, and reports the exposure
on CLOCK_MONOTONIC through ``CAP_PROP_POS_MSEC`` as OpenCV's V4L2 backend does.
"""

import asyncio
import logging
import time

import cv2
import numpy as np
import pytest

from onboard.adapters import camera as camera_mod
from onboard.adapters.camera import CameraReader, NewestFrameSlot, driver_capture_us
from onboard.adapters.mavlink import companion_now_us
from onboard.config import CameraSection

QUEUED_S = 0.030  # how long each frame waits in the driver's queue before grab() returns it


class StandInDevice:
    def __init__(self, n_frames: int, *, backend: str = "V4L2", grants=(640, 480, 30.0)) -> None:
        self.n_frames = n_frames
        self.backend = backend
        self.grants = grants
        self.requested: dict[int, float] = {}
        self.exposed_us: list[int] = []  # companion time of each frame's exposure
        self._pos_ms = 0.0

    def isOpened(self) -> bool:
        return True

    def getBackendName(self) -> str:
        return self.backend

    def set(self, prop: int, value: float) -> bool:
        self.requested[prop] = value
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self._pos_ms
        return {cv2.CAP_PROP_FRAME_WIDTH: self.grants[0], cv2.CAP_PROP_FRAME_HEIGHT: self.grants[1],
                cv2.CAP_PROP_FPS: self.grants[2]}.get(prop, -1.0)

    def grab(self) -> bool:
        if len(self.exposed_us) >= self.n_frames:
            time.sleep(0.01)
            return False
        self.exposed_us.append(companion_now_us())
        self._pos_ms = time.monotonic_ns() / 1e6
        time.sleep(QUEUED_S)
        return True

    def retrieve(self):
        return True, np.zeros((self.grants[1], self.grants[0], 3), np.uint8)

    def release(self) -> None:
        pass


def _read(monkeypatch, device: StandInDevice, config: CameraSection) -> tuple[CameraReader, list]:
    monkeypatch.setattr(camera_mod, "open_capture", lambda source: device)
    loop = asyncio.new_event_loop()
    frames = []
    try:
        slot = NewestFrameSlot(loop)
        original_put = slot.put
        slot.put = lambda frame: (frames.append(frame), original_put(frame))
        reader = CameraReader(config, slot)
        reader.start()
        deadline = time.monotonic() + 10.0
        while reader.stats.frames < device.n_frames and time.monotonic() < deadline:
            time.sleep(0.01)
        reader.stop()
    finally:
        loop.close()
    return reader, frames


def test_a_v4l2_frame_is_stamped_at_its_exposure_not_when_grab_returns(monkeypatch):
    device = StandInDevice(5)
    reader, frames = _read(monkeypatch, device, CameraSection(source="0", width=640, height=480, fps=30.0))
    assert len(frames) == 5
    late_ms = [(f.t_us - e) / 1e3 for f, e in zip(frames, device.exposed_us)]
    # grab() returned 30 ms after each exposure; the stamps are the exposures, to the clocks' read
    assert max(abs(v) for v in late_ms) < 5.0, late_ms
    assert reader.stats.driver_stamped == 5 and reader.stats.grab_stamped == 0


class QueuedDevice(StandInDevice):
    """Frames exposed every `period_s` and handed over `delay_s` later (a queue several frames
    deep: a starved capture thread); frame `stale` repeats the previous buffer's timestamp."""

    def __init__(self, n_frames: int, *, period_s: float, delay_s: float, stale: int) -> None:
        super().__init__(n_frames)
        self.period_s, self.delay_s, self.stale = period_s, delay_s, stale
        self._t0_mono = time.monotonic() + 0.2
        self._t0_unix_us = companion_now_us() + 200_000

    def grab(self) -> bool:
        k = len(self.exposed_us)
        if k >= self.n_frames:
            time.sleep(0.01)
            return False
        exposed_mono = self._t0_mono + k * self.period_s
        time.sleep(max(0.0, exposed_mono + self.delay_s - time.monotonic()))
        self.exposed_us.append(self._t0_unix_us + round(k * self.period_s * 1e6))
        if k != self.stale:
            self._pos_ms = exposed_mono * 1e3
        return True


def test_a_stale_buffer_stamp_costs_that_frame_only(monkeypatch):
    # 30 ms of queue at a 10 ms period: after the stale frame's (late) grab stamp, the next
    # frames' true stamps are earlier than it, and are still the ones to take
    device = QueuedDevice(8, period_s=0.010, delay_s=0.030, stale=3)
    reader, frames = _read(monkeypatch, device, CameraSection(source="0", width=640, height=480, fps=100.0))
    assert len(frames) == 8
    assert reader.stats.driver_stamped == 7 and reader.stats.grab_stamped == 1
    late_ms = [(f.t_us - e) / 1e3 for f, e in zip(frames, device.exposed_us)]
    assert all(abs(v) < 5.0 for k, v in enumerate(late_ms) if k != 3), late_ms
    assert late_ms[3] >= 25.0, late_ms


def test_a_stream_position_is_not_taken_for_a_capture_time(monkeypatch):
    # FFmpeg's POS_MSEC of an RTSP stream is its position in the stream: the grab stamp is kept
    device = StandInDevice(4, backend="FFMPEG")
    reader, frames = _read(monkeypatch, device, CameraSection(source="0", width=640, height=480, fps=30.0))
    assert len(frames) == 4
    assert all(f.t_us - e >= QUEUED_S * 1e6 * 0.9 for f, e in zip(frames, device.exposed_us))
    assert reader.stats.grab_stamped == 4 and reader.stats.driver_stamped == 0


def test_a_device_is_asked_for_the_configured_mode_and_a_refusal_is_said(monkeypatch, caplog):
    device = StandInDevice(1, grants=(640, 480, 30.0))
    config = CameraSection(source="0", width=1280, height=720, fps=25.0)
    with caplog.at_level(logging.WARNING, logger="onboard.adapters.camera"):
        reader, _ = _read(monkeypatch, device, config)
    assert device.requested == {cv2.CAP_PROP_FRAME_WIDTH: 1280, cv2.CAP_PROP_FRAME_HEIGHT: 720,
                                cv2.CAP_PROP_FPS: 25.0}
    assert reader.stats.granted == "640x480@30"
    assert any("gave 640x480, not the configured 1280x720" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("pos_ms, expected", [
    (0.0, None),                       # OpenCV's 0 before the first capture
    (float("nan"), None),
    (99_990.0, 1_700_000_000_000_000 - 10_000),  # CLOCK_MONOTONIC, 10 ms ago
    (1_700_000_000_000.0 - 20.0, 1_700_000_000_000_000 - 20_000),  # a wall-clock driver, 20 ms ago
    (100_005.0, None),                 # 5 ms in the future: another clock
    (98_000.0, None),                  # 2 s old: a stale buffer
])
def test_driver_stamps_are_believed_only_between_now_and_a_second_ago(pos_ms, expected):
    assert driver_capture_us(pos_ms, 100_000_000, 1_700_000_000_000_000) == expected


def test_the_configured_pixel_format_is_asked_for_first(monkeypatch):
    device = StandInDevice(1, grants=(1280, 720, 30.0))
    order = []
    device.set = lambda prop, value: (order.append(prop), device.requested.__setitem__(prop, value))
    reader, _ = _read(monkeypatch, device, CameraSection(source="0", width=1280, height=720, fps=30.0,
                                                         fourcc="MJPG"))
    assert order[0] == cv2.CAP_PROP_FOURCC
    assert device.requested[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")
    assert reader.stats.granted == "1280x720@30"


def _video(path, n: int, w: int = 64, h: int = 48) -> None:
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (w, h))
    for k in range(n):
        out.write(np.full((h, w, 3), 10 * k % 256, np.uint8))
    out.release()


class RaisingCapture:
    """A real ``cv2.VideoCapture`` whose retrieve() raises cv2.error after `good` frames, as
    GStreamer's does on a caps renegotiation ("unsupported format")."""

    def __init__(self, path, good: int | None) -> None:
        self.cap = cv2.VideoCapture(str(path))
        self.good = good

    def __getattr__(self, name):
        return getattr(self.cap, name)

    def retrieve(self):
        if self.good is not None:
            if self.good == 0:
                raise cv2.error("OpenCV(4.10.0) cap_gstreamer.cpp:1134: error: (-210:Unsupported "
                                "format or combination of formats) unsupported format in function "
                                "'retrieveFrame'\n")
            self.good -= 1
        return self.cap.retrieve()


def _watched_slot(loop: asyncio.AbstractEventLoop) -> tuple[NewestFrameSlot, list]:
    """A slot that notes when it is closed (the service reads a closed slot as the camera's end)."""
    slot = NewestFrameSlot(loop)
    closes = []
    original_close = slot.close
    slot.close = lambda: (closes.append(time.monotonic()), original_close())
    return slot, closes


def _wait(condition, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)


def test_a_capture_that_raises_is_reopened_not_ended(monkeypatch, tmp_path, caplog):
    """cv2.error out of retrieve() ended the capture thread; its slot closed as at a file's end,
    and the service stopped with exit 0 mid-flight (systemd does not restart a clean exit)."""
    _video(tmp_path / "video.avi", 30)
    opens = []
    monkeypatch.setattr(camera_mod, "open_capture",
                        lambda source: opens.append(1) or RaisingCapture(tmp_path / "video.avi", good=4))
    config = CameraSection(source="videotestsrc ! videoconvert ! appsink", width=64, height=48,
                           fps=30.0, reconnect_s=0.05)
    loop = asyncio.new_event_loop()
    try:
        slot, closes = _watched_slot(loop)
        reader = CameraReader(config, slot)
        with caplog.at_level(logging.WARNING, logger="onboard.adapters.camera"):
            reader.start()
            _wait(lambda: reader.stats.frames >= 12)
            assert reader.stats.frames >= 12, reader.stats  # frames after each raise: reopened
            assert closes == []
            reader.stop()
        assert len(closes) == 1  # stop() closes it
    finally:
        loop.close()
    assert len(opens) >= 3
    assert reader.stats.read_failures >= 2 and not reader.file_ended
    assert reader.stats.last_error.startswith("retrieve() raised cv2.error: OpenCV(4.10.0)")
    raised = [r.getMessage() for r in caplog.records if "raised" in r.getMessage()]
    assert len(raised) == 1, raised  # said once, not at each reopening
    assert raised[0].endswith("unsupported format in function 'retrieveFrame'; closed it, "
                              "reopening every 0.05 s"), raised


@pytest.mark.parametrize("good, file_ended", [(None, True), (4, False)])
def test_only_a_file_played_to_its_end_is_a_file_end(monkeypatch, tmp_path, good, file_ended):
    """The slot closes for a file without loop either way; `file_ended` tells the service which."""
    _video(tmp_path / "video.avi", 10)
    monkeypatch.setattr(camera_mod, "open_capture",
                        lambda source: RaisingCapture(source, good=good))
    config = CameraSection(source=str(tmp_path / "video.avi"), width=64, height=48, fps=30.0,
                           reconnect_s=0.05)
    loop = asyncio.new_event_loop()
    try:
        slot, closes = _watched_slot(loop)
        reader = CameraReader(config, slot)
        reader.start()
        _wait(lambda: closes)
        assert len(closes) == 1
        assert reader.file_ended is file_ended
        assert reader.stats.frames == (10 if good is None else good)
        assert reader.stats.opened == 1  # the broken file is not played again from its start
        reader.stop()
    finally:
        loop.close()
