"""Interoperability with MAVSDK (mavsdk 4.x, the native libcmavsdk binding), on 127.0.0.1 only.

1. **Same sequence, same replies.**  One pymavlink ground station sends the same MAVLink-2 *signed*
   command sequence (``mavsdk_peer.SEQUENCE``) to MAVSDK's own ``CameraServer`` and to our live service
   (``run_service``, signing on), and records each COMMAND_ACK and the messages that followed.  Where
   both implement a command the replies must be the same:

   ==============================================  ======================================================
   discovery                                        HEARTBEAT from (1, 100), MAV_TYPE_CAMERA, AUTOPILOT_INVALID
   REQUEST_MESSAGE(CAMERA_INFORMATION)              ACCEPTED, then CAMERA_INFORMATION with
                                                    CAMERA_CAP_FLAGS_HAS_TRACKING_POINT|_RECTANGLE, 160x120
   SET_MESSAGE_INTERVAL(TRACKING_IMAGE_STATUS, …)   ACCEPTED, then the status streams (and -1 stops it)
   CAMERA_TRACK_RECTANGLE (valid box)               ACCEPTED; status mode RECTANGLE, that box
   CAMERA_TRACK_POINT                               ACCEPTED
   CAMERA_STOP_TRACKING                             ACCEPTED; status IDLE, mode NONE
   every COMMAND_ACK                                addressed to the sender (255, 190)
   ==============================================  ======================================================

   Where they differ, by design (asserted too, so a change on either side is noticed):

   * REQUEST_MESSAGE(CAMERA_TRACKING_IMAGE_STATUS): MAVSDK DENIED ("unknown request message"); ours
     ACCEPTED and sends the status now (a ground station without SET_MESSAGE_INTERVAL can poll).
   * CAMERA_TRACK_RECTANGLE with an inverted box (0.9, 0.9, 0.1, 0.1): MAVSDK has no notion of an
     invalid ROI and hands it to the application (our peer application accepts, as MAVSDK examples do);
     ours DENIED (MAV_RESULT_DENIED = "supported, but a parameter is invalid").
   * a command neither implements (MAV_CMD_NAV_TAKEOFF addressed to the camera): MAVSDK sends no
     COMMAND_ACK at all; ours UNSUPPORTED, as the command protocol asks.
   * status after CAMERA_TRACK_POINT: MAVSDK's C API has no point-status setter (only rectangle and
     off), so its status keeps the previous mode; ours reports mode POINT.
   * COMMAND_ACK.progress: MAVSDK 255 ("unknown"), ours 0 (only meaningful with IN_PROGRESS).
   * idle status coordinates: MAVSDK 0.0, ours NaN (the message definition: "NAN if unknown").
   * MAVSDK also sends PING; ours does not.
   * MAVSDK ignores signatures (no signing in this binding): it takes the signed packets as plain ones.

2. **MAVSDK as the client.**  A MAVSDK ground station connected to our service (signing off: MAVSDK
   4.x cannot sign) discovers it as a camera component (system 1, component 100), its Camera plugin
   fetches CAMERA_INFORMATION by itself, and ``mavlink_direct`` drives tracking: TRACK_RECTANGLE
   ACCEPTED, the streamed status switches to mode RECTANGLE, STOP_TRACKING ACCEPTED.  With signing on,
   the same MAVSDK client still discovers the camera (heartbeats need no signature) but its unsigned
   command is refused without an answer and counted (test 1).
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import threading
import time

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

try:  # mavsdk >= 4 (native binding); 2.x/3.x (gRPC, mavsdk_server) lack mavsdk.plugins -> skip, saying so
    import mavsdk  # noqa: F401
    from mavsdk.plugins.camera_server.camera_server import CameraServer  # noqa: F401
    MAVSDK_PROBLEM = None
except (ImportError, OSError, AttributeError) as exc:
    MAVSDK_PROBLEM = f"mavsdk 4.x native binding (libcmavsdk) unavailable: {type(exc).__name__}: {exc}"

from mavsdk_peer import RECT, Gcs, MavsdkCamera, MavsdkGcs, Transcript, free_udp_port  # noqa: E402

from onboard.config import config_from_dict  # noqa: E402
from onboard.service import run_service  # noqa: E402

pytestmark = pytest.mark.skipif(MAVSDK_PROBLEM is not None, reason=MAVSDK_PROBLEM or "")

KEY = hashlib.sha256(b"teletrack-mavsdk-interop").digest()
W_PX, H_PX = 160, 120
ACCEPTED, DENIED, UNSUPPORTED = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED,
                                  mavlink.MAV_RESULT_UNSUPPORTED)
TRACKING_FLAGS = mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT | mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_RECTANGLE
MODE_NONE, MODE_POINT, MODE_RECT = (mavlink.CAMERA_TRACKING_MODE_NONE, mavlink.CAMERA_TRACKING_MODE_POINT,
                                    mavlink.CAMERA_TRACKING_MODE_RECTANGLE)
IDLE, ACTIVE, ERROR = (mavlink.CAMERA_TRACKING_STATUS_FLAGS_IDLE, mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE,
                       mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR)
BOTH = ("request CAMERA_INFORMATION", "stream tracking status 10 Hz", "track rectangle", "track point",
        "stop tracking", "stop the status stream")


def _video(path, n: int = 30) -> None:
    """A textured ground with a bright 13x9 px box drifting 0..4 px right per loop (RECT covers it)."""
    rng = np.random.default_rng(0)
    ground = cv2.GaussianBlur(rng.integers(0, 255, (H_PX, W_PX, 3), dtype=np.uint8), (5, 5), 0)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (W_PX, H_PX))
    for k in range(n):
        img = ground.copy()
        cv2.rectangle(img, (40 + k // 7, 50), (52 + k // 7, 58), (255, 255, 255), -1)
        out.write(img)
    out.release()


def _config(tmp_path, port: int, *, key: bytes | None):
    _video(tmp_path / "video.avi")
    mav = {"connection": f"udpin:127.0.0.1:{port}", "request_streams": False}
    if key is not None:
        mav["signing_key"] = key.hex()
    return config_from_dict({
        "mavlink": mav,
        "camera": {"source": str(tmp_path / "video.avi"), "width": W_PX, "height": H_PX, "fps": 15.0,
                   "loop": True},
        "log": {"state_dir": str(tmp_path / "state"), "mcap": False},
    }, base_dir=str(tmp_path))


class ServiceThread:
    """Our live service on its own event loop in a thread, so the blocking GCS/MAVSDK code can drive it."""

    def __init__(self, config) -> None:
        self.config = config
        self.service = None
        self.summary = None
        self.error: BaseException | None = None
        self._started = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="service", daemon=True)

    def _run(self) -> None:
        async def main():
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            self.summary = await run_service(self.config, stop=self._stop, started=self._on_started)

        try:
            asyncio.run(main())
        except BaseException as exc:  # re-raised in the test's thread by __exit__
            self.error = exc
        finally:
            self._started.set()

    def _on_started(self, service) -> None:
        self.service = service
        self._started.set()

    def __enter__(self) -> "ServiceThread":
        self._thread.start()
        assert self._started.wait(30), "service did not start"
        if self.error:
            raise self.error
        return self

    def __exit__(self, *exc) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)
        assert not self._thread.is_alive(), "service did not stop within 30 s"
        if self.error and exc[0] is None:
            raise self.error


def _show(name: str, t: Transcript) -> None:
    print(f"--- {name}: heartbeat {t.heartbeat} information {t.camera_information}")
    for r in t.replies:
        print(f"  {r.step:40s} ack={r.ack_result} progress={r.ack_progress} to={r.ack_target} "
              f"statuses={r.status_count}/{r.status_after_ack} last={r.last_status} {sorted(r.messages)}")


def test_same_signed_sequence_gets_same_replies_as_mavsdk_camera_server(tmp_path):
    t0 = time.monotonic()
    ref_port, svc_port = free_udp_port(), free_udp_port()
    with MavsdkCamera(ref_port, width_px=W_PX, height_px=H_PX) as ref_cam, \
            ServiceThread(_config(tmp_path, svc_port, key=KEY)) as svc:
        gcs = Gcs(ref_port, key=KEY)
        try:
            ref = gcs.run_sequence(ack_wait_s=1.5)
        finally:
            gcs.close()
        gcs = Gcs(svc_port, key=KEY)
        try:
            ours = gcs.run_sequence(ack_wait_s=1.5)
        finally:
            gcs.close()
        # MAVSDK as a client of the *signed* service: it discovers the camera, but cannot sign
        with MavsdkGcs(svc_port) as client:
            seen = client.wait_for_camera(10.0)
            refused_before = svc.service.link.stats.refused_unsigned
            unsigned_ack = client.send_command(mavlink.MAV_CMD_CAMERA_STOP_TRACKING)
            refused_unsigned = svc.service.link.stats.refused_unsigned - refused_before
        link = svc.service.link
        goodsig, bad = link.mav.signing.goodsig_count, link.stats.refused_bad_signature + link.stats.refused_replay
    _show("mavsdk CameraServer", ref)
    _show("teletrack service", ours)
    print(f"mavsdk client on the signed service: {seen}, unsigned ack {unsigned_ack}, refused {refused_unsigned}; "
          f"good signatures {goodsig}; whole test {time.monotonic() - t0:.1f} s")

    camera_heartbeat = (1, 100, mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID)
    assert ref.heartbeat == camera_heartbeat and ours.heartbeat == camera_heartbeat
    for t in (ref, ours):
        assert t.camera_information is not None
        assert t.camera_information["flags"] & TRACKING_FLAGS == TRACKING_FLAGS
        assert t.camera_information["resolution_px"] == (W_PX, H_PX)
    assert [r.step for r in ref.replies] == [r.step for r in ours.replies]

    # --- the same, where both implement it
    for step in BOTH:
        a, b = ref.reply(step), ours.reply(step)
        assert a.ack_result == b.ack_result == ACCEPTED, f"{step}: mavsdk {a.ack_result}, ours {b.ack_result}"
        assert a.ack_target == b.ack_target == (255, 190), step
    for t in (ref, ours):
        assert "CAMERA_INFORMATION" in t.reply("request CAMERA_INFORMATION").messages
        assert t.reply("stream tracking status 10 Hz").status_after_ack >= 1  # the stream started
        rect = t.reply("track rectangle").last_status
        assert rect is not None and rect.tracking_mode == MODE_RECT
        if rect.tracking_status == ACTIVE:
            # ours reports the tracked box once the engine has a result: the target drifts at most 5 px
            assert np.allclose(rect.rect, RECT, atol=6 / W_PX), rect.rect
        else:  # ours only: ERROR = target lost, coordinates unknown
            assert rect.tracking_status == ERROR and all(math.isnan(v) for v in rect.rect), rect
        stop = t.reply("stop tracking").last_status
        assert stop is not None and (stop.tracking_status, stop.tracking_mode) == (IDLE, MODE_NONE)
        assert t.reply("stop the status stream").status_after_ack == 0  # -1 stopped it
    assert ref.reply("track rectangle").last_status.tracking_status == ACTIVE
    assert ours.reply("track rectangle").last_status.tracking_status in (ACTIVE, ERROR)  # ERROR: target lost
    assert [c[0] for c in ref_cam.commands] == ["rectangle", "point", "off", "rectangle"]
    assert np.allclose(ref_cam.commands[0][1], RECT, atol=1e-6)  # MAVSDK decoded the same box

    # --- where they differ, by design (see the module docstring)
    a, b = ref.reply("request CAMERA_TRACKING_IMAGE_STATUS"), ours.reply("request CAMERA_TRACKING_IMAGE_STATUS")
    assert (a.ack_result, b.ack_result) == (DENIED, ACCEPTED), "REQUEST_MESSAGE(tracking status): mavsdk " \
        "does not serve it, ours sends the status now"
    a, b = ref.reply("track inverted rectangle"), ours.reply("track inverted rectangle")
    assert (a.ack_result, b.ack_result) == (ACCEPTED, DENIED), "invalid ROI: mavsdk leaves it to the " \
        "application (ours accepts everything), ours refuses it as an invalid parameter"
    a, b = ref.reply("unsupported command (NAV_TAKEOFF)"), ours.reply("unsupported command (NAV_TAKEOFF)")
    assert (a.ack_result, b.ack_result) == (None, UNSUPPORTED), "unknown command: mavsdk stays silent"
    assert ref.reply("track point").last_status.tracking_mode == MODE_RECT  # no point-status setter in C API
    assert ours.reply("track point").last_status.tracking_mode == MODE_POINT
    assert ref.reply("track rectangle").ack_progress == 255 and ours.reply("track rectangle").ack_progress == 0
    assert ref.reply("stop tracking").last_status.rect == (0.0, 0.0, 0.0, 0.0)
    assert all(math.isnan(v) for v in ours.reply("stop tracking").last_status.rect)

    # --- signing: every command of the sequence was signed and checked; MAVSDK cannot sign
    assert goodsig >= len(ours.replies) and bad == 0
    assert seen is not None and seen["system_id"] == 1 and 100 in seen["component_ids"]
    assert unsigned_ack is None and refused_unsigned >= 1


def test_mavsdk_client_discovers_and_drives_the_service_as_a_camera(tmp_path):
    t0 = time.monotonic()
    svc_port = free_udp_port()
    with ServiceThread(_config(tmp_path, svc_port, key=None)) as svc, MavsdkGcs(svc_port) as client:
        seen = client.wait_for_camera(10.0)
        assert seen is not None, "MAVSDK did not see a camera component"
        cams = client.camera_list(5.0)  # MAVSDK's Camera plugin requests CAMERA_INFORMATION itself
        interval_ack = client.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                           mavlink.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS, 100_000)
        rect_ack = client.send_command(mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT)
        end = time.monotonic() + 5.0
        while time.monotonic() < end and not any(
                s["tracking_mode"] == MODE_RECT for s in client.status_snapshot()):
            time.sleep(0.05)
        stop_ack = client.send_command(mavlink.MAV_CMD_CAMERA_STOP_TRACKING)
        statuses = client.status_snapshot()
        accepted = svc.service.component.stats.commands_accepted
    views = [(c.component_id, c.vendor_name, c.model_name, c.horizontal_resolution_px, c.vertical_resolution_px)
             for c in cams]
    print(f"mavsdk client: {seen}; cameras {views}; "
          f"acks interval {interval_ack} rectangle {rect_ack} stop {stop_ack}; {len(statuses)} statuses; "
          f"{time.monotonic() - t0:.1f} s")
    assert seen["system_id"] == 1 and 100 in seen["component_ids"] and not seen["has_autopilot"]
    assert len(cams) == 1 and cams[0].component_id == 100
    assert cams[0].vendor_name == "teletrack" and cams[0].horizontal_resolution_px == W_PX
    assert cams[0].vertical_resolution_px == H_PX
    assert (interval_ack, rect_ack, stop_ack) == (ACCEPTED, ACCEPTED, ACCEPTED)
    tracking = [s for s in statuses if s["tracking_mode"] == MODE_RECT]
    assert tracking and tracking[0]["tracking_status"] in (ACTIVE, ERROR)
    assert accepted >= 3
