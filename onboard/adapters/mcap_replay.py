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
    replay_mcap_file(path, options, *, on_result=None, progress=False) -> list[FrameResult]
                                                         the CLI's replay: config from the log
    engine_config_from_log(config, override=None) -> EngineConfig
    result_mismatches(replayed, logged) -> list[str]     all fields but "ms" and "latency_ms"
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from onboard.adapters.mcap_log import (
    ENGINE_RECORD_COMPLETE,
    ENGINE_RECORD_KEY,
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
            # the opening magic first: a file that is no MCAP at all is named as such, not read
            # as a log whose records all went missing; a log cut inside its magic (or empty)
            # is a truncated log like any other
            head = f.read(len(MCAP0_MAGIC))
            if not MCAP0_MAGIC.startswith(head):
                raise UserError(f"{path} is not an MCAP file (it does not start with MCAP's "
                                f"magic bytes)")
            f.seek(0)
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
            for m, t in decoder.feed(msg.data, recv_us):
                ev = event_from_message(m, t)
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
    if not flight.complete:
        raise UserError(f"MCAP log {flight.files[0]} is cut short before its camera.json "
                        f"attachment ({flight.files[0].stat().st_size} bytes): nothing to replay")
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
    baseline while a plain replay is exact.  `attitude_rates` (the CLI's ``--attitude-rates`` /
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
        base = _changed_over(base, override, EngineConfig())
    if attitude_rates is not None:
        base = dataclasses.replace(base, sync=dataclasses.replace(base.sync, attitude_rates=attitude_rates))
    return base


def _changed_over(base: Any, override: Any, default: Any) -> Any:
    """`base` with each field where `override` differs from `default` taken from `override`;
    nested configs field by field (a None one in `base` or `default` stands for its defaults)."""
    import dataclasses

    changed = {}
    for f in dataclasses.fields(override):
        new, old = getattr(override, f.name), getattr(default, f.name)
        if new == old:
            continue
        here = getattr(base, f.name)
        if new is not None and dataclasses.is_dataclass(new) and not isinstance(new, type):
            blank = type(new)()
            changed[f.name] = _changed_over(here if here is not None else blank, new,
                                            old if old is not None else blank)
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
) -> list[FrameResult]:
    """`onboard replay FLIGHT.mcap`: the logged inputs through a fresh Engine, results as published.

    The engine config comes from the log (:func:`engine_config_from_log`, CLI changes on top); the
    status of each result gets the notes the live service logged with its frame (budget skips,
    frames dropped before it), so the results equal
    the logged live ones in every field but ``ms`` (the live process must also run OpenCV
    single-threaded, as :func:`onboard.service.single_thread_compute` makes it).  `options` is a
    :class:`onboard.replay.ReplayOptions`; with an ROI it is fed as SelectTarget before frame
    ``roi_frame`` (a replay-time selection: the results then differ from the live ones on purpose).
    `on_note` is told what the replay says of the log as a whole (an old log's engine settings)."""
    import dataclasses
    import time

    from onboard.core.engine import Engine, validate_roi

    flight = read_flight_mcap(path)
    _require_camera(flight)
    config = engine_config_from_log(flight.config, getattr(options, "engine", None),
                                    attitude_rates=getattr(options, "attitude_rates", None),
                                    on_note=on_note)
    roi = getattr(options, "roi", None)
    roi_frame = getattr(options, "roi_frame", 0)
    if roi is not None:
        why = validate_roi(roi, flight.camera)
        if why is not None:
            raise UserError(why)
    # OpenCV's own worker threads make the background model's results vary from run to run
    # (measured: frame 1 of a live flight gave 33, 38 or 64 objects); one thread is reproducible.
    # The BLAS runs single-threaded too, as live (faster on a 2-core companion; same results).
    from onboard.service import single_thread_compute

    single_thread_compute()
    engine = Engine(flight.camera, config)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(flight.results) or None, unit="frame", desc=Path(path).name)
    out: list[FrameResult] = []
    from onboard.core.budget import status_with_notes
    from onboard.replay import feed_lookahead_us

    inputs = _inputs_with_notes(flight.files)
    if config.sync.smooth:
        inputs = _telemetry_ahead(inputs, feed_lookahead_us(config.sync), engine.sync.clock_step_from,
                                  config.sync.timebase)
    try:
        for item, notes in inputs:
            if not isinstance(item, (ReplayFrame, CorruptFrame)):
                feed_engine(engine, item)
                continue
            index = item.frame.index if isinstance(item, ReplayFrame) else item.index
            if roi is not None and index == roi_frame:
                engine.feed(SelectTarget(roi, frame_index=index))
            start = time.perf_counter()
            results = feed_engine(engine, item)
            ms = (time.perf_counter() - start) * 1e3
            for r in results:  # the notes the service logged with the frame, applied as it did
                r = dataclasses.replace(r, ms=ms, status=status_with_notes(r.status, notes or ()))
                if on_result is not None:
                    on_result(r)
                out.append(dataclasses.replace(r, mask=None))
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    if on_note is not None and not flight.complete:
        # not silent: what was lost is the tail after the last intact chunk
        on_note("the log is cut short (it ends without MCAP's footer: the service was stopped "
                "hard, the power went or the disk filled): replayed what was intact, "
                + (f"{len(out)} frames, the last frame {out[-1].frame}" if out else "no frames"))
    return out
