"""Pinned behaviour of the ground station's command sender that the mutation round found untested
(groundstation/commands.py).  In-process: no sockets, a list as the link."""

from __future__ import annotations

import asyncio

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from groundstation.commands import CommandSender, with_shown_frame

CAMERA = (1, mavlink.MAV_COMP_ID_CAMERA)


def _decoded(msg, src):
    codec = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(codec)))


def _ack(command: int, result: int, src=CAMERA, instance: int = 0):
    return _decoded(mavlink.MAVLink_command_ack_message(command, result, 0, instance, 0, 0), src)


def _sent(packets: list[bytes]) -> list:
    parser = mavlink.MAVLink(None)
    return [parser.decode(bytearray(p)) for p in packets]


def _run(sender: CommandSender, answers, *, command=mavlink.MAV_CMD_CAMERA_STOP_TRACKING):
    """Send `command`; feed each message of `answers` to the sender after its first packet."""
    packets: list[bytes] = []

    async def main():
        task = asyncio.ensure_future(sender.send(command, (), packets.append))
        await asyncio.sleep(0)
        for msg in answers:
            sender.on_message(msg)
            await asyncio.sleep(0)
        return await task

    return asyncio.run(main()), packets


def test_an_ack_from_another_component_of_the_vehicle_does_not_answer_the_camera_command():
    # the autopilot (component 1) answering the same command id is not the camera's answer
    sender = CommandSender(target_system=1, ack_timeout_s=0.05, retries=0)
    ack, _ = _run(sender, [_ack(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_RESULT_UNSUPPORTED, src=(1, 1))])
    assert ack.result == "timeout"
    ack, _ = _run(sender, [_ack(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_RESULT_ACCEPTED)])
    assert ack.result == "accepted" and ack.accepted


def test_in_progress_is_not_the_final_answer():
    sender = CommandSender(target_system=1, ack_timeout_s=0.5, retries=0)
    ack, _ = _run(sender, [_ack(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_RESULT_IN_PROGRESS),
                           _ack(mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_RESULT_ACCEPTED)])
    assert (ack.result, ack.attempts) == ("accepted", 1)


def test_each_resend_counts_up_the_confirmation_field():
    sender = CommandSender(target_system=1, ack_timeout_s=0.02, retries=2)
    ack, packets = _run(sender, [])
    assert (ack.result, ack.attempts) == ("timeout", 3)
    assert [m.confirmation for m in _sent(packets)] == [0, 1, 2]


def test_the_shown_frame_is_stamped_only_while_float32_holds_frame_plus_one_exactly():
    params = (0.1, 0.2, 0.3, 0.4)
    top = 2**24 - 2
    stamped = with_shown_frame(params, top)
    assert len(stamped) == 7 and int(np.float32(stamped[6])) - 1 == top  # what the onboard reads
    for beyond in (2**24, 2**24 + 1):  # frame + 1 is no float32 integer: not stamped at all
        assert with_shown_frame(params, beyond) == params
    assert with_shown_frame(params, -1) == params and with_shown_frame(params, None) == params
