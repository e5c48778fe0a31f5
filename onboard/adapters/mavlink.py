"""The live MAVLink link: bytes on a serial port / UDP / TCP <-> pymavlink's codec, signing, streams.

Theory of operation
-------------------
:class:`MavlinkLink` owns one transport at a time and reconnects after a loss (`reconnect_s`).
Bytes go through the shared sans-I/O :class:`~onboard.adapters.mavlink_decode.MavlinkStreamDecoder`
(dialect ``common``), whose pymavlink ``MAVLink`` object also packs what we send, so sequence numbers
and the signing state are one.  No ``mavutil`` connection factory and no wall-clock polling: reads are
event-driven (asyncio for sockets, one blocking reader thread for a serial port).

**One time base.**  Every chunk of bytes is stamped ONCE, on receipt, with the companion clock
:func:`companion_now_us` = ``time.time_ns() // 1000`` (Unix microseconds, integer); every message it
completes carries that stamp as ``recv_us``.  A serial chunk is stamped in the reader thread right after
``read`` returns, before it is queued to the loop.  Camera frames use the same clock at grab.

**Signing** (MAVLink 2, https://mavlink.io/en/guide/message_signing.html).  With a 32-byte key, all we
send is signed, and a command (COMMAND_LONG, COMMAND_INT, SETUP_SIGNING, PARAM_SET)
is only accepted when correctly signed; telemetry may stay unsigned (an autopilot's serial port
usually is).  Refusals are counted by kind: unsigned, wrong key (signature mismatch) and replayed
(good signature, timestamp not newer than the last one of that stream, or a new stream more than one
minute behind our timestamp).  We check the signature *before* pymavlink updates the stream
timestamp, so a forged packet cannot push a stream's timestamp ahead (pymavlink's own order would let
it).  The signing timestamp and the per-stream timestamps are saved in the state directory
(``signing.json``) every 10 s and on exit, so they survive restarts and a packet recorded before a
restart is still a replay after it.  A state directory that cannot be written (read-only, missing,
full) is said once and tried again at the next save: the link and the service's stop go on (the
first failure used to end the saver for the rest of the flight, and the stop with a traceback).

**UDP peers.**  A ``udpin`` link sends to every address a valid MAVLink frame (CRC good, a known
message) came from in the last `UDP_PEER_TIMEOUT_US` (10 s); peers quiet for longer are pruned.
Garbage or a frame with a bad CRC makes no peer — any datagram used to, so whoever sent one byte
got the heartbeats and the status stream — and with signing on neither does a frame whose
signature fails (wrong key, replay).  An *unsigned* valid frame still makes a peer with signing
on: telemetry may be unsigned (an autopilot behind a router, whose stream requests go back the
same way), and a ground station that cannot sign (MAVSDK 4.x) must still discover the camera
from its heartbeats (``tests/test_mavsdk_interop.py``); its commands are refused all the same.

**IPv6.**  ``udpin``/``udpout``/``tcp`` take an IPv6 address as ``::1`` or ``[::1]`` (the brackets
are stripped by :meth:`MavlinkConfig.endpoint`), and a name that has only IPv6 addresses (one with
both is reached on IPv4, `lookup.NameLookup`).  The UDP socket is opened in the family of the looked-up address: a ``udpout`` socket bound
to 0.0.0.0 (AF_INET) could not send to an IPv6 peer, and asyncio hands such a failure to
``error_received``, not to the caller, so every heartbeat was counted as sent and none left.  A
datagram the system refuses (an address of another family, a broadcast address, no route) is
counted in ``LinkStats.send_errors``, not in ``sent``, and said once per link.

**Opening.**  A failure to open the endpoint (a serial device missing or not ours, a TCP peer
refusing) is logged as "cannot open", a failure of an open one as "lost"; a serial port refused
for its permissions names the fix (the ``dialout`` group, a serial console holding it).

**A port another process holds.**  A ``udpin`` port that is taken when the service starts is a
configuration error, not a loss: another process (a second instance, MAVProxy, mavlink-router,
MAVSDK) owns the autopilot's link, and retrying would run the camera on, silently, without
telemetry or commands for the whole flight.  The link tries `STARTUP_TAKEN_TRIES` times
(`reconnect_s` apart: a previous instance still closing its socket is the one transient case),
then ends with :class:`EndpointRefused` (a ``UserError``: ``onboard run`` prints one line and exits
with status 75, EX_TEMPFAIL, which the unit restarts, as it does not restart a bad config's 2).
Once the link has been up, any loss is retried for as long as the service runs (its journal lines
rate-limited by ``RetryWarnings``).

**Whose telemetry.**  A router joins every system and component on it; only the autopilot the
link has locked onto (:class:`TelemetrySources`: the first autopilot HEARTBEAT, one of our own
`system_id` first; before any, the first sender of ATTITUDE / GLOBAL_POSITION_INT) has its
telemetry dispatched.  The rest is counted (``telemetry_ignored``) and said once per source; an
autopilot of another system than `system_id` is said once, naming both ids and the key.

**Streams.**  With `request_streams` (the default), on the first HEARTBEAT of the autopilot followed,
at its first HEARTBEAT after a reboot (its ATTITUDE / ATTITUDE_QUATERNION / SYSTEM_TIME
``time_boot_ms`` gone back by more than `REBOOT_BACKSTEP_MS`: a reboot forgets the rates), and
again every 30 s in case a reboot went unseen, the link asks for ATTITUDE at `attitude_hz`,
GLOBAL_POSITION_INT at `position_hz`, GPS_RAW_INT at `gps_hz` and SYSTEM_TIME at `system_time_hz`
with MAV_CMD_SET_MESSAGE_INTERVAL; only when the autopilot has not accepted that within
``STREAM_FALLBACK_AFTER_US`` (an old autopilot, a link that loses the ACK) the deprecated
REQUEST_DATA_STREAM (EXTRA1, POSITION, EXTENDED_STATUS at those rates) follows.  This changes the
autopilot's rates on that port: behind a router the streams reach every endpoint (a telemetry
radio included), and on ArduPilot REQUEST_DATA_STREAM sets the port's SRn_* parameters (it was
sent every time until 2026-12-25; SET_MESSAGE_INTERVAL, which ArduPilot and PX4 accept, leaves
them alone).  ``request_streams = false``
leaves the rates to the autopilot's own settings (README, "Telemetry rates").

**Telemetry sources.**  :class:`TelemetrySource` is the seam: an async iterator of
``(recv_us, event)``.  :class:`LinkTelemetry` is fed by this link; :class:`MavsdkTelemetry` reads the
same events through MAVSDK (4.x, ``mavsdk.asyncio``) for setups where MAVSDK already owns the port.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import json
import logging
import math
import os
import socket
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, AsyncIterator, Callable, Protocol

from pymavlink.dialects.v20 import common as mavlink

from onboard.adapters.lookup import NameLookup, udp_socket_for
from onboard.adapters.mavlink_decode import (HANDLED_TYPES, VEHICLE_TYPES,
                                              MavlinkStreamDecoder, event_from_message,
                                              is_autopilot_heartbeat)
from onboard.adapters.retry_log import RetryWarnings
from onboard.config import MavlinkConfig
from onboard.core.types import AttitudeSample, PositionSample, TelemetryEvent
from onboard.errors import EXIT_TEMPFAIL, UserError

log = logging.getLogger(__name__)

SIGNED_ONLY = frozenset({
    mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT,
    mavlink.MAVLINK_MSG_ID_SETUP_SIGNING,
    mavlink.MAVLINK_MSG_ID_PARAM_SET,
})
SIGNING_EPOCH_S = 1420070400  # MAVLink signing timestamps count 10 µs units from 2015-01-01
UDP_PEER_TIMEOUT_US = 10_000_000
STREAM_REQUEST_EVERY_US = 30_000_000
#: The followed autopilot's time_boot_ms going back by more than this is a reboot (which forgets the
#: rates asked for): they are asked again at its next HEARTBEAT, not up to 30 s later.  Far above
#: what packet disorder on a router reorders by (ms), far below a reboot's time since boot.
REBOOT_BACKSTEP_MS = 1000
#: The telemetry whose time_boot_ms is watched for that (cheap: one attribute, one comparison).
BOOT_CLOCK_TYPES = frozenset({"ATTITUDE", "ATTITUDE_QUATERNION", "SYSTEM_TIME"})
# REQUEST_DATA_STREAM goes out only when SET_MESSAGE_INTERVAL was not accepted within this long (an
# autopilot answers a COMMAND_LONG within a few hundred ms, at 1 Hz HEARTBEATs it is looked at then)
STREAM_FALLBACK_AFTER_US = 1_500_000
STARTUP_TAKEN_TRIES = 5  # a udpin port still taken after this many tries at start-up: EndpointRefused
SIGNING_SAVE_EVERY_S = 10.0  # signing.json is saved this often while the link runs (and on exit)

IGNORED_SOURCES_NAMED = 8  # sources whose telemetry is ignored said by name; more only counted
#: Telemetry held before any lock (HOME_POSITION, SYSTEM_TIME, VFR_HUD… before the first ATTITUDE
#: or HEARTBEAT), released to the sender that takes the lock; more than this is ignored.
PRE_LOCK_HELD = 64


class EndpointRefused(UserError):
    """The MAVLink endpoint cannot be opened at start-up for a reason retrying soon will not fix
    (the udpin port is another process's): a configuration error, mostly.  It exits with 75
    (EX_TEMPFAIL), not 2, because the holder may go away (a previous instance, a MAVProxy that
    is stopped): the unit restarts on 75 and not on 2."""

    exit_status = EXIT_TEMPFAIL


def _carries_signature(msg: Any) -> bool:
    """Whether a decoded MAVLink 2 frame came with a signature block (valid or not)."""
    header = getattr(msg, "_header", None)
    return bool(getattr(header, "incompat_flags", 0) & mavlink.MAVLINK_IFLAG_SIGNED)


def companion_now_us() -> int:
    """THE companion clock of this process: Unix time in integer microseconds."""
    return time.time_ns() // 1000


# --------------------------------------------------------------------------------------------
# Signing


@dataclass(slots=True)
class LinkStats:
    connects: int = 0
    bytes_in: int = 0
    messages_in: int = 0
    sent: int = 0
    send_dropped: int = 0  # nothing to send to (not connected, no peer yet)
    # datagrams the system refused to send (asyncio's `error_received`: an address of another
    # family, a broadcast address, no route); not in `sent`
    send_errors: int = 0
    refused_unsigned: int = 0
    refused_bad_signature: int = 0
    refused_replay: int = 0
    telemetry_ignored: int = 0  # telemetry not from the autopilot followed (see TelemetrySources)

    @property
    def refused(self) -> int:
        return self.refused_unsigned + self.refused_bad_signature + self.refused_replay


class SigningGuard:
    """Sets up pymavlink's signing on `codec` and classifies/counts what it refuses."""

    def __init__(self, codec: Any, key: bytes, *, link_id: int, state_file: Path | None,
                 stats: LinkStats, now_us: Callable[[], int] = companion_now_us) -> None:
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        self.codec, self.key, self.state_file, self.stats = codec, key, state_file, stats
        # a state directory that cannot be written is said once, not at every save (every 10 s)
        self._save_warnings = RetryWarnings(log, f"signing state {state_file}", every_s=math.inf)
        s = codec.signing
        s.secret_key = key
        s.sign_outgoing = True
        s.link_id = link_id
        s.allow_unsigned_callback = self._allow_unsigned
        now_ts = max(0, (now_us() // 1_000_000 - SIGNING_EPOCH_S)) * 100_000
        saved_ts, streams = self._load()
        # never go back: a timestamp at or below one already used would be a replay of ourselves
        s.timestamp = max(now_ts, saved_ts + 1)
        s.stream_timestamps = streams
        self._pymavlink_check = codec.check_signature
        codec.check_signature = self._check_signature  # instance attribute: our check runs first

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        if msg_id in SIGNED_ONLY:
            self.stats.refused_unsigned += 1
            return False
        return True

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        digest = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            self._count_refusal(msgbuf, "refused_bad_signature")
            return False
        if not self._pymavlink_check(msgbuf, src_system, src_component):
            self._count_refusal(msgbuf, "refused_replay")
            return False
        return True

    def _count_refusal(self, msgbuf: bytearray, counter: str) -> None:
        # only commands count as refused: a badly signed telemetry packet is still accepted as unsigned
        msg_id = msgbuf[7] | (msgbuf[8] << 8) | (msgbuf[9] << 16)
        if msg_id in SIGNED_ONLY:
            setattr(self.stats, counter, getattr(self.stats, counter) + 1)
            # pymavlink will ask allow_unsigned next; do not count this packet twice
            self.stats.refused_unsigned -= 1

    def _load(self) -> tuple[int, dict]:
        if self.state_file is None or not self.state_file.exists():
            return 0, {}
        try:
            doc = json.loads(self.state_file.read_text())
            streams = {tuple(int(v) for v in k.split(",")): int(t) for k, t in doc.get("streams", {}).items()}
            return int(doc.get("timestamp", 0)), streams
        except (OSError, ValueError, AttributeError) as exc:
            log.warning("ignoring unreadable signing state %s: %s", self.state_file, exc)
            return 0, {}

    def save(self) -> bool:
        """Write the timestamps to `state_file`; False (said once per run of failures) when it
        cannot be written.  Never raises OSError: it runs in the periodic saver, which one
        failure ended for the rest of the flight, and in the link's `finally`, where it turned
        the service's stop into an error.  The next save tries again (a directory mounted late,
        a disk that was full)."""
        if self.state_file is None:
            return True
        s = self.codec.signing
        doc = {"timestamp": int(s.timestamp),
               "streams": {",".join(map(str, k)): int(t) for k, t in s.stream_timestamps.items()}}
        tmp = self.state_file.with_suffix(".tmp")
        try:
            self.state_file.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(doc))
            os.replace(tmp, self.state_file)  # atomic: a crash leaves the old or the new file
        except OSError as exc:
            self._save_warnings.failed(
                f"signing state {self.state_file} cannot be saved ({exc}): a signed packet heard "
                f"since the last save could be replayed after a restart; trying again at the next "
                f"save (every {SIGNING_SAVE_EVERY_S:g} s and on exit)")
            return False
        self._save_warnings.recovered()
        return True


# --------------------------------------------------------------------------------------------
# Whose telemetry


class TelemetrySources:
    """Which sender's telemetry the link passes on: one autopilot's, the one it locked onto.

    A router (mavlink-router, MAVProxy) joins every MAVLink system and component on it: a second
    vehicle, a gimbal or a companion sending ATTITUDE or GLOBAL_POSITION_INT would otherwise be
    mixed into the ego-motion with ours.  The tlog reader votes on the vehicle after the fact;
    live, the link locks on:

    * a HEARTBEAT from an autopilot (``autopilot`` not MAV_AUTOPILOT_INVALID, ``type`` not a
      ground station or a peripheral, `NOT_AUTOPILOT_TYPES`) locks onto its (system, component).
      One of our own `system_id` wins over one of another system (two vehicles on a router: the
      other may be heard first); otherwise the first heard stays, for as long as the process runs
      (a vehicle whose id changes needs a restart: whatever autopilot speaks next could be
      another vehicle, and stale telemetry is flagged in every result, a foreign one would not be);
    * before any autopilot's HEARTBEAT (it comes at 1 Hz, ATTITUDE at up to 100), the first
      sender of vehicle telemetry (`VEHICLE_TYPES`) that has not said it is a ground station
      or a peripheral is followed until a HEARTBEAT names the autopilot (or says the sender is
      a peripheral after all: then the next sender is taken); other telemetry before
      then (HOME_POSITION, SYSTEM_TIME, VFR_HUD...) says nothing of whose it is: it is held
      (`PRE_LOCK_HELD` messages) and released, in order, to the sender that takes the lock
      (ArduPilot sends HOME_POSITION when home is set or asked: dropped, the height's reference
      was the first altitude for the rest of the flight);
    * everything else that would become a telemetry event (`HANDLED_TYPES`) is ignored: counted
      (`LinkStats.telemetry_ignored`) and said once per source, the first
      `IGNORED_SOURCES_NAMED` by name.

    An autopilot of another system than `system_id` is said once, as a warning naming both ids
    and the key: the camera heartbeats as `system_id`, so a ground station shows it as a vehicle
    of its own, and commands for the autopilot's system are not ours (see camera_component)."""

    NONE, FIRST_TELEMETRY, OTHER_SYSTEM, OUR_SYSTEM = range(4)  # how the lock was taken, weakest first

    def __init__(self, system_id: int, what: str) -> None:
        self.system_id, self.what = system_id, what
        self.locked: tuple[int, int] | None = None
        self.rank = self.NONE
        self._not_autopilots: set[tuple[int, int]] = set()
        self._named: set[tuple[int, int]] = set()
        self._unnamed_said = False
        self._other_system_said = False
        self._held: list[tuple[Any, int]] = []  # telemetry before any lock (see `hold`)

    def heartbeat(self, msg: Any) -> bool:
        """Take a HEARTBEAT into account; whether it is the followed autopilot's."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if not is_autopilot_heartbeat(msg):
            if len(self._not_autopilots) < 1024:  # bounded: a router carries a few dozen at most
                self._not_autopilots.add(src)
            if src == self.locked and self.rank == self.FIRST_TELEMETRY:
                log.info("%s: system %d component %d is not an autopilot (its HEARTBEAT): its "
                         "telemetry is not followed", self.what, *src)
                self.locked, self.rank = None, self.NONE
            return False
        rank = self.OUR_SYSTEM if src[0] == self.system_id else self.OTHER_SYSTEM
        if src == self.locked:
            if rank > self.rank:  # the sender followed so far is the autopilot
                self._lock(src, rank)
            return True
        if rank <= self.rank:
            return False
        self._lock(src, rank)
        return True

    def _lock(self, src: tuple[int, int], rank: int, mtype: str = "") -> None:
        before, self.locked, self.rank = self.locked, src, rank
        sysid, compid = src
        if rank == self.FIRST_TELEMETRY:
            log.info("%s: no autopilot HEARTBEAT yet: taking telemetry from system %d component %d, "
                     "the first to send %s, until one is heard", self.what, sysid, compid, mtype)
        elif before is not None and before != src:
            log.warning("%s: following the autopilot system %d component %d (its HEARTBEAT); the "
                        "telemetry of system %d component %d is ignored from now on", self.what,
                        sysid, compid, *before)
        else:
            log.info("%s: following the autopilot system %d component %d", self.what, sysid, compid)
        if rank == self.OTHER_SYSTEM and not self._other_system_said:
            self._other_system_said = True
            log.warning(
                "%s: the autopilot is system %d, but [mavlink] system_id = %d: the camera component "
                "heartbeats as system %d, so ground stations show it as a vehicle of its own, and "
                "commands to system %d's camera are not answered; set [mavlink] system_id = %d (or "
                "the autopilot's SYSID_THISMAV / MAV_SYS_ID to %d)", self.what, sysid,
                self.system_id, self.system_id, sysid, sysid, self.system_id)

    def accepts(self, msg: Any, mtype: str) -> bool | None:
        """Whether telemetry message `msg` (of type `mtype`, one of HANDLED_TYPES) is passed on;
        None: no lock yet and it does not take one, so it waits (`hold`)."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == self.locked:
            return True
        if self.locked is None and src not in self._not_autopilots:
            if mtype in VEHICLE_TYPES:
                self._lock(src, self.FIRST_TELEMETRY, mtype)
                return True
            return None
        if self.locked is not None:
            self._say_ignored(src, mtype)
        return False

    def hold(self, msg: Any, t_us: int) -> bool:
        """Keep a message `accepts` could not place yet; False when the hold is full."""
        if len(self._held) >= PRE_LOCK_HELD:
            return False
        self._held.append((msg, t_us))
        return True

    def release(self) -> tuple[list[tuple[Any, int]], int]:
        """(the held messages of the sender now locked onto, in order; how many of others')."""
        held, self._held = self._held, []
        mine = [(m, t) for m, t in held if (m.get_srcSystem(), m.get_srcComponent()) == self.locked]
        return mine, len(held) - len(mine)

    def _say_ignored(self, src: tuple[int, int], mtype: str) -> None:
        if src in self._named:
            return
        if len(self._named) < IGNORED_SOURCES_NAMED:
            self._named.add(src)
            log.warning("%s: ignoring telemetry from system %d component %d (%s first): it is not "
                        "the autopilot followed, system %d component %d (said once per source; "
                        "counted in telemetry_ignored)", self.what, *src, mtype, *self.locked)
        elif not self._unnamed_said:
            self._unnamed_said = True
            log.warning("%s: ignoring telemetry from more than %d other sources; the others are only "
                        "counted (telemetry_ignored)", self.what, IGNORED_SOURCES_NAMED)


# --------------------------------------------------------------------------------------------
# Transports (each: async context, `send(bytes)`, chunks pushed to a callback)


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, on_data: Callable[[bytes, Any, int], None],
                 on_error: Callable[[Exception], None]) -> None:
        self.on_data = on_data
        self.on_error = on_error
        self.lost: asyncio.Future = asyncio.get_running_loop().create_future()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.on_data(data, addr, companion_now_us())  # stamped once, here

    def error_received(self, exc: Exception) -> None:
        # asyncio's `transport.sendto` reports a refused datagram here, not to its caller (on
        # an unconnected socket, Linux reports no ICMP errors): keep going, but count and say it
        self.on_error(exc)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class MavlinkLink:
    """One MAVLink endpoint (serial, udpin, udpout, tcp) with signing, stamping and reconnection."""

    def __init__(self, config: MavlinkConfig, *, on_message: Callable[[Any, int], None],
                 key: bytes | None = None, state_dir: Path | None = None) -> None:
        self.config = config
        self.on_message = on_message
        self.stats = LinkStats()
        self.decoder = MavlinkStreamDecoder(mavlink)
        self.mav = self.decoder.codec
        self.mav.srcSystem = config.system_id
        self.mav.srcComponent = config.component_id
        self.signing = None if key is None else SigningGuard(
            self.mav, key, link_id=config.signing_link_id,
            state_file=None if state_dir is None else Path(state_dir) / "signing.json", stats=self.stats)
        self._send_raw: Callable[[bytes], bool] | None = None
        self._peers: dict[Any, int] = {}
        self.sources = TelemetrySources(config.system_id, f"mavlink {config.connection}")
        self._requested_from: tuple[int, int] | None = None  # the autopilot last asked for streams
        self._last_request_us = 0
        # when REQUEST_DATA_STREAM is due unless SET_MESSAGE_INTERVAL is accepted first (None: not)
        self._fallback_due_us: int | None = None
        self.interval_accepted = False  # the autopilot followed ACKed SET_MESSAGE_INTERVAL ACCEPTED
        self._bad_rates_said: set[str] = set()  # [mavlink] *_hz keys that are no rate, said once
        # the followed autopilot's latest time_boot_ms (BOOT_CLOCK_TYPES) and whose it was
        self._boot_ms: tuple[tuple[int, int], int] | None = None
        self._rebooted = False  # it rebooted since the streams were last asked for: ask again
        self.reboots_seen = 0
        self.connected = asyncio.Event()
        self.ever_up = False  # the endpoint has been opened once (later failures are losses)
        # the start is settled: the endpoint is open, or failed in a way that is retried for as long
        # as the service runs (not a port another process holds, which raises EndpointRefused)
        self.settled = asyncio.Event()
        self._retries = RetryWarnings(log, f"mavlink {config.connection}")
        self._send_error_said = False  # a refused UDP datagram is said once per link, then counted
        # the endpoint's host name (udpin/udpout/tcp), looked up off the loop
        self._look_up = NameLookup(socket.SOCK_STREAM if config.transport == "tcp" else socket.SOCK_DGRAM)

    # ------------------------------------------------------------------------------- sending

    def encode(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))  # signs when signing is on
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, msg: Any) -> bool:
        """Pack and send now; False (and counted) when there is no one to send to or the system
        refused the datagram (counted in `send_errors` by `_udp_error`, not again here)."""
        if self._send_raw is None:
            self.stats.send_dropped += 1
            return False
        errors = self.stats.send_errors
        ok = self._send_raw(self.encode(msg))
        if ok:
            self.stats.sent += 1
        elif self.stats.send_errors == errors:
            self.stats.send_dropped += 1
        return ok

    def _udp_error(self, exc: Exception) -> None:
        """A datagram the system refused (see `_UdpProtocol.error_received`)."""
        self.stats.send_errors += 1
        if self._send_error_said:
            log.debug("mavlink %s: udp error: %s", self.config.connection, exc)
            return
        self._send_error_said = True
        log.warning("mavlink %s: a datagram could not be sent (%s); nothing may reach the peer: "
                    "said once, further failures are only counted (send_errors)",
                    self.config.connection, exc)

    # ------------------------------------------------------------------------------- receiving

    def feed(self, data: bytes, recv_us: int, peer: Any = None) -> None:
        """Bytes from the transport, already stamped: decode, dispatch, and watch for the autopilot.

        `peer`: the UDP address the bytes came from; it becomes a peer (we send to it) with a
        message from it that decoded (CRC good, a known message) and, with signing on, was either
        correctly signed (pymavlink's ``get_signed()``: our check passed, not a replay) or carried
        no signature at all; a signature that failed makes no peer.  Registered before the
        message is dispatched, so the answer to it reaches it.

        Telemetry (what ``event_from_message`` turns into events) from any sender but the
        autopilot the link follows (`TelemetrySources`) is not dispatched at all: counted in
        ``stats.telemetry_ignored``.  Dropped here rather than by the consumer, so the flight log,
        which records what was dispatched, replays to the same events."""
        self.stats.bytes_in += len(data)
        for msg, t_us in self.decoder.feed(data, recv_us):
            self.stats.messages_in += 1
            if peer is not None and (self.signing is None or msg.get_signed() or not _carries_signature(msg)):
                self._peers[peer] = t_us
            mtype = msg.get_type()
            if (mtype == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                    and msg.result == mavlink.MAV_RESULT_ACCEPTED
                    and (msg.get_srcSystem(), msg.get_srcComponent()) == self._requested_from
                    # ours, not a ground station's on the same router (0: a sender that fills none)
                    and msg.target_system in (0, self.config.system_id)
                    and msg.target_component in (0, self.config.component_id)):
                self.interval_accepted = True
            unlocked = self.sources.locked is None
            if mtype == "HEARTBEAT":
                if self.sources.heartbeat(msg):
                    self._on_autopilot(msg.get_srcSystem(), msg.get_srcComponent(), t_us)
            elif mtype in HANDLED_TYPES:
                verdict = self.sources.accepts(msg, mtype)
                if verdict is None:
                    if not self.sources.hold(msg, t_us):
                        self.stats.telemetry_ignored += 1
                    continue
                if not verdict:
                    self.stats.telemetry_ignored += 1
                    continue
                if mtype in BOOT_CLOCK_TYPES:
                    self._watch_boot(msg)
            if unlocked and self.sources.locked is not None:
                mine, others = self.sources.release()
                self.stats.telemetry_ignored += others
                for held, held_us in mine:  # before the message that took the lock: in order
                    self.on_message(held, held_us)
            self.on_message(msg, t_us)

    def _watch_boot(self, msg: Any) -> None:
        """Telemetry of the autopilot followed with a time_boot_ms: a step back of more than
        `REBOOT_BACKSTEP_MS` is a reboot, and the streams are asked for again at its next HEARTBEAT
        (with the fallback, as for a new autopilot: the rebooted one has ACKed nothing yet)."""
        ms = getattr(msg, "time_boot_ms", None)
        if ms is None:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        seen = self._boot_ms
        if seen is not None and seen[0] == src and ms >= seen[1] - REBOOT_BACKSTEP_MS:
            if ms > seen[1]:
                self._boot_ms = (src, ms)
            return
        self._boot_ms = (src, ms)
        if seen is not None and seen[0] == src:
            self.reboots_seen += 1
            self._rebooted = True  # the next HEARTBEAT asks, whatever `_last_request_us` says
            self.interval_accepted = False  # so the fallback follows unless it ACKs again
            log.info("mavlink %s: the autopilot system %d component %d rebooted (time since boot "
                     "%.1f s, was %.1f s): asking for its streams again", self.config.connection,
                     *src, ms / 1000, seen[1] / 1000)

    def _on_autopilot(self, sysid: int, compid: int, now_us: int) -> None:
        """A HEARTBEAT of the autopilot followed: ask it for the streams, at once when it is new
        (the first, or one that took over) or rebooted (`_watch_boot`), and again every 30 s in
        case a reboot went unseen."""
        new = self._requested_from != (sysid, compid)
        if self.config.request_streams and (new or self._rebooted
                                            or now_us - self._last_request_us > STREAM_REQUEST_EVERY_US):
            if new:
                self.interval_accepted = False
            self._rebooted = False
            self._requested_from, self._last_request_us = (sysid, compid), now_us
            self.request_streams(sysid, compid)
            self._fallback_due_us = now_us + STREAM_FALLBACK_AFTER_US
        elif self._fallback_due_us is not None and now_us >= self._fallback_due_us:
            self._fallback_due_us = None
            if not self.interval_accepted:
                self.request_data_streams(sysid, compid)

    def request_streams(self, sysid: int, compid: int) -> None:
        for key, msg_id in (("attitude_hz", mavlink.MAVLINK_MSG_ID_ATTITUDE),
                            ("position_hz", mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
                            ("gps_hz", mavlink.MAVLINK_MSG_ID_GPS_RAW_INT),
                            ("system_time_hz", mavlink.MAVLINK_MSG_ID_SYSTEM_TIME)):
            hz = self._rate(key)
            if hz is not None:
                # at least 1 us: an interval of 0 is the autopilot's default rate, not the fastest
                self.send(mavlink.MAVLink_command_long_message(
                    sysid, compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, max(1.0, 1e6 / hz),
                    0, 0, 0, 0, 0))

    def request_data_streams(self, sysid: int, compid: int) -> None:
        """The deprecated stream request, for an autopilot that did not accept SET_MESSAGE_INTERVAL
        (rates in whole Hz; on ArduPilot it sets the port's SRn_* parameters)."""
        for key, stream in (("attitude_hz", mavlink.MAV_DATA_STREAM_EXTRA1),
                            ("position_hz", mavlink.MAV_DATA_STREAM_POSITION),
                            ("gps_hz", mavlink.MAV_DATA_STREAM_EXTENDED_STATUS)):
            hz = self._rate(key)
            if hz is not None:
                # the rate is a uint16: 100000 Hz raised struct.error, and the streams after it
                # were never asked for
                rate = min(0xFFFF, max(1, round(hz)))
                self.send(mavlink.MAVLink_request_data_stream_message(sysid, compid, stream, rate, 1))

    def _rate(self, key: str) -> float | None:
        """[mavlink] `key` in Hz, or None (said once) when it is no rate: the config check
        refuses it, a config built around that check must not end the other requests."""
        hz = getattr(self.config, key)
        if isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0:
            return float(hz)
        if key not in self._bad_rates_said:
            self._bad_rates_said.add(key)
            log.warning("mavlink %s: [mavlink] %s = %r is not a rate in Hz: that stream is not asked "
                        "for", self.config.connection, key, hz)
        return None

    # ------------------------------------------------------------------------------- running

    async def run(self) -> None:
        """Connect, read until the link is lost, wait `reconnect_s`, repeat (until cancelled)."""
        saver = asyncio.create_task(self._save_signing_periodically()) if self.signing else None
        refused = 0  # start-up tries that found the port taken
        try:
            while True:
                try:
                    await self._run_once()
                except (OSError, EOFError) as exc:
                    why = self._refused_at_start(exc)
                    if why is None:
                        self.settled.set()
                        # "lost" only for an endpoint that was open: a serial port that never
                        # opened was logged as "lost: No such file or directory"
                        self._retries.failed(f"mavlink {self.config.connection} lost: {exc}"
                                             if self.connected.is_set() else self._cannot_open(exc))
                    else:
                        refused += 1
                        if refused >= STARTUP_TAKEN_TRIES:
                            raise EndpointRefused(
                                f"[mavlink] connection {self.config.connection}: {why}, still after "
                                f"{refused} tries {self.config.reconnect_s:g} s apart; another "
                                f"process owns this port (a second onboard service, MAVProxy, "
                                f"mavlink-router, MAVSDK): give this service a port of its own") from None
                        self._retries.failed(
                            f"mavlink {self.config.connection}: {why}; trying "
                            f"{STARTUP_TAKEN_TRIES - 1} more times, then giving up")
                finally:
                    self._send_raw = None
                    self.connected.clear()
                await asyncio.sleep(self.config.reconnect_s)
        finally:
            if saver:
                saver.cancel()
            if self.signing:
                self.signing.save()

    async def _save_signing_periodically(self) -> None:
        while True:
            await asyncio.sleep(SIGNING_SAVE_EVERY_S)
            self.signing.save()  # a failure is said (once) by the guard and tried again next time

    def _cannot_open(self, exc: BaseException) -> str:
        """The retry line for an endpoint that did not open, with the fix where it is known."""
        line = f"mavlink {self.config.connection} cannot open: {exc}"
        if self.config.transport == "serial" and getattr(exc, "errno", None) in (errno.EACCES, errno.EPERM):
            line += (f"; the service's user must be in the `dialout` group (the unit adds it: "
                     f"SupplementaryGroups=dialout; a shell user: `sudo usermod -aG dialout USER`, "
                     f"then log in again), and no serial console may hold {self.config.device()} "
                     f"(`systemctl status serial-getty@{Path(self.config.device()).resolve().name}`; on a "
                     f"Raspberry Pi raspi-config: Serial Port, login shell off, hardware on)")
        return line

    def _refused_at_start(self, exc: BaseException) -> str | None:
        """Why the endpoint cannot be opened at start-up, when retrying will not help; None for a
        loss (or a failure that may pass: an address not configured yet, a device not there yet)."""
        if self.ever_up or self.config.transport != "udpin" or not isinstance(exc, OSError):
            return None
        host, port = self.config.endpoint()
        if exc.errno == errno.EADDRINUSE:
            return f"port {port} on {host} is taken ({exc})"
        if exc.errno == errno.EACCES:
            return f"port {port} on {host} may not be opened by this user ({exc})"
        return None

    def _link_up(self) -> None:
        self.ever_up = True
        self.settled.set()
        self.connected.set()
        self._retries.recovered()

    async def _run_once(self) -> None:
        t = self.config.transport
        self.stats.connects += 1
        if t in ("udpin", "udpout"):
            await self._run_udp(listen=(t == "udpin"))
        elif t == "tcp":
            await self._run_tcp()
        else:
            await self._run_serial()

    async def _run_udp(self, *, listen: bool) -> None:
        loop = asyncio.get_running_loop()
        # numeric from here on: `transport.sendto(buf, (name, port))` looked the name up on the
        # loop's thread for every datagram (a DNS that hangs would have stalled the camera)
        host, port = await self._look_up(self.config.endpoint())
        fixed = None if listen else (host, port)
        # the socket in the family of the address looked up (an AF_INET one sent nothing to an
        # IPv6 peer, every datagram "sent"); udpout on the loopback only for a peer on it
        family, any_local = udp_socket_for(host)

        def on_data(data: bytes, addr: Any, recv_us: int) -> None:
            # not every sender is a peer: only one a valid frame came from (see `feed`)
            self.feed(data, recv_us, peer=addr)

        local = (host, port) if listen else (any_local, 0)
        transport, proto = await loop.create_datagram_endpoint(
            lambda: _UdpProtocol(on_data, self._udp_error), local_addr=local, family=family)

        def sendto(buf: bytes, addr: Any) -> bool:
            """Whether the system took the datagram: asyncio reports a refusal to `_udp_error`
            from inside `transport.sendto` (one that fails later, once queued, is only counted)."""
            errors = self.stats.send_errors
            transport.sendto(buf, addr)
            return self.stats.send_errors == errors

        def send_raw(buf: bytes) -> bool:
            if fixed is not None:
                return sendto(buf, fixed)
            now = companion_now_us()
            if any(now - t >= UDP_PEER_TIMEOUT_US for t in self._peers.values()):  # gone quiet
                self._peers = {a: t for a, t in self._peers.items() if now - t < UDP_PEER_TIMEOUT_US}
            went = [sendto(buf, a) for a in list(self._peers)]  # every peer, not up to a refusal
            return any(went)

        self._send_raw = send_raw
        self._link_up()
        try:
            await proto.lost
        finally:
            transport.close()

    async def _run_tcp(self) -> None:
        host, port = await self._look_up(self.config.endpoint())
        reader, writer = await asyncio.open_connection(host, port)

        def send_raw(buf: bytes) -> bool:
            if writer.is_closing():
                return False
            writer.write(buf)
            return True

        self._send_raw = send_raw
        self._link_up()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    raise EOFError("tcp peer closed")
                self.feed(data, companion_now_us())
        finally:
            writer.close()

    async def _run_serial(self) -> None:
        import serial  # pyserial: only needed for a serial link

        loop = asyncio.get_running_loop()
        port = await asyncio.to_thread(serial.Serial, self.config.device(), self.config.baud, timeout=0.2)
        lost: asyncio.Future = loop.create_future()
        stop = threading.Event()
        lock = threading.Lock()

        def reader() -> None:
            try:
                while not stop.is_set():
                    data = port.read(max(1, port.in_waiting))
                    if data:
                        recv_us = companion_now_us()  # stamped once, in the reader thread
                        loop.call_soon_threadsafe(self.feed, data, recv_us)
            except (OSError, serial.SerialException) as exc:
                # bind the error now: `exc` is unbound once the except block ends, and the callback
                # runs later on the loop (a NameError there left a vanished port never reconnected)
                error = OSError(str(exc))
                loop.call_soon_threadsafe(lambda: lost.done() or lost.set_exception(error))

        def send_raw(buf: bytes) -> bool:
            try:
                with lock:
                    port.write(buf)
                return True
            except (OSError, serial.SerialException):
                return False

        thread = threading.Thread(target=reader, name="mavlink-serial", daemon=True)
        thread.start()
        self._send_raw = send_raw
        self._link_up()
        try:
            await lost
        finally:
            stop.set()
            await asyncio.to_thread(thread.join, 1.0)
            port.close()


# --------------------------------------------------------------------------------------------
# Telemetry sources


class TelemetrySource(Protocol):
    """Async iterator of (recv_us, event): companion-clock receive time and a core telemetry event."""

    def __aiter__(self) -> AsyncIterator[tuple[int, TelemetryEvent]]: ...


class LinkTelemetry:
    """Telemetry events from a MavlinkLink's messages (via the shared ``event_from_message``).

    Bounded: when the consumer falls behind by `maxlen` events the oldest are dropped and counted."""

    def __init__(self, maxlen: int = 20_000) -> None:
        self._queue: deque[tuple[int, TelemetryEvent]] = deque(maxlen=maxlen)
        self._ready = asyncio.Event()
        self.dropped = 0

    def on_message(self, msg: Any, recv_us: int) -> None:
        # the link sends no TIMESYNC request: every TIMESYNC reply on it is someone else's
        event = event_from_message(msg, recv_us, timesync_replies=False)
        if event is None:
            return
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append((recv_us, event))
        self._ready.set()

    def drain(self) -> list[tuple[int, TelemetryEvent]]:
        items = list(self._queue)
        self._queue.clear()
        self._ready.clear()
        return items

    async def __aiter__(self) -> AsyncIterator[tuple[int, TelemetryEvent]]:
        while True:
            await self._ready.wait()
            for item in self.drain():
                yield item


class ReceiptPairs:
    """Two MAVSDK streams that one MAVLink message feeds, paired by receipt: MAVSDK turns ATTITUDE
    into an Euler and an angular-velocity callback, GLOBAL_POSITION_INT into a position and a
    velocity one, each pair 0.02-0.5 ms apart (measured against a 50 Hz / 10 Hz peer; the next
    message is 20-100 ms on).  A main update waits up to `pair_us` for its partner (either may
    come first) and goes out alone when none comes.  `make(main, partner or None)` builds the
    event; `recv_us` is the first item of `main`."""

    def __init__(self, pair_us: int, make: Callable[[tuple, Any], TelemetryEvent]) -> None:
        self.pair_us, self._make = pair_us, make
        self._main: tuple | None = None                # waiting for its partner
        self._partner: tuple[int, Any] | None = None   # (recv_us, value) waiting for its main

    def flush(self, now_us: int | None = None) -> list[TelemetryEvent]:
        """The waiting main update alone (when `now_us` is given: once it has waited `pair_us`)."""
        if self._main is None or (now_us is not None and now_us - self._main[0] < self.pair_us):
            return []
        out, self._main = [self._make(self._main, None)], None
        return out

    def main(self, item: tuple) -> list[TelemetryEvent]:
        """The events one main update releases: a previous one still waiting, and this one if
        its partner came first."""
        out = self.flush()
        if self._partner is not None and 0 <= item[0] - self._partner[0] <= self.pair_us:
            out.append(self._make(item, self._partner[1]))
            self._partner = None
        else:
            self._main = item
        return out

    def partner(self, recv_us: int, value: Any) -> list[TelemetryEvent]:
        """The events one partner update releases (`value` None: an unusable one, paired as none)."""
        if self._main is not None and 0 <= recv_us - self._main[0] <= self.pair_us:
            out, self._main = [self._make(self._main, value)], None
            return out
        out = self.flush()
        self._partner = None if value is None else (recv_us, value)
        return out

    @property
    def waiting(self) -> bool:
        return self._main is not None


def _finite3(a: float, b: float, c: float) -> tuple[float, float, float] | None:
    v = (float(a), float(b), float(c))
    return v if all(math.isfinite(x) for x in v) else None


def mavsdk_telemetry_problem() -> str | None:
    """Why `MavsdkTelemetry` cannot run here (mavsdk 4.x's native binding, libcmavsdk, missing or
    unloadable), or None when it can."""
    import importlib

    try:
        importlib.import_module("mavsdk.asyncio.plugins.telemetry")
    except (ImportError, OSError, AttributeError) as exc:
        return f"mavsdk 4.x native binding (libcmavsdk) unavailable: {type(exc).__name__}: {exc}"
    return None


class MavsdkTelemetry:
    """Attitude, body rates, position and velocity through MAVSDK (``mavsdk.asyncio``, 4.x).

    An attitude sample carries the autopilot's time, MAVSDK's ``EulerAngle.timestamp_us`` (the
    message's time_boot_ms; checked against a peer's), so the sync places it through the clock
    mapping as it does ATTITUDE read by pymavlink.  A position has none (MAVSDK's Position has no
    time): its `boot_us` is None and the sync places it by its receive time.

    MAVSDK splits ATTITUDE into its Euler angles and its body rates, and GLOBAL_POSITION_INT into
    the position and the NED velocity, each from its own callback: `ReceiptPairs` puts each pair
    back together (within `pair_us`; an update whose partner does not come goes out without it,
    and the sync then fits the angles alone or filters the height without its rate)."""

    def __init__(self, url: str, *, timeout_s: float = 10.0, maxlen: int = 20_000,
                 pair_us: int = 5_000) -> None:
        self.url, self.timeout_s = url, timeout_s
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=maxlen)
        self.attitude = ReceiptPairs(pair_us, self._attitude_event)
        self.position = ReceiptPairs(pair_us, self._position_event)
        self.dropped = 0

    def _enqueue(self, item: tuple[int | None, Any]) -> None:
        """Into the bounded queue, the oldest item making way (counted in `dropped`)."""
        if self._queue.full():
            self._queue.get_nowait()
            self.dropped += 1
        self._queue.put_nowait(item)

    def _put(self, events: list[TelemetryEvent]) -> None:
        for event in events:
            self._enqueue((event.recv_us, event))

    @staticmethod
    def _attitude_event(main: tuple, rates: tuple[float, float, float] | None) -> AttitudeSample:
        recv_us, boot_us, roll_deg, pitch_deg, yaw_deg = main
        return AttitudeSample(recv_us, boot_us, math.radians(roll_deg), math.radians(pitch_deg),
                              math.radians(yaw_deg), rates)

    @staticmethod
    def _position_event(main: tuple, velocity: tuple[float, float, float] | None) -> PositionSample:
        recv_us, lat_deg, lon_deg, alt_m, relative_alt_m = main
        vn, ve, vd = velocity if velocity is not None else (None, None, None)
        return PositionSample(recv_us, None, lat_deg, lon_deg, alt_m, relative_alt_m, "fused",
                              vn_m_s=vn, ve_m_s=ve, vd_m_s=vd)

    def euler_received(self, recv_us: int, roll_deg: float, pitch_deg: float, yaw_deg: float,
                       boot_us: int | None = None) -> list[TelemetryEvent]:
        """One Euler update (`boot_us`: its autopilot time; None or 0: unknown)."""
        return self.attitude.main((recv_us, boot_us or None, roll_deg, pitch_deg, yaw_deg))

    def rates_received(self, recv_us: int, roll_rad_s: float, pitch_rad_s: float, yaw_rad_s: float
                       ) -> list[TelemetryEvent]:
        """One angular-velocity update (a non-finite rate: paired as none)."""
        return self.attitude.partner(recv_us, _finite3(roll_rad_s, pitch_rad_s, yaw_rad_s))

    def position_received(self, recv_us: int, lat_deg: float, lon_deg: float, alt_m: float,
                          relative_alt_m: float) -> list[TelemetryEvent]:
        return self.position.main((recv_us, lat_deg, lon_deg, alt_m, relative_alt_m))

    def velocity_received(self, recv_us: int, north_m_s: float, east_m_s: float, down_m_s: float
                          ) -> list[TelemetryEvent]:
        return self.position.partner(recv_us, _finite3(north_m_s, east_m_s, down_m_s))

    async def _stream(self, updates: AsyncIterator[Any], pairs: ReceiptPairs,
                      received: Callable[[Any], list[TelemetryEvent]]) -> None:
        loop = asyncio.get_running_loop()

        def late() -> None:  # a partner that never came: the main update goes out alone
            self._put(pairs.flush(companion_now_us()))

        async for update in updates:
            self._put(received(update))
            if pairs.waiting:
                loop.call_later(pairs.pair_us * 1e-6, late)

    def _streams(self, tel: Any) -> list[Any]:
        """The four stream readers for TelemetryAsync `tel`."""
        return [
            self._stream(tel.subscribe_attitude_euler(), self.attitude, lambda a: self.euler_received(
                companion_now_us(), a.roll_deg, a.pitch_deg, a.yaw_deg,
                int(a.timestamp_us) if a.timestamp_us else None)),
            self._stream(tel.subscribe_attitude_angular_velocity_body(), self.attitude, lambda w: self.rates_received(
                companion_now_us(), w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s)),
            self._stream(tel.subscribe_position(), self.position, lambda p: self.position_received(
                companion_now_us(), p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, p.relative_altitude_m)),
            self._stream(tel.subscribe_velocity_ned(), self.position, lambda v: self.velocity_received(
                companion_now_us(), v.north_m_s, v.east_m_s, v.down_m_s)),
        ]

    async def __aiter__(self) -> AsyncIterator[tuple[int, TelemetryEvent]]:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(config) as sdk:
            await sdk.add_any_connection(self.url)
            system = await sdk.first_autopilot(timeout_s=self.timeout_s)
            if system is None:
                raise ConnectionError(f"mavsdk: no autopilot on {self.url} within {self.timeout_s:g} s")
            tel = TelemetryAsync(system)
            # tasks of its own rather than a TaskGroup around the yield: a consumer that stops
            # iterating closes this generator at the yield, which a TaskGroup would report as an
            # error group of GeneratorExit
            streams = [asyncio.create_task(reader) for reader in self._streams(tel)]

            def ended(task: asyncio.Task) -> None:  # wakes the reader below: (None, the task)
                self._enqueue((None, task))

            for task in streams:
                task.add_done_callback(ended)
            try:
                while True:
                    recv_us, item = await self._queue.get()
                    if recv_us is None:
                        raise item.exception() or ConnectionError(f"mavsdk: a telemetry stream on {self.url} ended")
                    yield recv_us, item
            finally:
                for t in streams:
                    t.cancel()
                await asyncio.gather(*streams, return_exceptions=True)


def stats_dict(stats: LinkStats) -> dict:
    return {**asdict(stats), "refused": stats.refused}
