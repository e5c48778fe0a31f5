"""Read a flight log written by :mod:`onboard.adapters.mcap_log` back into engine inputs.

Theory of operation
-------------------
Records are read sequentially with mcap's ``StreamReader`` (CRCs checked) instead of the indexed
reader, because a log cut by a power loss has no summary or footer: reading stops quietly at the first
incomplete or corrupt record, so a truncated log yields everything up to its last complete chunk.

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
    read_flight_mcap(path) -> McapFlight                 camera, config, logged results, counts
    iter_engine_inputs(path) -> Iterator[ReplayFrame | CorruptFrame | TelemetryEvent | Command]
    feed_engine(engine, item) -> list[FrameResult]       dispatch one input like the live service
    replay_mcap(path, *, engine_factory) -> list[FrameResult]
    result_mismatches(replayed, logged) -> list[str]     all fields but "ms"
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from onboard.adapters.mcap_log import (
    TELEMETRY_TYPES,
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
from onboard.core.types import Box, CameraModel, Frame, FrameResult, SelectTarget, StopTracking
from onboard.errors import UserError


@dataclass(frozen=True, slots=True)
class ReplayFrame:
    """A logged frame: `plan` is the WorkPlan fields the live engine used (None: plain feed)."""

    frame: Frame
    plan: dict | None
    pixels_match: bool


@dataclass(frozen=True, slots=True)
class McapFlight:
    files: tuple[Path, ...]
    camera: CameraModel | None
    config: dict
    metadata: dict
    results: tuple[dict, ...] = field(repr=False)
    input_count: int
    complete: bool  # every file ended with its footer (no truncation)


def flight_files(path: str | Path) -> list[Path]:
    """`NAME.mcap` then `NAME_001.mcap`, `NAME_002.mcap` … as the logger rotates them."""
    p = Path(path)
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


def _records(path: Path, scan: _Scan) -> Iterator[Any]:
    """Every record up to the first incomplete/corrupt one; `scan.complete` says if the footer came."""
    try:
        with open(path, "rb") as f:
            intact = False
            try:
                for rec in StreamReader(f, validate_crcs=True, record_size_limit=1 << 30).records:
                    yield rec
                intact = True  # footer and closing magic read
            except Exception:  # noqa: BLE001 - any damage in the tail ends the log there
                pass
            if not intact:
                scan.complete = False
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


def read_flight_mcap(path: str | Path | Sequence[str | Path]) -> McapFlight:
    """Camera model, config and logged results (frame order) of a flight; images are not kept."""
    paths = _paths(path)
    scan = _Scan()
    results: list[dict] = []
    seqs: set[int] = set()
    for topic, msg in _messages(paths, scan):
        if topic == TOPIC_RESULTS:
            results.append(json.loads(msg.data))
        elif topic in (TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY, TOPIC_COMMAND):
            seqs.add(msg.sequence)
    return McapFlight(
        files=tuple(paths),
        camera=scan.camera,
        config=scan.config,
        metadata=scan.metadata,
        results=tuple(results),
        input_count=len(seqs),
        complete=scan.complete,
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
    return cls(**d)


def iter_engine_inputs(path: str | Path | Sequence[str | Path]) -> Iterator[Any]:
    """Engine inputs in the order the live engine got them (see the module docstring)."""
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
            for m, t in decoder.feed(msg.data, recv_us):
                ev = event_from_message(m, t)
                if ev is not None:
                    yield ev
        elif topic == TOPIC_TELEMETRY:
            yield _telemetry(json.loads(msg.data))
        elif topic == TOPIC_COMMAND:
            yield _command(json.loads(msg.data))
        elif topic == TOPIC_FRAME:
            info = json.loads(msg.data)
            if info.get("corrupt") is not None:
                yield CorruptFrame(info["index"], info["t_us"], info["corrupt"])
                continue
            if pending_image is None or pending_image[0] != seq:
                continue  # its image was lost (cannot happen short of a damaged log)
            image = decode_jpeg(pending_image[1])
            pending_image = None
            yield ReplayFrame(
                frame=Frame(index=info["index"], t_us=info["t_us"], image=image),
                plan=info.get("plan"),
                pixels_match=info.get("crc32") is None or pixels_crc32(image) == info["crc32"],
            )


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


def replay_mcap(
    path: str | Path | Sequence[str | Path],
    *,
    engine_factory: Callable[[CameraModel, dict], Any],
) -> list[FrameResult]:
    """Replay a logged flight through a fresh engine built by `engine_factory(camera, config)`."""
    flight = read_flight_mcap(path)
    if flight.camera is None:
        raise UserError(f"MCAP log {flight.files[0]} has no camera.json attachment")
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
        b = {k: v for k, v in d.items() if k not in ("ms", "pose")}
        if a != b:
            keys = sorted(k for k in a if a[k] != b.get(k))
            problems.append(f"frame {a['frame']}: {', '.join(keys)} differ")
    return problems
