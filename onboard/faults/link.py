"""The autopilot's end of the telemetry link (UDP, TCP, a pty serial pair) for the live rig, and the
faults of losing it: an outage, then a reconnect, against the real service in real time."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path
from typing import Any, Callable

from onboard.faults.live_rig import degraded_by_data, frame_accounting, run_live
from onboard.faults.report import FaultRow


# --------------------------------------------------------------------------------------------
# The autopilot's end of the link (the service connects to it)


def _free_port(kind: int = 2) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class UdpAutopilotLink:
    """The autopilot's end of a UDP link (the service listens: udpin)."""

    def __init__(self) -> None:
        import socket

        self.port = _free_port()
        self.connection = f"udpin:127.0.0.1:{self.port}"
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.on_bytes: Callable[[bytes], None] = lambda b: None

    async def start(self) -> None:
        asyncio.get_running_loop().add_reader(self.sock.fileno(), self._read)

    def _read(self) -> None:
        try:
            self.on_bytes(self.sock.recv(65536))
        except OSError:
            pass

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    async def lose(self) -> None:  # a radio out of range: nothing gets through
        pass

    async def restore(self) -> None:
        pass

    async def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.sock.fileno())
        self.sock.close()


class MavsdkUdpAutopilotLink(UdpAutopilotLink):
    """The autopilot's end of a UDP link that MAVSDK listens on (`[mavlink] source = "mavsdk"`,
    `mavsdk_url`): the telemetry goes to MAVSDK's port, and the service's own MAVLink link (its
    heartbeats and the ground's commands) listens on another one, which nothing sends to here."""

    def __init__(self) -> None:
        super().__init__()
        self.mavsdk_url = f"udpin://127.0.0.1:{self.port}"
        self.connection = f"udpin:127.0.0.1:{_free_port()}"


class TcpAutopilotLink:
    """The autopilot (or a router) as a TCP server; losing the link closes the connection and
    refuses new ones until it is restored."""

    def __init__(self) -> None:
        self.port = _free_port(1)
        self.connection = f"tcp:127.0.0.1:{self.port}"
        self.server: asyncio.AbstractServer | None = None
        self.writers: list[asyncio.StreamWriter] = []
        self.accepted = 0
        self.on_bytes: Callable[[bytes], None] = lambda b: None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        self.writers.append(writer)
        try:
            while data := await reader.read(4096):
                self.on_bytes(data)
        except OSError:
            pass

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", self.port)

    def send(self, data: bytes) -> None:
        for w in self.writers:
            if not w.is_closing():
                w.write(data)

    async def lose(self) -> None:
        assert self.server is not None
        self.server.close()
        for w in self.writers:
            w.close()
        self.writers.clear()
        await self.server.wait_closed()

    async def restore(self) -> None:
        await self.start()

    async def close(self) -> None:
        await self.lose()


class PtyAutopilotLink:
    """A serial port on a pty pair behind a stable symlink (as udev makes /dev/serial0): losing
    the link closes the master (the device vanishes: reads fail) and removes the symlink;
    restoring opens a new pty and points the symlink at it."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "ttyAP0"
        self.connection = f"serial:{self.path}"
        self.master: int | None = None
        self.on_bytes: Callable[[bytes], None] = lambda b: None
        self.opened = 0

    async def start(self) -> None:
        import tty

        master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(master, False)
        tmp = self.path.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(name)
        os.replace(tmp, self.path)
        self.master = master
        self.opened += 1
        asyncio.get_running_loop().add_reader(master, self._read)

    def _read(self) -> None:
        try:
            self.on_bytes(os.read(self.master, 65536))  # type: ignore[arg-type]
        except OSError:
            pass

    def send(self, data: bytes) -> None:
        if self.master is not None:
            try:
                os.write(self.master, data)
            except (BlockingIOError, OSError):
                pass

    async def lose(self) -> None:
        if self.master is not None:
            asyncio.get_running_loop().remove_reader(self.master)
            os.close(self.master)
            self.master = None
        self.path.unlink(missing_ok=True)

    async def restore(self) -> None:
        await self.start()

    async def close(self) -> None:
        await self.lose()


# --------------------------------------------------------------------------------------------
# Link-loss faults (live)


def _outage_name(kind: str, outage_s: float) -> str:
    """A link-loss row's name, run or not."""
    return f"{kind} link loss {outage_s:g} s and reconnect"


def _live_outage_row(kind: str, tmp: Path, link: Any, outage_s: float, *, start_s: float = 2.0,
                     mav: dict | None = None) -> FaultRow:
    a = start_s
    run = run_live(tmp, link, seconds=a + outage_s + 3.0, outage=(a, a + outage_s), mav=mav)
    res = run.results
    i0, i1 = run.extra.get("lost_at_frame", 0), run.extra.get("restored_at_frame", len(res))
    during = res[i0 + 3:i1]  # attitude is stale 100 ms after the last packet
    flagged = sum(degraded_by_data(r.status) for r in during)
    # the outage is judged seen by the capture time its frames span, not by their count: on a
    # loaded machine the newest-frame slot replaces most frames (counted), and 8 frames can span it
    span_s = (during[-1].t_us - during[0].t_us) / 1e6 if len(during) >= 2 else 0.0
    seen = len(during) >= 3 and span_s >= outage_s / 2
    after = res[i1:]
    first_ok = next((k for k, r in enumerate(after) if not degraded_by_data(r.status)), None)
    rec_s = None if first_ok is None else (after[first_ok].t_us - after[0].t_us) / 1e6 if after else None
    stats = run.service.link.stats
    tail_ok = not any(degraded_by_data(r.status) for r in after[-10:]) and len(after) > 10
    frames_missing, frames_counted = frame_accounting(res)
    # a stream link must reconnect (at least two connections); MAVSDK keeps its own connection,
    # so its row reports the service's retries of it and is judged, like UDP, by the frames
    via_mavsdk = mav is not None and mav.get("source") == "mavsdk"
    link_ok = True if via_mavsdk else stats.connects >= (1 if kind == "UDP" else 2)
    connects = (f"{run.service.mavsdk_failures} MAVSDK retries" if via_mavsdk
                else f"{stats.connects} connects")
    ok = (seen and flagged == len(during) and tail_ok and link_ok and rec_s is not None and rec_s <= 2.0
          and frames_missing == frames_counted)
    sample = next((r.status for r in during), "")
    return FaultRow("telemetry", _outage_name(kind, outage_s),
                    f"{run.summary.frames} frames processed; {flagged}/{len(during)} during the outage "
                    f"({span_s:.1f} s of it) flagged ({sample[:60]!r}); {connects}; ok again {rec_s if rec_s is None else f'{rec_s:.1f}'} s "
                    f"after the link returned",
                    f"telemetry of the outage; {frames_missing} frames skipped by the slot, "
                    f"{frames_counted} counted in results", ok,
                    {"frames": run.summary.frames, "flagged_during": flagged, "during": len(during),
                     "during_span_s": span_s,
                     "connects": stats.connects, "recovery_s": rec_s, "dropped_frames": run.summary.dropped_frames,
                     "mavsdk_failures": run.service.mavsdk_failures})


def fault_tcp_link_loss(tmp: Path, outage_s: float = 2.0) -> FaultRow:
    return _live_outage_row("TCP", tmp, TcpAutopilotLink(), outage_s)


def fault_serial_vanish(tmp: Path, outage_s: float = 2.0) -> FaultRow:
    return _live_outage_row("serial (pty) device vanishing:", tmp, PtyAutopilotLink(tmp), outage_s)


def fault_udp_link_loss(tmp: Path, outage_s: float = 2.0) -> FaultRow:
    return _live_outage_row("UDP", tmp, UdpAutopilotLink(), outage_s)


def fault_mavsdk_link_loss(tmp: Path, outage_s: float = 2.0) -> FaultRow:
    """UDP silence with the telemetry through MAVSDK. The outage starts 4 s in, not 2: MAVSDK
    first has to discover the autopilot (1-2 s on a loaded machine)."""
    from onboard.adapters.mavlink import mavsdk_telemetry_problem

    problem = mavsdk_telemetry_problem()
    if problem is not None:
        return FaultRow("telemetry", _outage_name("MAVSDK (UDP)", outage_s),
                        f"not run: {problem[:120]}, so `source = \"mavsdk\"` cannot run here either",
                        "?", False)
    link = MavsdkUdpAutopilotLink()
    return _live_outage_row("MAVSDK (UDP)", tmp, link, outage_s, start_s=4.0,
                            mav={"source": "mavsdk", "mavsdk_url": link.mavsdk_url})
