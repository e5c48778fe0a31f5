"""Read a flight log written by :mod:`onboard.adapters.mcap_log` back into engine inputs.

Theory of operation
-------------------
A log whose summary section can be trusted (it ends with MCAP's footer, the summary's CRC matches, it
indexes every chunk, attachment and metadata record) is read by that index, record by record in file
order: a damaged chunk (bad CRC, does not decompress, bad records) or attachment is skipped and named
(`McapFlight.damage`, how many inputs of which kind went with it, from the chunk's message index), and
the chunks after it are read as usual.  Any other log (one cut by a power loss has no summary or
footer) is read sequentially with mcap's ``StreamReader`` (CRCs checked): reading stops at the first
incomplete or corrupt record, so a truncated log yields everything up to its last complete chunk
(`McapFlight.cut_short` names a file that ends without its footer).

Inputs come back in engine-input sequence order (the MCAP ``sequence`` field the logger stamps on each
input; one writer writes them in that order, and the reader checks it).  Each input becomes what the
live engine was fed:

- ``/mavlink/raw`` bytes go through the same decoder the live service uses
  (:class:`onboard.adapters.mavlink_decode.MavlinkStreamDecoder` ``.feed`` then ``event_from_message``),
  so the telemetry events appear at the same place in the stream;
- ``/engine/telemetry`` JSON becomes the TelemetryEvent it was;
- ``/camera/image`` + ``/camera/frame`` become a :class:`ReplayFrame` (the decoded JPEG, the WorkPlan
  the live engine used, and whether the pixels' CRC matches what the live engine saw);
- a ``/camera/frame`` marked corrupt becomes a ``recording.CorruptFrame`` (fed as
  ``Engine.report_corrupt_frame``);
- ``/operator/command`` becomes SelectTarget / StopTracking.

Public API
    flight_files(path) -> list[Path]                     the file and its rotations, in order
    read_flight_mcap(path, keep_results=True) -> McapFlight
                                                         camera, config, logged results, counts
    iter_engine_inputs(path) -> Iterator[ReplayFrame | CorruptFrame | TelemetryEvent | Command]
    feed_engine(engine, item) -> list[FrameResult]       dispatch one input like the live service
    replay_mcap(path, *, engine_factory) -> list[FrameResult]
    replay_mcap_file(path, options, *, on_result=None, progress=False, keep_results=True)
                                                         the CLI's replay: config from the log
                                                         (-> list[FrameResult]; [] unless kept)
    engine_config_from_log(config, override=None) -> EngineConfig
    result_mismatches(replayed, logged) -> list[str]     all fields but "ms" and "latency_ms"
"""

from __future__ import annotations

import io
import json
import os
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC

from onboard.adapters.mcap_log import (
    ENGINE_RECORD_COMPLETE,
    ENGINE_RECORD_KEY,
    TELEMETRY_TYPES,
    TIMESYNC_REPLIES_KEY,
    TOPIC_COMMAND,
    TOPIC_FRAME,
    TOPIC_IMAGE,
    TOPIC_MAVLINK,
    TOPIC_RESULTS,
    TOPIC_TELEMETRY,
    decode_jpeg,
    pixels_crc32,
)
from onboard.adapters.recording import CorruptFrame  # the same type the recording reader yields
from onboard.core.timebase import TimebaseConfig
from onboard.core.types import Box, CameraModel, Frame, FrameResult, SelectTarget, StopTracking
from onboard.errors import UserError


@dataclass(frozen=True, slots=True)
class ReplayFrame:
    """A logged frame: `plan` is the WorkPlan fields the live engine used (None: plain feed);
    `notes` the status notes the service added (None: a log from before they were logged)."""

    frame: Frame
    plan: dict | None
    pixels_match: bool
    notes: tuple[str, ...] | None = None


@dataclass(frozen=True, slots=True)
class McapFlight:
    files: tuple[Path, ...]
    camera: CameraModel | None
    config: dict
    metadata: dict
    results: tuple[dict, ...] = field(repr=False)  # () when read with keep_results=False
    input_count: int
    complete: bool  # every file was read to its end (no truncation, no damage that stopped the read)
    # what a damaged log lost, a sentence each, in file order (a skipped chunk: which, why, its inputs)
    damage: tuple[str, ...] = ()
    cut_short: tuple[Path, ...] = ()  # the files that end without MCAP's footer (truncated)
    # capture times (µs) of the camera frames that damaged chunks held, where their index says
    lost_frames_us: tuple[int, ...] = ()
    # of the logged results, kept whether or not the rows are: how many, and the lowest and
    # highest frame number among them (None: no result numbers a frame)
    result_count: int = 0
    result_frames: tuple[int, int] | None = None


def _check_roi_frame(roi_frame: int | None, flight: McapFlight) -> None:
    """A replay-time ROI on a frame past the flight's last result would select nothing, silently."""
    if roi_frame is None or flight.result_frames is None:
        return
    first, last = flight.result_frames
    if not first <= roi_frame <= last:
        raise UserError(f"--roi-frame {roi_frame} is not a frame of the log: its results number "
                        f"frames {first}..{last}")


def flight_files(path: str | Path) -> list[Path]:
    """`NAME.mcap` then `NAME_001.mcap`, `NAME_002.mcap` … as the logger rotates them."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{p} is a folder, not an MCAP log (the service writes "
                        f"flight-YYYYMMDD-HHMMSS.mcap into its [log] dir)")
    if not p.is_file():
        raise UserError(f"no such MCAP log: {p}")
    m = re.fullmatch(r"(.*)_(\d{3})", p.stem)
    if m:  # a rotation was named: replay just that file
        return [p]
    out = [p]
    n = 1
    while (q := p.with_name(f"{p.stem}_{n:03d}{p.suffix}")).is_file():
        out.append(q)
        n += 1
    return out


@dataclass(slots=True)
class _Scan:
    complete: bool = True
    camera: CameraModel | None = None
    config: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    damage: list[str] = field(default_factory=list)
    cut_short: list[Path] = field(default_factory=list)
    lost_frames_us: set[int] = field(default_factory=set)  # capture times of frames in damaged chunks


_RECORD_LIMIT = 1 << 30
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
# what an input topic's messages are called in a damaged chunk's note; the image and the frame record
# of one camera frame share its log time (`McapLogger.log_frame`), so a frame counts once
_INPUT_KINDS = ((TOPIC_FRAME, "camera frame"), (TOPIC_MAVLINK, "MAVLink read"),
                (TOPIC_TELEMETRY, "telemetry event"), (TOPIC_COMMAND, "operator command"))


class _Damaged(Exception):
    """A record found damaged by a check of our own (its own text says how)."""


def _counted(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


def _why(exc: BaseException) -> str:
    """Why a record could not be read, in words (deterministic: from the exception alone)."""
    if isinstance(exc, CRCValidationError):
        return "its CRC does not match its data"
    if isinstance(exc, _Damaged):
        return str(exc)
    if type(exc).__module__.startswith("zstandard") or "lz4" in type(exc).__module__:
        return f"it does not decompress: {exc}"
    return f"its records do not parse: {type(exc).__name__}" + (f": {exc}" if str(exc) else "")


def _usable_summary(f: Any, size: int) -> tuple[bool, Summary | None]:
    """(whether the file ends with MCAP's footer and closing magic, its summary when it can be
    trusted to read the data section by: the summary's CRC matches, every chunk it indexes lies
    in the data section, and it indexes every chunk, attachment and metadata record)."""
    tail_size = _FOOTER_SIZE + len(MCAP0_MAGIC)
    if size < len(MCAP0_MAGIC) + tail_size:
        return False, None
    f.seek(size - tail_size)
    tail = f.read(tail_size)
    if tail[-len(MCAP0_MAGIC):] != MCAP0_MAGIC or tail[0] != Opcode.FOOTER:
        return False, None
    try:
        footer = next(StreamReader(io.BytesIO(tail[:_FOOTER_SIZE]), skip_magic=True).records)
    except Exception:  # noqa: BLE001 - a footer that does not parse is no footer
        return False, None
    if not isinstance(footer, Footer):
        return False, None
    data_end = size - tail_size  # where the footer starts
    if not len(MCAP0_MAGIC) < footer.summary_start < data_end:
        return True, None
    if footer.summary_crc:
        f.seek(footer.summary_start)
        covered = f.read(data_end + _FOOTER_SIZE - 4 - footer.summary_start)  # through the footer's
        if zlib.crc32(covered) != footer.summary_crc:                          # summary_offset_start
            return True, None
    try:
        f.seek(0)
        summary = SeekingReader(f, record_size_limit=_RECORD_LIMIT).get_summary()
    except Exception:  # noqa: BLE001 - an unreadable summary: read the data section in sequence
        return True, None
    if summary is None or not summary.chunk_indexes:
        return True, None
    stats = summary.statistics
    if stats is not None and (stats.chunk_count != len(summary.chunk_indexes)
                              or stats.attachment_count != len(summary.attachment_indexes)
                              or stats.metadata_count != len(summary.metadata_indexes)):
        return True, None  # records the index does not point to would be missed
    for index in (*summary.chunk_indexes, *summary.attachment_indexes, *summary.metadata_indexes):
        offset, length = ((index.chunk_start_offset, index.chunk_length) if isinstance(index, ChunkIndex)
                          else (index.offset, index.length))
        if not (len(MCAP0_MAGIC) <= offset and offset + length <= footer.summary_start):
            return True, None
    return True, summary


def _record_at(f: Any, offset: int, length: int, kind: type) -> tuple[Any, bytes]:
    """The one record of type `kind` that fills `length` bytes at `offset`, and those bytes."""
    f.seek(offset)
    data = f.read(length)
    if len(data) != length:
        raise _Damaged("it runs past the end of the file")
    stream = io.BytesIO(data)
    try:
        rec = next(StreamReader(stream, skip_magic=True, emit_chunks=True,
                                record_size_limit=_RECORD_LIMIT).records)
    except Exception as exc:  # noqa: BLE001
        raise _Damaged(f"its record does not parse ({type(exc).__name__})") from None
    if not isinstance(rec, kind) or stream.tell() != length:
        raise _Damaged(f"it is not one {kind.__name__} record of {length} bytes")
    return rec, data


def _chunk_inputs(f: Any, ci: ChunkIndex, channels: dict[int, Channel]) -> tuple[str, set[int]]:
    """`its K inputs (…)` of a chunk, from the message index records after it (says so when those
    are damaged too), and the log times (ns) of the camera frames it held."""
    unknown = "its inputs, how many unknown (its message index is damaged too),", set()
    if not ci.message_index_offsets:
        return "no inputs (it holds no messages),", set()
    start = min(ci.message_index_offsets.values())
    f.seek(start)
    block = f.read(ci.message_index_length)
    stream = io.BytesIO(block)
    found: dict[int, MessageIndex] = {}
    try:
        records = StreamReader(stream, skip_magic=True, record_size_limit=_RECORD_LIMIT).records
        while stream.tell() < len(block):
            rec = next(records)
            if not isinstance(rec, MessageIndex):
                return unknown
            found[rec.channel_id] = rec
    except Exception:  # noqa: BLE001
        return unknown
    if set(found) != set(ci.message_index_offsets) or any(
            cid not in channels or any(o >= ci.uncompressed_size for _, o in mi.records)
            for cid, mi in found.items()):
        return unknown
    times: dict[str, set[int]] = {}
    for cid, mi in found.items():
        topic = channels[cid].topic
        topic = TOPIC_FRAME if topic == TOPIC_IMAGE else topic
        times.setdefault(topic, set()).update(t for t, _ in mi.records)
    counts: dict[str, int] = {TOPIC_FRAME: len(times.get(TOPIC_FRAME, ()))}
    for cid, mi in found.items():
        topic = channels[cid].topic
        if topic in (TOPIC_MAVLINK, TOPIC_TELEMETRY, TOPIC_COMMAND):
            counts[topic] = counts.get(topic, 0) + len(mi.records)
    parts = [_counted(counts[t], what) for t, what in _INPUT_KINDS if counts.get(t)]
    total = sum(counts.values())
    frames_ns = times.get(TOPIC_FRAME, set())
    if not total:
        return "no inputs (only logged results),", frames_ns
    return f"its {_counted(total, 'input')} ({', '.join(parts)})", frames_ns


def _indexed_records(f: Any, path: Path, summary: Summary, scan: _Scan) -> Iterator[Any]:
    """The data section's records by the summary's index, in file order; a damaged chunk,
    attachment or metadata record is skipped and named in `scan.damage`."""
    # the summary's channels first: a skipped chunk that declared a channel costs only its messages
    yield from (summary.channels[cid] for cid in sorted(summary.channels))
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    entries: list[tuple[int, int, Any]] = [(ci.chunk_start_offset, n, ci) for n, ci in enumerate(chunks, 1)]
    entries += [(a.offset, 0, a) for a in summary.attachment_indexes]
    entries += [(m.offset, 0, m) for m in summary.metadata_indexes]
    entries.sort(key=lambda e: e[0])
    for offset, n, index in entries:
        if isinstance(index, ChunkIndex):
            try:
                chunk, _ = _record_at(f, offset, index.chunk_length, Chunk)
                records = breakup_chunk(chunk, validate_crc=True)
            except Exception as exc:  # noqa: BLE001 - skip this chunk, go on with the next
                held, frames_ns = _chunk_inputs(f, index, summary.channels)
                scan.damage.append(f"{path.name}: chunk {n} of {len(chunks)} at byte offset {offset} "
                                   f"is damaged ({_why(exc)}): {held} skipped")
                scan.lost_frames_us.update(t // 1000 for t in frames_ns)
                continue
            yield from records
        elif isinstance(index, AttachmentIndex):
            try:
                rec, data = _record_at(f, offset, index.length, Attachment)
                crc = int.from_bytes(data[-4:], "little")
                if crc and zlib.crc32(data[9:-4]) != crc:
                    raise _Damaged("its CRC does not match its data")
            except Exception as exc:  # noqa: BLE001
                scan.damage.append(f"{path.name}: the attachment {index.name} at byte offset {offset} "
                                   f"is damaged ({_why(exc)}): not read")
                continue
            yield rec
        elif isinstance(index, MetadataIndex):
            try:
                rec, _ = _record_at(f, offset, index.length, Metadata)
            except Exception as exc:  # noqa: BLE001
                scan.damage.append(f"{path.name}: the metadata {index.name} at byte offset {offset} "
                                   f"is damaged ({_why(exc)}): not read")
                continue
            yield rec


def _streamed_records(f: Any, path: Path, size: int, has_footer: bool, scan: _Scan) -> Iterator[Any]:
    """Every record up to the first incomplete/corrupt one, in sequence."""
    at = 0  # where the record being read starts
    data_end = False  # the data section's end (DataEnd, its CRC checked) was read
    try:
        for rec in StreamReader(f, validate_crcs=True, emit_chunks=True,
                                record_size_limit=_RECORD_LIMIT).records:
            if isinstance(rec, Chunk):
                yield from breakup_chunk(rec, validate_crc=True)
            else:
                yield rec
            at = f.tell()
            data_end = data_end or isinstance(rec, DataEnd)
        return  # footer and closing magic read
    except Exception as exc:  # noqa: BLE001 - any damage in the tail ends the log there
        if has_footer and data_end:
            return  # the summary section is damaged: every record of the flight was read
        if not has_footer:
            scan.complete = False
            scan.cut_short.append(path)
        elif isinstance(exc, CRCValidationError) and isinstance(exc.record, DataEnd):
            # every chunk's own CRC matched and every record came: something between them changed
            scan.damage.append(f"{path.name}: the data section's CRC does not match (a record outside "
                               f"the chunks is damaged; every chunk's CRC matched, every record was read)")
        else:
            scan.complete = False
            scan.damage.append(f"{path.name} is damaged at byte offset {at} ({_why(exc)}) and has no "
                               f"usable summary to go on past it: its last {size - at} bytes were not "
                               f"read")


def log_messages(path: Path) -> Iterator[tuple[str, Message]]:
    """(topic, message) of every message of one log file that can be read, as a replay reads
    them (a damaged chunk skipped, a cut log read to its last complete chunk); for readers of
    other topics (the ground station's review reads the frames' images)."""
    return _messages([Path(path)], _Scan())


def _records(path: Path, scan: _Scan) -> Iterator[Any]:
    """Every record of the file that can be read (see the module docstring); `scan` is told what
    was lost."""
    try:
        with open(path, "rb") as f:
            # the opening magic first: a file that is no MCAP at all is named as such, not read
            # as a log whose records all went missing; a log cut inside its magic (or empty)
            # is a truncated log like any other
            head = f.read(len(MCAP0_MAGIC))
            if not MCAP0_MAGIC.startswith(head):
                raise UserError(f"{path} is not an MCAP file (it does not start with MCAP's "
                                f"magic bytes)")
            size = os.fstat(f.fileno()).st_size
            has_footer, summary = _usable_summary(f, size)
            f.seek(0)
            if summary is not None:
                yield from _indexed_records(f, path, summary, scan)
            else:
                yield from _streamed_records(f, path, size, has_footer, scan)
    except OSError as e:
        raise UserError(f"cannot read MCAP log {path}: {e}") from None


def _messages(paths: Sequence[Path], scan: _Scan) -> Iterator[tuple[str, Message]]:
    for path in paths:
        channels: dict[int, str] = {}
        for rec in _records(path, scan):
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
            elif isinstance(rec, Message):
                topic = channels.get(rec.channel_id)
                if topic is not None:
                    yield topic, rec
            elif isinstance(rec, Attachment):
                if rec.name == "camera.json" and scan.camera is None:
                    scan.camera = CameraModel(**json.loads(rec.data))
                elif rec.name == "config.json" and not scan.config:
                    scan.config = json.loads(rec.data)
            elif isinstance(rec, Metadata) and rec.name not in scan.metadata:
                scan.metadata[rec.name] = dict(rec.metadata)


def _paths(path: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(path, (str, Path)):
        return flight_files(path)
    return [Path(p) for p in path]


def read_flight_mcap(path: str | Path | Sequence[str | Path], *, keep_results: bool = True) -> McapFlight:
    """Camera model, config and logged results (frame order) of a flight; images are not kept.

    `keep_results=False` (a replay, which needs only how many results and their frame numbers'
    range, `result_count` and `result_frames`) keeps no row: ``results`` is empty and the read
    holds nothing per frame (every row, ~5 KB a frame, was held through the whole replay), and
    `input_count` counts the inputs as they come in sequence order (a set of every sequence
    number otherwise; the same count for a log whose inputs are in order, which a replay
    requires)."""
    paths = _paths(path)
    scan = _Scan()
    results: list[dict] = []
    seqs: set[int] = set()
    inputs, last_seq = 0, None
    count, first, last = 0, None, None
    for topic, msg in _messages(paths, scan):
        if topic == TOPIC_RESULTS:
            row = json.loads(msg.data)
            count += 1
            frame = row.get("frame") if isinstance(row, dict) else None
            if isinstance(frame, int):
                first = frame if first is None else min(first, frame)
                last = frame if last is None else max(last, frame)
            if keep_results:
                results.append(row)
        elif topic in (TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY, TOPIC_COMMAND):
            if keep_results:
                seqs.add(msg.sequence)
            elif msg.sequence != last_seq:
                inputs, last_seq = inputs + 1, msg.sequence
    return McapFlight(
        files=tuple(paths),
        camera=scan.camera,
        config=scan.config,
        metadata=scan.metadata,
        results=tuple(results),
        input_count=len(seqs) if keep_results else inputs,
        complete=scan.complete,
        damage=tuple(scan.damage),
        cut_short=tuple(scan.cut_short),
        lost_frames_us=tuple(sorted(scan.lost_frames_us)),
        result_count=count,
        result_frames=None if first is None else (first, last),
    )


def _command(d: dict) -> SelectTarget | StopTracking:
    if d["type"] == "SelectTarget":
        return SelectTarget(box=Box(*(float(v) for v in d["box"])), frame_index=d["frame_index"])
    if d["type"] == "StopTracking":
        return StopTracking()
    raise ValueError(f"unknown command {d['type']!r}")


def _telemetry(d: dict) -> Any:
    d = dict(d)
    cls = TELEMETRY_TYPES[d.pop("type")]
    if d.get("body_rates_rad_s") is not None:  # JSON has lists; the frozen event holds a tuple
        d["body_rates_rad_s"] = tuple(float(v) for v in d["body_rates_rad_s"])
    return cls(**d)


def iter_engine_inputs(path: str | Path | Sequence[str | Path]) -> Iterator[Any]:
    """Engine inputs in the order the live engine got them (see the module docstring)."""
    for item, _ in _inputs_with_notes(path):
        yield item


def _notes(info: dict) -> tuple[str, ...] | None:
    notes = info.get("notes")
    return None if notes is None else tuple(str(n) for n in notes)


def _inputs_with_notes(path: str | Path | Sequence[str | Path]) -> Iterator[tuple[Any, tuple[str, ...] | None]]:
    """(input, the service's status notes for it): notes only for frames, None where not logged."""
    from onboard.adapters.mavlink_decode import MavlinkStreamDecoder, event_from_message

    decoder = MavlinkStreamDecoder()
    scan = _Scan()
    last_seq = -1
    pending_image: tuple[int, bytes] | None = None  # (seq, jpeg) waiting for its /camera/frame
    for topic, msg in _messages(_paths(path), scan):
        if topic not in (TOPIC_IMAGE, TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY, TOPIC_COMMAND):
            continue
        seq = msg.sequence
        if topic == TOPIC_IMAGE:
            from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

            img = CompressedImage()
            img.ParseFromString(msg.data)
            pending_image = (seq, img.data)
            continue
        if seq <= last_seq and not (seq == 0 and last_seq == 0xFFFFFFFF):
            raise UserError(f"MCAP log inputs out of order: sequence {seq} after {last_seq}")
        last_seq = seq
        if topic == TOPIC_MAVLINK:
            recv_us = msg.publish_time // 1000
            # as the build that wrote the log decoded (`mcap_log.TIMESYNC_REPLIES_KEY`)
            replies = bool(scan.config.get(TIMESYNC_REPLIES_KEY, True)) if scan.config else True
            for m, t in decoder.feed(msg.data, recv_us):
                ev = event_from_message(m, t, timesync_replies=replies)
                if ev is not None:
                    yield ev, None
        elif topic == TOPIC_TELEMETRY:
            yield _telemetry(json.loads(msg.data)), None
        elif topic == TOPIC_COMMAND:
            yield _command(json.loads(msg.data)), None
        elif topic == TOPIC_FRAME:
            info = json.loads(msg.data)
            if info.get("corrupt") is not None:
                yield CorruptFrame(info["index"], info["t_us"], info["corrupt"]), _notes(info)
                continue
            if pending_image is None or pending_image[0] != seq:
                continue  # its image was lost (cannot happen short of a damaged log)
            image = decode_jpeg(pending_image[1])
            pending_image = None
            yield ReplayFrame(
                frame=Frame(index=info["index"], t_us=info["t_us"], image=image),
                plan=info.get("plan"),
                pixels_match=info.get("crc32") is None or pixels_crc32(image) == info["crc32"],
                notes=_notes(info),
            ), _notes(info)


def feed_engine(engine: Any, item: Any) -> list[FrameResult]:
    """Feed one logged input the way the live service did."""
    if isinstance(item, ReplayFrame):
        if item.plan is None:
            return engine.feed(item.frame)
        from onboard.core.engine import WorkPlan

        return [engine.process_frame(item.frame, WorkPlan(**item.plan))]
    if isinstance(item, CorruptFrame):
        return [engine.report_corrupt_frame(item.index, item.t_us, item.reason)]
    return engine.feed(item)


def _require_camera(flight: McapFlight) -> None:
    """UserError unless the log carries its camera model, which a replay cannot go without."""
    if flight.camera is not None:
        return
    if flight.files[0] in flight.cut_short:
        raise UserError(f"MCAP log {flight.files[0]} is cut short before its camera.json "
                        f"attachment ({flight.files[0].stat().st_size} bytes): nothing to replay")
    if flight.damage:
        raise UserError(f"MCAP log {flight.files[0]} has no readable camera.json attachment: "
                        + "; ".join(flight.damage))
    raise UserError(f"MCAP log {flight.files[0]} has no camera.json attachment")


def replay_mcap(
    path: str | Path | Sequence[str | Path],
    *,
    engine_factory: Callable[[CameraModel, dict], Any],
) -> list[FrameResult]:
    """Replay a logged flight through a fresh engine built by `engine_factory(camera, config)`."""
    flight = read_flight_mcap(path)
    _require_camera(flight)
    engine = engine_factory(flight.camera, flight.config)
    out: list[FrameResult] = []
    for item in iter_engine_inputs(flight.files):
        out.extend(feed_engine(engine, item))
    return out


def result_mismatches(replayed: Sequence[FrameResult], logged: Sequence[dict]) -> list[str]:
    """Differences between replayed results and the logged live ones, all fields but `ms`."""
    problems = []
    if len(replayed) != len(logged):
        problems.append(f"{len(replayed)} replayed results, {len(logged)} logged")
    for r, d in zip(replayed, logged):
        a = {k: v for k, v in r.to_json_dict().items() if k != "ms"}
        b = {k: v for k, v in d.items() if k not in ("ms", "pose", "latency_ms")}
        if a != b:
            keys = sorted(k for k in a if a[k] != b.get(k))
            problems.append(f"frame {a['frame']}: {', '.join(keys)} differ")
    return problems


# --------------------------------------------------------------------------------------------
# `onboard replay FLIGHT.mcap`: the engine config from the log, the service's status notes


def engine_config_from_log(config: dict, override: Any = None, *,
                           given: frozenset[str] = frozenset(),
                           attitude_rates: bool | None = None,
                           on_note: Callable[[str], None] | None = None) -> Any:
    """The EngineConfig the live service ran with, from the log's ``config.json``.

    A log with the complete record (`mcap_log.engine_record`, logs since 2026-12-24) gets exactly
    its sections, whatever today's defaults.  An older log gets the sections it holds (a
    service's TOML as configured, or none) over the defaults, and ``attitude_rates = false``
    where it does not say: the builds that wrote it ran without the rates (`on_note` is told).
    Fields of `override` (the CLI's EngineConfig) that differ from EngineConfig() (what the CLI
    gives when no flag is passed; a test holds the two equal) win, field by field within
    ``sync``, ``tracker`` and ``background`` too, so ``--no-correction`` on a log still gives the
    baseline while a plain replay is exact; so do the fields named in `given` ("sync.height",
    what the command line set) even where they equal the default.  `attitude_rates` (the CLI's ``--attitude-rates`` /
    ``--no-attitude-rates``; None: as the log says) wins over both."""
    import dataclasses

    from onboard.config import ENGINE_SECTIONS, config_from_dict
    from onboard.core.engine import EngineConfig

    sections = {k: dict(config[k]) for k in ENGINE_SECTIONS if isinstance(config.get(k), dict)}
    sync = sections.setdefault("sync", {})
    if config.get(ENGINE_RECORD_KEY) != ENGINE_RECORD_COMPLETE and "attitude_rates" not in sync:
        # Every log without the record was written by a build before it, and those builds but
        # the last one (2026-12-24, which already had them) had no attitude rates.
        sync["attitude_rates"] = False
        if on_note is not None and attitude_rates is None:
            on_note("the log predates the complete engine record: replayed with [sync] "
                    "attitude_rates = false, as the software that wrote it ran (a log from a "
                    "2026-12-24 build ran with the attitude rates: --attitude-rates)")
    try:
        base = config_from_dict(sections, name="config.json (MCAP log)").engine_config()
    except UserError as exc:
        raise UserError(f"MCAP log engine config: {exc}") from None
    if override is not None:
        base = _changed_over(base, override, EngineConfig(), given)
    if attitude_rates is not None:
        base = dataclasses.replace(base, sync=dataclasses.replace(base.sync, attitude_rates=attitude_rates))
    return base


def _changed_over(base: Any, override: Any, default: Any, given: frozenset[str] = frozenset(),
                  prefix: str = "") -> Any:
    """`base` with each field where `override` differs from `default`, or that `given` names
    (dotted paths), taken from `override`; nested configs field by field (a None one in `base` or
    `default` stands for its defaults)."""
    import dataclasses

    changed = {}
    for f in dataclasses.fields(override):
        new, old = getattr(override, f.name), getattr(default, f.name)
        path = prefix + f.name
        nested = new is not None and dataclasses.is_dataclass(new) and not isinstance(new, type)
        if new == old and path not in given and not (
                nested and any(g.startswith(path + ".") for g in given)):
            continue
        here = getattr(base, f.name)
        if nested:
            blank = type(new)()
            changed[f.name] = _changed_over(here if here is not None else blank, new,
                                            old if old is not None else blank, given, path + ".")
        else:
            changed[f.name] = new
    return dataclasses.replace(base, **changed) if changed else base


def _telemetry_ahead(inputs: Iterator[tuple[Any, Any]], lookahead_us: int,
                     clock_step_from: Callable[[Any], int | None] | None = None,
                     timebase: TimebaseConfig = TimebaseConfig()) -> Iterator[tuple[Any, Any]]:
    """The logged inputs (item, notes) with each frame held back until the telemetry received up
    to its capture time + `lookahead_us` has gone by (post-flight: the smoother needs the fixes
    after a frame), by :func:`onboard.replay.telemetry_ahead`, the policy a recording's replay
    follows too."""
    from onboard.replay import telemetry_ahead

    telemetry_types = tuple(TELEMETRY_TYPES.values())

    def capture_us(entry: tuple[Any, Any]) -> int | None:
        item = entry[0]
        if isinstance(item, ReplayFrame):
            return item.frame.t_us
        if isinstance(item, CorruptFrame):
            return item.t_us
        return None  # a command: due as soon as the frames before it are

    return telemetry_ahead(inputs, lookahead_us,
                           telemetry_of=lambda entry: entry[0] if isinstance(entry[0], telemetry_types) else None,
                           capture_us_of=capture_us, clock_step_from=clock_step_from,
                           timebase=timebase)


def replay_mcap_file(
    path: str | Path,
    options: Any,
    *,
    on_result: Callable[[FrameResult], None] | None = None,
    progress: bool = False,
    on_note: Callable[[str], None] | None = None,
    keep_results: bool = True,
) -> list[FrameResult]:
    """`onboard replay FLIGHT.mcap`: the logged inputs through a fresh Engine, results as published.

    Each result goes to `on_result` (mask included) as it is produced; `keep_results`: also
    return them all (masks left out).  With False the list is empty and the replay holds nothing
    per frame (`onboard replay` writes each result as it comes, `onboard.replay.ResultsFile`):
    the logged results are read for their count and frame range only
    (``read_flight_mcap(keep_results=False)``).

    The engine config comes from the log (:func:`engine_config_from_log`, CLI changes on top); the
    status of each result gets the notes the live service logged with its frame (budget skips,
    frames dropped before it), so the results equal
    the logged live ones in every field but ``ms`` (the live process must also run OpenCV
    single-threaded, as :func:`onboard.service.single_thread_compute` makes it).  `options` is a
    :class:`onboard.replay.ReplayOptions`; with an ROI it is fed as SelectTarget before frame
    ``roi_frame`` (a replay-time selection: the results then differ from the live ones on purpose;
    None: the first frame), or before the first frame after it when the log does not hold it.
    `on_note` is told what the replay says of the log as a whole (an old log's engine settings).

    ``options.ignore_budget`` (``--no-budget``): every frame gets the full work the config allows
    instead of the logged WorkPlan, and the budget's notes ("background skipped (budget)") are
    left out of the statuses, which would be false: the careful post-flight pass, no longer
    expected to equal the live results, and a note says on how many frames.  With an ROI, a
    logged operator command that comes after it replaces the replay-time target as it did live,
    and a note says at which frame (the track jumped to the operator's target without a word)."""
    import dataclasses
    import time

    from onboard.core.engine import Engine, validate_roi
    from onboard.replay import refuse_options_for

    refuse_options_for(options, mcap=True)
    ignore_budget = bool(getattr(options, "ignore_budget", False))
    flight = read_flight_mcap(path, keep_results=False)  # the rows are not needed, only their frames
    _require_camera(flight)
    config = engine_config_from_log(flight.config, getattr(options, "engine", None),
                                    given=getattr(options, "engine_given", frozenset()),
                                    attitude_rates=getattr(options, "attitude_rates", None),
                                    on_note=on_note)
    roi = getattr(options, "roi", None)
    roi_frame = getattr(options, "roi_frame", None)
    if roi is not None:
        why = validate_roi(roi, flight.camera)
        if why is not None:
            raise UserError(why)
        _check_roi_frame(roi_frame, flight)
    # OpenCV's own worker threads make the background model's results vary from run to run
    # (measured: frame 1 of a live flight gave 33, 38 or 64 objects); one thread is reproducible.
    # The BLAS runs single-threaded too, as live (faster on a 2-core companion; same results).
    from onboard.service import single_thread_compute

    single_thread_compute()
    engine = Engine(flight.camera, config)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=flight.result_count or None, unit="frame", desc=Path(path).name)
    out: list[FrameResult] = []  # with keep_results only
    replayed, last_replayed = 0, None  # how many results, the last one's frame
    from onboard.core.budget import SKIP_BACKGROUND, SKIP_REFINE, status_with_notes
    from onboard.replay import feed_lookahead_us

    inputs = _inputs_with_notes(flight.files)
    if config.sync.smooth:
        inputs = _telemetry_ahead(inputs, feed_lookahead_us(config.sync), engine.sync.clock_step_from,
                                  config.sync.timebase)
    # A log the service finished (its footer, nothing damaged) holds a result for every frame it
    # processed; a frame logged after its last result came in as it stopped, and was never
    # processed: replaying it gave one result more than the flight had (1726 against 1725).
    last_live = ((flight.result_frames[1] if flight.result_frames is not None else -1)
                 if flight.result_count and flight.complete and not flight.damage else None)
    # the frames after it: how many, the first and the last
    never_processed, never_first, never_last = 0, None, None
    # the frames of damaged chunks: the first frame after them says so in its status (its motion
    # spans them, as after frames the camera dropped)
    lost_us, lost_next = flight.lost_frames_us, 0
    frames_fed = 0
    # the budget's notes on work this replay's config does not do at all (--no-segment): the live
    # budget's reasons, not this replay's, on frames alike with or without them
    moot = ((SKIP_BACKGROUND, SKIP_REFINE) if not config.segment
            else (SKIP_REFINE,) if not config.refine else ())
    lifted = 0  # frames whose logged plan left work out, given the full work (--no-budget)
    roi_fed = False
    # the log's own operator commands after the replay-time ROI: how many, the first's kind, and
    # the frame it took effect on (the engine takes a command with the next frame)
    overrides, override_what, override_at = 0, "", None
    try:
        for item, notes in inputs:
            if not isinstance(item, (ReplayFrame, CorruptFrame)):
                if roi_fed and isinstance(item, (SelectTarget, StopTracking)):
                    overrides += 1
                    override_what = override_what or (
                        "target selection" if isinstance(item, SelectTarget) else "stop tracking")
                feed_engine(engine, item)
                continue
            index = item.frame.index if isinstance(item, ReplayFrame) else item.index
            if last_live is not None and index > last_live:
                never_processed += 1
                never_first = index if never_first is None else never_first
                never_last = index
                continue
            t_us = item.frame.t_us if isinstance(item, ReplayFrame) else item.t_us
            gone = 0
            while lost_next < len(lost_us) and lost_us[lost_next] < t_us:
                gone, lost_next = gone + 1, lost_next + 1
            if gone:
                notes = (*(notes or ()), f"{_counted(gone, 'frame')} before it lost with a damaged "
                                         f"chunk of the log")
            frames_fed += 1
            if roi is not None and (roi_frame is None or index >= roi_frame):
                # a frame the log lacks (dropped live): the engine applies it to the next, and says so
                engine.feed(SelectTarget(roi, frame_index=roi_frame))
                roi, roi_fed = None, True
            if overrides and override_at is None:
                override_at = index
            if ignore_budget and isinstance(item, ReplayFrame):
                plan = item.plan or {}
                # counted only where the config does more than the logged plan did
                if config.segment and (not plan.get("segment", True)
                                       or (config.refine and not plan.get("refine", True))):
                    lifted += 1
                item = dataclasses.replace(item, plan=None)
                notes = tuple(n for n in notes or () if n not in (SKIP_BACKGROUND, SKIP_REFINE))
            elif moot and notes:
                notes = tuple(n for n in notes if n not in moot)
            start = time.perf_counter()
            results = feed_engine(engine, item)
            ms = (time.perf_counter() - start) * 1e3
            for r in results:  # the notes the service logged with the frame, applied as it did
                r = dataclasses.replace(r, ms=ms, status=status_with_notes(r.status, notes or ()))
                if on_result is not None:
                    on_result(r)
                replayed, last_replayed = replayed + 1, r.frame
                if keep_results:
                    out.append(dataclasses.replace(r, mask=None))
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    if not frames_fed:  # an empty results file would read as a flight that was replayed
        name = flight.files[0]
        if flight.cut_short:
            why = (f"it is cut short ({name.stat().st_size} bytes; it ends without MCAP's footer) "
                   f"before its first complete chunk of camera frames")
        elif flight.damage:
            why = "the damaged records held them all: " + "; ".join(flight.damage)
        else:
            why = "it holds none"
        raise UserError(f"no camera frames in the MCAP log {name} to replay: {why}")
    if on_note is not None and ignore_budget:
        on_note(f"--no-budget: every frame got the full work; the live frame budget had left some "
                f"out on {_counted(lifted, 'frame')}, so the results are not expected to equal "
                f"the live ones" if lifted else
                "--no-budget: the live frame budget had left no work out on any frame, so "
                "there was nothing to add")
    if on_note is not None and overrides:
        more = overrides - 1
        where = f"at frame {override_at}" if override_at is not None else "after the last frame"
        on_note(f"the log's own operator {override_what} replaced the --roi target {where}"
                + (f" ({more} more operator command{'s' if more > 1 else ''} after it)" if more else "")
                + ": the replay-time target holds only until the log's next command")
    if on_note is not None and never_processed:
        on_note(f"{_counted(never_processed, 'frame')} logged as the service stopped "
                f"(frame {never_first}" + (f"..{never_last}" if never_processed > 1
                                           else "") + ") had no result in the flight: not replayed")
    if on_note is not None:
        # not silent: a damaged chunk's inputs are named where it was skipped
        for what in flight.damage:
            on_note(f"the log is damaged: {what}")
        if flight.damage:
            on_note("replayed what could be read of the damaged log: "
                    + (f"{replayed} frames, the last frame {last_replayed}" if replayed else "no frames"))
    if on_note is not None and flight.cut_short:
        # not silent: what was lost is the tail after the last intact chunk
        on_note("the log is cut short (it ends without MCAP's footer: the service was stopped "
                "hard, the power went or the disk filled): replayed what was intact, "
                + (f"{replayed} frames, the last frame {last_replayed}" if replayed else "no frames"))
    return out
