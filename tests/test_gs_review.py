"""Post-flight review: a real MCAP flight log (onboard.adapters.mcap_log over a short sim flight through
the Engine) opened by the ground station and scrubbed through its HTTP endpoints, and in the browser."""

from __future__ import annotations

import contextlib
import http.client
import json
import re
from dataclasses import replace

import cv2
import numpy as np
import pytest

from groundstation.cli import main
from groundstation.review import ReviewBackend, load_review, window_offset
from groundstation.web import WebServer
from gs_loopback import StationThread, load_gt_boxes, sim_events
from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log
from onboard.core.engine import Engine, EngineConfig, WorkPlan
from onboard.core.types import Box, Frame, SelectTarget, StopTracking

ROI_FRAME = 3
FIX_FRAME = 2  # the vehicle's position is logged from this frame on (none before: no fix yet)


def _fix(index: int) -> tuple[float, float]:
    return 47.3977419 + 1e-6 * index, 8.5455938 - 2e-6 * index


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gs_review")
    events, camera = sim_events(folder / "sim", scenario="hover", seconds=2.0, seed=2)
    gt = load_gt_boxes(folder / "sim", 0)
    path = folder / "flight.mcap"
    engine = Engine(camera)
    jpegs: dict[int, bytes] = {}
    results = []
    # the budget the service records: a miss is compute over 30 ms (the flight's frames take
    # 5 + frame ms, so frames 26.. miss)
    with McapLogger(path, camera=camera,
                    config={"frame_budget": {"period_us": 40_000, "lookahead_us": 10_000}}) as log:
        for ev in events:
            if not isinstance(ev, Frame):
                log.log_telemetry(ev)
                engine.feed(ev)
                continue
            if ev.index == ROI_FRAME:
                cmd = SelectTarget(Box(*gt[ROI_FRAME]), frame_index=ROI_FRAME)
                log.log_command(cmd, ev.t_us)
                engine.feed(cmd)
            image, jpeg = frame_for_engine_and_log(ev.image)
            frame = Frame(ev.index, ev.t_us, image)
            plan = WorkPlan(segment=ev.index % 5 != 4)  # every fifth frame: background skipped (budget)
            log.log_frame(frame, jpeg, plan=plan)
            result = replace(engine.process_frame(frame, plan), ms=5.0 + ev.index)
            if ev.index >= FIX_FRAME:
                lat, lon = _fix(ev.index)
                log.log_result(result, lat_deg=lat, lon_deg=lon, alt_m=488.0)
            else:
                log.log_result(result)
            jpegs[ev.index] = jpeg
            results.append(result)
    return path, results, jpegs, camera


def test_load_review_reads_results_images_and_plans(flight_log):
    path, results, jpegs, camera = flight_log
    f = load_review(path)
    assert f.frames == [r.frame for r in results]
    assert f.image_size == (camera.width_px, camera.height_px)
    assert f.images == jpegs and f.complete
    s = f.series()
    assert s["score"][:ROI_FRAME] == [None] * ROI_FRAME
    assert all(isinstance(v, float) for v in s["score"][ROI_FRAME:])
    # named for what it counts: frames the budget took work from, not the service's budget misses
    assert "budget" not in s
    assert s["budget_skipped"] == [1 if r.frame % 5 == 4 else 0 for r in results]
    # and the service's own budget misses, from the period and lookahead the log records
    assert s["budget_miss"] == [int(5.0 + r.frame > 30.0) for r in results]
    from groundstation.review import _miss_over_us

    assert _miss_over_us({}) is None and _miss_over_us({"frame_budget": "x"}) is None  # older logs
    assert s["ms"] == [5.0 + r.frame for r in results]
    assert "containment" not in s  # the tracker's box in its own window: 1.0 on every frame
    c = [v for v in s["window_offset"] if v is not None]
    # (the selection frame itself has no search window yet)
    assert len(c) >= len(results) - ROI_FRAME - 1 and all(v >= 0.0 for v in c)
    assert np.median(c) < 0.5  # the corrected window is centred near the target ...
    assert len(set(c)) > len(c) // 2  # ... and the offset says how near, frame by frame


def test_window_offset_is_the_targets_offset_over_the_windows_room():
    assert window_offset([5, 5, 10, 10], [0, 0, 20, 20]) == 0.0  # centred
    assert window_offset([10, 5, 10, 10], [0, 0, 20, 20]) == 1.0  # at the window's right edge
    assert window_offset([5, 2.5, 10, 10], [0, 0, 20, 20]) == 0.5  # half way up
    assert window_offset([0, 0, 20, 20], [0, 0, 20, 20]) is None  # no room to move in
    assert window_offset(None, [0, 0, 1, 1]) is None


def test_review_has_the_vehicles_position_where_the_log_has_it(flight_log):
    # the review said "unknown" on every frame although the log has /vehicle/location
    path, results, _, _ = flight_log
    f = load_review(path)
    for r in f.results:
        want = _fix(r["frame"]) if r["frame"] >= FIX_FRAME else (None, None)
        assert (r["lat_deg"], r["lon_deg"]) == want, r["frame"]


def test_long_flights_keep_every_kth_image_and_truncated_logs_open(flight_log, tmp_path):
    path, results, jpegs, _ = flight_log
    biggest = max(len(j) for j in jpegs.values())
    f = load_review(path, max_image_bytes=biggest * 8)
    assert f.image_stride > 1 and len(f.images) <= 8
    assert all(k % f.image_stride == 0 for k in f.images)
    k, jpeg = f.image_at(results[-1].frame)
    assert k <= results[-1].frame and jpeg == jpegs[k]
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    g = load_review(cut)
    assert not g.complete and 0 < len(g.results) < len(results)
    assert g.results == load_review(path).results[: len(g.results)]


def test_a_damaged_chunk_costs_the_review_its_frames_only(flight_log, tmp_path):
    # the review read the images with a reader that stopped at the damage: every frame after it
    # had its result but no image; now it reads as the replay does, past the damaged chunk
    import io

    from mcap.reader import make_reader

    path, results, jpegs, _ = flight_log
    data = bytearray(path.read_bytes())
    chunks = sorted(make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes,
                    key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    for i in range(middle.chunk_start_offset + 100, middle.chunk_start_offset + 300):
        data[i] ^= 0xA5
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    f = load_review(damaged)
    assert not f.complete  # the page says the log is damaged
    # named as the replay names it (the console prints these lines)
    assert len(f.damage) == 1 and f.damage[0].startswith(
        f"damaged.mcap: chunk {chunks.index(middle) + 1} of {len(chunks)} at byte offset "
        f"{middle.chunk_start_offset} is damaged ("), f.damage
    assert 0 < len(f.results) < len(results) and 0 < len(f.images) < len(jpegs)
    after = [k for k in f.images if k > max(f.frames[: len(f.frames) // 2])]
    assert after and all(f.images[k] == jpegs[k] for k in f.images)
    assert max(f.images) == max(jpegs)  # the last frames' images, after the damage, are there


# The operator's commands of `command_log` (before the frame they are logged ahead of) and the
# engine's word on each; the engine holds 4 frames back, so a pick on frame 15 is gone by frame 24.
PICK = Box(300.0, 200.0, 40.0, 30.0)
COMMANDS = {5: SelectTarget(Box(740.0, 200.0, 40.0, 30.0), frame_index=4),  # off the right edge
            10: SelectTarget(PICK, frame_index=60),  # far ahead: another numbering
            12: SelectTarget(PICK, frame_index=13),  # waits one frame, then is applied
            20: StopTracking(),
            24: SelectTarget(PICK, frame_index=15)}  # older than the frames held: applied late


@pytest.fixture(scope="module")
def command_log(flight_log, tmp_path_factory):
    """The flight's frames again, with operator commands: refused, waiting, late, a stop, and one
    logged after the last frame (the flight ended before a frame took it)."""
    _, results, jpegs, camera = flight_log
    path = tmp_path_factory.mktemp("gs_review_commands") / "commands.mcap"
    engine = Engine(camera, EngineConfig(select_history_frames=4))
    logged = []
    with McapLogger(path, camera=camera) as log:
        for r in results:
            if r.frame in COMMANDS:
                log.log_command(COMMANDS[r.frame], r.t_us)
                engine.feed(COMMANDS[r.frame])
            image = cv2.imdecode(np.frombuffer(jpegs[r.frame], np.uint8), cv2.IMREAD_COLOR)
            frame = Frame(r.frame, r.t_us, image)
            log.log_frame(frame, jpegs[r.frame])
            logged.append(engine.process_frame(frame, WorkPlan()))
            log.log_result(logged[-1])
        log.log_command(StopTracking(), results[-1].t_us + 1000)
    return path, logged


def test_review_meta_lists_the_commands_and_the_engines_word_on_them(command_log, flight_log):
    # the review showed no selection, stop or refusal: an edge refusal, in one frame's status, was
    # found only by scrubbing to that frame
    path, results = command_log
    meta = ReviewBackend(load_review(path)).meta()
    pos = {r.frame: i for i, r in enumerate(results)}
    t_s = {r.frame: round((r.t_us - results[0].t_us) / 1e6, 3) for r in results}
    got = [(c["kind"], c["frame"], c["pos"], c["t_s"], c["box"], c["picked_frame"])
           for c in meta["commands"]]
    assert got == [
        ("select", 5, pos[5], t_s[5], [740.0, 200.0, 40.0, 30.0], 4),
        ("select", 10, pos[10], t_s[10], PICK.as_list(), 60),
        ("select", 12, pos[12], t_s[12], PICK.as_list(), 13),
        ("stop", 20, pos[20], t_s[20], None, None),
        ("select", 24, pos[24], t_s[24], PICK.as_list(), 15),
        # taken by no frame of the log: at its end
        ("stop", None, len(results) - 1, round(t_s[results[-1].frame] + 0.001, 3), None, None),
    ], got
    words = [(o["kind"], o["frame"], o["pos"], o["frames"]) for o in meta["outcomes"]]
    assert words == [("refused", 5, pos[5], 1), ("refused", 10, pos[10], 1), ("waiting", 12, pos[12], 1),
                     ("late", 24, pos[24], 1)], words
    texts = [o["text"] for o in meta["outcomes"]]
    assert texts[0] == ("target refused: ROI [740.0, 200.0, 40.0, 30.0] is not inside the 752x480 image "
                        "(picked on frame 4)")
    assert texts[1].startswith("target refused: picked on frame 60, 50 frames ahead")
    assert texts[2] == "target selection waiting for frame 13"
    assert texts[3] == "target picked on frame 15, no longer held: applied to frame 24"
    # each is the frame's own status clause, not a copy of it
    for o in meta["outcomes"]:
        assert o["text"] in results[o["pos"]].status.split("; ")
    # the first fixture's one selection, on the frame it was taken with, which the engine took silently
    meta = ReviewBackend(load_review(flight_log[0])).meta()
    assert [(c["kind"], c["frame"]) for c in meta["commands"]] == [("select", ROI_FRAME)]
    assert meta["outcomes"] == []


@contextlib.contextmanager
def _serving(path):
    loop = StationThread()
    server = WebServer(ReviewBackend(load_review(path)), host="127.0.0.1", port=0)
    loop.call(server.start())
    try:
        yield server
    finally:
        loop.call(server.close())
        loop.stop()


@pytest.fixture
def review_server(flight_log):
    with _serving(flight_log[0]) as server:
        yield server


def _get(port, path):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        c.request("GET", path)
        r = c.getresponse()
        return r.status, r.read(), dict(r.getheaders())
    finally:
        c.close()


def test_review_endpoints_scrub_through_the_flight(review_server, flight_log):
    _, results, jpegs, camera = flight_log
    port = review_server.port
    status, body, _ = _get(port, "/api/state")
    assert status == 200 and json.loads(body)["mode"] == "review"
    meta = json.loads(_get(port, "/api/review/meta")[1])
    assert meta["frames"] == len(results) and meta["image_size"] == [752, 480]
    assert meta["series"]["frame"] == [r.frame for r in results]
    for r in results[::4] + results[-1:]:
        status, body, _ = _get(port, f"/api/review/frame?i={r.frame}")
        assert status == 200
        got = json.loads(body)
        assert got["result"]["frame"] == r.frame
        assert got["result"]["track"] == (None if r.track is None else r.track.as_list())
        assert got["result"]["status"] == r.status
        assert got["preview"]["frame"] == r.frame
        assert got["plan"]["segment"] == (r.frame % 5 != 4)
        assert got["result"]["lat_deg"] == (_fix(r.frame)[0] if r.frame >= FIX_FRAME else None)
        status, jpeg, headers = _get(port, f"/api/review/preview.jpg?i={r.frame}")
        assert status == 200 and jpeg == jpegs[r.frame] and headers["Content-Type"] == "image/jpeg"
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[:2] == (camera.height_px, camera.width_px)
    # beyond the end: the last frame; before the start or malformed: refused
    assert json.loads(_get(port, "/api/review/frame?i=100000")[1])["result"]["frame"] == results[-1].frame
    assert _get(port, "/api/review/frame?i=-1")[0] == 404
    assert _get(port, "/api/review/frame?i=abc")[0] == 400
    assert _get(port, "/api/track/rectangle")[0] == 404


def test_cli_review_rejects_a_file_that_is_not_a_flight_log(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_bytes(b"not an mcap at all")
    assert main(["review", str(bad), "--http", "127.0.0.1:0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("groundstation: error:") and "not an MCAP file" in err[0]


def test_cli_review_says_a_log_cut_before_its_first_result_is_cut(flight_log, tmp_path, capsys):
    path = flight_log[0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:4])
    assert main(["review", str(cut), "--http", "127.0.0.1:0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cut short before its first /results" in err[0], err


@contextlib.contextmanager
def _review_page(server, before_load=lambda page: None):
    """A chromium page on the review server, opened at the log's first frame."""
    from test_gs_browser import BROWSER_ARGS, CHROMIUM, _playwright

    with _playwright()() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS, timeout=20_000)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800}, bypass_csp=True)
            before_load(page)
            page.goto(f"http://127.0.0.1:{server.port}/", timeout=10_000)
            page.wait_for_function("document.body.dataset.reviewFrame === '0'", timeout=5_000)
            yield page
        finally:
            browser.close()


def _network(page, *, offline=False, latency_ms=0):
    """Chromium's own network emulation (DevTools), for this page from now on."""
    cdp = getattr(page, "_test_cdp", None)
    if cdp is None:
        cdp = page._test_cdp = page.context.new_cdp_session(page)
        cdp.send("Network.enable")
    cdp.send("Network.emulateNetworkConditions", {
        "offline": offline, "latency": latency_ms, "downloadThroughput": -1, "uploadThroughput": -1})


def test_review_page_in_the_browser(review_server, flight_log):
    from test_gs_browser import ARTIFACTS

    _, results, _, camera = flight_log
    with _review_page(review_server) as page:
        assert page.locator("#timeline").get_attribute("max") == str(len(results) - 1)
        assert page.locator("#position").inner_text() == "unknown"  # frame 0: no fix logged yet
        last = results[-1]
        page.locator("#timeline").fill(str(len(results) - 1))  # scrub to the end
        page.wait_for_function(f"document.body.dataset.reviewFrame === '{last.frame}'", timeout=5_000)
        assert page.locator("#frame").inner_text() == str(last.frame)
        assert page.locator("#track-box").inner_text() == ", ".join(f"{v:.0f}" for v in last.track.as_list())
        assert page.locator("#plots").is_visible() and not page.locator("#stop").is_visible()
        # the log's frame rate over the last second, and the frames the budget skipped work on so
        # far, under that name (the page called them "budget misses", the service's name for
        # frames over the latency allowance: 73 here against the service's 12 on a demo flight)
        fps = float(page.locator("#fps").inner_text().split()[0])
        assert fps == pytest.approx(camera.fps, rel=0.1), fps
        skipped = sum(1 for r in results if r.frame % 5 == 4)  # the fixture's budget plans
        budget_row = page.locator("#budget").locator("xpath=..")
        assert budget_row.locator("th").inner_text() == "work skipped (budget)"
        assert page.locator("#budget").inner_text().startswith(f"{skipped} frames so far"), skipped
        misses = sum(1 for r in results if 5.0 + r.frame > 30.0)  # the service's count, as logged
        assert page.locator("#budget").inner_text().endswith(f"; {misses} budget misses"), misses
        # the vehicle's position from the log's /vehicle/location, as the live page has it
        lat, lon = _fix(last.frame)
        assert page.locator("#position").inner_text() == f"{lat:.6f}, {lon:.6f}"
        assert "containment" not in page.locator("#plots").inner_html()
        # the score plot has drawn a line (non-black pixels beyond the label)
        lit = page.evaluate("""() => { const c = document.getElementById('plot-score');
            const d = c.getContext('2d').getImageData(0, 20, c.width, c.height - 20).data;
            let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i + 2] > 100) n++; return n; }""")
        assert lit > 50
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "gs_browser_review.png"))
        # the operator's selection is a mark on the timeline: what, when and the box in its
        # tooltip, and a click goes to the frame that took it
        marks = page.locator("#marks .mark")
        assert marks.count() == 1
        pick = results[ROI_FRAME]
        t = (pick.t_us - results[0].t_us) / 1e6
        assert marks.get_attribute("title") == (
            f"target selection at t = {t:.2f} s, taken with frame {ROI_FRAME}: box "
            + ", ".join(f"{v:.0f}" for v in pick.track.as_list()) + f" px (drawn on frame {ROI_FRAME})")
        marks.click()
        page.wait_for_function(f"document.body.dataset.reviewFrame === '{ROI_FRAME}'", timeout=5_000)
        assert page.locator("#timeline").input_value() == str(ROI_FRAME)


def test_review_page_marks_the_engines_refusal_on_the_timeline(command_log):
    # an edge refusal is in its one frame's status only: a red mark under the timeline says it, and
    # a click on it shows that frame
    path, results = command_log
    with _serving(path) as server, _review_page(server) as page:
        assert page.locator("#marks .mark.cmd").count() == 6
        refusals = page.locator("#marks .mark.word.refused")
        assert refusals.count() == 2 and page.locator("#marks .mark.word").count() == 4
        first = refusals.first
        assert "target refused: ROI [740.0, 200.0, 40.0, 30.0] is not inside" in first.get_attribute("title")
        first.click()
        page.wait_for_function("document.body.dataset.reviewFrame === '5'", timeout=5_000)
        assert "target refused: ROI" in page.locator("#status").inner_text()
        # under the slider's thumb at its frame (both at 5 of the flight's frames, within 2 px)
        track = page.locator("#timeline").bounding_box()
        mark = first.bounding_box()
        want = track["x"] + 8 + 5 / (len(results) - 1) * (track["width"] - 16)
        assert abs(mark["x"] + mark["width"] / 2 - want) < 2, (mark, track)


def test_review_plays_at_the_flights_pace_over_a_slow_link(review_server, flight_log):
    # an analyst reviewing over a VPN: each frame's fetch takes longer than the gap between two
    # frames, so playback must skip frames to keep the flight's pace, not wait for each one (nor
    # drop every answer as stale, which froze the page on its first frame)
    _, results, _, camera = flight_log
    with _review_page(review_server) as page:
        _network(page, latency_ms=250)  # each way: a frame's fetch takes ~0.5 s, 7 frame gaps at 15 fps
        page.evaluate("""() => { window.shownFrames = [];
            new MutationObserver(() => window.shownFrames.push(document.body.dataset.reviewFrame))
                .observe(document.body, { attributes: true, attributeFilter: ['data-review-frame'] }); }""")
        page.locator("#play").click()
        page.wait_for_timeout(2_500)
        page.locator("#play").click()  # pause
        shown = [int(f) for f in page.evaluate("window.shownFrames")]
        # the link gone: a scrub says so on the page, and the next frame that arrives clears it
        _network(page, offline=True)
        page.locator("#timeline").fill("5")
        page.wait_for_function("document.getElementById('alarm').textContent === 'REVIEW SERVER UNREACHABLE'",
                               timeout=5_000)
        assert page.locator("#alarm").is_visible()
        _network(page)
        page.locator("#timeline").fill("6")
        page.wait_for_function("document.body.dataset.reviewFrame === '6'", timeout=5_000)
        # paused on 6 already, the wait above passes before frame 6's fetch clears the alarm
        page.locator("#alarm").wait_for(state="hidden", timeout=5_000)
    print("shown over the slow link:", shown)
    # 2.5 s of a 15 fps flight is ~37 frames (the flight has 30: it wraps) in ~5 fetches
    assert len(shown) >= 3, shown
    assert len(set(shown)) >= 3, shown
    played = sum((b - a) % len(results) for a, b in zip([0, *shown], shown))
    assert played >= 0.6 * 2.5 * camera.fps, (played, shown)


def test_review_keeps_the_newer_preview_when_an_older_one_lands_late(review_server, flight_log):
    # scrubbing over a slow link: frame 10's preview is still on its way when the analyst moves to
    # frame 12, whose preview lands first; 10's, landing after, must not replace it
    held = []

    def hold_frame_10(route):
        if re.search(r"[?&]i=10(&|$)", route.request.url) and not held:
            held.append(route)  # answered below, after frame 12's
        else:
            route.continue_()

    preview_frame = "document.getElementById('preview').dataset.frame"
    with _review_page(review_server, lambda page: page.route("**/api/review/preview.jpg*", hold_frame_10)) as page:
        page.wait_for_function(f"{preview_frame} === '0'", timeout=5_000)
        page.locator("#timeline").fill("10")
        page.wait_for_function("document.body.dataset.reviewFrame === '10'", timeout=5_000)
        page.wait_for_timeout(300)
        assert len(held) == 1  # frame 10's preview was asked for, and is held
        page.locator("#timeline").fill("12")
        page.wait_for_function(f"{preview_frame} === '12'", timeout=5_000)
        held[0].continue_()
        page.wait_for_timeout(500)
        shown = page.evaluate(preview_frame)
    assert shown == "12"


def test_review_names_a_folder_and_a_log_stopped_before_its_first_frame(flight_log, tmp_path):
    # a folder was "no such MCAP log"; the service's own log of a flight stopped before its first
    # frame was "is it a teletrack flight log?"
    from onboard.errors import UserError

    _, _, _, camera = flight_log
    with pytest.raises(UserError, match="is a folder, not an MCAP log"):
        load_review(tmp_path)
    early = tmp_path / "early.mcap"
    with McapLogger(early, camera=camera):
        pass
    with pytest.raises(UserError, match="stopped before its first result"):
        load_review(early)


def test_review_blames_the_damage_when_damaged_chunks_held_every_result(flight_log, tmp_path, capsys):
    # it said "the service stopped before its first result": the results were logged, in chunks
    # the reader had to skip; say so and name them, as the replay does
    import io

    from mcap.reader import make_reader

    path = flight_log[0]
    data = bytearray(path.read_bytes())
    chunks = sorted(make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes,
                    key=lambda c: c.chunk_start_offset)
    for c in chunks:  # one byte inside every chunk's records: every chunk's CRC fails
        data[c.chunk_start_offset + c.chunk_length - 8] ^= 0xFF
    damaged = tmp_path / "all_chunks.mcap"
    damaged.write_bytes(bytes(data))
    assert main(["review", str(damaged), "--http", "127.0.0.1:0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "damaged part of the log held every one" in err[0], err
    assert "stopped before its first result" not in err[0]
    assert f"chunk {len(chunks)} of {len(chunks)} at byte offset {chunks[-1].chunk_start_offset} " \
           f"is damaged" in err[0], err
