"""Data faults: a truncated MCAP log, the disk filling mid-flight, SIGTERM/SIGKILL of a real
``onboard run`` subprocess."""

from __future__ import annotations

import dataclasses
import os
import random
import time
from pathlib import Path
from typing import Any

import cv2

from onboard.core.types import Frame
from onboard.faults.flight import CAMERA, HoverFlight
from onboard.faults.link import UdpAutopilotLink, _free_port
from onboard.faults.live_rig import LiveAutopilot, run_live
from onboard.faults.report import FaultRow


# --------------------------------------------------------------------------------------------
# Data


def _write_flight_log(path: Path, seconds: float = 3.0) -> int:
    from onboard.adapters.mcap_log import McapLogger, frame_for_engine_and_log

    f = HoverFlight()
    log = McapLogger(path, camera=CAMERA, chunk_size=16 * 1024, min_free_bytes=0)
    pk = f.packets(seconds, start_s=0.0)
    i = 0
    for k, t_s in enumerate(f.frame_times_s(seconds)):
        t_us = f.t0_us + int(t_s * 1e6)
        while i < len(pk) and pk[i].recv_us <= t_us:
            log.log_mavlink(pk[i].data, pk[i].recv_us)
            i += 1
        img, jpeg = frame_for_engine_and_log(f.image(t_s))
        log.log_frame(Frame(k, t_us, img), jpeg)
    log.close()
    return log.state.inputs


def fault_truncated_mcap(tmp: Path, cuts: int = 25, seed: int = 3) -> FaultRow:
    """Cut a flight log at random offsets: replay must give every input of every complete chunk."""
    from mcap.reader import make_reader

    from onboard.adapters.mcap_replay import read_flight_mcap

    full = tmp / "full.mcap"
    inputs = _write_flight_log(full)
    data = full.read_bytes()
    with open(full, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    # inputs per chunk: the sequence numbers in it (read from the intact file)
    from mcap.stream_reader import StreamReader
    from mcap.records import Chunk, Message

    from onboard.adapters.mcap_log import TOPIC_COMMAND, TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY

    input_ids = {cid for cid, ch in summary.channels.items()
                 if ch.topic in (TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY, TOPIC_COMMAND)}
    per_chunk: list[tuple[int, set[int]]] = []
    with open(full, "rb") as fh:
        recs = StreamReader(fh, emit_chunks=True).records
        chunk_recs = [r for r in recs if isinstance(r, Chunk)]
    import zstandard

    from mcap.stream_reader import breakup_chunk

    for c, ci in zip(chunk_recs, chunks):
        raw = zstandard.ZstdDecompressor().decompress(c.data, max_output_size=c.uncompressed_size) \
            if c.compression == "zstd" else c.data
        seqs = {m.sequence for m in breakup_chunk(dataclasses.replace(c, data=raw, compression=""))
                if isinstance(m, Message) and m.channel_id in input_ids}
        per_chunk.append((ci.chunk_start_offset + ci.chunk_length, seqs))
    rnd = random.Random(seed)
    bad = []
    recovered = []
    for _ in range(cuts):
        cut = rnd.randrange(len(data))
        p = tmp / "cut.mcap"
        p.write_bytes(data[:cut])
        try:
            fl = read_flight_mcap(p)
        except Exception as exc:  # noqa: BLE001
            bad.append(f"{cut}: {type(exc).__name__}")
            continue
        expected = len(set().union(*[s for end, s in per_chunk if end <= cut])) if per_chunk else 0
        recovered.append(fl.input_count / max(1, inputs))
        if fl.input_count < expected:
            bad.append(f"cut {cut}: {fl.input_count} < {expected}")
    ok = not bad and len(chunks) > 5
    return FaultRow("data", f"MCAP truncated at {cuts} random offsets",
                    f"replay read every input of every complete chunk at each cut ({len(chunks)} chunks, "
                    f"{inputs} inputs)" + (f"; NOT: {bad[:3]}" if bad else ""),
                    "the incomplete tail chunk only (≤ 16 kB / 1 s)", ok, {"bad": bad, "chunks": len(chunks)})


def fault_disk_full(tmp: Path) -> FaultRow:
    """Free space falls below the floor mid-flight (injected free-space function): logging stops with
    an alarm and the drops counted; tracking goes on."""
    from onboard.adapters.mcap_log import McapLogger
    from onboard.adapters.mcap_replay import read_flight_mcap

    free = [10**12]
    log = McapLogger(tmp / "full-disk.mcap", camera=CAMERA, min_free_bytes=100 * 2**20, free_bytes=lambda: free[0])

    def during(el: float, svc: Any) -> None:
        if el >= 1.5:
            free[0] = 50 * 2**20

    run = run_live(tmp, UdpAutopilotLink(), seconds=4.0, service_log=log, during=during)
    st = log.state
    fl = read_flight_mcap(tmp / "full-disk.mcap")
    after_alarm = len(run.results) - len(fl.results)
    ok = st.alarm and st.state.startswith("stopped: free disk") and st.dropped > 0 and after_alarm > 10 and fl.complete
    return FaultRow("data", "disk full (free space below the 100 MB floor mid-flight)",
                    f"log finished cleanly and stopped ({st.state!r}, alarm raised); tracking went on: "
                    f"{after_alarm} frames processed after it",
                    f"log records after the floor: {st.dropped} counted as dropped", ok,
                    {"dropped": st.dropped, "frames_after": after_alarm, "state": st.state})


# --------------------------------------------------------------------------------------------
# SIGTERM / SIGKILL of a real `onboard run` subprocess


def fault_kill(tmp: Path, sig: int, run_s: float = 4.0) -> FaultRow:
    """`python -m onboard.cli run --config F` with a file camera and a simulated autopilot over UDP,
    killed with `sig` mid-flight: the MCAP log must be readable (SIGTERM: complete)."""
    import signal
    import socket
    import subprocess
    import sys

    from onboard.adapters.mavlink import companion_now_us
    from onboard.adapters.mcap_replay import read_flight_mcap

    flight = HoverFlight()
    video = tmp / "video.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), CAMERA.fps, (CAMERA.width_px, CAMERA.height_px), False)
    for t_s in flight.frame_times_s(3.0):
        out.write(flight.image(t_s))
    out.release()
    port = _free_port()
    (tmp / "onboard.toml").write_text(
        f'[mavlink]\nconnection = "udpin:127.0.0.1:{port}"\nrequest_streams = false\n'
        f'[camera]\nsource = "{video}"\nwidth = 160\nheight = 120\nfx = 150.0\nfps = 15.0\nloop = true\n'
        f'[log]\ndir = "{tmp / "logs"}"\nstate_dir = "{tmp / "state"}"\n')
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, "-m", "onboard.cli", "run", "--config", str(tmp / "onboard.toml"),
                             "--log-level", "WARNING"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    live = LiveAutopilot(HoverFlight(t0_us=companion_now_us()), lambda b: sock.sendto(b, ("127.0.0.1", port)))
    t0 = time.monotonic()
    k = 0
    started = None
    first_size = None
    try:
        while time.monotonic() - t0 < 60:
            live.send(live.burst(k))
            k += 1
            time.sleep(0.02)
            logs = list((tmp / "logs").glob("*.mcap"))
            # the clock starts once frames are being logged (the file grows past its header; the
            # worker logs a frame just before processing it), not when the file appears: a first
            # run compiles the kernels before the first frame, and a signal then finds no results
            if logs and started is None:
                size = logs[0].stat().st_size
                first_size = size if first_size is None else first_size
                if size > first_size:
                    started = time.monotonic()
            if started is not None and time.monotonic() - started >= run_s:
                break
        proc.send_signal(sig)
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        sock.close()
    output = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    if proc.stdout:
        proc.stdout.close()
    logs = sorted((tmp / "logs").glob("*.mcap"))
    name = signal.Signals(sig).name
    if not logs:
        return FaultRow("data", f"{name} mid-flight", f"no log written (rc {rc}): {output[-120:]!r}", "everything", False)
    fl = read_flight_mcap(logs[0])
    frames = sum(1 for _ in fl.results)
    if sig == signal.SIGTERM:
        ok = rc == 0 and fl.complete and frames > 0 and fl.input_count > 0
        did = f"exit {rc}; log finished (footer written): {frames} results, {fl.input_count} inputs readable"
        lost = "nothing"
    else:
        ok = frames > 0 and fl.input_count > 0 and not fl.complete
        did = f"killed (rc {rc}); truncated log replays: {frames} results, {fl.input_count} inputs readable"
        lost = "the last unflushed chunk (≤ 1 s of data)"
    return FaultRow("data", f"{name} mid-flight (`onboard run` subprocess)", did, lost, ok,
                    {"rc": rc, "complete": fl.complete, "results": frames, "inputs": fl.input_count})
