"""Telemetry logs (``.tlog``) as MAVProxy and QGroundControl write them.

Theory of operation
-------------------
A tlog is a flat sequence of records ``<8-byte big-endian receive time, Unix µs><one MAVLink packet>``;
MAVLink 1 (magic 0xFE) and 2 (0xFD) packets may be mixed.  The packet length follows from its header
(v1: 6 + len + 2; v2: 10 + len + 2, + 13 when signed), so records are framed without guessing.

Real logs are not always clean: a ground station killed mid-write leaves a truncated last record,
and links glitch.  The framer therefore checks each record header (timestamp between 2000 and 2100,
a magic byte, sane v2 flags); on a mismatch it *resyncs* by scanning forward for the next position
where a plausible timestamp + magic starts a record that is followed by another plausible record (or
ends the file exactly), and counts the bytes it skipped.  A record cut by the end of the file is
counted as ``truncated_tail_bytes``.  Nothing here raises on bad bytes.

A file that gives no message at all says why (:meth:`TlogContents.unreadable_reason`): empty, garbage,
a recorder whose clock was never set (records that frame, with receive times before 2000), or — the
common slip — a raw MAVLink byte stream saved as ``.tlog``, without the timestamps.  The framer
cannot tell those from garbage (no plausible timestamp anywhere), so the bytes are then framed once
more without the plausibility check, and read as a bare stream by pymavlink's own parser: packets
with a good CRC there mean an unset clock, or a raw stream.

Whose telemetry: one (system, component), as the live link locks it (`read_tlog`): a gimbal or a
companion of the vehicle's own system sending ATTITUDE is dropped and counted, not mixed in.

Receive times are the *ground station's* clock; in a recording they are the companion time base
(DESIGN.md "external recording").  Events are sorted by receive time (stable) because ground stations
interleave what they sent with what they received and their timestamps are not always monotonic.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import ModuleType
from typing import Iterable, Iterator

from pymavlink.dialects.v20.common import enums

from onboard.core.types import TelemetryEvent
from onboard.errors import UserError

from .mavlink_decode import (HANDLED_TYPES, VEHICLE_TYPES, MavlinkStreamDecoder, event_from_message,
                             is_autopilot_heartbeat)

_MAV_TYPES = enums["MAV_TYPE"]

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
_TS = struct.Struct(">Q")
# Plausible receive times: 2000-01-01 .. 2100-01-01 in Unix µs.
MIN_PLAUSIBLE_US = 946_684_800_000_000
MAX_PLAUSIBLE_US = 4_102_444_800_000_000


@dataclass(slots=True)
class FramingStats:
    """Counters of the tlog framer (mutable while reading, copied into :class:`TlogStats`)."""

    records: int = 0
    skipped_bytes: int = 0
    resyncs: int = 0
    truncated_tail_bytes: int = 0


@dataclass(frozen=True, slots=True)
class TlogStats:
    """What was wrong with a tlog: framing (skipped garbage, truncated tail) and decoding."""

    records: int
    skipped_bytes: int
    resyncs: int
    truncated_tail_bytes: int
    packets: int
    unknown: int
    bad_crc: int
    bad_data: int

    @property
    def clean(self) -> bool:
        return not (
            self.skipped_bytes or self.truncated_tail_bytes or self.bad_crc or self.bad_data
        )


def damage_note(stats: TlogStats, name: str) -> str | None:
    """A note on what a damaged tlog lost, for a verb that goes on with the rest of it (a replay,
    realcheck); None when `stats` are clean.  `name` is the file as the note names it
    ("telemetry.tlog", "flight.tlog").

    The framer and the decoder count every fault (:class:`TlogStats`) and nothing said them: 40
    flipped bytes (28 bad CRCs, 198 bytes skipped) replayed as "0 degraded", and a cuav log with
    2000 flips changed realcheck's figures without a word.  Unknown message ids are not damage
    (a dialect the decoder lacks).  Where bytes were flipped rather than cut, the records kept
    may be hit too: a record's 8-byte receive time has no CRC, so a flipped one moves its packet.
    """
    if stats.clean:
        return None
    parts: list[str] = []
    if stats.skipped_bytes:
        parts.append(f"{stats.skipped_bytes} bytes not framed as records "
                     f"({stats.resyncs} resync{'s' if stats.resyncs != 1 else ''})")
    if stats.bad_crc:
        parts.append(f"{stats.bad_crc} of {stats.records} records with a bad CRC "
                     f"({100 * stats.bad_crc / max(stats.records, 1):.0f} %)")
    if stats.bad_data:
        parts.append(f"{stats.bad_data} malformed packet{'s' if stats.bad_data != 1 else ''}")
    if stats.truncated_tail_bytes:
        parts.append(f"a last record cut short ({stats.truncated_tail_bytes} bytes at its end)")
    note = f"note: {name} is damaged: {', '.join(parts)}; the telemetry in them is missing"
    if stats.skipped_bytes or stats.bad_crc or stats.bad_data:
        note += " (and receive times have no CRC: those of the records kept may be off too)"
    return note


_GCS_TLOG = "; a replay reads the tlog a ground station (QGroundControl, MAVProxy) records"
#: Files given as a tlog that are another format, by their first bytes: (magic, what, what to do).
OTHER_FORMATS = (
    (b"\xa3\x95", "an ArduPilot DataFlash log (the autopilot's .BIN)", _GCS_TLOG),
    (b"ULog", "a PX4 ULog (.ulg)", _GCS_TLOG),
    (b"\x1f\x8b", "gzip-compressed", ": gunzip it first"),
    (b"PK\x03\x04", "a zip archive", ": unzip it first"),
)


@dataclass(frozen=True, slots=True)
class TlogContents:
    """Everything read from one tlog.

    `events` are the core telemetry events of the vehicle, system `system_id` component
    `component_id`, sorted by `recv_us` (stable); `message_counts` counts every decoded message of
    that sender by type; `rejected_counts` counts its telemetry messages whose values were invalid
    (e.g. no position yet, out-of-range rangefinder) and gave no event; `other_system_messages`
    counts what every other sender (ground stations, other vehicles, our own gimbal) sent, which
    gives no events.  `system_messages` counts the decoded messages of every system id,
    `vehicle_messages` the attitude/position messages of each system's best component (the vote
    that picks the vehicle), most first: a second vehicle on the link is told
    apart from the ground station by these, so a replay can say which one it took (a vote lost to
    a vehicle sending twice the rate was silent).  `ignored_components`: per other component of
    the vehicle's system, (its telemetry messages dropped, its HEARTBEAT's MAV_TYPE or None).
    """

    path: Path
    events: tuple[TelemetryEvent, ...]
    message_counts: dict[str, int] = field(hash=False)
    rejected_counts: dict[str, int] = field(hash=False)
    stats: TlogStats
    first_recv_us: int | None
    last_recv_us: int | None
    system_id: int | None = None
    other_system_messages: int = 0
    size_bytes: int = 0
    raw_stream_packets: int = 0  # `raw_mavlink_packets`, looked for only when no record decoded
    system_messages: dict[int, int] = field(default_factory=dict, hash=False)
    vehicle_messages: dict[int, int] = field(default_factory=dict, hash=False)
    component_id: int | None = None
    autopilot: bool = False  # `component_id` sent an autopilot's HEARTBEAT
    tied_systems: tuple[int, ...] = ()  # systems the vote could not tell from `system_id`
    ignored_components: dict[int, tuple[int, int | None]] = field(default_factory=dict, hash=False)
    head_bytes: bytes = b""  # the file's first bytes: what other format it is (`unreadable_reason`)
    unset_clock_records: int = 0  # `_unset_clock_records`, looked for only when no record decoded
    unset_clock_first_us: int | None = None

    @property
    def vehicle_systems(self) -> tuple[int, ...]:
        """The system ids that sent attitude/position, most messages first (as the vote ranks them)."""
        return tuple(self.vehicle_messages)

    @property
    def messages(self) -> int:
        """Every message decoded, of any system (unknown ids and rejects excluded)."""
        return sum(self.message_counts.values()) + self.other_system_messages

    def unreadable_reason(self) -> str | None:
        """One line (without the file name) on why no MAVLink message could be read, or None when
        some were.  Callers say this before any "no attitude/height" message, which would otherwise
        blame the flight for what is a broken or mis-saved file."""
        if self.messages:
            return None
        if self.size_bytes == 0:
            return "no MAVLink messages could be read: the file is empty (0 bytes)"
        head = f"no MAVLink messages could be read from its {self.size_bytes} bytes"
        if self.unset_clock_records >= RAW_STREAM_MIN_PACKETS and self.unset_clock_first_us is not None:
            when = datetime.fromtimestamp(self.unset_clock_first_us / 1e6, timezone.utc)
            return (f"{head} ({self.stats.records} tlog records): its records have receive times "
                    f"before 2000 (the first at {when:%Y-%m-%d %H:%M:%S} UTC, "
                    f"{self.unset_clock_first_us // 1_000_000} s after 1970): the recorder's clock was "
                    f"not set ({self.unset_clock_records} packets frame as records with them); a "
                    "replay needs the Unix times the frames were taken on")
        if self.raw_stream_packets >= RAW_STREAM_MIN_PACKETS:
            return (f"{head} ({self.stats.records} tlog records): it looks like a raw MAVLink stream "
                    f"({self.raw_stream_packets} packets parse as one in its first "
                    f"{min(self.size_bytes, RAW_PROBE_BYTES)} bytes) without the 8-byte big-endian "
                    "Unix-microsecond timestamp a tlog has before each packet")
        for magic, what, advice in OTHER_FORMATS:
            if self.head_bytes.startswith(magic):
                # "2981888 bytes not framed as records" named no cause for a file of another kind
                return f"{head}: it is {what}, not a MAVLink tlog{advice}"
        st = self.stats
        parts = [f"{st.records} records"]
        if st.skipped_bytes:
            parts.append(f"{st.skipped_bytes} bytes not framed as records")
        if st.bad_crc:
            parts.append(f"{st.bad_crc} with a bad CRC")
        if st.unknown:
            parts.append(f"{st.unknown} of message ids the dialect does not know")
        if st.bad_data:
            parts.append(f"{st.bad_data} malformed")
        if st.truncated_tail_bytes:
            parts.append(f"{st.truncated_tail_bytes} bytes of a cut last record")
        return f"{head} ({', '.join(parts)})"

    @property
    def duration_s(self) -> float:
        if self.first_recv_us is None or self.last_recv_us is None:
            return 0.0
        return (self.last_recv_us - self.first_recv_us) * 1e-6

    def rate_hz(self, message_type: str) -> float:
        """Mean rate of one message type over the whole log."""
        d = self.duration_s
        return self.message_counts.get(message_type, 0) / d if d > 0 else 0.0

    def events_of(self, kind: type) -> tuple[TelemetryEvent, ...]:
        return tuple(e for e in self.events if isinstance(e, kind))


def _packet_length(data: bytes | memoryview, at: int) -> int | None:
    """Length of the MAVLink packet starting at `at`, or None when the header is implausible."""
    n = len(data)
    if at + 2 > n:
        return None
    magic = data[at]
    if magic == MAGIC_V1:
        return 6 + data[at + 1] + 2
    if magic == MAGIC_V2:
        if at + 3 > n:
            return None
        flags = data[at + 2]
        if flags & ~0x01:  # only "signed" is defined; anything else is garbage
            return None
        return 10 + data[at + 1] + 2 + (13 if flags & 0x01 else 0)
    return None


def _record_at(data: bytes, pos: int) -> int | None:
    """Total record length (8 + packet) when a plausible record header starts at `pos`."""
    if pos + 9 > len(data):
        return None
    ts = _TS.unpack_from(data, pos)[0]
    if not MIN_PLAUSIBLE_US <= ts < MAX_PLAUSIBLE_US:
        return None
    plen = _packet_length(data, pos + 8)
    return None if plen is None else 8 + plen


def _resync(data: bytes, start: int) -> int:
    """Next position >= start where a plausible record begins (confirmed by the one after), or len."""
    n = len(data)
    scan = start + 8
    while scan < n:
        fe, fd = data.find(b"\xfe", scan), data.find(b"\xfd", scan)
        cands = [c for c in (fe, fd) if c >= 0]
        if not cands:
            return n
        m = min(cands)
        pos = m - 8
        rlen = _record_at(data, pos) if pos >= start else None
        if rlen is not None:
            nxt = pos + rlen
            if nxt == n or (nxt < n and _record_at(data, nxt) is not None) or nxt > n:
                return pos
        scan = m + 1
    return n


def _iter_records(data: bytes, stats: FramingStats) -> Iterator[tuple[int, bytes]]:
    n, pos = len(data), 0
    while pos < n:
        rlen = _record_at(data, pos)
        if rlen is None:
            if n - pos < 8 + 8:  # too short for any record: a cut tail, not garbage
                stats.truncated_tail_bytes += n - pos
                return
            nxt = _resync(data, pos + 1)
            stats.resyncs += 1
            stats.skipped_bytes += nxt - pos
            pos = nxt
            continue
        if pos + rlen > n:
            stats.truncated_tail_bytes += n - pos
            return
        stats.records += 1
        yield _TS.unpack_from(data, pos)[0], data[pos + 8 : pos + rlen]
        pos += rlen


def _read_bytes(path: Path) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"telemetry log not found: {p}")
    try:
        return p.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read telemetry log {p}: {exc.strerror or exc}") from exc


def iter_tlog_packets(
    path: Path | str, stats: FramingStats | None = None
) -> Iterator[tuple[int, bytes]]:
    """Yield ``(recv_us, packet_bytes)`` for each record; garbage and a cut tail go into `stats`."""
    data = _read_bytes(Path(path))
    yield from _iter_records(data, stats if stats is not None else FramingStats())


def write_tlog(path: Path | str, records: Iterable[tuple[int, bytes]]) -> int:
    """Write ``(recv_us, packet_bytes)`` records as a tlog; returns the number written."""
    count = 0
    with open(path, "wb") as fh:
        for recv_us, packet in records:
            fh.write(_TS.pack(int(recv_us)))
            fh.write(bytes(packet))
            count += 1
    return count


#: How much of a file the raw-stream probe reads: a raw stream shows itself in its first packets,
#: and pymavlink's pure-Python parser need not walk a whole large file to say so.
RAW_PROBE_BYTES = 1 << 16
#: Good-CRC packets that make a raw stream: random bytes give one by chance about once in 65 536
#: candidate headers (CRC-16 with the message's CRC_EXTRA), i.e. ~0.01 in a probe.
RAW_STREAM_MIN_PACKETS = 3


def raw_mavlink_packets(data: bytes, dialect: ModuleType | None = None) -> int:
    """Packets with a good CRC (known ids only: unknown ones cannot be checked) that pymavlink's
    stream parser finds in the first RAW_PROBE_BYTES of `data` read as a bare MAVLink byte stream."""
    decoder = MavlinkStreamDecoder(dialect)
    decoder.feed(bytes(data[:RAW_PROBE_BYTES]), 0)
    return decoder.stats.packets - decoder.stats.unknown




def _unset_clock_records(data: bytes, dialect: ModuleType | None = None) -> tuple[int, int | None]:
    """(packets with a good CRC, the first receive time) of the records that frame from the start
    of `data` (its first RAW_PROBE_BYTES) with receive times before 2000, which the framer takes
    for garbage: a recorder whose clock was never set (a Pi or an embedded ground station without
    RTC or NTP: 1970 + 1000 s) wrote them, and a whole such tlog was called a raw MAVLink stream,
    its timestamps missing, when they are there and wrong."""
    decoder = MavlinkStreamDecoder(dialect)
    pos, n, good, first = 0, min(len(data), RAW_PROBE_BYTES), 0, None
    while pos + 9 <= n:
        ts = _TS.unpack_from(data, pos)[0]
        plen = _packet_length(data, pos + 8)
        if ts >= MIN_PLAUSIBLE_US or plen is None:
            break
        if decoder.decode_packet(bytes(data[pos + 8 : pos + 8 + plen]), ts) is not None:
            good += 1
            first = ts if first is None else first
        pos += 8 + plen
    return good, first


Source = tuple[int, int]  # (system id, component id) of a MAVLink sender


@dataclass(slots=True)
class _Heard:
    """Who sent what in a tlog: the facts the vehicle's (system, component) is chosen from."""

    per_system: Counter[int] = field(default_factory=Counter)  # every message
    votes: Counter[Source] = field(default_factory=Counter)  # attitude/position, first heard first
    autopilots: set[Source] = field(default_factory=set)  # an autopilot's HEARTBEAT
    peripherals: dict[Source, int] = field(default_factory=dict)  # a GCS/gimbal/...: its MAV_TYPE
    positions: set[Source] = field(default_factory=set)  # sent a position (GLOBAL_POSITION_INT, GPS_RAW_INT)

    def rank(self, src: Source) -> tuple[bool, bool, bool, int]:
        """How strongly `src` is the vehicle's autopilot, as the live link ranks it
        (`mavlink.TelemetrySources`): an autopilot HEARTBEAT first, then a sender that never
        said it is a peripheral, then one that sent positions too (without HEARTBEATs a gimbal's
        50 Hz ATTITUDE outvoted the autopilot's attitude and position, and the recording was
        refused for "no position"); the most attitude/position messages last (a tie: the first
        heard, as `max` keeps the first)."""
        return (src in self.autopilots, src not in self.peripherals, src in self.positions,
                self.votes[src])

    def best_of(self, system: int) -> Source | None:
        cands = [src for src in self.votes if src[0] == system]
        return max(cands, key=self.rank) if cands else None


def _hear(msgs: list[tuple[object, int]]) -> _Heard:
    heard = _Heard()
    for msg, _ in msgs:
        src = (msg.get_srcSystem(), msg.get_srcComponent())  # type: ignore[attr-defined]
        heard.per_system[src[0]] += 1
        mtype = msg.get_type()  # type: ignore[attr-defined]
        if mtype in VEHICLE_TYPES:
            heard.votes[src] += 1
            if mtype in ("GLOBAL_POSITION_INT", "GPS_RAW_INT"):
                heard.positions.add(src)
        elif mtype == "HEARTBEAT":  # the live lock's test of an autopilot
            if is_autopilot_heartbeat(msg):
                heard.autopilots.add(src)
            else:
                heard.peripherals[src] = msg.type  # type: ignore[attr-defined]
    return heard


def mav_type_name(mav_type: int) -> str:
    """What a component's HEARTBEAT says it is: "GIMBAL" for MAV_TYPE_GIMBAL (26)."""
    entry = _MAV_TYPES.get(mav_type)
    return entry.name.removeprefix("MAV_TYPE_") if entry is not None else f"MAV_TYPE {mav_type}"


def read_tlog(
    path: Path | str, *, dialect: ModuleType | None = None, system_id: int | None = None
) -> TlogContents:
    """Read a whole tlog into core events.  Raises UserError only when the file is missing/unreadable.

    Only messages from one MAVLink sender, a (system, component), become events, as on the live
    link (`mavlink.TelemetrySources`): the system `system_id`, or by default the one whose
    component (below) sent the most attitude/position messages (a tie: the first heard), and of
    that system its best component (`_Heard.rank`: an autopilot HEARTBEAT, then the most).  A tlog also holds what the ground station sent (its
    HEARTBEATs, TIMESYNC replies on *its* clock); a second vehicle's positions must never be mixed
    into ours, nor a gimbal's or a companion's of our own system: a gimbal (component 154) sending
    ATTITUDE at the autopilot's rate was 25 px of ego-motion error with every frame "ok".
    """
    p = Path(path)
    data = _read_bytes(p)
    framing = FramingStats()
    decoder = MavlinkStreamDecoder(dialect)
    counts: Counter[str] = Counter()
    rejected: Counter[str] = Counter()
    events: list[TelemetryEvent] = []
    first = last = None
    decoded_all: list[tuple[object, int]] = []
    for recv_us, packet in _iter_records(data, framing):
        first = recv_us if first is None else min(first, recv_us)
        last = recv_us if last is None else max(last, recv_us)
        decoded = decoder.decode_packet(packet, recv_us)
        if decoded is not None:
            decoded_all.append(decoded)
    heard = _hear(decoded_all)
    best: dict[int, Source] = {s: b for s in dict.fromkeys(src[0] for src in heard.votes)
                               if (b := heard.best_of(s)) is not None}
    if system_id is not None:
        lock = best.get(system_id)
        vehicle = system_id
    else:  # between systems (vehicles) the count alone, as before: the louder vehicle wins
        lock = max(best.values(), key=heard.votes.__getitem__) if best else None
        vehicle = lock[0] if lock is not None else None
    component = lock[1] if lock is not None else None  # None: none of `vehicle` (nothing to pick)
    tied = () if system_id is not None or lock is None else tuple(
        s for s, b in best.items() if s != vehicle and heard.votes[b] == heard.votes[lock])
    others = 0
    ignored: Counter[int] = Counter()
    for msg, recv_us in decoded_all:
        mtype = msg.get_type()  # type: ignore[attr-defined]
        if msg.get_srcSystem() != vehicle:  # type: ignore[attr-defined]
            others += 1
            continue
        if component is not None and msg.get_srcComponent() != component:  # type: ignore[attr-defined]
            others += 1
            if mtype in HANDLED_TYPES:
                ignored[msg.get_srcComponent()] += 1  # type: ignore[attr-defined]
            continue
        counts[mtype] += 1
        # the recorder (MAVProxy, QGroundControl) sends TIMESYNC requests itself and stamps the tlog on
        # its own clock: a reply echoing a recent ts1 answers it (a round-trip sample on that clock)
        ev = event_from_message(msg, recv_us, timesync_replies=True)
        if ev is not None:
            events.append(ev)
        elif mtype in HANDLED_TYPES:
            rejected[mtype] += 1
    events.sort(key=lambda e: e.recv_us)  # list.sort is stable
    ds = decoder.stats
    stats = TlogStats(
        records=framing.records,
        skipped_bytes=framing.skipped_bytes,
        resyncs=framing.resyncs,
        truncated_tail_bytes=framing.truncated_tail_bytes,
        packets=ds.packets,
        unknown=ds.unknown,
        bad_crc=ds.bad_crc,
        bad_data=ds.bad_data,
    )
    raw = raw_mavlink_packets(data, dialect) if not decoded_all else 0
    unset = _unset_clock_records(data, dialect) if not decoded_all else (0, None)
    # the systems, ranked as the vote ranks them (sorted is stable: a tie keeps the first heard)
    ranked = sorted(best, key=lambda s: heard.votes[best[s]], reverse=True)
    return TlogContents(
        path=p,
        events=tuple(events),
        message_counts=dict(counts),
        rejected_counts=dict(rejected),
        stats=stats,
        first_recv_us=first,
        last_recv_us=last,
        system_id=vehicle,
        other_system_messages=others,
        size_bytes=len(data),
        head_bytes=bytes(data[:8]),
        raw_stream_packets=raw,
        system_messages=dict(heard.per_system),
        vehicle_messages={s: heard.votes[best[s]] for s in ranked},
        component_id=component,
        autopilot=lock in heard.autopilots,
        tied_systems=tied,
        ignored_components={c: (n, heard.peripherals.get((vehicle, c))) for c, n in ignored.items()},
        unset_clock_records=unset[0],
        unset_clock_first_us=unset[1],
    )
