"""Flight log: every engine input and every result, to MCAP.

Theory of operation
-------------------
The log is the flight's golden record: ``onboard replay FLIGHT.mcap`` feeds the logged inputs to a
fresh Engine and must reproduce the live results exactly.  So the logger records each input *as it
entered the engine*, and every input message carries the engine-input sequence number in the MCAP
``sequence`` field (replay sorts on it).  Call the ``log_*`` input methods in the thread that feeds
the engine, right before the matching ``Engine.feed`` (or ``process_frame``) call.

Frames and determinism.  The log stores frames as JPEG (foxglove.CompressedImage) because PNG costs
~21 ms and ~570 kB per 752×480 frame against ~1.1 ms + ~1.7 ms decode and ~120 kB for JPEG q90
(measured on this 2-core box, aukerman mosaic crop; see the report).  A JPEG is lossy, so the *live*
engine must see the decoded JPEG too: :func:`frame_for_engine_and_log` encodes once (the same bytes
serve the log and the downlink preview source), decodes, and the service feeds the decoded image.
A CRC32 of the pixels the engine saw is logged beside each frame so replay can prove it saw the same
pixels (a different libjpeg build could decode differently; replay then reports it).

Topics (all times companion microseconds ×1000 as MCAP nanoseconds; log_time = publish_time = the
input's own companion time, so the log is deterministic and the Foxglove timeline is the flight's):

==========================  ======================  =============================================
topic                       encoding                 content
==========================  ======================  =============================================
/camera/image               protobuf CompressedImage  JPEG of the frame the engine saw
/camera/frame               json                      {index, t_us, crc32, plan, notes, corrupt}
/mavlink/raw                raw bytes (no schema)     bytes as read from the link; recv_us =
                                                      publish_time // 1000
/engine/telemetry           json                      a decoded TelemetryEvent (non-MAVLink sources)
/operator/command           json                      SelectTarget / StopTracking
/results                    json                      FrameResult.to_json_dict() + pose
                                                      + latency_ms (capture -> published, live)
/results/annotations        protobuf ImageAnnotations target, window, objects (Foxglove's pixel
                                                      origin: +0.5 px, see `_box_loop`)
/vehicle/location           protobuf LocationFix      vehicle position when known
==========================  ======================  =============================================

Attachments ``camera.json`` (the CameraModel) and ``config.json`` (the link, the camera source and
every setting of the core: `engine_record`) open every file; metadata ``teletrack``
holds the format version and the version of the software that wrote the log.

Durability: chunks are small and a chunk is closed whenever the data time passes one second since the
last one (``flush_interval_us``), so a power cut loses at most the last second; ``flush()`` does it on
demand (the service may call it from a 1 s timer when inputs stop).  Rotation by size and/or data time
writes ``NAME_001.mcap``, ``NAME_002.mcap`` … beside ``NAME.mcap``; the engine-input sequence goes on
across files.  ``never_overwrite`` (the service's flight logs): when ``NAME.mcap`` or a rotation of it
is on disk the log is ``NAME-2.mcap`` (then ``-3`` …; never ``_NNN``, the rotations' suffix), and
every file is created exclusively, so an earlier flight is never written over (``state.files``
names what was written).  Disk floor: when free space drops below ``min_free_bytes`` the logger finishes the
file, stops, raises ``alarm`` and says so once (a WARNING on this module's logger, naming why, the
file and the floor's key, `floor_name`); later inputs are counted in ``dropped`` (tracking goes on — the
logger never raises into the caller after construction).  ``close()`` (SIGTERM path) finishes cleanly.

Public API
    frame_for_engine_and_log(image, *, quality=90) -> (engine_image, jpeg_bytes)
    McapLogger(output: path | binary stream, *, camera=None, config=None, rotate_bytes=None,
               rotate_us=None, min_free_bytes=200 MB, flush_interval_us=1_000_000, free_bytes=None,
               never_overwrite=False)
      .log_frame(frame, jpeg, *, plan=None, notes=())   frame.image is what the engine saw; notes:
                                                  the service's status notes (budget, drops)
      .log_corrupt_frame(index, t_us, reason, *, notes=())
      .log_mavlink(data, recv_us)                 raw link bytes, before feeding their events
      .log_telemetry(event)                       a TelemetryEvent from a non-MAVLink source
      .log_command(command, recv_us)
      .log_result(result, *, latency_ms=None, lat_deg=None, lon_deg=None, alt_m=None)
      .flush(); .close(); .state -> LogState
"""

from __future__ import annotations

import dataclasses
import glob
import json
import logging
import shutil
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Mapping

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from onboard.core.types import (
    AltitudeSample,
    AttitudeSample,
    Box,
    CameraModel,
    ClockSample,
    Frame,
    FrameResult,
    HomeSample,
    PositionSample,
    RangeSample,
    SelectTarget,
    StopTracking,
)
from onboard.results_jsonl import results_record

log = logging.getLogger(__name__)

FORMAT_VERSION = "1"
JPEG_QUALITY = 90

TOPIC_IMAGE = "/camera/image"
TOPIC_FRAME = "/camera/frame"
TOPIC_MAVLINK = "/mavlink/raw"
TOPIC_TELEMETRY = "/engine/telemetry"
TOPIC_COMMAND = "/operator/command"
TOPIC_RESULTS = "/results"
TOPIC_ANNOTATIONS = "/results/annotations"
TOPIC_LOCATION = "/vehicle/location"
INPUT_TOPICS = (TOPIC_IMAGE, TOPIC_FRAME, TOPIC_MAVLINK, TOPIC_TELEMETRY, TOPIC_COMMAND)

TELEMETRY_TYPES: dict[str, type] = {
    t.__name__: t
    for t in (AttitudeSample, PositionSample, RangeSample, AltitudeSample, HomeSample, ClockSample)
}

_JSON_SCHEMA_OBJECT = b'{"type": "object"}'


#: config.json's mark of a log that records every field of the core's sections
#: (`onboard.config.engine_sections`), not only those its TOML set.
ENGINE_RECORD_KEY, ENGINE_RECORD_COMPLETE = "engine_record", "complete"
#: Whether the live link took a TIMESYNC reply as a clock sample (`mavlink_decode.event_from_message`):
#: false since 2026-12-25; a log without the key was written by a build that did, and its replay
#: decodes as that build did, so that it still gives the flight's results.
TIMESYNC_REPLIES_KEY = "mavlink_timesync_replies"


def engine_record(engine: Any) -> dict[str, Any]:
    """What a flight log's config.json holds of the engine: `engine`'s four sections with every
    field set, and the mark that says so (read back by `mcap_replay.engine_config_from_log`);
    and how the link decoded TIMESYNC (`TIMESYNC_REPLIES_KEY`, read back by the replay)."""
    from onboard.config import engine_sections

    return {**engine_sections(engine), ENGINE_RECORD_KEY: ENGINE_RECORD_COMPLETE,
            TIMESYNC_REPLIES_KEY: False}


def _software_version() -> str:
    """The installed teletrack's version, for a log's metadata ("unknown" from a bare checkout)."""
    from importlib import metadata

    try:
        return metadata.version("teletrack")
    except metadata.PackageNotFoundError:
        return "unknown"


def frame_for_engine_and_log(image: np.ndarray, *, quality: int = JPEG_QUALITY) -> tuple[np.ndarray, bytes]:
    """Encode `image` to JPEG once and decode it back: feed the decoded image to the engine, log
    (and preview from) the bytes.  Replay decodes the same bytes, so it sees the same pixels."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cannot JPEG-encode an image of shape {image.shape} dtype {image.dtype}")
    jpeg = buf.tobytes()
    return decode_jpeg(jpeg), jpeg


def decode_jpeg(jpeg: bytes) -> np.ndarray:
    """The one decoder used live and in replay (gray stays gray, colour stays BGR)."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("not a decodable JPEG")
    return img


def pixels_crc32(image: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(image).data) & 0xFFFFFFFF


def camera_to_json(camera: CameraModel) -> dict:
    return dataclasses.asdict(camera)


def event_to_json(event: Any) -> dict:
    """A TelemetryEvent as {"type": name, field: value ...} (lossless: ints stay ints)."""
    name = type(event).__name__
    if name not in TELEMETRY_TYPES:
        raise TypeError(f"not a telemetry event: {name}")
    return {"type": name, **{f.name: getattr(event, f.name) for f in dataclasses.fields(event)}}


def command_to_json(command: SelectTarget | StopTracking, recv_us: int) -> dict:
    if isinstance(command, SelectTarget):
        b = command.box
        return {
            "type": "SelectTarget",
            "recv_us": int(recv_us),
            "box": [b.x_px, b.y_px, b.w_px, b.h_px],
            "frame_index": command.frame_index,
        }
    if isinstance(command, StopTracking):
        return {"type": "StopTracking", "recv_us": int(recv_us)}
    raise TypeError(f"not an operator command: {type(command).__name__}")


@dataclass(frozen=True, slots=True)
class LogState:
    """What the service reports in STATUS: `state` is "recording", "closed" or "stopped: <why>"."""

    state: str
    alarm: bool
    inputs: int
    dropped: int
    files: tuple[str, ...]
    bytes_written: int


def _ns(us: int) -> int:
    return max(0, int(us)) * 1000


def _stamp(msg: Any, t_us: int) -> None:
    msg.timestamp.seconds = int(t_us) // 1_000_000
    msg.timestamp.nanos = (int(t_us) % 1_000_000) * 1000


class _CountingStream:
    """Wraps the output to count bytes (for size rotation) without seeking."""

    def __init__(self, raw: IO[bytes]) -> None:
        self.raw = raw
        self.count = 0

    def write(self, b: bytes) -> int:
        n = self.raw.write(b)
        self.count += len(b)
        return n if n is not None else len(b)

    def tell(self) -> int:
        return self.count

    def flush(self) -> None:
        self.raw.flush()


class McapLogger:
    """Lossless, chunked, rotating MCAP writer of engine inputs and results.  Thread-safe."""

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        camera: CameraModel | None = None,
        config: Mapping[str, Any] | None = None,
        rotate_bytes: int | None = None,
        rotate_us: int | None = None,
        min_free_bytes: int = 200 * 1024 * 1024,
        flush_interval_us: int = 1_000_000,
        chunk_size: int = 256 * 1024,
        free_bytes: Callable[[], int] | None = None,
        never_overwrite: bool = False,
        floor_name: str = "min_free_bytes",
    ) -> None:
        self._lock = threading.Lock()
        self._floor_name = floor_name  # how the warning names the floor (the service's config key)
        self._never_overwrite = bool(never_overwrite)
        self._camera = camera
        self._config = dict(config or {})
        self._rotate_bytes = rotate_bytes
        self._rotate_us = rotate_us
        self._min_free = int(min_free_bytes)
        self._flush_interval_us = int(flush_interval_us)
        self._chunk_size = int(chunk_size)
        if isinstance(output, (str, Path)):
            self._base: Path | None = Path(output)
            self._base.parent.mkdir(parents=True, exist_ok=True)
            self._free = free_bytes or (lambda: shutil.disk_usage(self._base.parent).free)  # type: ignore[union-attr]
            self._stream_out: IO[bytes] | None = None
        else:
            if rotate_bytes or rotate_us:
                raise ValueError("rotation needs a path, not a stream")
            self._base = None
            self._free = free_bytes or (lambda: 1 << 62)
            self._stream_out = output
        self._seq = 0
        self._dropped = 0
        self._state = "recording"
        self._alarm = False
        self._files: list[str] = []
        self._bytes_done = 0
        self._writer: Writer | None = None
        self._file: IO[bytes] | None = None
        self._out: _CountingStream | None = None
        self._channels: dict[str, int] = {}
        self._file_start_us: int | None = None
        self._last_flush_us: int | None = None
        if (free := self._free()) < self._min_free:
            self._stop(self._below_floor(free))
        else:
            self._open()

    # -- public ------------------------------------------------------------------------------
    @property
    def state(self) -> LogState:
        with self._lock:
            written = self._bytes_done + (self._out.count if self._out else 0)
            return LogState(self._state, self._alarm, self._seq, self._dropped, tuple(self._files), written)

    def log_frame(self, frame: Frame, jpeg: bytes, *, plan: Any = None, notes: tuple[str, ...] = ()) -> None:
        """`frame.image` must be what the engine is fed (the decoded `jpeg`).  `notes`: what the
        service adds to this frame's status (budget skips, frames dropped before it), so replay
        publishes the same status without inferring it."""
        t = frame.t_us
        info = {
            "index": int(frame.index),
            "t_us": int(t),
            "crc32": pixels_crc32(frame.image),
            "plan": None if plan is None else {f.name: getattr(plan, f.name) for f in dataclasses.fields(plan)},
            "notes": [str(n) for n in notes],
            "corrupt": None,
        }
        img = CompressedImage(frame_id="camera", data=bytes(jpeg), format="jpeg")
        _stamp(img, t)
        self._input([(TOPIC_IMAGE, img.SerializeToString()), (TOPIC_FRAME, _dumps(info))], t)

    def log_corrupt_frame(self, index: int, t_us: int, reason: str, *, notes: tuple[str, ...] = ()) -> None:
        info = {"index": int(index), "t_us": int(t_us), "crc32": None, "plan": None,
                "notes": [str(n) for n in notes], "corrupt": str(reason)}
        self._input([(TOPIC_FRAME, _dumps(info))], t_us)

    def log_mavlink(self, data: bytes, recv_us: int) -> None:
        self._input([(TOPIC_MAVLINK, bytes(data))], recv_us)

    def log_telemetry(self, event: Any) -> None:
        self._input([(TOPIC_TELEMETRY, _dumps(event_to_json(event)))], event.recv_us)

    def log_command(self, command: SelectTarget | StopTracking, recv_us: int) -> None:
        self._input([(TOPIC_COMMAND, _dumps(command_to_json(command, recv_us)))], recv_us)

    def log_result(
        self,
        result: FrameResult,
        *,
        latency_ms: float | None = None,
        lat_deg: float | None = None,
        lon_deg: float | None = None,
        alt_m: float | None = None,
    ) -> None:
        """Results are outputs: not sequenced, but logged losslessly like inputs."""
        d = results_record(result, latency_ms=latency_ms)  # the results line's, latency and all
        p = result.pose
        d["pose"] = None if p is None else {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
        t = result.t_us
        records = [(TOPIC_RESULTS, _dumps(d)), (TOPIC_ANNOTATIONS, _annotations(result).SerializeToString())]
        if lat_deg is not None and lon_deg is not None:
            # an unknown altitude is NaN, not 0 (sea level); 0.0 was also what `or` made of it
            fix = LocationFix(frame_id="vehicle", latitude=lat_deg, longitude=lon_deg,
                              altitude=float("nan") if alt_m is None else alt_m)
            _stamp(fix, t)
            records.append((TOPIC_LOCATION, fix.SerializeToString()))
        self._write(records, t, sequence=None)

    def flush(self) -> None:
        with self._lock:
            if self._writer is not None:
                try:
                    self._writer.flush()
                    self._file_flush()
                except OSError as e:
                    self._stop(f"write error: {e}")

    def close(self) -> None:
        """Finish the file (summary, footer) and close it; idempotent."""
        with self._lock:
            self._finish()
            if not self._state.startswith("stopped"):
                self._state = "closed"

    def __enter__(self) -> "McapLogger":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------
    def _input(self, records: list[tuple[str, bytes]], t_us: int) -> None:
        with self._lock:
            seq = self._seq
            self._seq += 1
            self._write_locked(records, t_us, sequence=seq)

    def _write(self, records: list[tuple[str, bytes]], t_us: int, sequence: int | None) -> None:
        with self._lock:
            self._write_locked(records, t_us, sequence)

    def _write_locked(self, records: list[tuple[str, bytes]], t_us: int, sequence: int | None) -> None:
        if self._writer is None:
            self._dropped += 1
            if self._state == "closed":
                self._alarm = True
            return
        try:
            self._maybe_rotate(t_us)
            if self._writer is None:  # rotation found the disk full
                self._dropped += 1
                return
            ns = _ns(t_us)
            for topic, data in records:
                self._writer.add_message(
                    channel_id=self._channels[topic],
                    log_time=ns,
                    publish_time=ns,
                    data=data,
                    sequence=0 if sequence is None else sequence & 0xFFFFFFFF,
                )
            if self._last_flush_us is None:
                self._last_flush_us = t_us
            elif t_us - self._last_flush_us >= self._flush_interval_us:
                self._last_flush_us = t_us
                self._writer.flush()
                self._file_flush()
                free = self._free()
                if free < self._min_free:
                    self._stop(self._below_floor(free))
        except OSError as e:
            self._dropped += 1
            self._stop(f"write error: {e}")

    def _file_flush(self) -> None:
        if self._out is not None:
            self._out.flush()

    def _maybe_rotate(self, t_us: int) -> None:
        if self._file_start_us is None:
            self._file_start_us = t_us
        if self._base is None or self._out is None:
            return
        too_big = self._rotate_bytes is not None and self._out.count >= self._rotate_bytes
        too_old = self._rotate_us is not None and t_us - self._file_start_us >= self._rotate_us
        if too_big or too_old:
            self._finish()
            if self._state.startswith("stopped"):
                # the finish failed (a write error): stopped, as it said; opening the next file
                # logged on under a "stopped" warning, alarm and stop line
                return
            free = self._free()
            if free < self._min_free:
                self._stop(self._below_floor(free))
                return
            self._open()
            self._file_start_us = t_us

    def _open(self) -> None:
        if self._base is not None:
            n = len(self._files)
            if n == 0 and self._never_overwrite:
                self._file, self._base = _create_free(self._base)
                path = self._base
            else:
                path = self._base if n == 0 else _rotation(self._base, n)
                # a rotation of a name chosen free is free; one that is not stops the log (a
                # write error) rather than write over another flight's file
                self._file = open(path, "xb" if self._never_overwrite else "wb")
            self._files.append(str(path))
            raw: IO[bytes] = self._file
        else:
            assert self._stream_out is not None
            raw = self._stream_out
            self._files.append("<stream>")
        self._out = _CountingStream(raw)
        w = Writer(self._out, chunk_size=self._chunk_size, compression=CompressionType.ZSTD)  # type: ignore[arg-type]
        w.start(profile="", library="teletrack")
        w.add_metadata("teletrack", {"format_version": FORMAT_VERSION, "software_version": _software_version(),
                                     "jpeg_quality": str(JPEG_QUALITY),
                                     "file_index": str(len(self._files) - 1), "first_seq": str(self._seq)})
        if self._camera is not None:
            w.add_attachment(0, 0, "camera.json", "application/json", _dumps(camera_to_json(self._camera)))
        w.add_attachment(0, 0, "config.json", "application/json", _dumps(self._config))
        json_schema = w.register_schema("teletrack.json", "jsonschema", _JSON_SCHEMA_OBJECT)
        ch = self._channels = {}
        ch[TOPIC_IMAGE] = w.register_channel(TOPIC_IMAGE, "protobuf", register_schema(w, CompressedImage))
        ch[TOPIC_FRAME] = w.register_channel(TOPIC_FRAME, "json", json_schema)
        ch[TOPIC_MAVLINK] = w.register_channel(TOPIC_MAVLINK, "mavlink", 0, {"recv_us": "publish_time // 1000"})
        ch[TOPIC_TELEMETRY] = w.register_channel(TOPIC_TELEMETRY, "json", json_schema)
        ch[TOPIC_COMMAND] = w.register_channel(TOPIC_COMMAND, "json", json_schema)
        ch[TOPIC_RESULTS] = w.register_channel(TOPIC_RESULTS, "json", json_schema)
        ch[TOPIC_ANNOTATIONS] = w.register_channel(TOPIC_ANNOTATIONS, "protobuf", register_schema(w, ImageAnnotations))
        ch[TOPIC_LOCATION] = w.register_channel(TOPIC_LOCATION, "protobuf", register_schema(w, LocationFix))
        self._writer = w

    def _finish(self) -> None:
        if self._writer is None:
            return
        w, self._writer = self._writer, None
        try:
            w.finish()
            self._file_flush()
        except OSError as e:
            if not self._state.startswith("stopped"):  # else the reason `_stop` gave stands
                self._stopped(f"write error: {e}")
        if self._out is not None:
            self._bytes_done += self._out.count
            self._out = None
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None

    def _stop(self, why: str) -> None:
        self._stopped(why)
        self._finish()

    def _below_floor(self, free: int) -> str:
        return f"free disk space {free / 1e6:.0f} MB below floor {self._min_free / 1e6:.0f} MB"

    def _stopped(self, why: str) -> None:
        """The log stops for good: said once in the journal, which was silent (the state and the
        alarm reach only the downlink's STATUS, off in the example config), while the flight goes on."""
        first = not self._state.startswith("stopped")
        self._state = f"stopped: {why}"
        self._alarm = True
        if first:
            after = f"after {self._files[-1]}" if self._files else "before its first file"
            floor = f" (the floor is {self._floor_name})" if why.startswith("free disk space") else ""
            log.warning("flight log stopped: %s%s, %s; tracking goes on, later inputs are not logged",
                        why, floor, after)


def _rotation(base: Path, n: int) -> Path:
    """The `n`-th rotation of `base`: NAME_001.mcap … (what `mcap_replay.flight_files` follows)."""
    return base.with_name(f"{base.stem}_{n:03d}{base.suffix}")


def _taken(base: Path) -> bool:
    """`base` or a rotation of it is on disk (a later rotation would land on it)."""
    pattern = glob.escape(base.stem) + "_[0-9][0-9][0-9]" + glob.escape(base.suffix)
    return base.exists() or next(base.parent.glob(pattern), None) is not None


def _create_free(base: Path) -> tuple[IO[bytes], Path]:
    """`base`, else NAME-2, NAME-3 … (its suffix), the first free of it and its rotations,
    created exclusively (another process may take the name between the look and the open)."""
    for k in range(1, 10_000):
        path = base if k == 1 else base.with_name(f"{base.stem}-{k}{base.suffix}")
        if _taken(path):
            continue
        try:
            return open(path, "xb"), path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free name for {base} (NAME-2 … NAME-9999 are taken)")


def _dumps(d: Any) -> bytes:
    return json.dumps(d, separators=(",", ":")).encode()


#: Foxglove's image annotations put (0, 0) at the top-left CORNER of the top-left pixel; the
#: project's pixels (DESIGN.md "Conventions") at its CENTRE: a box drawn unshifted sat half a pixel
#: up and left of the target (the ground station's page shifts its boxes the same way).
FOXGLOVE_PIXEL_OFFSET_PX = 0.5


def _box_loop(b: Box, rgba: tuple[float, float, float, float], t_us: int, thickness: float = 2.0) -> PointsAnnotation:
    p = PointsAnnotation(type=PointsAnnotation.Type.LINE_LOOP, thickness=thickness)
    _stamp(p, t_us)
    d = FOXGLOVE_PIXEL_OFFSET_PX
    for x, y in ((b.x_px, b.y_px), (b.x_px + b.w_px, b.y_px), (b.x_px + b.w_px, b.y_px + b.h_px), (b.x_px, b.y_px + b.h_px)):
        pt = p.points.add()
        pt.x, pt.y = float(x) + d, float(y) + d
    p.outline_color.r, p.outline_color.g, p.outline_color.b, p.outline_color.a = rgba
    return p


def _annotations(result: FrameResult) -> ImageAnnotations:
    a = ImageAnnotations()
    t = result.t_us
    if result.track is not None and result.track.is_finite():
        a.points.append(_box_loop(result.track, (0.0, 1.0, 0.0, 1.0), t, 3.0))
    if result.window is not None and result.window.is_finite():
        a.points.append(_box_loop(result.window, (1.0, 1.0, 0.0, 1.0), t, 1.0))
    for b in result.objects:
        if b.is_finite():
            a.points.append(_box_loop(b, (1.0, 0.0, 1.0, 1.0), t, 1.0))
    return a
