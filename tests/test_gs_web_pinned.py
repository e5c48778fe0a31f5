"""Pinned behaviour of the ground station's live backend that the mutation round found untested
(groundstation/web.py).  In-process: the backend's handler is called directly, a list is the link."""

from __future__ import annotations

import asyncio
import json

from pymavlink.dialects.v20 import common as mavlink

from groundstation.commands import CommandSender
from groundstation.link_model import LinkModel
from groundstation.web import LiveBackend, Request

CAMERA = (1, mavlink.MAV_COMP_ID_CAMERA)


def _post(path: str, body: dict) -> Request:
    return Request("POST", path, {}, {"content-type": "application/json"}, json.dumps(body).encode())


def _ack(command: int, result: int, instance: int):
    codec = mavlink.MAVLink(None, srcSystem=CAMERA[0], srcComponent=CAMERA[1])
    msg = mavlink.MAVLink_command_ack_message(command, result, 0, instance, 0, 0)
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(codec)))


def test_a_superseded_box_does_not_overwrite_the_newer_boxs_line():
    # the operator drew box A, then box B before A was ACKed: A's request ends "superseded", and
    # the ack line must go on showing B (pending, then its own answer), not A's "superseded"
    now = [10.0]
    model = LinkModel()
    sender = CommandSender(target_system=1, ack_timeout_s=5.0, retries=0)
    packets: list[bytes] = []
    backend = LiveBackend(model, sender=sender, transmit=packets.append, clock=lambda: now[0])
    rect = mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE

    async def main():
        a = asyncio.ensure_future(backend.handle(_post("/api/track/rectangle",
                                                       {"x1": 0.1, "y1": 0.1, "x2": 0.2, "y2": 0.2})))
        await asyncio.sleep(0)
        now[0] = 10.5
        b = asyncio.ensure_future(backend.handle(_post("/api/track/rectangle",
                                                       {"x1": 0.5, "y1": 0.5, "x2": 0.6, "y2": 0.6})))
        ra = json.loads((await a).body)
        assert ra["result"] == "superseded"
        await asyncio.sleep(0)
        line = model.snapshot(10.6)["command"]
        assert line["result"] == "pending" and line["params"] == [0.5, 0.5, 0.6, 0.6], line
        sender.on_message(_ack(rect, mavlink.MAV_RESULT_ACCEPTED, instance=2))  # B's own answer
        rb = json.loads((await b).body)
        assert rb["result"] == "accepted"
        line = model.snapshot(10.7)["command"]
        assert line["result"] == "accepted" and line["params"] == [0.5, 0.5, 0.6, 0.6], line

    asyncio.run(main())


def test_a_dotfile_in_the_static_folder_is_not_served(tmp_path):
    from groundstation.web import WebServer

    (tmp_path / "index.html").write_text("<p>page</p>")
    (tmp_path / ".secret.js").write_text("token = 'x'")
    server = WebServer(LiveBackend(LinkModel()), static_dir=tmp_path)
    get = lambda path: server._static(Request("GET", path, {}, {}))  # noqa: E731
    assert get("/").status == 200
    assert get("/static/.secret.js").status == 404
