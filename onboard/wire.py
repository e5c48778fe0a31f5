"""Sans-I/O codec for the ground link (shared by `onboard` and `groundstation`).

Theory of operation
-------------------
Bytes in, messages out; messages in, bytes out.  Nothing here touches a socket or a clock, so the
sender (`onboard.adapters.downlink`) and the receiver (the ground station) are thin shells around it
and tests push datagrams through a fake link (loss, reorder, duplicates, garbage).

Every datagram is at most ``MAX_DATAGRAM_BYTES`` (1200: fits any IPv4/IPv6 path MTU, no IP
fragmentation) and reads::

    magic b"TT" | version u8 | kind u8 | seq u32 | payload ... | crc32 u32      (little-endian)

`seq` is one counter per sender over all kinds (wraps at 2**32); the receiver uses it to count loss,
reordering and duplicates (duplicates are dropped).  The CRC32 covers everything before it, so
garbage and corrupted datagrams are counted and dropped, never decoded.

Kinds
- RESULT: compact JSON of the results.jsonl fields (`FrameResult.to_json_dict()`) plus a pose
  summary (`height_m`, `yaw_rad`, `lat_deg`, `lon_deg`), `budget_flags` and `latency_ms`.  When the
  object list would not fit, trailing objects are dropped and `objects_dropped` says how many.
- PREVIEW: a low-rate JPEG of a frame split into fragments (header: frame u32, t_us u64,
  fragment index u16, fragment count u16).  The receiver reassembles in a bounded buffer; latest
  wins: a completed frame discards every older incomplete one, fragments older than the last
  completed frame are ignored.
- STATUS: link/health JSON (fps, budget misses, dropped frames, log state and alarm; optional:
  latency p50/p99 over the last second, what the frame budget runs now, background-skipped frames,
  and the camera's image size so the ground can scale boxes without CAMERA_INFORMATION).

Public API
    WireEncoder().result(ResultMessage) -> bytes
    WireEncoder().preview(PreviewMessage) -> list[bytes]
    WireEncoder().status(StatusMessage) -> bytes
    encode_result(msg, seq) / encode_preview(msg, seq) / encode_status(msg, seq)   (explicit seq)
    result_message(FrameResult, *, lat_deg, lon_deg, budget_flags, latency_ms) -> ResultMessage
    WireDecoder().feed(datagram: bytes) -> list[ResultMessage | PreviewMessage | StatusMessage]
    WireDecoder().stats -> LinkStats   (received, bad, lost, reordered, duplicates, previews ...)
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import dataclass, field
from typing import Union

from onboard.core.types import FrameResult

MAGIC = b"TT"
VERSION = 1
MAX_DATAGRAM_BYTES = 1200

KIND_RESULT = 1
KIND_PREVIEW = 2
KIND_STATUS = 3

_HEADER = struct.Struct("<2sBBI")  # magic, version, kind, seq
_CRC = struct.Struct("<I")
_PREVIEW = struct.Struct("<IQHH")  # frame, t_us, fragment index, fragment count
_OVERHEAD = _HEADER.size + _CRC.size
PREVIEW_FRAGMENT_BYTES = MAX_DATAGRAM_BYTES - _OVERHEAD - _PREVIEW.size
MAX_PREVIEW_FRAGMENTS = 512  # ~ 575 kB: far above any low-rate preview; bounds reassembly
_SEQ_MOD = 1 << 32


# --------------------------------------------------------------------------------------------
# Messages


@dataclass(frozen=True, slots=True)
class ResultMessage:
    """One frame's results as the ground station sees them (boxes as [x, y, w, h] pixels)."""

    frame: int
    t_us: int
    prev_from_cur: tuple[float, ...] | None
    track: tuple[float, float, float, float] | None
    score: float | None
    window: tuple[float, float, float, float] | None
    objects: tuple[tuple[float, float, float, float], ...]
    ms: float
    status: str
    height_m: float | None = None
    yaw_rad: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    budget_flags: tuple[str, ...] = ()
    latency_ms: float | None = None
    objects_dropped: int = 0


@dataclass(frozen=True, slots=True, eq=True)
class PreviewMessage:
    """A whole preview JPEG (the encoder splits it, the decoder hands it back whole)."""

    frame: int
    t_us: int
    jpeg: bytes = field(repr=False)


@dataclass(frozen=True, slots=True)
class StatusMessage:
    """Link and health summary, sent about once a second."""

    t_us: int
    fps: float
    budget_misses: int
    dropped_frames: int
    log_state: str  # "recording", "off", "stopped: <why>"
    log_alarm: bool
    log_dropped: int = 0
    latency_p50_ms: float | None = None  # capture -> result published, over the last second
    latency_p99_ms: float | None = None
    budget_mode: str = ""  # "full", "no registration", "thinning", "tracker only"
    background_skipped: int = 0
    width_px: int = 0  # camera image size (0: not said)
    height_px: int = 0


Message = Union[ResultMessage, PreviewMessage, StatusMessage]


def _box(v) -> tuple[float, float, float, float] | None:
    return None if v is None else tuple(float(x) for x in v)  # type: ignore[return-value]


def result_message(
    result: FrameResult,
    *,
    lat_deg: float | None = None,
    lon_deg: float | None = None,
    budget_flags: tuple[str, ...] = (),
    latency_ms: float | None = None,
) -> ResultMessage:
    """Build the RESULT message from an engine result (same rounding as results.jsonl)."""
    d = result.to_json_dict()
    pose = result.pose
    return ResultMessage(
        frame=d["frame"],
        t_us=d["t_us"],
        prev_from_cur=None if d["prev_from_cur"] is None else tuple(d["prev_from_cur"]),
        track=_box(d["track"]),
        score=d["score"],
        window=_box(d["window"]),
        objects=tuple(_box(b) for b in d["objects"]),  # type: ignore[misc]
        ms=d["ms"],
        status=d["status"],
        height_m=None if pose is None else float(pose.height_m),
        yaw_rad=None if pose is None else float(pose.yaw_rad),
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        budget_flags=tuple(budget_flags),
        latency_ms=latency_ms,
    )


# --------------------------------------------------------------------------------------------
# Encoding


def _frame(kind: int, seq: int, payload: bytes) -> bytes:
    body = _HEADER.pack(MAGIC, VERSION, kind, seq % _SEQ_MOD) + payload
    return body + _CRC.pack(zlib.crc32(body))


def _json(d: dict) -> bytes:
    # allow_nan=False: NaN is not JSON; the encoder maps non-finite floats to None first
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def _finite(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _result_dict(m: ResultMessage, objects: tuple, dropped: int) -> dict:
    return {
        "frame": int(m.frame),
        "t_us": int(m.t_us),
        "prev_from_cur": None
        if m.prev_from_cur is None
        else [_finite(v) for v in m.prev_from_cur],
        "track": None if m.track is None else [_finite(v) for v in m.track],
        "score": _finite(m.score),
        "window": None if m.window is None else [_finite(v) for v in m.window],
        "objects": [[_finite(v) for v in b] for b in objects],
        "ms": _finite(m.ms),
        "status": m.status,
        "height_m": _finite(m.height_m),
        "yaw_rad": _finite(m.yaw_rad),
        "lat_deg": _finite(m.lat_deg),
        "lon_deg": _finite(m.lon_deg),
        "budget_flags": list(m.budget_flags),
        "latency_ms": _finite(m.latency_ms),
        "objects_dropped": int(m.objects_dropped) + dropped,
    }


def encode_result(msg: ResultMessage, seq: int) -> bytes:
    """RESULT datagram (≤ MAX_DATAGRAM_BYTES): drops trailing objects, then truncates the status
    text, until it fits; `objects_dropped` counts the objects left out."""
    objects = tuple(msg.objects)
    status = msg.status
    room = MAX_DATAGRAM_BYTES - _OVERHEAD
    payload = _json(_result_dict(msg, objects, 0))
    if len(payload) > room and objects:
        # binary search the number of objects that fit
        lo, hi = 0, len(objects)
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if len(_json(_result_dict(msg, objects[:mid], len(objects) - mid))) <= room:
                lo = mid
            else:
                hi = mid - 1
        payload = _json(_result_dict(msg, objects[:lo], len(objects) - lo))
        objects = objects[:lo]
    cut = len(status)
    while len(payload) > room and cut > 0:
        # each character is at least one byte: cutting `excess` characters is enough (+ "...")
        cut = max(0, cut - max(1, len(payload) - room))
        d = _result_dict(msg, objects, len(msg.objects) - len(objects))
        d["status"] = status[:cut] + "..."
        payload = _json(d)
    if len(payload) > room:
        raise ValueError(f"result for frame {msg.frame} cannot fit one datagram")
    return _frame(KIND_RESULT, seq, payload)


def encode_status(msg: StatusMessage, seq: int) -> bytes:
    d = {
        "t_us": int(msg.t_us),
        "fps": _finite(msg.fps),
        "budget_misses": int(msg.budget_misses),
        "dropped_frames": int(msg.dropped_frames),
        "log_state": msg.log_state[:200],
        "log_alarm": bool(msg.log_alarm),
        "log_dropped": int(msg.log_dropped),
        "latency_p50_ms": _finite(msg.latency_p50_ms),
        "latency_p99_ms": _finite(msg.latency_p99_ms),
        "budget_mode": msg.budget_mode[:40],
        "background_skipped": int(msg.background_skipped),
        "width_px": int(msg.width_px),
        "height_px": int(msg.height_px),
    }
    return _frame(KIND_STATUS, seq, _json(d))


def encode_preview(msg: PreviewMessage, seq: int) -> list[bytes]:
    """PREVIEW fragments with consecutive sequence numbers starting at `seq`."""
    data = bytes(msg.jpeg)
    count = max(1, -(-len(data) // PREVIEW_FRAGMENT_BYTES))
    if count > MAX_PREVIEW_FRAGMENTS:
        raise ValueError(
            f"preview of {len(data)} bytes needs {count} fragments (max {MAX_PREVIEW_FRAGMENTS})"
        )
    out = []
    for i in range(count):
        part = data[i * PREVIEW_FRAGMENT_BYTES : (i + 1) * PREVIEW_FRAGMENT_BYTES]
        head = _PREVIEW.pack(msg.frame % _SEQ_MOD, msg.t_us, i, count)
        out.append(_frame(KIND_PREVIEW, seq + i, head + part))
    return out


class WireEncoder:
    """Holds the sender's sequence counter (one counter over all kinds)."""

    def __init__(self, first_seq: int = 0) -> None:
        self.next_seq = first_seq % _SEQ_MOD

    def _take(self, n: int = 1) -> int:
        s = self.next_seq
        self.next_seq = (s + n) % _SEQ_MOD
        return s

    def result(self, msg: ResultMessage) -> bytes:
        return encode_result(msg, self._take())

    def status(self, msg: StatusMessage) -> bytes:
        return encode_status(msg, self._take())

    def preview(self, msg: PreviewMessage) -> list[bytes]:
        frags = encode_preview(msg, self.next_seq)
        self._take(len(frags))
        return frags


# --------------------------------------------------------------------------------------------
# Decoding


@dataclass(slots=True)
class LinkStats:
    """What the receiver saw.  `lost` is net of late arrivals (a reordered datagram first counts
    as lost, then is taken back)."""

    received: int = 0
    bad: int = 0
    lost: int = 0
    reordered: int = 0
    duplicates: int = 0
    restarts: int = 0
    previews: int = 0
    previews_incomplete: int = 0


_DUP_WINDOW = 4096  # sequence numbers remembered for duplicate/reorder detection
# Duplicates in a row that mean the sender started its numbering again (a link duplicates a
# datagram now and then, not dozens on end): a restarted sender that numbered from where an old
# session had been would be dropped until it passed the old session's last number.
_RESTART_DUPLICATES = 32


def _opt_float(v) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("not a number")
    return float(v)


def _opt_box(v) -> tuple[float, float, float, float] | None:
    if v is None:
        return None
    if not isinstance(v, list) or len(v) != 4:
        raise ValueError("box must be 4 numbers")
    return tuple(_opt_float(x) for x in v)  # type: ignore[return-value]


def _int(v) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError("not an int")
    return v


def _str(v) -> str:
    if not isinstance(v, str):
        raise ValueError("not a string")
    return v


def _parse_result(d: dict) -> ResultMessage:
    pfc = d["prev_from_cur"]
    if pfc is not None and (not isinstance(pfc, list) or len(pfc) != 9):
        raise ValueError("prev_from_cur must be 9 numbers")
    objects = d["objects"]
    if not isinstance(objects, list):
        raise ValueError("objects must be a list")
    flags = d.get("budget_flags", [])
    if not isinstance(flags, list):
        raise ValueError("budget_flags must be a list")
    return ResultMessage(
        frame=_int(d["frame"]),
        t_us=_int(d["t_us"]),
        prev_from_cur=None if pfc is None else tuple(_opt_float(v) for v in pfc),  # type: ignore[misc]
        track=_opt_box(d["track"]),
        score=_opt_float(d["score"]),
        window=_opt_box(d["window"]),
        objects=tuple(_opt_box(b) for b in objects),  # type: ignore[misc]
        ms=_opt_float(d["ms"]),  # type: ignore[arg-type]
        status=_str(d["status"]),
        height_m=_opt_float(d.get("height_m")),
        yaw_rad=_opt_float(d.get("yaw_rad")),
        lat_deg=_opt_float(d.get("lat_deg")),
        lon_deg=_opt_float(d.get("lon_deg")),
        budget_flags=tuple(_str(f) for f in flags),
        latency_ms=_opt_float(d.get("latency_ms")),
        objects_dropped=_int(d.get("objects_dropped", 0)),
    )


def _parse_status(d: dict) -> StatusMessage:
    return StatusMessage(
        t_us=_int(d["t_us"]),
        fps=_opt_float(d["fps"]),  # type: ignore[arg-type]
        budget_misses=_int(d["budget_misses"]),
        dropped_frames=_int(d["dropped_frames"]),
        log_state=_str(d["log_state"]),
        log_alarm=bool(d["log_alarm"]),
        log_dropped=_int(d.get("log_dropped", 0)),
        latency_p50_ms=_opt_float(d.get("latency_p50_ms")),
        latency_p99_ms=_opt_float(d.get("latency_p99_ms")),
        budget_mode=_str(d.get("budget_mode", "")),
        background_skipped=_int(d.get("background_skipped", 0)),
        width_px=_int(d.get("width_px", 0)),
        height_px=_int(d.get("height_px", 0)),
    )


class WireDecoder:
    """Receiver side: `feed(datagram) -> [messages]`; never raises on bad input.

    `max_previews_in_flight` bounds the reassembly buffer (frames with fragments outstanding).
    """

    def __init__(self, *, max_previews_in_flight: int = 3) -> None:
        self.stats = LinkStats()
        self._max_seq: int | None = None
        self._seen: set[int] = set()
        self._seen_order: list[int] = []
        self._duplicate_run = 0  # duplicates since the last datagram accepted
        self._max_in_flight = max(1, max_previews_in_flight)
        # frame -> (t_us, count, {index: bytes})
        self._partial: dict[int, tuple[int, int, dict[int, bytes]]] = {}
        self._last_preview: int | None = None

    # -- sequence bookkeeping ----------------------------------------------------------------
    def _remember(self, seq: int) -> None:
        self._seen.add(seq)
        self._seen_order.append(seq)
        if len(self._seen_order) > 2 * _DUP_WINDOW:
            old = self._seen_order[:-_DUP_WINDOW]
            self._seen_order = self._seen_order[-_DUP_WINDOW:]
            self._seen.difference_update(old)
            self._seen.update(self._seen_order)

    def _accept_seq(self, seq: int) -> bool:
        """False for a duplicate.  Updates loss / reorder counts."""
        if self._max_seq is None:
            self._max_seq = seq
            self._remember(seq)
            return True
        if seq in self._seen:
            self.stats.duplicates += 1
            self._duplicate_run += 1
            if self._duplicate_run >= _RESTART_DUPLICATES:
                self._restart(seq)
                return True
            return False
        self._duplicate_run = 0
        diff = (seq - self._max_seq) % _SEQ_MOD
        if diff >= _SEQ_MOD // 2:
            diff -= _SEQ_MOD  # signed distance
        if diff > 0:
            if diff > 1 << 20:  # a jump this large is a sender restart, not loss
                self._restart(seq)
                return True
            self.stats.lost += diff - 1
            self._max_seq = seq
        elif -diff <= _DUP_WINDOW:
            self.stats.reordered += 1
            self.stats.lost = max(0, self.stats.lost - 1)
        else:
            self._restart(seq)
            return True
        self._remember(seq)
        return True

    def _restart(self, seq: int) -> None:
        self.stats.restarts += 1
        self._duplicate_run = 0
        self._max_seq = seq
        self._seen.clear()
        self._seen_order.clear()
        self._partial.clear()
        self._last_preview = None
        self._remember(seq)

    # -- datagrams ---------------------------------------------------------------------------
    def feed(self, datagram: bytes) -> list[Message]:
        self.stats.received += 1
        try:
            return self._feed(bytes(datagram))
        except (ValueError, KeyError, TypeError, struct.error, UnicodeDecodeError, RecursionError):
            self.stats.bad += 1
            return []

    def _feed(self, data: bytes) -> list[Message]:
        if len(data) < _OVERHEAD or len(data) > MAX_DATAGRAM_BYTES:
            raise ValueError("bad size")
        magic, version, kind, seq = _HEADER.unpack_from(data)
        if magic != MAGIC or version != VERSION:
            raise ValueError("not ours")
        (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
        if crc != zlib.crc32(data[: -_CRC.size]):
            raise ValueError("crc")
        payload = data[_HEADER.size : -_CRC.size]
        # parse before touching sequence state so a bad datagram changes nothing but `bad`
        if kind == KIND_RESULT:
            msg: Message | None = _parse_result(self._dict(payload))
        elif kind == KIND_STATUS:
            msg = _parse_status(self._dict(payload))
        elif kind == KIND_PREVIEW:
            frame, t_us, index, count = _PREVIEW.unpack_from(payload)
            if count == 0 or count > MAX_PREVIEW_FRAGMENTS or index >= count:
                raise ValueError("bad fragment")
            if not self._accept_seq(seq):
                return []
            done = self._fragment(frame, t_us, index, count, payload[_PREVIEW.size :])
            return [] if done is None else [done]
        else:
            raise ValueError("unknown kind")
        if not self._accept_seq(seq):
            return []
        return [msg]

    @staticmethod
    def _dict(payload: bytes) -> dict:
        d = json.loads(payload.decode())
        if not isinstance(d, dict):
            raise ValueError("payload is not an object")
        return d

    def _fragment(
        self, frame: int, t_us: int, index: int, count: int, part: bytes
    ) -> PreviewMessage | None:
        if self._last_preview is not None and frame <= self._last_preview:
            return None  # older than what the operator already sees: latest wins
        entry = self._partial.get(frame)
        if entry is None or entry[1] != count or entry[0] != t_us:
            if entry is None and len(self._partial) >= self._max_in_flight:
                oldest = min(self._partial)
                if oldest > frame:
                    return None
                del self._partial[oldest]
                self.stats.previews_incomplete += 1
            entry = (t_us, count, {})
            self._partial[frame] = entry
        entry[2][index] = part
        if len(entry[2]) < count:
            return None
        jpeg = b"".join(entry[2][i] for i in range(count))
        for f in [f for f in self._partial if f <= frame]:
            if f != frame:
                self.stats.previews_incomplete += 1
            del self._partial[f]
        self._last_preview = frame
        self.stats.previews += 1
        return PreviewMessage(frame=frame, t_us=t_us, jpeg=jpeg)
