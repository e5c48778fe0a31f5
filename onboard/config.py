"""The on-board service's one TOML config, loaded once into frozen dataclasses and checked at load.

Theory of operation
-------------------
``load_config(path)`` parses the file with :mod:`tomllib` and builds a :class:`ServiceConfig`, one
frozen dataclass per section (STYLE.md habit 7).  Every key is checked against its section's fields and
every value against the field's type and range; the first problem is raised as a
:class:`~onboard.errors.UserError` whose message names file, section, key, expectation and value::

    onboard.toml: [mavlink] baud: expected a positive integer, got "fast"

Sections: ``[mavlink]`` (link to the autopilot / router, signing), ``[camera]`` (capture and
intrinsics), ``[sync]`` / ``[tracker]`` / ``[background]`` / ``[engine]`` (the core's own config
dataclasses, filled field by field), ``[budget]`` (frame-budget policy), ``[downlink]`` (results to
the ground over UDP), ``[log]`` (MCAP log and state directories).  Every section is optional.
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import logging
import math
import re
import string
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from onboard.adapters.lookup import is_ipv6
from onboard.core.settings import BackgroundConfig, EngineConfig, SyncConfig, TrackerConfig
from onboard.core.types import CameraModel
from onboard.errors import UserError

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Sections


@dataclass(frozen=True, slots=True)
class MavlinkConfig:
    """Where the autopilot's MAVLink is and who we are on it.

    `connection`: ``serial:/dev/serial0`` (with `baud`), ``udpin:HOST:PORT`` (listen, reply to every
    peer heard, e.g. a mavlink-router endpoint), ``udpout:HOST:PORT`` (send to a fixed peer) or
    ``tcp:HOST:PORT`` (client); an IPv6 HOST as ``[::1]`` (or ``::1``).  `system_id` is the vehicle's system id (a camera component shares it);
    `component_id` 100 is MAV_COMP_ID_CAMERA.  `source` "pymavlink" reads telemetry from the same link;
    "mavsdk" reads it through MAVSDK from `mavsdk_url` while commands still use the link.
    """

    connection: str = "serial:/dev/serial0"
    baud: int = 921600
    system_id: int = 1
    component_id: int = 100
    source: Literal["pymavlink", "mavsdk"] = "pymavlink"
    mavsdk_url: str = "udpin://0.0.0.0:14540"
    request_streams: bool = True
    attitude_hz: float = 100.0
    position_hz: float = 10.0
    gps_hz: float = 5.0
    system_time_hz: float = 1.0
    reconnect_s: float = 1.0
    heartbeat_hz: float = 1.0
    signing_key: str = ""  # 64 hex digits, or empty
    signing_key_file: str = ""  # file holding 64 hex digits (or 32 raw bytes), or empty
    signing_link_id: int = 0

    @property
    def transport(self) -> str:
        return self.connection.split(":", 1)[0]

    def endpoint(self) -> tuple[str, int]:
        """(host, port) of a udpin/udpout/tcp connection.  An IPv6 address comes without the
        brackets of ``[::1]:14550`` (the usual spelling, which the ground station's
        ``Endpoint.parse`` takes too): looked up with them it was "Name or service not known",
        retried for ever.  ``::1:14550`` is the same address (the port is after the last colon)."""
        _, rest = self.connection.split(":", 1)
        host, port = rest.rsplit(":", 1)
        if host.startswith("[") and host.endswith("]"):
            host = host[1:-1]
        return host, int(port)

    def device(self) -> str:
        return self.connection.split(":", 1)[1]

    def key_bytes(self, base: Path | None = None) -> bytes | None:
        """The 32-byte signing key, or None when signing is off."""
        if self.signing_key:
            return bytes.fromhex(self.signing_key)
        if self.signing_key_file:
            p = Path(self.signing_key_file)
            if base is not None and not p.is_absolute():
                p = base / p
            try:
                raw = p.read_bytes()
                problem = key_file_problem(p)
            except OSError as exc:
                raise UserError(f"[mavlink] signing_key_file: cannot read {p}: {exc.strerror}") from None
            if problem is not None:
                raise UserError(f"[mavlink] signing_key_file: {problem}")
            key = key_from_file_bytes(raw)
            if key is None:
                raise UserError(f"[mavlink] signing_key_file: {p} {KEY_FILE_FORMAT}")
            return key
        return None


@dataclass(frozen=True, slots=True)
class CameraSection:
    """Capture source and intrinsics.  `source`: device index ("0"), a file, an RTSP URL or a
    GStreamer pipeline (contains "!").  Intrinsics from lens+sensor or fx/fy/cx/cy (fx > 0 wins)."""

    source: str = "0"
    width: int = 640
    height: int = 480
    fps: float = 15.0
    focal_length_mm: float = 3.5
    sensor_width_mm: float = 3.68
    sensor_height_mm: float = 2.76
    fx: float = 0.0
    fy: float = 0.0
    cx: float = -1.0
    cy: float = -1.0
    mount_yaw_deg: float = 0.0
    reconnect_s: float = 1.0
    pace: bool = True  # files: deliver at `fps` like a live camera (else as fast as they decode)
    loop: bool = False  # files: start again at the end
    # devices: the pixel format to ask for, e.g. "MJPG" (a USB camera's 720p at 30 fps is often
    # MJPG only: uncompressed it does not fit USB 2); "" takes the driver's choice
    fourcc: str = ""

    def model(self) -> CameraModel:
        if self.fx > 0:
            fy = self.fy if self.fy > 0 else self.fx
            cx = self.cx if self.cx >= 0 else (self.width - 1) / 2.0
            cy = self.cy if self.cy >= 0 else (self.height - 1) / 2.0
            return CameraModel(self.width, self.height, self.fx, fy, cx, cy,
                               math.radians(self.mount_yaw_deg), self.fps)
        return CameraModel.from_sensor(
            width_px=self.width, height_px=self.height, focal_length_mm=self.focal_length_mm,
            sensor_width_mm=self.sensor_width_mm, sensor_height_mm=self.sensor_height_mm,
            mount_yaw_deg=self.mount_yaw_deg, fps=self.fps)


@dataclass(frozen=True, slots=True)
class BudgetSection:
    """Frame-budget policy (see onboard.core.budget).  `period_ms` 0 = one camera frame period."""

    period_ms: float = 0.0
    headroom: float = 0.9  # plan to use at most this share of the period
    ema_alpha: float = 0.2  # weight of the newest compute time in the running estimates


@dataclass(frozen=True, slots=True)
class DownlinkSection:
    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 14600


@dataclass(frozen=True, slots=True)
class LogSection:
    dir: str = "logs"  # MCAP output
    mcap: bool = True
    state_dir: str = "state"  # signing timestamps survive restarts here
    results_jsonl: str = ""  # optional: also write results.jsonl lines here
    # a new NAME_001.mcap … each this many MB (0: one file a run); the log stops, and tracking goes
    # on, when the disk's free space falls below min_free_mb (a 752x480 flight logs ~1-2.3 MB a
    # second).  Not 0 by default: the MCAP writer keeps ~800 B per chunk of an open file until it
    # closes it, for the file's index (9 chunks a second at 752x480 and 30 fps: ~26 MB an hour of
    # resident memory for an always-on unit), and FAT32 cards and sticks refuse a file past 4 GiB.
    rotate_mb: float = 1024.0
    min_free_mb: float = 200.0


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    camera: CameraSection = field(default_factory=CameraSection)
    budget: BudgetSection = field(default_factory=BudgetSection)
    downlink: DownlinkSection = field(default_factory=DownlinkSection)
    log: LogSection = field(default_factory=LogSection)
    # the core's own sections, kept as checked key/value pairs; engine_config() builds EngineConfig
    sync: tuple[tuple[str, Any], ...] = ()
    tracker: tuple[tuple[str, Any], ...] = ()
    background: tuple[tuple[str, Any], ...] = ()
    engine: tuple[tuple[str, Any], ...] = ()
    base_dir: str = "."  # folder of the config file: relative paths in it are relative to this

    def path(self, p: str) -> Path:
        q = Path(p)
        return q if q.is_absolute() else Path(self.base_dir) / q

    def engine_config(self) -> EngineConfig:
        """The core's EngineConfig with [engine], [sync], [tracker], [background] applied."""
        kw: dict[str, Any] = dict(self.engine)
        for name, items, cls in (("sync", self.sync, SyncConfig), ("tracker", self.tracker, TrackerConfig),
                                 ("background", self.background, BackgroundConfig)):
            if items:
                kw[name] = _build(cls, dict(items), f"[{name}]", "")
        return EngineConfig(**kw)


#: The config sections EngineConfig's nested configs are read from, and all the core's sections
#: (the [engine] scalars first): what a flight log records (`engine_sections`).
ENGINE_SUBSECTIONS = ("sync", "tracker", "background")
ENGINE_SECTIONS = ("engine", *ENGINE_SUBSECTIONS)


def engine_sections(engine: EngineConfig) -> dict[str, dict[str, Any]]:
    """`engine` as the core's four sections, ``engine``, ``sync``, ``tracker`` and
    ``background``, with every field set (JSON-ready; nested configs as sub-tables, None as
    null): what a flight log records, so that its replay runs the engine the flight ran whatever
    the defaults of the software that replays it.  ``config_from_dict(engine_sections(e))
    .engine_config()`` behaves as `e` (a None tracker or background comes back as its defaults,
    which is what None means)."""
    return {
        "engine": {f.name: getattr(engine, f.name) for f in dataclasses.fields(engine)
                   if f.name not in ENGINE_SUBSECTIONS},
        "sync": dataclasses.asdict(engine.sync),
        "tracker": dataclasses.asdict(engine.tracker or TrackerConfig()),
        "background": dataclasses.asdict(engine.background or BackgroundConfig()),
    }


# --------------------------------------------------------------------------------------------
# Loading and checking


def load_config(path: str | Path) -> ServiceConfig:
    """Read and check `path`; raises UserError naming the first problem."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise UserError(f"{p}: cannot read config: {exc.strerror}") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{p.name}: not valid TOML: {exc}") from None
    cfg = config_from_dict(doc, name=p.name, base_dir=str(p.resolve().parent))
    if cfg.mavlink.signing_key:
        # the key in the config is as secret as in a key file, and `sudo cp` leaves the config
        # 644: refused the same way (a 644 key file was refused while the same key inline passed)
        try:
            problem = key_file_problem(p)
        except OSError as exc:
            raise UserError(f"{p}: cannot read config: {exc.strerror}") from None
        if problem is not None:
            raise UserError(f"{p.name}: [mavlink] signing_key: the key is in the config, and {problem}; "
                            f"or move the key to a signing_key_file of its own")
    return cfg


def config_from_dict(doc: dict[str, Any], *, name: str = "config", base_dir: str = ".") -> ServiceConfig:
    sections = {"mavlink": MavlinkConfig, "camera": CameraSection, "budget": BudgetSection,
                "downlink": DownlinkSection, "log": LogSection}
    core = {"sync": SyncConfig, "tracker": TrackerConfig, "background": BackgroundConfig,
            "engine": _engine_section()}
    kw: dict[str, Any] = {"base_dir": base_dir}
    for key, value in doc.items():
        if key not in sections and key not in core:
            known = ", ".join(f"[{k}]" for k in [*sections, *core])
            raise UserError(f"{name}: unknown section [{key}] (known: {known})")
        if not isinstance(value, dict):
            raise UserError(f"{name}: [{key}] must be a table, got {_show(value)}")
        if key in sections:
            kw[key] = _build(sections[key], value, f"[{key}]", name)
        else:
            # check now (names, types, ranges); keep the pairs so the engine is built later
            _build(core[key], value, f"[{key}]", name)
            kw[key] = tuple(sorted(value.items()))
    cfg = ServiceConfig(**kw)
    _check_semantics(cfg, name)
    if "camera" in doc or "budget" in doc:
        # a service's config; the core's sections alone (a flight log's config.json, the warm-up
        # child's) have no frame period of their own, and the default camera's refused replays
        problem = lookahead_problem(cfg)
        if problem is not None:
            raise UserError(f"{name}: {problem}")
    return cfg


def lookahead_problem(cfg: ServiceConfig) -> str | None:
    """Why the service cannot run with this [sync] lookahead_us (it waits that long for each
    frame's telemetry, so it must be below the frame period), or None.  Checked at load, so that
    `onboard check-config` refuses what `onboard run` refused: any camera of 100 fps or more
    with the default 10 ms."""
    sync = dict(cfg.sync)
    lookahead_us = int(sync.get("lookahead_us", SyncConfig().lookahead_us))
    b, c = cfg.budget, cfg.camera
    if b.period_ms > 0:
        period_us, source = int(b.period_ms * 1000), f"[budget] period_ms {b.period_ms:g}"
    else:
        period_us, source = int(round(1e6 / c.fps)), f"[camera] fps {c.fps:g}"
    if 0 <= lookahead_us < period_us:
        return None
    default = "" if "lookahead_us" in sync else " (the default)"
    return (f"{source} gives a frame period of {period_us} us, not above [sync] lookahead_us "
            f"{lookahead_us}{default}: lower lookahead_us"
            + ("" if b.period_ms > 0 else " or set [budget] period_ms"))


#: A serial device with the baud glued on (pymavlink's "DEV:BAUD", MAVProxy's "DEV,BAUD"); a
#: /dev/serial/by-path name has colons too, but never digits alone after the last one.
_GLUED_BAUD = re.compile(r"(.+)[:,](\d+)")

#: How far the image's width/height may be from the sensor's before fx and fy disagree by more
#: than a rounded datasheet explains (a 1/2.3" sensor is 6.17x4.55 mm, 1.7 % off 4:3); the
#: common frame shapes (4:3, 3:2, 5:4, 16:9) are 6.7 % or more apart.
ASPECT_TOLERANCE = 0.05

#: The highest rate a [mavlink] *_hz key may ask for.  Above it no autopilot delivers (ArduPilot
#: sends a stream at most once per main-loop run, 400 Hz on a Copter; PX4's ATTITUDE follows its
#: ~250 Hz attitude estimate), and past 65535 Hz REQUEST_DATA_STREAM cannot carry the rate at all.
MAX_RATE_HZ = 1000.0

#: The connection schemes MAVSDK 4 takes (udp:// and tcp:// are its deprecated spellings).
_MAVSDK_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout", "serial", "serial_flowcontrol", "udp", "tcp")


def _check_semantics(cfg: ServiceConfig, name: str) -> None:
    m = cfg.mavlink
    where = f"{name}: [mavlink]"
    if m.transport not in ("serial", "udpin", "udpout", "tcp"):
        raise UserError(f'{where} connection: expected "serial:DEV", "udpin:HOST:PORT", '
                        f'"udpout:HOST:PORT" or "tcp:HOST:PORT", got {_show(m.connection)}')
    if m.transport == "serial":
        glued = _GLUED_BAUD.fullmatch(m.device())
        if glued:
            # pymavlink's habit ("/dev/ttyAMA0:921600", mavproxy's --master "/dev/ttyAMA0,921600"):
            # the service would try to open a device of that name, and say only "No such file"
            raise UserError(f'{where} connection: the baud goes in its own key, not after the device: '
                            f'connection = "serial:{glued[1]}" and baud = {glued[2]}, '
                            f'got {_show(m.connection)}')
        if not m.device():
            raise UserError(f'{where} connection: expected "serial:DEV" (e.g. "serial:/dev/serial0"), '
                            f'got {_show(m.connection)}')
    else:
        try:
            host, port = m.endpoint()
        except ValueError:
            raise UserError(f"{where} connection: expected HOST:PORT after {m.transport}:, "
                            f"got {_show(m.connection)}") from None
        if not (0 < port < 65536) or not host:
            raise UserError(f"{where} connection: port must be 1..65535, got {_show(m.connection)}")
        if ":" in host and not is_ipv6(host) or "[" in host or "]" in host:
            # "udpout:tcp:127.0.0.1:5760" looked up the host "tcp:127.0.0.1" for ever; a colon
            # in HOST is only an IPv6 address's (as the ground station's Endpoint.parse has it)
            raise UserError(f"{where} connection: expected HOST:PORT after {m.transport}: with a "
                            f"host name, an IPv4 address or an IPv6 address (as [::1]:PORT), "
                            f"got {_show(m.connection)}")
    if m.source == "mavsdk":
        # MAVSDK's own URL syntax, not pymavlink's: "udpin:0.0.0.0:14540" is refused by MAVSDK at
        # connect time (CONNECTION_URL_INVALID), after the service has started
        scheme, sep, rest = m.mavsdk_url.partition("://")
        if not sep or scheme not in _MAVSDK_SCHEMES or not rest:
            raise UserError(f'{where} mavsdk_url: expected a MAVSDK URL, "udpin://HOST:PORT", '
                            f'"udpout://HOST:PORT", "tcpin://HOST:PORT", "tcpout://HOST:PORT" or '
                            f'"serial:///dev/DEV:BAUD", got {_show(m.mavsdk_url)}')
    if not (1 <= m.system_id <= 255):
        raise UserError(f"{where} system_id: expected 1..255, got {m.system_id}")
    if not (1 <= m.component_id <= 255):
        raise UserError(f"{where} component_id: expected 1..255, got {m.component_id}")
    if not (0 <= m.signing_link_id <= 255):
        raise UserError(f"{where} signing_link_id: expected 0..255, got {m.signing_link_id}")
    if m.signing_key:
        # the key is a secret: name where it goes wrong, never what it holds
        bad = next((i for i, ch in enumerate(m.signing_key)
                    if ch not in string.hexdigits and not ch.isspace()), None)
        if bad is not None:
            raise UserError(f"{where} signing_key: expected 64 hex digits (32 bytes), character "
                            f"{bad + 1} is not hexadecimal (the key is not shown)")
        try:
            key = bytes.fromhex(m.signing_key)
        except ValueError:
            key = b""
        if len(key) != 32:
            raise UserError(f"{where} signing_key: expected 64 hex digits (32 bytes), got "
                            f"{len(m.signing_key)} characters")
        if m.signing_key_file:
            raise UserError(f"{where}: give signing_key or signing_key_file, not both")
    for k in ("attitude_hz", "position_hz", "gps_hz", "system_time_hz", "heartbeat_hz"):
        if not 0 < getattr(m, k) <= MAX_RATE_HZ:
            raise UserError(f"{where} {k}: expected 0 < hz <= {MAX_RATE_HZ:g}, got {getattr(m, k)}")
    if not m.reconnect_s > 0:
        raise UserError(f"{where} reconnect_s: expected a positive number, got {m.reconnect_s}")
    c = cfg.camera
    if not c.source.strip():
        raise UserError(f'{name}: [camera] source: expected a device index ("0"), a file, an RTSP URL '
                        f'or a GStreamer pipeline, got {_show(c.source)}')
    # fx <= 0 meant "use the lens and sensor", so a negative fx, an fy or a cx/cy off the image
    # passed and were silently ignored (or, off the image, put the principal point there)
    if c.fx < 0:
        raise UserError(f"{name}: [camera] fx: expected a focal length in pixels > 0 (or 0: from the "
                        f"lens and sensor), got {c.fx}")
    if c.fy < 0 or (c.fy > 0 and not c.fx > 0):
        raise UserError(f"{name}: [camera] fy: expected > 0 with fx (or 0: the same as fx), got {c.fy}"
                        + ("" if c.fx > 0 else " without fx"))
    for k, size, dim in (("cx", c.width, "width"), ("cy", c.height, "height")):
        v = getattr(c, k)
        if v != -1.0 and not c.fx > 0:  # the lens-and-sensor form puts it at the centre regardless
            raise UserError(f"{name}: [camera] {k}: given without fx, where it is not used (the lens "
                            f"and sensor put it at the image centre): give fx too, or leave {k} out")
        if v != -1.0 and not 0 <= v <= size - 1:
            raise UserError(f"{name}: [camera] {k}: expected a pixel of the image, 0..{size - 1} "
                            f"([camera] {dim} {size}), or -1 for its centre, got {v}")
    # named here, not by CameraModel: its messages are in derived pixels (fx=-608.7) or none at all
    # (a zero sensor size divided by zero); the lens and sensor only count without fx
    for k in ("fps", *(("focal_length_mm", "sensor_width_mm", "sensor_height_mm") if not c.fx > 0 else ())):
        if not getattr(c, k) > 0:
            raise UserError(f"{name}: [camera] {k}: expected a positive number, got {getattr(c, k)}")
    try:
        c.model()
    except ValueError as exc:
        raise UserError(f"{name}: [camera]: {exc}") from None
    if not c.fx > 0 and (why := aspect_problem(c.width, c.height, c.sensor_width_mm,
                                               c.sensor_height_mm)) is not None:
        raise UserError(f"{name}: [camera]: {why}")
    if not c.reconnect_s > 0:
        raise UserError(f"{name}: [camera] reconnect_s: expected a positive number, got {c.reconnect_s}")
    if c.fourcc and (len(c.fourcc) != 4 or not c.fourcc.isascii() or not c.fourcc.isprintable()):
        raise UserError(f'{name}: [camera] fourcc: expected four characters such as "MJPG" or "YUYV" '
                        f"(or \"\" for the driver's choice), got {_show(c.fourcc)}")
    b = cfg.budget
    if b.period_ms < 0:
        raise UserError(f"{name}: [budget] period_ms: expected >= 0, got {b.period_ms}")
    if not 0 < b.headroom <= 1:
        raise UserError(f"{name}: [budget] headroom: expected a number in (0, 1], got {b.headroom}")
    if not 0 < b.ema_alpha <= 1:
        raise UserError(f"{name}: [budget] ema_alpha: expected a number in (0, 1], got {b.ema_alpha}")
    for key in ("rotate_mb", "min_free_mb"):
        value = getattr(cfg.log, key)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise UserError(f"{name}: [log] {key}: expected a number of megabytes >= 0, got {value!r}")
    if 0 < cfg.log.rotate_mb < 1:
        raise UserError(f"{name}: [log] rotate_mb: expected 0 (no rotation) or at least 1 MB, "
                        f"got {cfg.log.rotate_mb}")
    if not (0 < cfg.downlink.port < 65536):
        raise UserError(f"{name}: [downlink] port: expected 1..65535, got {cfg.downlink.port}")
    if cfg.downlink.enabled and not _is_host(cfg.downlink.host):
        raise UserError(f"{name}: [downlink] host: expected an IP address or a host name, "
                        f"got {_show(cfg.downlink.host)}")
    sync = _build(SyncConfig, dict(cfg.sync), "[sync]", name)  # checked already: no error here
    _check_signs(sync, f"{name}: [sync]", _SYNC_POSITIVE, _SYNC_NON_NEGATIVE)
    _check_signs(sync.timebase, f"{name}: [sync.timebase]", _TIMEBASE_POSITIVE, _TIMEBASE_NON_NEGATIVE)


def aspect_problem(width: int, height: int, sensor_width_mm: float, sensor_height_mm: float) -> str | None:
    """Why a frame's shape is not the sensor's, or None: from_sensor gives fx = f·W/sensor_w and
    fy = f·H/sensor_h, so 1280x720 on a 3.68x2.76 mm (4:3) sensor makes fx 33 % larger than fy
    (pixels 33 % taller than wide), and every ground distance along one of the image's axes is
    off by that.  For [camera] (check-config, the service) and a recording's camera.toml.
    The sensor size must be the area that mode reads out (a 16:9 mode crops a 4:3 sensor), or
    the intrinsics given in pixels (fx, fy) from a calibration."""
    image = width / height
    sensor = sensor_width_mm / sensor_height_mm
    apart = max(image / sensor, sensor / image) - 1.0  # = how much larger fx is than fy, or fy than fx
    if apart <= ASPECT_TOLERANCE:
        return None
    return (f"the frame's aspect ratio is not the sensor's: width/height = "
            f"{width}/{height} = {image:.3f}, sensor_width_mm/sensor_height_mm = "
            f"{sensor_width_mm:g}/{sensor_height_mm:g} = {sensor:.3f} (fx and fy would differ by "
            f"{apart * 100:.0f} %); give the sensor's active area in that mode "
            f"(a 16:9 mode of a 4:3 sensor reads a crop: e.g. sensor_height_mm = "
            f"{sensor_width_mm / image:.3g}), or fx and fy in pixels from a calibration")


# [sync] durations and noise levels that only make sense > 0: a stale limit of 0 calls every
# sample stale, a history of 0 keeps one sample, a sigma of 0 trusts a sensor absolutely (and its
# sign is squared away); those >= 0, where 0 is "none" (no lookahead, no fit window, no velocity
# check, restart at once) but a negative window is nonsense (the climb check then fails on an
# empty window)
_SYNC_POSITIVE = ("stale_attitude_us", "stale_position_us", "stale_height_us", "history_s",
                  "height_sigma_m", "vertical_velocity_sigma_m_s", "fused_sigma_m", "gps_sigma_m",
                  "velocity_sigma_m_s", "accel_sigma_m_s2", "max_ahead_us", "max_climb_m_s",
                  "max_height_m")
_SYNC_NON_NEGATIVE = ("lookahead_us", "attitude_fit_us", "attitude_gyro_fit_us", "climb_check_us",
                      "velocity_check_us", "gate_reset_us", "height_jump_margin_m")
# [sync.timebase]: a bucket of 0 divides by zero, a step of 0 calls every jitter a clock step
_TIMEBASE_POSITIVE = ("bucket_us", "step_us")
_TIMEBASE_NON_NEGATIVE = ("reboot_jump_us", "prompt_us", "offline_tolerance_us")


def _check_signs(obj: Any, where: str, positive: tuple[str, ...], non_negative: tuple[str, ...]) -> None:
    for k in positive:
        v = getattr(obj, k)
        if not v > 0:
            word = "a positive integer" if isinstance(v, int) else "a positive number"
            raise UserError(f"{where} {k}: expected {word}, got {_show(v)}")
    for k in non_negative:
        v = getattr(obj, k)
        if not v >= 0:
            raise UserError(f"{where} {k}: expected >= 0, got {_show(v)}")


_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def _is_host(host: str) -> bool:
    """Whether `host` is an IP address or a plausible host name (RFC 1123 labels), without
    asking DNS: a check at load must not wait on the network.  An all-digit last label must be
    an address ("10.0.0.300" is a typo, not a name)."""
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        pass
    name = host[:-1] if host.endswith(".") else host
    labels = name.split(".")
    return (0 < len(name) <= 253 and all(_HOST_LABEL.fullmatch(label) for label in labels)
            and not labels[-1].isdigit())


def folder_problems(cfg: ServiceConfig) -> list[str]:
    """Why the service could not make or write its folders (`[log] dir` when it logs, `state_dir`)
    and its `results_jsonl` file, one line each naming the key; [] when it can.  Tried as
    `onboard replay` tries its output (`errors.check_writable`: made and taken away again,
    nothing left behind).  Not part of loading (a replay loads a flight log's config on another
    machine); `onboard check-config` and `onboard run` ask.  Before, `dir = "/proc/nope"` passed
    the check and `run` said only "/proc/nope: No such file or directory"; a `results_jsonl` the
    service cannot write passed too, and `run` failed on it.

    A relative path is the config file's folder's (`ServiceConfig.path`), not the current
    folder's: under the unit that is /etc/teletrack, read-only to the service
    (ProtectSystem=strict), while its working directory is /var/lib/teletrack.  A relative
    path (`results_jsonl`, `dir`, `state_dir`, their defaults too) is said (a warning on the
    log, once per check) when the two differ, and a
    problem with a relative path names where it resolved."""
    from .errors import UserError, check_writable

    out = []
    for key, value, used, probe in (
            ("dir", cfg.log.dir, cfg.log.mcap, True), ("state_dir", cfg.log.state_dir, True, True),
            ("results_jsonl", cfg.log.results_jsonl, bool(cfg.log.results_jsonl), False)):
        if not used:
            continue
        where, relative = cfg.path(value), _relative_note(cfg, value)
        if not probe and where.exists() and not where.is_file() and not where.is_dir():
            continue  # a pipe or a device (a consumer reading live): opening it to try may block
        try:
            # a folder is tried with a file in it; the results file is tried itself
            check_writable(where / ".teletrack-write-check" if probe else where)
        except UserError as exc:
            out.append(f"[log] {key} = {value!r}: {exc}" + relative)
            continue
        if relative:
            # the defaults of dir and state_dir ("logs", "state") are relative too: under the unit
            # they are in /etc/teletrack, read-only there, and the start failed on them
            default = " (the default)" if value == getattr(LogSection(), key) else ""
            log.warning("[log] %s = %r%s is relative: it is written %s %s%s", key, value, default,
                        "to" if key == "results_jsonl" else "in", where, relative)
    return out


def camera_source_warning(cfg: ServiceConfig) -> str | None:
    """A line for `onboard check-config` when [camera] source is a file that is not there (a
    warning, not an error: it may be copied there later), else None.  The service waits for it
    (retried every reconnect_s), and under the unit the start timed out and restarted for ever.
    A device node (/dev/...) comes and goes with its cable; a URL, a pipeline or an index is not
    a file."""
    src = cfg.camera.source.strip()
    if (src.isdigit() or "!" in src or "://" in src or re.match(r"[A-Za-z][\w+.-]*:", src)
            or src.startswith("/dev/") or Path(src).exists()):
        return None
    where = "" if Path(src).is_absolute() else (
        f" (a relative source is opened from the service's working directory, here {Path.cwd()}; "
        f"/var/lib/teletrack under the unit)")
    return (f"[camera] source = {src!r}: no such file{where}; the service waits for it, retrying "
            f"every [camera] reconnect_s = {cfg.camera.reconnect_s:g} s")


def _relative_note(cfg: ServiceConfig, value: str) -> str:
    """Why a relative path resolved where it did, when that is not the current folder's ("" else)."""
    if Path(value).is_absolute():
        return ""
    base = Path(cfg.base_dir).resolve()
    if base == Path.cwd().resolve():
        return ""
    return (f" (a relative path in the config is taken from the config's folder, {base}, not from "
            f"the current one; give an absolute path)")


def _build(cls: type, table: dict[str, Any], section: str, name: str) -> Any:
    """cls(**table) with every key and value checked against cls's fields (recursing into
    nested dataclass fields given as sub-tables)."""
    prefix = f"{name}: {section}" if name else section
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kw: dict[str, Any] = {}
    for key, value in table.items():
        if key not in fields or key == "base_dir":
            known = ", ".join(k for k in fields)
            raise UserError(f"{prefix}: unknown key {key!r} (known: {known})")
        kw[key] = _check_value(hints[key], value, f"{prefix} {key}", f"{section[:-1]}.{key}]")
    try:
        return cls(**kw)
    except (ValueError, TypeError) as exc:
        raise UserError(f"{prefix}: {exc}") from None


def _check_value(tp: Any, value: Any, where: str, sub_section: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise UserError(f"{where}: expected one of {', '.join(_show(a) for a in allowed)}, "
                            f"got {_show(value)}")
        return value
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in typing.get_args(tp):
            return None  # TOML has no null; a log's JSON record (`engine_sections`) has
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _check_value(args[0], value, where, sub_section)
        return value  # e.g. `object | None`: the core checks it
    if origin is tuple:
        # a TOML array or a log's JSON list; the frozen configs hold tuples
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{where}: expected an array, got {_show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_value(args[0], v, where, sub_section) for v in value)
        if args and len(args) != len(value):
            raise UserError(f"{where}: expected an array of {len(args)}, got {len(value)} values")
        return tuple(_check_value(a, v, where, sub_section) for a, v in zip(args, value)) if args else tuple(value)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise UserError(f"{where}: expected a table, got {_show(value)}")
        return _build(tp, value, sub_section, where.split(":")[0] if ":" in where else "")
    if tp is bool:
        if not isinstance(value, bool):
            raise UserError(f"{where}: expected true or false, got {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"{where}: expected {_int_word(where)}, got {_show(value)}")
        if _wants_positive(where) and value <= 0:
            raise UserError(f"{where}: expected {_int_word(where)}, got {_show(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise UserError(f"{where}: expected a number, got {_show(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise UserError(f"{where}: expected a string, got {_show(value)}")
        return value
    return value


# integer fields that must be > 0 (ids and ports have their own range checks)
_POSITIVE_INTS = {"baud", "width", "height"}


def _wants_positive(where: str) -> bool:
    return where.rsplit(" ", 1)[-1] in _POSITIVE_INTS


def _int_word(where: str) -> str:
    return "a positive integer" if _wants_positive(where) else "an integer"


def _show(value: Any) -> str:
    if isinstance(value, str):
        return '"' + value.replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return repr(value)


def key_file_problem(path: Path) -> str | None:
    """Why the signing key file `path` must not be used, or None: every user may read (or write)
    it.  Whoever reads the key can sign commands that steer the camera, so a key file open to
    all is refused, as ssh refuses such a private key.  Raises OSError if it cannot be read."""
    import stat

    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o007:
        return (f"{path} is open to every user (mode {mode:04o}): chmod 600 it (or 640, for the "
                f"group that runs the service)")
    return None


KEY_FILE_FORMAT = "must hold 64 hex digits or 32 raw bytes"


def key_from_file_bytes(raw: bytes) -> bytes | None:
    """A signing key file's 32-byte key: 64 hex digits (whitespace anywhere allowed) or 32 raw
    bytes; None when it holds neither.  The one rule for the service and the ground station."""
    try:
        key = bytes.fromhex(raw.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) == 32:
        return key
    return bytes(raw) if len(raw) == 32 else None


@functools.cache  # one class for every config read (a replay reads one per log)
def _engine_section() -> type:
    """[engine]: EngineConfig's scalar knobs (ego_mode, correction, segment, refine, gps_error_m)."""
    scalar = [f for f in dataclasses.fields(EngineConfig) if f.name not in ENGINE_SUBSECTIONS]
    hints = typing.get_type_hints(EngineConfig)
    return dataclasses.make_dataclass(
        "EngineSection", [(f.name, hints[f.name], field(default=f.default)) for f in scalar], frozen=True)
