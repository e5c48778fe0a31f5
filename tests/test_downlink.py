"""Downlink over real loopback UDP: latest wins, preview rate limit, fragments reassemble."""

from __future__ import annotations

import asyncio
import threading

import numpy as np

from onboard.adapters.downlink import Downlink, make_preview_jpeg
from onboard.wire import PreviewMessage, ResultMessage, StatusMessage, WireDecoder


class _Ground(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.decoder = WireDecoder()
        self.messages: list = []
        self.got = asyncio.Event()

    def datagram_received(self, data: bytes, addr) -> None:
        self.messages += self.decoder.feed(data)
        self.got.set()


def _result(frame: int) -> ResultMessage:
    return ResultMessage(
        frame=frame, t_us=frame * 100_000, prev_from_cur=None, track=(1.0, 2.0, 3.0, 4.0),
        score=0.5, window=None, objects=(), ms=2.0, status="ok",
    )


async def _with_link(body):
    loop = asyncio.get_running_loop()
    transport, ground = await loop.create_datagram_endpoint(_Ground, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    link = Downlink(("127.0.0.1", port), preview_fps=3.0)
    await link.start()
    try:
        await body(link, ground)
    finally:
        link.close()
        transport.close()


async def _settle(ground: _Ground, n: int) -> None:
    for _ in range(200):
        if len(ground.messages) >= n:
            return
        await asyncio.sleep(0.005)


def test_latest_wins_no_backlog():
    async def body(link: Downlink, ground: _Ground):
        for f in range(5):  # the sender has not run yet: only the newest survives
            link.publish_result(_result(f))
        task = asyncio.create_task(link.run())
        await _settle(ground, 1)
        link.publish_status(StatusMessage(1, 14.9, 2, 3, "recording", False))
        await _settle(ground, 2)
        task.cancel()
        assert [type(m).__name__ for m in ground.messages] == ["ResultMessage", "StatusMessage"]
        assert ground.messages[0] == _result(4)
        assert link.stats.replaced == 4 and link.stats.results == 1
        assert ground.decoder.stats.lost == 0

    asyncio.run(_with_link(body))


def test_preview_rate_limit_and_reassembly():
    rng = np.random.default_rng(2)
    image = rng.integers(0, 255, (480, 752, 3), dtype=np.uint8)
    jpeg = make_preview_jpeg(image)
    assert 1200 < len(jpeg) < 100_000

    async def body(link: Downlink, ground: _Ground):
        task = asyncio.create_task(link.run())
        taken = []
        for k in range(15):  # 1 s of frames at 15 fps
            t_us = k * 66_667
            if link.wants_preview(t_us):
                taken.append(k)
                link.publish_preview(PreviewMessage(frame=k, t_us=t_us, jpeg=jpeg))
                await _settle(ground, len(taken))
        task.cancel()
        assert taken == [0, 5, 10]  # 3 fps
        assert [m.frame for m in ground.messages] == taken
        assert all(m.jpeg == jpeg for m in ground.messages)
        assert ground.decoder.stats.previews == 3

    asyncio.run(_with_link(body))


def test_publish_from_worker_thread():
    async def body(link: Downlink, ground: _Ground):
        task = asyncio.create_task(link.run())
        t = threading.Thread(target=lambda: link.publish_result(_result(9)))
        t.start()
        t.join()
        await _settle(ground, 1)
        task.cancel()
        assert ground.messages == [_result(9)]

    asyncio.run(_with_link(body))
