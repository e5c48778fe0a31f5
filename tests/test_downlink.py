"""Downlink over real loopback UDP: latest wins, preview rate limit, fragments reassemble."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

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


def test_a_lookup_that_hangs_does_not_hold_up_the_stop(monkeypatch):
    """A DNS server that does not answer: asyncio's lookup ran on the loop's default executor,
    which `asyncio.run` joins on the way out, so a stop waited for the resolver to give up
    (10-30 s of glibc retries, for ever behind a hung NSS module).  Now the lookup's thread is
    left behind: the loop ends while the lookup still hangs, and the cancelled start is quiet."""
    import socket

    real_getaddrinfo = socket.getaddrinfo
    release, finished = threading.Event(), threading.Event()
    calls = []

    def getaddrinfo(host, *args, **kwargs):
        if host == "hangs.test":
            calls.append(host)
            release.wait(10)  # a resolver that does not answer
            finished.set()
            raise socket.gaierror(socket.EAI_AGAIN, "Temporary failure in name resolution")
        return real_getaddrinfo(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)

    async def main():
        link = Downlink(("hangs.test", 14600), retry_s=0.01)
        task = asyncio.create_task(link.run())
        await asyncio.sleep(0.2)  # many retry periods: the hanging lookup is not started again
        assert link.state == "starting" and not link.up
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    try:
        asyncio.run(main())
        assert not finished.is_set(), "the stop waited for the lookup"
        assert calls == ["hangs.test"]
    finally:
        release.set()


def test_a_ground_host_that_does_not_resolve_leaves_the_downlink_down_until_it_does(monkeypatch, caplog):
    """`[downlink] host` a name that does not resolve yet (DNS or /etc/hosts not up at boot): the
    downlink does not raise, says why in `state` and once in the journal, retries every
    `retry_s`, and sends the newest result once the name resolves."""
    import logging
    import socket

    real_getaddrinfo = socket.getaddrinfo
    dns_up = threading.Event()

    def getaddrinfo(host, *args, **kwargs):  # the resolver asyncio calls: a name that comes up later
        if host == "ground.test":
            if not dns_up.is_set():
                raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
            host = "127.0.0.1"
        return real_getaddrinfo(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    caplog.set_level(logging.INFO, logger="onboard.adapters.downlink")

    async def main():
        loop = asyncio.get_running_loop()
        transport, ground = await loop.create_datagram_endpoint(_Ground, local_addr=("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
        link = Downlink(("ground.test", port), retry_s=0.05)
        try:
            assert await link.start() is False  # not an exception that ends the service
            assert not link.up
            assert link.state == "down: host ground.test does not resolve (Name or service not known)"
            task = asyncio.create_task(link.run())
            for f in range(3):
                link.publish_result(_result(f))
                await asyncio.sleep(0.06)  # a retry in between each
            assert ground.messages == [] and link.stats.connect_failures >= 3
            dns_up.set()
            await _settle(ground, 1)
            assert link.up and link.state == "up"
            assert ground.messages == [_result(2)]  # the newest, no backlog
            link.publish_result(_result(3))
            await _settle(ground, 2)
            assert ground.messages[-1] == _result(3)
            task.cancel()
        finally:
            link.close()
            transport.close()

    asyncio.run(main())
    lines = [(r.levelname, r.getMessage()) for r in caplog.records]
    warnings = [m for lvl, m in lines if lvl == "WARNING"]
    assert len(warnings) == 1, lines  # once, not once per retry
    assert warnings[0].startswith("downlink to ground.test:") and warnings[0].endswith(
        " down: host ground.test does not resolve (Name or service not known); nothing goes to the "
        "ground until it is up (retrying every 0.05 s)"), warnings
    assert any(lvl == "INFO" and "back after" in m for lvl, m in lines), lines
