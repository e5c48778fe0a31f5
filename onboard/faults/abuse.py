"""Input abuse: random and mutated MAVLink packets and ground-link datagrams, bad ROIs, bad configs."""

from __future__ import annotations

import asyncio
import os
import random
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.core.types import FrameResult
from onboard.faults.report import FaultRow


# --------------------------------------------------------------------------------------------
# Input abuse


def _rss_kb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)


def _mutate(rnd: random.Random, buf: bytes) -> bytes:
    b = bytearray(buf)
    op = rnd.randrange(6)
    if op == 0 and b:  # flip bits
        for _ in range(rnd.randint(1, 4)):
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
    elif op == 1:  # truncate
        b = b[:rnd.randrange(len(b) + 1)]
    elif op == 2:  # random bytes
        b = bytearray(rnd.randbytes(rnd.randint(0, 300)))
    elif op == 3 and len(b) > 3:  # lie about the length
        b[1] = rnd.randrange(256)
    elif op == 4:  # splice two packets / duplicate a tail
        b = b + b[rnd.randrange(len(b) + 1):]
    else:  # insert garbage in the middle
        i = rnd.randrange(len(b) + 1)
        b[i:i] = rnd.randbytes(rnd.randint(1, 20))
    return bytes(b)


def _valid_mavlink(rnd: random.Random, n: int) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [
        mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0),
        mavlink.MAVLink_global_position_int_message(1, 410000000, -815000000, 312000, 12000, 0, 0, 0, 0),
        mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0,
                                             0.1, 0.1, 0.2, 0.2, 0, 0, 0),
        mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_TRACK_POINT, 0, 0.5, 0.5, 0.05, 0, 0, 0, 0),
        mavlink.MAVLink_command_int_message(1, 100, 0, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_system_time_message(1_760_000_000_000_000, 5000),
        mavlink.MAVLink_gps_raw_int_message(1, 3, 410000000, -815000000, 312000, 100, 100, 0, 0, 10),
        mavlink.MAVLink_timesync_message(0, 123456789),
        mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3),
    ]
    out = []
    for _ in range(n):
        out.append(bytes(rnd.choice(msgs).pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def fault_fuzz_mavlink(n: int = 100_000, seed: int = 1, *, trace: bool = True) -> FaultRow:
    """Random and mutated packets through the service's receive path: MavlinkLink.feed (decoder,
    autopilot detection) → CameraComponent.receive + event_from_message."""
    import tracemalloc

    from onboard.adapters.mavlink import MavlinkLink
    from onboard.camera_component import CameraComponent
    from onboard.config import MavlinkConfig

    rnd = random.Random(seed)
    comp = CameraComponent(system_id=1, width_px=160, height_px=120, start_us=0)
    telemetry_events = [0]
    acks: dict[int, int] = {}

    def on_message(msg: Any, recv_us: int) -> None:
        from onboard.adapters.mavlink_decode import event_from_message

        if event_from_message(msg, recv_us) is not None:
            telemetry_events[0] += 1
        for m in comp.receive(msg, recv_us).messages:
            if m.get_type() == "COMMAND_ACK":
                acks[m.result] = acks.get(m.result, 0) + 1

    async def build() -> Any:
        return MavlinkLink(MavlinkConfig(connection="udpin:127.0.0.1:1", request_streams=False), on_message=on_message)

    link = asyncio.run(build())
    valid = _valid_mavlink(rnd, 500)
    t_start = time.perf_counter()
    chunk = 10_000
    rss0 = mem0 = None
    if trace:
        tracemalloc.start()
    worst_ms = 0.0
    for k in range(n):
        buf = _mutate(rnd, rnd.choice(valid)) if rnd.random() < 0.9 else rnd.choice(valid)
        t = time.perf_counter()
        link.feed(buf, 1_760_000_000_000_000 + k)
        worst_ms = max(worst_ms, (time.perf_counter() - t) * 1000)
        if k == chunk:  # after warm-up (codec caches, pymavlink's class tables)
            rss0, mem0 = _rss_kb(), tracemalloc.get_traced_memory()[0] if trace else 0
    mem1 = tracemalloc.get_traced_memory()[0] if trace else 0
    if trace:
        tracemalloc.stop()
    rss1 = _rss_kb()
    elapsed = time.perf_counter() - t_start
    st = link.decoder.stats
    growth_kb = (mem1 - (mem0 or 0)) / 1024
    ok = growth_kb < 512 and rss1 - (rss0 or rss1) < 4096 and worst_ms < 500
    return FaultRow("abuse", f"MAVLink fuzz: {n} random/mutated packets",
                    f"no crash, no hang (worst packet {worst_ms:.1f} ms, {n / elapsed:.0f} packets/s); "
                    f"{st.packets} decoded, {st.bad_crc} bad CRC, {st.bad_data} bad data counted; "
                    f"{sum(acks.values())} command acks; heap +{growth_kb:.0f} kB, RSS +{rss1 - (rss0 or rss1)} kB after warm-up",
                    "the damaged packets (counted)", ok,
                    {"packets": n, "decoded": st.packets, "bad_crc": st.bad_crc, "bad_data": st.bad_data,
                     "heap_growth_kb": growth_kb, "rss_growth_kb": rss1 - (rss0 or rss1), "worst_ms": worst_ms,
                     "acks": acks, "telemetry_events": telemetry_events[0]})


def fault_fuzz_wire(n: int = 100_000, seed: int = 2, *, trace: bool = True) -> FaultRow:
    import tracemalloc

    from onboard.wire import PreviewMessage, WireDecoder, WireEncoder, result_message

    rnd = random.Random(seed)
    enc = WireEncoder()
    from onboard.core.types import Box

    valid: list[bytes] = []
    for k in range(200):
        r = FrameResult(k, 1_760_000_000_000_000 + k, None, Box(1, 2, 3, 4), 0.5, None, (Box(5, 6, 7, 8),), 3.0, "ok")
        valid.append(enc.result(result_message(r)))
    valid += enc.preview(PreviewMessage(7, 1_760_000_000_000_000, bytes(3000)))  # fragments
    dec = WireDecoder()
    if trace:
        tracemalloc.start()
    mem0 = None
    rss0 = _rss_kb()
    t0 = time.perf_counter()
    worst_ms = 0.0
    for k in range(n):
        buf = _mutate(rnd, rnd.choice(valid)) if rnd.random() < 0.9 else rnd.choice(valid)
        t = time.perf_counter()
        dec.feed(buf)
        worst_ms = max(worst_ms, (time.perf_counter() - t) * 1000)
        if k == 10_000:
            mem0 = tracemalloc.get_traced_memory()[0] if trace else 0
            rss0 = _rss_kb()
    mem1 = tracemalloc.get_traced_memory()[0] if trace else 0
    if trace:
        tracemalloc.stop()
    rss_growth = _rss_kb() - rss0
    elapsed = time.perf_counter() - t0
    growth_kb = (mem1 - (mem0 or 0)) / 1024
    st = dec.stats
    ok = growth_kb < 512 and rss_growth < 4096 and worst_ms < 500
    return FaultRow("abuse", f"ground-link fuzz: {n} random/mutated datagrams",
                    f"no crash, no hang (worst {worst_ms:.1f} ms, {n / elapsed:.0f}/s); {st.bad} rejected and "
                    f"counted, {st.duplicates} duplicates; heap +{growth_kb:.0f} kB after warm-up",
                    "the damaged datagrams (counted)", ok,
                    {"datagrams": n, "bad": st.bad, "heap_growth_kb": growth_kb, "rss_growth_kb": rss_growth,
                     "worst_ms": worst_ms})


def fault_bad_rois() -> FaultRow:
    """Bad regions through the camera component as COMMAND_LONG: each answered DENIED, no command
    reaches the engine; a good one is ACCEPTED."""
    from onboard.camera_component import CameraComponent

    comp = CameraComponent(system_id=1, width_px=160, height_px=120, start_us=0)
    nan = float("nan")
    R, P = mavlink.MAV_CMD_CAMERA_TRACK_RECTANGLE, mavlink.MAV_CMD_CAMERA_TRACK_POINT
    cases = {
        "zero size": (R, (0.5, 0.5, 0.5, 0.5)), "negative": (R, (-0.2, 0.1, 0.1, 0.2)),
        "inverted": (R, (0.4, 0.4, 0.3, 0.3)), "NaN": (R, (nan, 0.1, 0.2, 0.2)),
        "infinite": (R, (0.1, 0.1, float("inf"), 0.2)), "outside": (R, (1.2, 1.2, 1.4, 1.4)),
        "absurdly large": (R, (0.0, 0.0, 1.0, 1.0)), "huge numbers": (R, (1e30, 1e30, 2e30, 2e30)),
        "point NaN": (P, (nan, 0.5, 0.01)), "point outside": (P, (1.5, 0.5, 0.01)),
        "point negative radius": (P, (0.5, 0.5, -1.0)), "point radius huge": (P, (0.5, 0.5, 10.0)),
    }
    results = {}
    commands = 0
    for name, (cmd, p) in cases.items():
        p7 = list(p) + [0.0] * (7 - len(p))
        msg = mavlink.MAVLink_command_long_message(1, 100, cmd, 0, *p7)
        msg.pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=190))  # as it arrives: with a header
        out = comp.receive(msg, 1_000_000)
        results[name] = out.messages[0].result if out.messages else None
        commands += len(out.commands)
    good = comp.receive(mavlink.MAVLink_command_long_message(1, 100, R, 0, 0.4, 0.4, 0.5, 0.5, 0, 0, 0), 1_000_000)
    denied = sum(v == mavlink.MAV_RESULT_DENIED for v in results.values())
    ok = denied == len(cases) and commands == 0 and good.messages[0].result == mavlink.MAV_RESULT_ACCEPTED
    return FaultRow("abuse", f"bad ROIs ({', '.join(cases)})",
                    f"{denied}/{len(cases)} answered COMMAND_ACK DENIED (invalid parameter), none reached the "
                    f"engine; a good ROI ACCEPTED", "nothing", ok, {"results": results, "commands": commands})


BAD_CONFIGS = {
    "[mavlink] baud = \"fast\"": ({"mavlink": {"baud": "fast"}}, "baud"),
    "unknown key": ({"camera": {"widht": 640}}, "widht"),
    "unknown section": ({"camrea": {}}, "camrea"),
    "bad connection": ({"mavlink": {"connection": "bluetooth:x"}}, "connection"),
    "port out of range": ({"mavlink": {"connection": "udpin:0.0.0.0:70000"}}, "connection"),
    "short signing key": ({"mavlink": {"signing_key": "abcd"}}, "signing_key"),
    "NaN fps": ({"camera": {"fps": float("nan")}}, "fps"),
    "negative width": ({"camera": {"width": -1}}, "width"),
    "headroom > 1": ({"budget": {"headroom": 3.0}}, "headroom"),
    "section not a table": ({"log": 5}, "log"),
    "bool as int": ({"downlink": {"port": True}}, "port"),
    "core key typo": ({"sync": {"stale_attitude": 5}}, "stale_attitude"),
    "pymavlink URL for MAVSDK": ({"mavlink": {"source": "mavsdk", "mavsdk_url": "udpin:0.0.0.0:14540"}},
                                 "mavsdk_url"),
}


def fault_bad_configs(tmp: Path | None = None) -> FaultRow:
    from onboard.config import config_from_dict, load_config
    from onboard.errors import UserError

    named = 0
    bad: list[str] = []
    for what, (doc, key) in BAD_CONFIGS.items():
        try:
            config_from_dict(doc, name="onboard.toml")
            bad.append(f"{what}: accepted")
        except UserError as exc:
            if key in str(exc):
                named += 1
            else:
                bad.append(f"{what}: {exc}")
        except Exception as exc:  # noqa: BLE001 - a traceback instead of a message is the bug
            bad.append(f"{what}: {type(exc).__name__}: {exc}")
    if tmp is not None:  # not TOML at all, and a file that is not there
        (tmp / "broken.toml").write_text("[mavlink\nbaud = 1")
        for p in (tmp / "broken.toml", tmp / "missing.toml"):
            try:
                load_config(p)
                bad.append(f"{p.name}: accepted")
            except UserError:
                named += 1
    total = len(BAD_CONFIGS) + (2 if tmp is not None else 0)
    return FaultRow("abuse", f"malformed configs ({len(BAD_CONFIGS)} kinds + broken TOML + missing file)",
                    f"{named}/{total} refused at load with a message naming the key"
                    + (f"; NOT: {'; '.join(bad)[:150]}" if bad else ""),
                    "nothing (the service does not start)", not bad, {"named": named, "total": total, "bad": bad})
