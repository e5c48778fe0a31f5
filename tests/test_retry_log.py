"""A reconnect loop's warnings: the first failure, then one line a minute, not one a second."""

from __future__ import annotations

import asyncio
import logging
import time

from onboard.adapters.camera import CameraReader, NewestFrameSlot
from onboard.adapters.retry_log import RetryWarnings
from onboard.config import CameraSection


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_a_run_of_the_same_failure_is_one_line_then_one_a_minute(caplog):
    clock = Clock()
    retries = RetryWarnings(logging.getLogger("test.retry"), "camera '0'", clock=clock)
    with caplog.at_level(logging.INFO, logger="test.retry"):
        for second in range(150):  # 150 failures, one a second
            clock.now = float(second)
            retries.failed("camera '0' did not open")
        assert _warnings(caplog) == ["camera '0' did not open",
                                     "camera '0' did not open (60 times in the last 60 s)",
                                     "camera '0' did not open (60 times in the last 60 s)"]
        caplog.clear()
        clock.now = 150.0
        retries.recovered()
        assert [r.getMessage() for r in caplog.records] == [
            "camera '0': back after 150 failed attempts over 150 s"]
        caplog.clear()
        retries.failed("camera '0' did not open")  # a new run starts with a line of its own
        assert _warnings(caplog) == ["camera '0' did not open"]


def test_another_failure_is_said_at_once(caplog):
    clock = Clock()
    retries = RetryWarnings(logging.getLogger("test.retry"), "mavlink tcp:x:1", clock=clock)
    with caplog.at_level(logging.WARNING, logger="test.retry"):
        retries.failed("lost: connection refused")
        clock.now = 1.0
        retries.failed("lost: connection refused")
        clock.now = 2.0
        retries.failed("lost: no route to host")
    assert _warnings(caplog) == ["lost: connection refused", "lost: no route to host"]


def test_recovered_without_a_failure_says_nothing(caplog):
    retries = RetryWarnings(logging.getLogger("test.retry"), "camera '0'")
    with caplog.at_level(logging.INFO, logger="test.retry"):
        retries.recovered()
    assert caplog.records == []


def test_a_missing_camera_is_warned_of_once_not_on_every_retry(tmp_path, caplog):
    """The real reader on a source that is not there, retrying every 0.05 s for a second."""
    config = CameraSection(source=str(tmp_path / "no-such-video.avi"), width=64, height=48,
                           fps=10.0, reconnect_s=0.05)
    loop = asyncio.new_event_loop()
    try:
        reader = CameraReader(config, NewestFrameSlot(loop))
        with caplog.at_level(logging.WARNING, logger="onboard.adapters.camera"):
            reader.start()
            time.sleep(1.0)
            reader.stop()
    finally:
        loop.close()
    warned = [m for m in _warnings(caplog) if "did not open" in m]
    assert warned == [f"camera {config.source!r} did not open (no such file); retrying every 0.05 s"], warned
