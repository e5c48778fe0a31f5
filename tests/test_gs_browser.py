"""End to end in a real browser: Debian's chromium driven by Playwright (no browser download).

An onboard side on 127.0.0.1 (tests/gs_loopback.py: a short ``onboard.sim`` hover flight through the
real Engine, the real wire codec and the real CameraComponent answering signed MAVLink) feeds the
ground station; the operator drags a rectangle over the target on the preview; the command must
arrive signed and be acked, the page must show the ack and the live box within a second, and the
tracked box must overlap the simulator's ground truth afterwards.  A screenshot is kept under
tests/artifacts/ (git-ignored).
"""

from __future__ import annotations

import asyncio
import statistics
import time
from pathlib import Path

import pytest

from groundstation.cli import open_live_station
from gs_loopback import LoopbackOnboard, StationThread, iou, load_gt_boxes, sim_events

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
BROWSER_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync"]
KEY = bytes(range(100, 132))


def _playwright():
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed at /usr/bin/chromium (run .ci/browser)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright for Python is not installed (pip install -e '.[test]')")
    return sync_playwright


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gs_flight")
    events, camera = sim_events(folder, scenario="hover", seconds=5.0, seed=3)
    return folder, events, camera


def _wait_until(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def test_drag_select_acked_and_tracked(flight, compiled_kernels):
    sync_playwright = _playwright()
    folder, events, camera = flight
    gt = load_gt_boxes(folder, 0)
    loop = StationThread()
    onboard = None
    st = None
    try:
        async def up():
            from gs_loopback import free_udp_port

            port = free_udp_port()
            ob = LoopbackOnboard(events, camera, ground_port=port, key=KEY, frame_period_s=0.1)
            await ob.open()
            station = await open_live_station(listen=("127.0.0.1", port), http=("127.0.0.1", 0),
                                              vehicle=f"udpout:127.0.0.1:{ob.mav_port}", key=KEY)
            ob.hold = True  # the flight waits for the page (first frame still sent below)
            asyncio.get_running_loop().create_task(ob.play())
            return ob, station

        onboard, st = loop.call(up())
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS, timeout=20_000)
            try:
                # bypass_csp: the page forbids eval, which Playwright's wait_for_function needs
                page = browser.new_page(viewport={"width": 1280, "height": 800}, bypass_csp=True)
                page.goto(st.server.url, timeout=10_000)
                onboard.hold = False
                # fly a few frames, then freeze on one while the operator draws (a real operator
                # would draw on a moving picture; freezing makes the test's drag land on the target)
                _wait_until(lambda: onboard.last_frame is not None and onboard.last_frame >= 4, 15, "frames")
                onboard.hold = True
                _wait_until(lambda: onboard.holding, 5, "the flight to hold")
                k = onboard.last_frame
                page.wait_for_function(f"document.getElementById('frame').textContent === '{k}'", timeout=5_000)
                page.wait_for_function("document.getElementById('cmd-link').textContent.includes('signed')",
                                       timeout=5_000)
                # the operator draws on the previewed frame k; the command arrives during frame
                # k + 1, and the onboard camera component stamps it with the last previewed frame so
                # the engine starts the target on frame k and carries it forward
                x, y, w, h = gt[k]
                box = page.locator("#preview").bounding_box()
                sx, sy = box["width"] / camera.width_px, box["height"] / camera.height_px
                # pixel coordinates have their origin at the top-left pixel's centre (DESIGN.md), the
                # canvas at the image's edge: canvas x = x_px + 0.5
                x0, y0 = box["x"] + (x + 0.5) * sx, box["y"] + (y + 0.5) * sy
                page.mouse.move(x0, y0)
                page.mouse.down()
                page.mouse.move(x0 + w * sx / 2, y0 + h * sy / 2, steps=4)
                page.mouse.move(x0 + w * sx, y0 + h * sy, steps=4)
                page.mouse.up()
                released = time.monotonic()
                onboard.hold = False
                page.wait_for_function(
                    "document.getElementById('ack').textContent.includes('accepted')", timeout=1_000)
                page.wait_for_function("document.getElementById('track-box').textContent !== ''", timeout=1_000)
                shown_s = time.monotonic() - released
                assert page.locator("#tracking-state").inner_text() == "tracking"
                # the position sent with the result (gs_loopback's fix), on the page as in review
                assert page.locator("#position").inner_text() == "47.400000, 8.500000"
                ARTIFACTS.mkdir(exist_ok=True)
                page.wait_for_timeout(300)
                page.screenshot(path=str(ARTIFACTS / "gs_browser_live.png"))
                # the command arrived (signed: the onboard parser rejects anything else) and was acked
                from onboard.core.types import SelectTarget
                from pymavlink.dialects.v20 import common as mavlink

                selects = [c for c in onboard.commands_in if isinstance(c, SelectTarget)]
                assert len(selects) == 1, onboard.commands_in
                b = selects[0].box
                assert iou((b.x_px, b.y_px, b.w_px, b.h_px), gt[k]) > 0.8
                assert selects[0].frame_index == k
                assert onboard.select_frames == [k + 1]
                assert (mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_RESULT_ACCEPTED) in onboard.acks_out
                assert onboard.rejected == 0
                # let the flight run on; the tracked box must stay on the target
                _wait_until(lambda: onboard.done.is_set() or onboard.last_frame >= k + 20, 20, "tracking frames")
                page.screenshot(path=str(ARTIFACTS / "gs_browser_tracking.png"))
                # a command whose POST cannot reach the server (the state stream still flowing, 10
                # updates a second with the last command's ack) says it was not sent, and keeps
                # saying it
                page.route("**/api/stop*", lambda route: route.abort("internetdisconnected"))
                page.locator("#stop").click()
                page.wait_for_function("document.getElementById('ack').textContent.includes('not sent')",
                                       timeout=5_000)
                page.evaluate("""() => { window.stateUpdates = 0;  // each update rewrites #age
                    new MutationObserver(() => window.stateUpdates++)
                        .observe(document.getElementById('age'), { childList: true }); }""")
                page.wait_for_timeout(600)
                assert page.evaluate("window.stateUpdates") >= 3  # the state kept coming
                assert page.locator("#ack").inner_text() == (
                    "stop tracking: not sent: ground station server unreachable")
                # one the server refuses is named as the server names it, as on the other path,
                # and its line stays too (the state updates overwrote it within 0.1 s)
                page.unroute("**/api/stop*")
                page.route("**/api/stop*", lambda route: route.fulfill(
                    status=503, content_type="application/json", body='{"error": "link down"}'))
                page.locator("#stop").click()
                page.wait_for_function("document.getElementById('ack').textContent.includes('link down')",
                                       timeout=5_000)
                page.wait_for_timeout(300)  # three state updates: the refusal is still shown
                assert page.locator("#ack").inner_text() == "stop tracking: link down"
            finally:
                browser.close()
        start = onboard.select_frames[0]
        ious = [iou(r.track.as_list(), gt[r.frame]) for r in onboard.results
                if r.frame >= start and r.frame in gt and r.track is not None]
        tracked = [r for r in onboard.results if r.frame >= start]
        print(f"gs browser: ack+box shown {shown_s * 1000:.0f} ms after release; {len(ious)}/{len(tracked)} "
              f"frames tracked, IoU median {statistics.median(ious):.2f} min {min(ious):.2f}")
        assert len(ious) == len(tracked) >= 15
        assert statistics.median(ious) > 0.5 and min(ious) > 0.2
    finally:
        if st is not None:
            loop.call(st.close())
        if onboard is not None:
            onboard.close()
        loop.stop()
