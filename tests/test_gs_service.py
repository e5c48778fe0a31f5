"""The ground station against the REAL on-board service (onboard.service.run_service) on 127.0.0.1.

A short ``onboard.sim`` hover flight is played in real time into the service: its MAVLink telemetry
(the sim's tlog packets, as an autopilot would send them) over UDP to the service's MAVLink port, its
frames into the service's frame slot, stamped at "capture" like the camera reader does.  The ground
station listens to the service's downlink and commands it over signed MAVLink; the operator drags the
target's rectangle in chromium on the service's preview, while a newer preview arrives.  Asserted:
the signed command is acked and shown, the page kept the picture being drawn on and named it in the
command, the live box appears, and the service's tracked box overlaps the simulator's ground truth
from the first frame after the command on.  The drag lands by image coordinates (the canvas is
sized from the camera's CAMERA_INFORMATION).
"""

from __future__ import annotations

import asyncio
import json
import socket
import statistics
import threading
import time
from pathlib import Path


from groundstation.cli import open_live_station
from gs_loopback import StationThread, free_udp_port, iou, load_gt_boxes
from test_gs_browser import ARTIFACTS, BROWSER_ARGS, CHROMIUM, _playwright

KEY = bytes(range(7, 39))


class SimPlayer:
    """Plays a sim recording in real time: telemetry packets to a UDP port, frames into the slot."""

    def __init__(self, folder: Path, mav_port: int) -> None:
        from onboard.adapters.recording import iter_frames, load_recording
        from onboard.adapters.tlog import iter_tlog_packets

        rec = load_recording(folder)
        self.frames = [f for f in iter_frames(rec)]
        self.packets = list(iter_tlog_packets(folder / "telemetry.tlog"))
        self.mav = ("127.0.0.1", mav_port)
        self.slot = None
        self.paused = threading.Event()
        self.holding = threading.Event()
        self.next_frame = 0
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread = None

    # FrameSource protocol (onboard.adapters.camera)
    def __call__(self, slot):
        self.slot = slot
        return self

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        from onboard.adapters.mavlink import companion_now_us
        from onboard.core.types import Frame

        items = [(t, 0, p) for t, p in self.packets] + [(f.t_us, 1, f) for f in self.frames]
        items.sort(key=lambda x: (x[0], x[1]))
        t0 = self.frames[0].t_us - 1_000_000  # one second of telemetry before the first frame
        items = [it for it in items if it[0] >= t0]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        start = time.monotonic()
        try:
            for t, kind, item in items:
                if self._stop.is_set():
                    return
                while True:
                    if self.paused.is_set() and kind == 1:
                        self.holding.set()
                        pause_start = time.monotonic()
                        while self.paused.is_set() and not self._stop.is_set():
                            time.sleep(0.01)
                        start += time.monotonic() - pause_start  # the flight resumes where it was
                        self.holding.clear()
                    if kind == 1 and self.slot.waiting:
                        # the service has not taken the last frame yet (a loaded machine: the
                        # browser shares its cores): the flight waits for it, as for the operator's
                        # pause, so no frame is replaced unseen and the test does not hang on this
                        # machine's speed
                        wait_start = time.monotonic()
                        while self.slot.waiting and not self._stop.is_set():
                            time.sleep(0.002)
                        start += time.monotonic() - wait_start
                    delay = start + (t - t0) / 1e6 - time.monotonic()
                    if delay <= 0:
                        break
                    time.sleep(min(delay, 0.01))
                if kind == 0:
                    sock.sendto(item, self.mav)
                else:
                    self.slot.put(Frame(item.index, companion_now_us(), item.image))
                    self.next_frame = item.index + 1
        finally:
            sock.close()
            self.done.set()


def test_real_service_drag_select_in_the_browser(tmp_path, compiled_kernels):
    sync_playwright = _playwright()
    from onboard.config import config_from_dict
    from onboard.service import run_service
    from onboard.sim import SimConfig, generate

    folder = tmp_path / "sim"
    generate(folder, SimConfig(scenario="hover", seconds=6.0, seed=3))
    gt = load_gt_boxes(folder, 0)
    svc_port, dl_port = free_udp_port(), free_udp_port()
    player = SimPlayer(folder, svc_port)
    cfg = config_from_dict({
        "mavlink": {"connection": f"udpin:127.0.0.1:{svc_port}", "signing_key": KEY.hex(),
                    "request_streams": False},
        "camera": {"width": 752, "height": 480, "fps": 15.0, "focal_length_mm": 3.5,
                   "sensor_width_mm": 4.512, "sensor_height_mm": 2.88},
        "downlink": {"enabled": True, "port": dl_port},
        # the whole pipeline on every frame, however loaded the machine (the browser shares its
        # cores): what is checked here is the operator's selection, the budget policy has its own tests
        "budget": {"period_ms": 1000.0},
        "log": {"mcap": False, "state_dir": str(tmp_path / "state"),
                "results_jsonl": str(tmp_path / "results.jsonl")},
    }, base_dir=str(tmp_path))
    loop = StationThread()
    stop = asyncio.Event()
    services = []
    st = None
    try:
        async def up():
            svc = asyncio.get_running_loop().create_task(
                run_service(cfg, stop=stop, frame_source=player, started=services.append))
            station = await open_live_station(listen=("127.0.0.1", dl_port), http=("127.0.0.1", 0),
                                              vehicle=f"udpout:127.0.0.1:{svc_port}", key=KEY)
            return svc, station

        svc_task, st = loop.call(up())
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS, timeout=20_000)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800}, bypass_csp=True)
                page.goto(st.server.url, timeout=10_000)
                # the camera answered CAMERA_INFORMATION: the canvas has the camera's size
                page.wait_for_function("document.getElementById('preview').width === 752", timeout=10_000)
                page.wait_for_function("Number(document.getElementById('frame').textContent) >= 15",
                                       timeout=15_000)
                player.paused.set()  # the operator's frozen moment (see the loopback test)
                assert player.holding.wait(5)
                held = player.next_frame
                # the operator draws on the preview the page shows; the page names that frame in
                # the command and the engine starts the target there.  First the page catches up
                # with the service (a loaded machine is still working through the frames before
                # `held`), so the test knows which picture is on screen
                component = services[0].component
                deadline = time.monotonic() + 10
                while True:
                    on_screen = page.evaluate("document.getElementById('preview').dataset.frame")
                    if (component.last_result_frame == held - 1 and on_screen is not None
                            and int(on_screen) == component.last_preview_frame):
                        break
                    assert time.monotonic() < deadline, (on_screen, component.last_preview_frame, held)
                    time.sleep(0.05)
                shown = int(on_screen)
                x, y, w, h = gt[shown]
                box = page.locator("#preview").bounding_box()
                sx, sy = box["width"] / 752, box["height"] / 480
                x0, y0 = box["x"] + (x + 0.5) * sx, box["y"] + (y + 0.5) * sy
                page.mouse.move(x0, y0)
                page.mouse.down()
                page.mouse.move(x0 + w * sx / 2, y0 + h * sy / 2, steps=3)
                # the flight goes on during the drag: a newer preview reaches the station, and the
                # page keeps the picture the operator is drawing on
                player.paused.clear()
                deadline = time.monotonic() + 5
                while json.loads(page.evaluate("() => fetch('/api/state').then(r => r.text())"))[
                        "preview"]["frame"] <= shown:
                    assert time.monotonic() < deadline, "no newer preview during the drag"
                    time.sleep(0.02)
                time.sleep(0.2)  # time for the page to have loaded it, were it to show it
                assert int(page.evaluate("document.getElementById('preview').dataset.frame")) == shown
                page.mouse.move(x0 + w * sx, y0 + h * sy, steps=3)
                released = player.next_frame  # the last frame put may still wait in the slot
                page.mouse.up()
                page.wait_for_function(
                    "document.getElementById('ack').textContent.includes('accepted')", timeout=2_000)
                # the held preview is shown once the drag is over
                page.wait_for_function(f"Number(document.getElementById('preview').dataset.frame) > {shown}",
                                       timeout=2_000)
                page.wait_for_function("document.getElementById('track-box').textContent !== ''",
                                       timeout=2_000)
                page.wait_for_function("document.getElementById('tracking-state').textContent === 'tracking'",
                                       timeout=2_000)
                assert player.done.wait(15)
                time.sleep(0.5)
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "gs_browser_real_service.png"))
                state = json.loads(page.evaluate("() => fetch('/api/state').then(r => r.text())"))
            finally:
                browser.close()
    finally:
        player.stop()

        async def down():
            stop.set()
            if st is not None:
                await st.close()
            if services:
                return await asyncio.wait_for(svc_task, 15)

        try:
            summary = loop.call(down())
        finally:
            loop.stop()
    lines = [json.loads(s) for s in (tmp_path / "results.jsonl").read_text().splitlines()]
    # from the first frame the engine saw after the command: started on `shown`, carried through
    # the frames of the drag
    m = next(r["frame"] for r in lines if r["track"] is not None)
    assert shown < released - 1 <= m <= released + 5, (shown, released, m)
    tracked = [r for r in lines if r["frame"] >= m]
    ious = [iou(r["track"], gt[r["frame"]]) for r in tracked if r["track"] and r["frame"] in gt]
    link = services[0].link
    print(f"gs real service: {len(lines)} frames processed, {len(tracked)} after the selection, IoU median "
          f"{statistics.median(ious):.2f} min {min(ious):.2f}; link {state['link']}; "
          f"signed commands accepted {services[0].component.stats.commands_accepted}; service {summary}")
    assert link.mav.signing.goodsig_count >= 1 and link.stats.refused_unsigned == 0
    assert services[0].component.stats.selections_stamped == 1  # the page named its preview
    assert len(ious) == len(tracked) > 30  # a track on every frame since
    assert statistics.median(ious) > 0.5
    assert state["camera_tracking"]["mode"] == "rectangle"
