"""End to end in a real browser: Debian's chromium driven by Playwright (no browser download).

An onboard side on 127.0.0.1 (tests/gs_loopback.py: a short ``onboard.sim`` hover flight through the
real Engine, the real wire codec and the real CameraComponent answering signed MAVLink) feeds the
ground station; the operator drags a rectangle over the target on the preview; the command must
arrive signed and be acked, the page must show the ack and the live box within a second, and the
tracked box must overlap the simulator's ground truth afterwards.  A screenshot is kept under
tests/artifacts/ (git-ignored).

The tests after it drive the page through conditions that go wrong (a touch drag, a lost link, a slow
preview, stopped previews, an unreachable server, a command on its way) over a synthetic downlink.
"""

from __future__ import annotations

import asyncio
import re
import statistics
import time
from contextlib import contextmanager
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


# ------------------------------------------------------------------------------------------------
# The page when conditions go wrong.  A synthetic downlink fed straight into the station's model on
# its own loop (results every frame, a JPEG preview every `preview_every` frames, 10 a second), with
# switches, so each condition is exact; the vehicle endpoint is a port nobody answers on (commands
# go out and time out, the vehicle alarm is up).  Every wait polls with a timeout.

class _Feed:
    """The synthetic downlink (see above); its switches are read on the station's loop."""

    def __init__(self, st, size=(320, 240)):
        import cv2
        import numpy as np

        self.st, self.size = st, size
        self.paused = False      # nothing arrives: the link is lost
        self.previews = True     # False: results go on, previews stop
        self.preview_every = 1
        self.frame = 0
        self.lost_before = 0     # datagrams lost before this session's window (an old outage)
        self.received = 0
        self.status = "ok"       # every result's status
        self.status_once = None  # the next result's status only (then `status` again)
        self.latency_ms = 20.0
        self.track = True        # False: no track (none selected, or lost)
        self.pose = None         # (height_m, yaw_rad) sent with each result
        self.restarts = 0        # the decoder's count: the onboard restarted (see restart())
        self.t0_us = 0           # capture times go on across a restart; frame numbers start again
        w, h = size
        self.jpegs = [cv2.imencode(".jpg", np.full((h, w, 3), 40 * i, np.uint8))[1].tobytes() for i in range(4)]

    async def run(self):
        from onboard.wire import LinkStats, PreviewMessage, ResultMessage

        m = self.st.model
        while True:
            if not self.paused:
                f, now = self.frame, time.monotonic()
                t_us = self.t0_us + f * 100_000
                status, self.status_once = self.status_once or self.status, None
                height_m, yaw_rad = self.pose or (None, None)
                m.on_datagram(now, LinkStats(received=self.received + self.lost_before, lost=self.lost_before,
                                             restarts=self.restarts))
                # each frame's track box is its own, so the page's overlay names the frame it is of
                m.on_message(ResultMessage(frame=f, t_us=t_us, prev_from_cur=None,
                                           track=(10.0 + f % 50, 20.0, 30.0, 20.0) if self.track else None,
                                           score=0.9, window=(0.0, 0.0, 100.0, 80.0), objects=(), ms=5.0,
                                           status=status, latency_ms=self.latency_ms, lat_deg=47.4, lon_deg=8.5,
                                           height_m=height_m, yaw_rad=yaw_rad), now)
                self.received += 1
                if self.previews and f % self.preview_every == 0:
                    m.on_message(PreviewMessage(f, t_us, self.jpegs[f % 4]), now)
                    self.received += 1
                self.frame += 1
            await asyncio.sleep(0.1)

    def restart(self, track=False):
        """The onboard service restarts: the decoder counts it, frame numbers start at 0 again."""
        self.t0_us += (self.frame + 100) * 100_000
        self.frame, self.track = 0, track
        self.restarts += 1


@pytest.fixture
def fed():
    from gs_loopback import free_udp_port

    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0),
                                     vehicle=f"udpout:127.0.0.1:{free_udp_port()}", image_size=(320, 240)))
    feed = _Feed(st)

    async def start():
        st.tasks.append(asyncio.get_running_loop().create_task(feed.run()))

    loop.call(start())
    try:
        yield loop, st, feed
    finally:
        loop.call(st.close())
        loop.stop()


@contextmanager
def _page(url, **context):
    sync_playwright = _playwright()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS, timeout=20_000)
        try:
            ctx = browser.new_context(bypass_csp=True, **({"viewport": {"width": 1280, "height": 800}} | context))
            page = ctx.new_page()
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url, timeout=10_000)
            yield page
            assert errors == [], errors
        finally:
            browser.close()


def _pump_until(page, pred, timeout_s, what):
    """`_wait_until` for a condition Playwright's own callbacks feed (routes, responses): the sync
    API runs them only while it is called, not during a time.sleep."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        page.wait_for_timeout(50)


def _js(page, expr, timeout_ms=5_000):
    page.wait_for_function(expr, timeout=timeout_ms)


def _start_mouse_drag(page) -> list:
    """Press the mouse on the preview and drag it partway (not released); -> the URLs of the
    POSTs the page sends from then on."""
    posts: list = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    _js(page, "Number(document.getElementById('preview').dataset.frame) >= 1")
    bb = page.locator("#preview").bounding_box()
    page.mouse.move(bb["x"] + 50, bb["y"] + 50)
    page.mouse.down()
    page.mouse.move(bb["x"] + 150, bb["y"] + 120, steps=4)
    return posts


def test_a_touch_drag_selects_and_a_cancelled_drag_sends_nothing(fed):
    # the canvas had touch-action: auto: the browser took a touch drag for a pan and cancelled it
    # (pointercancel), which the page did not handle: nothing sent, a red box left, and the preview
    # frozen for good ("held until the drag ends")
    _, st, feed = fed
    with _page(st.server.url, viewport={"width": 390, "height": 844}, is_mobile=True, has_touch=True) as page:
        posts = []
        page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 2")
        cdp = page.context.new_cdp_session(page)
        bb = page.locator("#preview").bounding_box()
        x0, y0 = bb["x"] + bb["width"] * 0.3, bb["y"] + bb["height"] * 0.3
        cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": x0, "y": y0}]})
        for i in range(1, 11):
            cdp.send("Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": [{"x": x0 + 6 * i, "y": y0 + 5 * i}]})
        cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
        _js(page, "document.getElementById('ack').textContent.startsWith('track rectangle')")
        assert page.evaluate("drag") is None
        assert len([u for u in posts if "/api/track/rectangle" in u]) == 1
        # a long mode text (the token's, a truncated review log's) pushed the one-line header, and
        # the page, sideways: 540-571 px on this 390 px screen; on a phone the header wraps
        page.evaluate("document.getElementById('mode').textContent = "
                      "'access token missing or wrong (open the URL with ?token=…)'")
        assert page.evaluate("document.documentElement.scrollWidth") <= 390
    with _page(st.server.url) as page:
        # a drag the browser cancels (or whose capture is lost): dropped, and the picture moves on
        posts = _start_mouse_drag(page)
        held = int(page.evaluate("document.getElementById('preview').dataset.frame"))
        _js(page, f"document.getElementById('frame').textContent > '' && Number(document.getElementById('frame').textContent) > {held} + 2")
        assert int(page.evaluate("document.getElementById('preview').dataset.frame")) == held  # held while drawing
        page.evaluate("document.getElementById('preview').dispatchEvent(new PointerEvent('pointercancel', { pointerId: 1 }))")
        assert page.evaluate("drag") is None
        _js(page, f"Number(document.getElementById('preview').dataset.frame) > {held}")
        page.mouse.up()
        page.wait_for_timeout(300)  # a POST would have gone at once
        assert posts == []
    with _page(st.server.url) as page:
        # Escape calls a mouse drag off: releasing it then sends nothing
        posts = _start_mouse_drag(page)
        page.keyboard.press("Escape")
        assert page.evaluate("drag") is None
        page.mouse.up()
        page.wait_for_timeout(300)  # a POST would have gone at once
        assert posts == []
        # the keyboard alone selects: Tab to the picture, arrows aim, Enter sends the point there
        bodies = []
        page.on("request", lambda r: bodies.append(r.post_data_json) if "/api/track/point" in r.url else None)
        assert page.evaluate("document.getElementById('preview').tabIndex") == 0  # reachable by Tab
        page.locator("#preview").focus()
        for _ in range(3):
            page.keyboard.press("Shift+ArrowRight")
        page.keyboard.press("Enter")
        _pump_until(page, lambda: bodies, 5, "the point command")
        assert bodies[0]["x"] == pytest.approx(0.5 + 120 / 320, abs=1e-6) and bodies[0]["y"] == pytest.approx(0.5)
        assert isinstance(bodies[0]["frame"], int)  # the picture aimed on, as with the mouse
        assert page.evaluate("getComputedStyle(document.getElementById('preview')).touchAction") == "none"


def _cell(page, cell_id):
    return page.evaluate(f"(() => {{ const e = document.getElementById('{cell_id}'); return [e.textContent, e.className]; }})()")


def test_a_lost_link_shows_the_last_values_as_stale_and_the_recent_loss(fed):
    # the red alarm was up, yet "tracking" and "status ok" stayed green beside it, the boxes in full
    # colour on the frozen picture; and the loss was the session's total, yellow for minutes after
    # one outage on a link that was fine again
    loop, st, feed = fed
    feed.lost_before = 5_000  # an old outage: the session's loss is high, the last 5 s' is nil
    with _page(st.server.url) as page:
        _js(page, "document.getElementById('tracking-state').textContent === 'tracking'")
        assert _cell(page, "tracking-state")[1] == "ok" and _cell(page, "status") == ["ok", "ok"]
        _js(page, "document.getElementById('loss').textContent.startsWith('0.0 % (last 5 s)')")
        loss = _cell(page, "loss")
        assert "session" in loss[0] and loss[1] == "", loss
        feed.paused = True
        _js(page, "document.body.classList.contains('stale')")
        _js(page, "document.getElementById('tracking-state').textContent === 'unknown (link lost)'")
        for cell in ("tracking-state", "status", "score", "track-box", "frame", "latency", "position"):
            assert _cell(page, cell)[1] == "stale", (cell, _cell(page, cell))
        assert " s ago)" in _cell(page, "frame")[0] and _cell(page, "status")[0].startswith("ok (last, ")
        assert _cell(page, "age")[1] == "bad"
        # the loss is not known while nothing comes: "0.0 %" read all through a total outage
        _js(page, "document.getElementById('loss').textContent.startsWith('unknown (link lost) (last 5 s)')")
        assert _cell(page, "loss")[1] == "stale"
        # the vehicle is not heard either (nobody answers on its port): commands would not get through
        assert _cell(page, "cmd-link") == ["enabled, unsigned – vehicle not heard", "bad"]
        feed.paused = False
        _js(page, "!document.body.classList.contains('stale')")
        _js(page, "document.getElementById('tracking-state').textContent === 'tracking'")
        assert _cell(page, "status") == ["ok", "ok"]


def test_the_picture_is_the_frame_it_is_labelled_with(fed):
    # /api/preview.jpg?f=N served the newest preview: on a slow link every picture was a newer one
    # than the page labelled it (and the box drawn on it named): 31 of 31 behind 800 ms
    _, st, feed = fed
    with _page(st.server.url) as page:
        served = []

        def slow(route):
            time.sleep(0.35)  # the station's feed runs on: 3 newer previews by then
            route.continue_()

        page.on("response", lambda r: served.append(
            (r.url.split("f=")[1].split("&")[0], r.status, r.headers.get("x-frame-index")))
            if "/api/preview.jpg" in r.url else None)
        page.route("**/api/preview.jpg*", slow)
        _pump_until(page, lambda: len([s for s in served if s[1] == 200]) >= 4, 20, "four previews")
        page.unroute("**/api/preview.jpg*")
        ok = [s for s in served if s[1] == 200]
        assert all(f == x for f, _, x in ok), served
        shown = page.evaluate("document.getElementById('preview').dataset.frame")
        assert shown in {f for f, _, _ in ok} or int(shown) > int(ok[-1][0]), (shown, served)


def test_the_boxes_are_the_pictures_own_and_an_old_picture_is_said_to_be(fed):
    # previews come every few frames: the newest result's boxes were drawn over an older picture
    # (off the target by the motion in between); previews that stopped left a 3 s old picture under
    # live numbers with nothing to say so
    _, st, feed = fed
    feed.preview_every = 3
    with _page(st.server.url) as page:
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 3")
        pairs = []
        for _ in range(10):
            pairs.append(page.evaluate("(() => { const c = document.getElementById('preview');"
                                       " return [c.dataset.frame, c.dataset.overlayFrame, document.getElementById('frame').textContent]; })()"))
            page.wait_for_timeout(70)
        assert all(p[0] == p[1] for p in pairs), pairs
        assert any(p[2] != p[0] for p in pairs), pairs  # the panel has the newest result meanwhile
        assert _cell(page, "picture")[1] == ""
        feed.previews = False
        _js(page, "document.getElementById('picture').className === 'warn'")
        assert " s old" in _cell(page, "picture")[0]
        _js(page, "document.getElementById('picture').className === 'bad'", timeout_ms=8_000)
        feed.previews = True
        _js(page, "document.getElementById('picture').className === ''")


def test_an_unreachable_server_is_said_and_the_first_state_is_retried(fed):
    # a failed first /api/state left the page at "connecting…" for good (an uncaught error); with the
    # state stream gone the panel kept "last packet 0.22 s" in green
    _, st, feed = fed
    sync_playwright = _playwright()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS, timeout=20_000)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800}, bypass_csp=True)
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            tries = {"state": 0}

            def first_fails(route):
                tries["state"] += 1
                route.abort("connectionreset") if tries["state"] == 1 else route.continue_()

            page.route("**/api/state*", first_fails)
            page.route("**/api/events*", lambda route: route.abort("connectionreset"))
            page.goto(st.server.url, timeout=10_000)
            _js(page, "document.getElementById('mode').textContent === 'live'", timeout_ms=10_000)
            assert tries["state"] >= 2
            _js(page, "document.getElementById('age').textContent.includes('server unreachable')")
            assert _cell(page, "age")[1] == "bad"
            assert page.evaluate("document.body.classList.contains('stale')")
            assert "SERVER UNREACHABLE" in page.locator("#alarm").inner_text()
            page.unroute("**/api/events*")  # the stream reconnects by itself
            _js(page, "document.getElementById('age').className === 'ok'", timeout_ms=15_000)
            assert not page.evaluate("document.body.classList.contains('stale')")
            assert "SERVER UNREACHABLE" not in page.locator("#alarm").inner_text()
            assert errors == [], errors
        finally:
            browser.close()


def test_the_ack_line_is_the_commands_own(fed):
    # a fresh page showed the last session's "accepted" as if it were now; a new box showed the
    # previous one's "accepted" until the server had recorded the new POST
    loop, st, feed = fed
    from groundstation.link_model import CommandRecord

    async def old_command():
        st.model.on_command(CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "accepted",
                                          time.monotonic() - 90, time.monotonic() - 89.9))

    loop.call(old_command())
    with _page(st.server.url) as page:
        _js(page, "document.getElementById('ack').textContent.startsWith('track rectangle: accepted')")
        assert re.fullmatch(r"track rectangle: accepted – 9\d s ago", page.locator("#ack").inner_text())
        assert page.evaluate("document.getElementById('ack').className") == "ack old"
        held = []
        page.route("**/api/track/rectangle*", lambda route: held.append(route))  # on its way, slowly
        bb = page.locator("#preview").bounding_box()
        page.mouse.move(bb["x"] + 50, bb["y"] + 50)
        page.mouse.down()
        page.mouse.move(bb["x"] + 150, bb["y"] + 120, steps=4)
        page.mouse.up()
        _pump_until(page, lambda: held, 5, "the POST")
        ticks = page.evaluate("""() => new Promise((done) => { const seen = [];
            const t = setInterval(() => { seen.push(document.getElementById('ack').textContent);
                if (seen.length === 8) { clearInterval(t); done(seen); } }, 75); })""")
        assert all(t == "command: pending" for t in ticks), ticks  # ten state updates came meanwhile
        held[0].continue_()
        # the server has it now: its own record (pending), then its end (nobody answers: timeout)
        _js(page, "document.getElementById('ack').textContent === 'track rectangle: pending'")
        _js(page, "document.getElementById('ack').textContent.startsWith('track rectangle: timeout')", timeout_ms=10_000)


def _on_loop(loop, fn):
    """Run `fn` on the station's loop (the feed and the model live there)."""
    async def call():
        return fn()
    return loop.call(call())


def test_an_onboard_restart_drops_the_old_runs_boxes_and_says_so(fed):
    # after a restart the page said "tracking" in green over the new run's idle camera, and drew
    # the old run's boxes of frame N over the new run's picture N (a green box on empty grass) until
    # the new frame numbers passed the old
    loop, st, feed = fed
    with _page(st.server.url) as page:
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 30", timeout_ms=10_000)
        assert _cell(page, "tracking-state") == ["tracking", "ok"]
        restart_us = _on_loop(loop, lambda: (feed.restart(), feed.t0_us)[1])
        _js(page, "document.getElementById('tracking-state').textContent.startsWith('idle (onboard restarted')")
        assert _cell(page, "tracking-state")[1] == "bad"
        assert "restart" in page.evaluate("document.getElementById('alarm').dataset.kinds")
        assert "select again" in page.locator("#alarm").inner_text()
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 2")
        for _ in range(8):  # the picture's boxes are the new run's own (none: nothing tracked)
            shown = page.evaluate("""(() => { const f = Number(document.getElementById('preview').dataset.frame);
                const r = overlayOf.get(f); return [f, r ? r.t_us : null, r ? r.track : null, overlayOf.size]; })()""")
            assert shown[1] is not None and shown[1] >= restart_us and shown[2] is None, shown
            assert shown[3] < 30, shown  # the old run's are gone
            page.wait_for_timeout(70)
        # the new run tracks (selected again): said as usual
        _on_loop(loop, lambda: setattr(feed, "track", True))
        _js(page, "document.getElementById('tracking-state').textContent === 'tracking'")
        assert "restart" not in page.evaluate("document.getElementById('alarm').dataset.kinds")


def test_the_ack_line_keeps_the_engines_word_and_says_another_pages_box_replaced_ours(fed):
    loop, st, feed = fed
    from groundstation.link_model import CommandRecord

    with _page(st.server.url) as page:
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 2")
        # a box refused here names the command once ("track rectangle: track rectangle refused: …")
        bb = page.locator("#preview").bounding_box()
        sx = bb["width"] / 320
        page.mouse.move(bb["x"] + 100 * sx, bb["y"] + 100 * sx)
        page.mouse.down()
        page.mouse.move(bb["x"] + 103 * sx, bb["y"] + 108 * sx, steps=3)
        page.mouse.up()
        _js(page, "document.getElementById('ack').textContent.includes('too small')")
        assert page.locator("#ack").inner_text().startswith("track rectangle: refused: too small"), \
            page.locator("#ack").inner_text()
        # the camera said "accepted"; the engine then refused it in one frame's status (on screen
        # 1/15 s): that word stays on the ack line, in red
        def accepted_then_refused():
            now = time.monotonic()
            st.model.on_command(CommandRecord("track_rectangle", (0.0, 0.0, 0.1, 0.1), "accepted", now, now))
            feed.status_once = "target refused: ROI [300.0, -0.0, 40.0, 30.0] is not inside the 320x240 image"
        _on_loop(loop, accepted_then_refused)
        _js(page, "document.getElementById('ack').textContent.includes('then target refused: ROI [300.0')")
        page.wait_for_timeout(500)  # five frames later, "ok" each
        assert page.locator("#ack").inner_text().startswith("track rectangle: accepted, then target refused")
        assert page.evaluate("document.getElementById('ack').className") == "ack bad"
        # the box on its way is drawn dashed until its answer; another page's newer box replaced it:
        # this page showed that box's "accepted" as its own
        held = []
        page.route("**/api/track/rectangle*", lambda route: held.append(route))
        page.mouse.move(bb["x"] + 50, bb["y"] + 50)
        page.mouse.down()
        page.mouse.move(bb["x"] + 150, bb["y"] + 120, steps=4)
        page.mouse.up()
        _pump_until(page, lambda: held, 5, "the POST")
        assert page.evaluate("pendingBox !== null && drag === null")

        def another_page():
            now = time.monotonic()
            st.model.on_command(CommandRecord("track_rectangle", (0.5, 0.5, 0.6, 0.6), "accepted", now, now))
        _on_loop(loop, another_page)
        page.wait_for_timeout(200)
        held[0].fulfill(status=200, content_type="application/json",
                        body='{"command": "track_rectangle", "params": [], "result": "superseded", '
                             '"attempts": 1, "accepted": false}')
        _js(page, "document.getElementById('ack').textContent.includes('replaced by a newer selection')")
        assert page.evaluate("pendingBox") is None
        page.wait_for_timeout(400)  # state updates with the other page's "accepted" meanwhile
        assert page.locator("#ack").inner_text() == (
            "track rectangle: replaced by a newer selection (another page)")


def test_another_pages_command_is_said_to_be_another_pages(fed):
    # two pages on one station: after A's box was accepted, B's box (the vehicle's newest
    # command) showed on A as "track rectangle: accepted", as if it were A's own
    loop, st, feed = fed
    from groundstation.link_model import CommandRecord

    with _page(st.server.url) as page:
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 2")
        own = page.evaluate("PAGE_NAME")
        assert re.fullmatch(r"[0-9a-f]{16}", own), own

        def command(sender):
            now = time.monotonic()
            st.model.on_command(CommandRecord("track_rectangle", (0.1, 0.1, 0.2, 0.2), "accepted", now, now,
                                              page=sender))
        _on_loop(loop, lambda: command(own))
        _js(page, "document.getElementById('ack').textContent === 'track rectangle: accepted'")
        _on_loop(loop, lambda: command("0123456789abcdef"))
        _js(page, "document.getElementById('ack').textContent === 'track rectangle (another page): accepted'")
        _on_loop(loop, lambda: command(None))  # a page that does not say: shown as before
        _js(page, "document.getElementById('ack').textContent === 'track rectangle: accepted'")
        # a tab opened from this one (as "Duplicate tab" does, it starts with a copy of this tab's
        # sessionStorage) is another page: the two had one name
        with page.context.expect_page() as opened:
            page.evaluate("window.open(location.href)")
        second = opened.value
        second.wait_for_load_state()
        _js(second, "typeof PAGE_NAME === 'string'")
        assert re.fullmatch(r"[0-9a-f]{16}", second.evaluate("PAGE_NAME")) and second.evaluate("PAGE_NAME") != own
        second.close()
        # its name stays over a reload of the tab, and goes with each command it sends
        page.reload()
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 2")
        assert page.evaluate("PAGE_NAME") == own
        bodies = []
        page.route("**/api/stop*", lambda route: (bodies.append(route.request.post_data_json),
                                                  route.fulfill(status=200, content_type="application/json",
                                                                body='{"command": "stop_tracking", "params": [], '
                                                                     '"result": "accepted", "attempts": 1, '
                                                                     '"accepted": true}')))
        page.click("#stop")
        _pump_until(page, lambda: bodies, 5, "the stop POST")
        assert bodies[0] == {"page": own}


def test_the_pictures_age_counts_the_onboard_latency_and_the_header_keeps_to_one_line(fed):
    loop, st, feed = fed
    with _page(st.server.url, viewport={"width": 1024, "height": 800}) as page:
        _js(page, "Number(document.getElementById('preview').dataset.frame) >= 2")
        top = page.locator("#preview").bounding_box()["y"]
        # a 2.5 s capture -> send latency: the picture is that old at least
        _on_loop(loop, lambda: setattr(feed, "latency_ms", 2500.0))
        _js(page, "document.getElementById('picture').className === 'warn'")
        assert _cell(page, "latency") == ["2500 ms", "warn"]
        _on_loop(loop, lambda: setattr(feed, "latency_ms", 3500.0))
        _js(page, "document.getElementById('picture').className === 'bad'")
        assert _cell(page, "latency")[1] == "bad"
        _on_loop(loop, lambda: setattr(feed, "latency_ms", 20.0))
        # the frame budget's routine notes: a yellow note, not the red banner
        _on_loop(loop, lambda: setattr(feed, "status", "background skipped (budget); 1 frame dropped (late)"))
        _js(page, "document.getElementById('alarm').dataset.kinds.includes('budget')")
        # (the vehicle alarm is up beside it: nobody answers on the vehicle's port)
        assert page.evaluate("document.getElementById('alarm').dataset.kinds") == "vehicle,budget"
        assert page.evaluate("document.querySelector('#alarm .note').textContent").endswith(
            "background skipped (budget); 1 frame dropped (late)")
        assert page.evaluate("""(() => { showAlarms([{ kind: "budget", level: "info", text: "x" }]);
            return document.getElementById('alarm').className; })()""") == "alarm info"  # notes alone: yellow
        # stale telemetry: red, long enough to wrap the header, which stays one line; the values the
        # frame's status calls stale are marked so
        long = "; ".join(["stale attitude (7809 ms)", "stale height (7826 ms, baro)",
                          "stale position (7900 ms, gps)", "background skipped (budget)"] * 3)
        _on_loop(loop, lambda: (setattr(feed, "pose", (11.9, 0.2356)), setattr(feed, "status", long)))
        _js(page, "document.getElementById('alarm').dataset.kinds.startsWith('degraded')")
        assert page.evaluate("document.querySelector('#alarm span').className") == ""  # red
        assert page.evaluate("document.getElementById('alarm').title").startswith("DEGRADED frame ")
        assert page.locator("#preview").bounding_box()["y"] == top
        _js(page, "document.getElementById('alt').textContent.includes('stale')")
        assert _cell(page, "alt") == ["11.9 m (stale 7.8 s)", "stale"]
        assert _cell(page, "yaw") == ["13.5° (stale 7.8 s)", "stale"]
        # a drag begun beside the picture selects no text
        assert page.evaluate("getComputedStyle(document.querySelector('main')).userSelect") == "none"
