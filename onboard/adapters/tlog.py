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
or — the common slip — a raw MAVLink byte stream saved as ``.tlog``, without the timestamps.  The
framer cannot tell that from garbage (no plausible timestamp anywhere), so the bytes are then read
once more as a bare stream by pymavlink's own parser: packets with a good CRC there mean a raw stream.

Receive times are the *ground station's* clock; in a recording they are the companion time base
(DESIGN.md "external recording").  Events are sorted by receive time (stable) because ground stations
interleave what they sent with what they received and their timestamps are not always monotonic.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Iterable, Iterator

from onboard.core.types import TelemetryEvent
from onboard.errors import UserError

from .mavlink_decode import HANDLED_TYPES, VEHICLE_TYPES, MavlinkStreamDecoder, event_from_message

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


@dataclass(frozen=True, slots=True)
class TlogContents:
    """Everything read from one tlog.

    `events` are the core telemetry events of the vehicle `system_id`, sorted by `recv_us` (stable);
    `message_counts` counts every decoded message of that system by type; `rejected_counts` counts
    its telemetry messages whose values were invalid (e.g. no position yet, out-of-range rangefinder)
    and gave no event; `other_system_messages` counts what other systems (ground stations, other
    vehicles) sent, which gives no events.  `system_messages` counts the decoded messages of every
    system id, `vehicle_messages` their attitude/position messages (the vote that picks the
    vehicle): a second vehicle on the link is told apart from the ground station by these, so a
    replay can say which one it took (a vote lost to a vehicle sending twice the rate was silent).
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

    @property
    def vehicle_systems(self) -> tuple[int, ...]:
        """The system ids that sent attitude/position, most messages first (as the vote ranks them)."""
        return tuple(s for s, _ in Counter(self.vehicle_messages).most_common())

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
        if self.raw_stream_packets >= RAW_STREAM_MIN_PACKETS:
            return (f"{head} ({self.stats.records} tlog records): it looks like a raw MAVLink stream "
                    f"({self.raw_stream_packets} packets parse as one in its first "
                    f"{min(self.size_bytes, RAW_PROBE_BYTES)} bytes) without the 8-byte big-endian "
                    "Unix-microsecond timestamp a tlog has before each packet")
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




def _system_votes(msgs: list[tuple[object, int]]) -> tuple[Counter[int], Counter[int]]:
    """(messages per system id, attitude/position messages per system id)."""
    everything: Counter[int] = Counter()
    votes: Counter[int] = Counter()
    for msg, _ in msgs:
        src = msg.get_srcSystem()  # type: ignore[attr-defined]
        everything[src] += 1
        if msg.get_type() in VEHICLE_TYPES:  # type: ignore[attr-defined]
            votes[src] += 1
    return everything, votes


def _vehicle_system(votes: Counter[int]) -> int | None:
    """The system id that sent the most attitude/position messages (the vehicle we fly)."""
    return votes.most_common(1)[0][0] if votes else None


def read_tlog(
    path: Path | str, *, dialect: ModuleType | None = None, system_id: int | None = None
) -> TlogContents:
    """Read a whole tlog into core events.  Raises UserError only when the file is missing/unreadable.

    Only messages from one MAVLink system become events: `system_id`, or by default the one that sent
    the most attitude/position messages.  A tlog also holds what the ground station sent (its
    HEARTBEATs, TIMESYNC replies on *its* clock), and a second vehicle's positions must never be
    mixed into ours.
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
    per_system, votes = _system_votes(decoded_all)
    vehicle = system_id if system_id is not None else _vehicle_system(votes)
    others = 0
    for msg, recv_us in decoded_all:
        if msg.get_srcSystem() != vehicle:  # type: ignore[attr-defined]
            others += 1
            continue
        mtype = msg.get_type()  # type: ignore[attr-defined]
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
        raw_stream_packets=raw,
        system_messages=dict(per_system),
        vehicle_messages=dict(votes),
    )
