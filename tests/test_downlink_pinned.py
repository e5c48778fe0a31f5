"""Pinned behaviour of the results downlink that the mutation round found untested
(onboard/adapters/downlink.py).  Meant to sit beside tests/test_downlink.py (reuses its helpers)."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np

from onboard.adapters.downlink import Downlink, make_preview_jpeg
from onboard.wire import PREVIEW_FRAGMENT_BYTES, PreviewMessage, StatusMessage
from test_downlink import _Ground, _result, _settle, _with_link


def test_a_preview_exactly_one_period_after_the_last_is_wanted():
    # 10 fps camera, 5 fps previews: every second frame (with `>` it was every third: 3.3 fps)
    link = Downlink(("127.0.0.1", 9), preview_fps=5.0)
    taken = []
    for k in range(10):
        t_us = k * 100_000
        if link.wants_preview(t_us):
            taken.append(k)
            link.publish_preview(PreviewMessage(frame=k, t_us=t_us, jpeg=b"x"))
    assert taken == [0, 2, 4, 6, 8]


def test_previews_resume_at_once_when_the_capture_clock_goes_back():
    # a camera/clock restart: capture times start again below the last preview's
    link = Downlink(("127.0.0.1", 9), preview_fps=3.0)
    link.publish_preview(PreviewMessage(frame=100, t_us=50_000_000, jpeg=b"x"))
    assert not link.wants_preview(50_100_000)
    assert link.wants_preview(1_000)  # not held back for 50 s
    link.publish_preview(PreviewMessage(frame=0, t_us=1_000, jpeg=b"y"))
    assert link._preview is not None and link._preview.frame == 0


def test_a_preview_too_large_for_the_link_is_skipped_and_the_result_still_goes():
    async def body(link: Downlink, ground: _Ground):
        link.publish_result(_result(7))
        link.publish_status(StatusMessage(1, 15.0, 0, 0, "recording", False))
        link.publish_preview(PreviewMessage(frame=7, t_us=700_000, jpeg=b"x" * (PREVIEW_FRAGMENT_BYTES * 600)))
        sent = link.send_pending()
        await _settle(ground, 2)
        assert sent == 2 and link.stats.send_errors == 1
        assert [type(m).__name__ for m in ground.messages] == ["ResultMessage", "StatusMessage"]
        assert ground.messages[0] == _result(7)

    asyncio.run(_with_link(body))


def test_make_preview_jpeg_keeps_the_aspect_ratio():
    image = np.random.default_rng(1).integers(0, 255, (480, 752, 3), dtype=np.uint8)
    small = cv2.imdecode(np.frombuffer(make_preview_jpeg(image), np.uint8), cv2.IMREAD_COLOR)
    assert small.shape[:2] == (204, 320)  # 480 * 320 / 752 = 204.3
    narrow = np.zeros((100, 200, 3), np.uint8)  # narrower than the limit: kept as it is
    same = cv2.imdecode(np.frombuffer(make_preview_jpeg(narrow), np.uint8), cv2.IMREAD_COLOR)
    assert same.shape[:2] == (100, 200)


def test_a_restarted_downlink_is_heard_by_the_ground_at_once():
    # each session numbers from a random start: a second session from the same start as the first
    # would be dropped by the ground as duplicates of the first session's datagrams
    async def main():
        loop = asyncio.get_running_loop()
        transport, ground = await loop.create_datagram_endpoint(_Ground, local_addr=("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
        try:
            for session in range(2):
                link = Downlink(("127.0.0.1", port))
                await link.start()
                for f in range(5):
                    link.publish_result(_result(session * 100 + f))
                    link.send_pending()
                    await _settle(ground, session * 5 + f + 1)
                link.close()
            assert [m.frame for m in ground.messages] == [0, 1, 2, 3, 4, 100, 101, 102, 103, 104]
            assert ground.decoder.stats.duplicates == 0
        finally:
            transport.close()

    asyncio.run(main())


def test_send_pending_while_down_keeps_the_newest_for_when_it_is_up():
    async def main():
        loop = asyncio.get_running_loop()
        transport, ground = await loop.create_datagram_endpoint(_Ground, local_addr=("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
        link = Downlink(("127.0.0.1", port))
        try:
            await link.start()
            link.close()  # down
            link.publish_result(_result(3))
            assert link.send_pending() == 0
            await link.start()  # up again
            assert link.send_pending() == 1
            await _settle(ground, 1)
            assert ground.messages == [_result(3)]
        finally:
            link.close()
            transport.close()

    asyncio.run(main())


def test_an_unsent_status_replaced_by_a_newer_one_is_counted():
    link = Downlink(("127.0.0.1", 9))
    link.publish_status(StatusMessage(1, 15.0, 0, 0, "recording", False))
    link.publish_status(StatusMessage(2, 15.0, 0, 0, "recording", False))
    assert link.stats.replaced == 1 and link._status.t_us == 2
