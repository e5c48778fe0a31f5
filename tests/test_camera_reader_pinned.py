"""Behaviours a mutation review found untested: the driver stamp's edge and precision, the granted
frame rate's warning, the slot's dropped count, the backoff of a camera that does not open, and
a paced file that does not burst after a stall."""

import asyncio
import logging
import time

import numpy as np

from onboard.adapters import camera as camera_mod
from onboard.adapters.camera import CameraReader, NewestFrameSlot, driver_capture_us
from onboard.config import CameraSection
from onboard.core.types import Frame

from test_camera_reader import RaisingCapture, StandInDevice, _read, _video, _wait

UNIX_NOW = 1_700_000_000_000_000


def test_a_driver_stamp_of_this_instant_is_believed():
    """Age 0 is "between now and a second ago" (the first test's bounds are inclusive)."""
    assert driver_capture_us(100_000.0, 100_000_000, UNIX_NOW) == UNIX_NOW
    assert driver_capture_us(99_000.0, 100_000_000, UNIX_NOW) == UNIX_NOW - 1_000_000  # a second: still


def test_a_driver_stamp_keeps_its_microseconds():
    """V4L2 stamps in µs; POS_MSEC carries them as a fraction of a ms.  Rounded to the ms, the
    stamp moved by up to 0.5 ms (0.5 mrad of ego-motion at 1 rad/s)."""
    assert driver_capture_us(99_990.4567, 100_000_000, UNIX_NOW) == UNIX_NOW - 9_543
    assert driver_capture_us(1_700_000_000_000.0 - 20.25, 100_000_000, UNIX_NOW) == UNIX_NOW - 20_250


def test_a_device_that_grants_another_frame_rate_is_said(monkeypatch, caplog):
    """The frame budget follows [camera] fps: a camera running at half of it is warned of."""
    device = StandInDevice(1, grants=(640, 480, 15.0))
    config = CameraSection(source="0", width=640, height=480, fps=30.0)
    with caplog.at_level(logging.WARNING, logger="onboard.adapters.camera"):
        reader, _ = _read(monkeypatch, device, config)
    assert reader.stats.granted == "640x480@15"
    said = [r.getMessage() for r in caplog.records if "fps" in r.getMessage()]
    assert said == ["camera 0 runs at 15 fps, not the configured 30: the frame budget follows "
                    "[camera] fps"], said


def test_a_device_within_one_percent_of_the_frame_rate_is_not_warned_of(monkeypatch, caplog):
    device = StandInDevice(1, grants=(640, 480, 29.97))
    with caplog.at_level(logging.WARNING, logger="onboard.adapters.camera"):
        _read(monkeypatch, device, CameraSection(source="0", width=640, height=480, fps=30.0))
    assert not [r for r in caplog.records if "fps" in r.getMessage()]


def test_the_slot_counts_each_frame_replaced_before_it_was_taken():
    """`dropped` is the service's "dropped frames" (status and stop line)."""
    loop = asyncio.new_event_loop()
    try:
        slot = NewestFrameSlot(loop)
        image = np.zeros((2, 2, 3), np.uint8)
        for k in range(3):
            slot.put(Frame(k, k, image))
        assert slot.dropped == 2 and slot.put_count == 3
        assert loop.run_until_complete(slot.get()).index == 2  # latest wins
        slot.put(Frame(3, 3, image))
        assert slot.dropped == 2  # the slot was empty: nothing replaced
        slot.close()
        assert loop.run_until_complete(slot.get()).index == 3
        assert loop.run_until_complete(slot.get()) is None
    finally:
        loop.close()


class _NeverOpens:
    def isOpened(self):
        return False

    def release(self):
        pass


def test_a_camera_that_does_not_open_is_tried_again_every_reconnect_s(monkeypatch):
    opens = []
    monkeypatch.setattr(camera_mod, "open_capture", lambda source: opens.append(time.monotonic()) or _NeverOpens())
    loop = asyncio.new_event_loop()
    try:
        reader = CameraReader(CameraSection(source="0", reconnect_s=0.2), NewestFrameSlot(loop))
        reader.start()
        time.sleep(0.7)
        reader.stop()
    finally:
        loop.close()
    assert 2 <= len(opens) <= 5, len(opens)  # ~4 tries in 0.7 s, not a busy loop
    gaps = [b - a for a, b in zip(opens, opens[1:])]
    assert all(g >= 0.15 for g in gaps), gaps


class _StallingFile(RaisingCapture):
    """A file whose frame `at` takes `stall_s` to decode (a CPU spike)."""

    def __init__(self, path, *, at: int, stall_s: float) -> None:
        super().__init__(path, None)
        self.at, self.stall_s, self.n = at, stall_s, 0

    def retrieve(self):
        self.n += 1
        if self.n == self.at:
            time.sleep(self.stall_s)
        return self.cap.retrieve()


def test_a_paced_file_does_not_burst_to_catch_up_after_a_stall(monkeypatch, tmp_path):
    """`pace` delivers a file like a live camera: after a 0.5 s stall at 20 fps it goes on at
    20 fps, rather than handing over the 10 frames it is behind back to back (a burst the
    slot drops but for the last, and a replay's timing unlike the flight's)."""
    _video(tmp_path / "video.avi", 24)
    monkeypatch.setattr(camera_mod, "open_capture",
                        lambda source: _StallingFile(source, at=4, stall_s=0.5))
    loop = asyncio.new_event_loop()
    times = []
    try:
        slot = NewestFrameSlot(loop)
        original_put = slot.put
        slot.put = lambda frame: (times.append(time.monotonic()), original_put(frame))
        reader = CameraReader(CameraSection(source=str(tmp_path / "video.avi"), width=64, height=48,
                                            fps=20.0, pace=True), slot)
        reader.start()
        _wait(lambda: len(times) >= 16, timeout_s=5.0)
        reader.stop()
    finally:
        loop.close()
    assert len(times) >= 16
    gaps = [b - a for a, b in zip(times, times[1:])]
    # the pacer lets a file fall one period behind and then catches up: 2-3 quick frames after
    # the stall, then 50 ms apart again (back to back all the way, it was ~10)
    assert sum(g < 0.02 for g in gaps[3:15]) <= 4, [round(g, 3) for g in gaps]
