"""The soak (``--long``): an hour of flight through the Engine and the MCAP logger, faster than real
time, watching memory and per-frame compute time."""

from __future__ import annotations

import dataclasses
import statistics
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from onboard.core.types import Frame
from onboard.faults.abuse import _rss_kb
from onboard.faults.flight import CAMERA, HoverFlight, Packet
from onboard.faults.report import FaultRow


# --------------------------------------------------------------------------------------------
# Soak (--long): an hour of flight through engine + logger, faster than real time


def fault_soak(tmp: Path, flight_s: float = 3600.0, fps: float = 5.0) -> FaultRow:
    """`flight_s` of flight at `fps` (160x120) with 50 Hz telemetry through the live decode path, the
    Engine and the MCAP logger (rotating every 64 MB); RSS and compute time per tenth of the flight."""
    from onboard.adapters.mavlink_decode import MavlinkStreamDecoder, event_from_message
    from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log
    from onboard.core.engine import Engine

    cam = dataclasses.replace(CAMERA, fps=fps)
    f = HoverFlight(camera=cam, speed_m_s=0.5)
    engine = Engine(cam)
    dec = MavlinkStreamDecoder(mavlink)
    log = McapLogger(tmp / "soak.mcap", camera=cam, rotate_bytes=64 * 2**20, min_free_bytes=0)
    n = int(flight_s * fps)
    tenth = max(1, n // 10)
    rss, p50, p99, ms = [], [], [], []
    wall0 = time.perf_counter()
    step_s = 60.0  # telemetry generated a minute at a time (bounded memory)
    pk: list[Packet] = []
    pk_end = -1.0
    i = 0
    for k in range(n):
        t_s = k / fps
        if t_s >= pk_end:
            pk = f.packets(t_s + step_s, start_s=t_s)
            pk_end, i = t_s + step_s, 0
            pk = [p for p in pk if p.recv_us >= f.t0_us + int(t_s * 1e6) - 30_000]
        t_us = f.t0_us + int(t_s * 1e6)
        t0 = time.perf_counter()
        while i < len(pk) and pk[i].recv_us <= t_us + 20_000:
            log.log_mavlink(pk[i].data, pk[i].recv_us)
            for msg, r_us in dec.feed(pk[i].data, pk[i].recv_us):
                ev = event_from_message(msg, r_us)
                if ev is not None:
                    engine.feed(ev)
            i += 1
        img, jpeg = frame_for_engine_and_log(f.image(t_s))
        fr = Frame(k, t_us, img)
        log.log_frame(fr, jpeg)
        res = engine.process_frame(fr)
        log.log_result(res)
        ms.append((time.perf_counter() - t0) * 1000)
        if (k + 1) % tenth == 0:
            rss.append(_rss_kb() / 1024)
            q = statistics.quantiles(ms, n=100)
            p50.append(q[49])
            p99.append(q[98])
            ms.clear()
    log.close()
    wall = time.perf_counter() - wall0
    st = log.state
    growth = rss[-1] - rss[1] if len(rss) > 2 else 0.0
    ok = growth < 50 and p50[-1] < 2 * p50[0] and st.dropped == 0
    return FaultRow("data", f"soak: {flight_s / 3600:g} h of flight at {fps:g} fps in {wall / 60:.1f} min",
                    f"RSS {rss[0]:.0f} → {rss[-1]:.0f} MB (growth after the first tenth {growth:+.1f} MB); "
                    f"per-frame p50 {p50[0]:.1f} → {p50[-1]:.1f} ms, p99 {p99[0]:.1f} → {p99[-1]:.1f} ms; "
                    f"{len(st.files)} log files, {st.bytes_written / 2**20:.0f} MB",
                    f"nothing ({st.dropped} log drops)", ok,
                    {"rss_mb": rss, "p50_ms": p50, "p99_ms": p99, "wall_s": wall, "files": len(st.files)})
