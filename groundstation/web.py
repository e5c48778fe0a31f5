"""A small HTTP/1.1 server on ``asyncio.start_server``: the page, its state feed, and its commands.

Theory of operation
-------------------
One minimal request parser (request line, headers, ``Content-Length`` body; keep-alive; size limits)
and a dispatcher.  The server itself knows only static files, authentication and the wire format of
responses; what the routes *mean* comes from a backend (:class:`LiveBackend` for ``groundstation
run``, :class:`groundstation.review.ReviewBackend` for ``groundstation review``), which implements
``async handle(request) -> Response | None``.

Live routes: ``GET /api/state`` (the :class:`~groundstation.link_model.LinkModel` snapshot),
``GET /api/events`` (the same snapshot as Server-Sent Events, 10 per second), ``GET
/api/preview.jpg?f=N`` (frame N's preview while the model keeps it, 404 after; without ``f`` the
newest; ``X-Frame-Index`` names the frame either way), ``POST /api/track/rectangle`` ``{x1, y1, x2, y2, frame?}``,
``POST /api/track/point`` ``{x, y, radius?, frame?}``, ``POST /api/stop`` — each command answers
with its COMMAND_ACK result once the vehicle has answered (or timed out), or with ``"superseded"``
as soon as a newer command of the same kind replaces it unanswered (a second box drawn before the
first was ACKed: the newer request carries the outcome; the page shows that one).  ``frame`` is the
index of the preview the operator drew on (the page sends it; `commands.with_shown_frame`).

Safety (issue 5):

* :func:`check_bind` refuses a non-loopback bind without a token; with a token every ``/api/``
  request must carry it (``?token=``, ``Authorization: Bearer`` or ``X-Token``), compared in
  constant time.
* on a loopback bind the ``Host`` header must name the loopback (defeats DNS rebinding: a page
  from elsewhere cannot make the browser talk to us under its own name).
* every ``/api/`` request that is not a GET or HEAD (the commands, ``/api/stop`` included) must
  have ``Content-Type: application/json`` (415 otherwise: a cross-site form cannot send that
  without a CORS preflight, which we never grant; a bodiless stop used to slip through) and, when
  it carries an ``Origin`` header, the page's own origin: ``http://`` plus the ``Host`` the request
  came to (403 otherwise; a browser sends Origin with every cross-site POST, so a page elsewhere
  cannot fire a command even with a guessed token).  Every value is validated server-side by
  :mod:`groundstation.commands` before anything is sent, and, once the camera has said its image
  size, a box the onboard would refuse (too small, too large: the onboard's own rule,
  :func:`onboard.camera_component.roi_problem` / ``point_roi``) is refused here with the reason
  (400), which the page shows; the onboard's DENIED would say only "denied".
* :attr:`WebServer.url` holds the token (tests open the page with it); what is printed (to the
  journal, under systemd) is :meth:`WebServer.display_url`, which does not, unless asked.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import struct
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Awaitable, Callable, Protocol
from urllib.parse import parse_qs, unquote, urlsplit

from .commands import AckResult, CommandError, CommandSender
from .link_model import CommandRecord, LinkModel

try:  # Linux: the bytes a TCP socket holds that its peer has not acknowledged (SIOCOUTQ)
    import fcntl
    from termios import TIOCOUTQ as _SIOCOUTQ
except ImportError:  # pragma: no cover - other platforms see asyncio's buffer only
    fcntl, _SIOCOUTQ = None, None

STATIC_DIR = Path(__file__).resolve().parent / "static"
MAX_HEADER_BYTES = 16 * 1024
MAX_BODY_BYTES = 16 * 1024
# A request (or the next one on a kept-alive connection) must come whole within this: a client
# that sends a few bytes and stops held a connection open for good, and a handful of them would
# hold the operator's page out.
REQUEST_TIMEOUT_S = 30.0
# Connections at once (a page uses a few: the state stream, previews, commands); more are turned
# away with 503 instead of costing the ground station memory and file descriptors.
MAX_CONNECTIONS = 64
SSE_PERIOD_S = 0.1
PAGE_NAME_MAX = 64  # a command's `page` (the page's own random name, see link_model.CommandRecord)
_STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8"}
_REASONS = {200: "OK", 204: "No Content", 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden",
            404: "Not Found", 405: "Method Not Allowed", 413: "Payload Too Large",
            408: "Request Timeout", 415: "Unsupported Media Type", 421: "Misdirected Request",
            431: "Request Header Fields Too Large",
            500: "Internal Server Error", 503: "Service Unavailable"}


def undelivered_bytes(writer: asyncio.StreamWriter) -> int:
    """Bytes written to this connection that the peer has not yet acknowledged: asyncio's buffer,
    plus the kernel's send queue where the platform tells it (Linux)."""
    n = writer.transport.get_write_buffer_size()
    sock = writer.get_extra_info("socket")
    if sock is not None and fcntl is not None:
        try:
            n += struct.unpack("i", fcntl.ioctl(sock.fileno(), _SIOCOUTQ, b"\0" * 4))[0]
        except OSError:
            pass
    return n


class BindError(ValueError):
    """The server must not start with this address/token combination."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str | None) -> None:
    """Issue 5 safety: loopback needs nothing; anything else needs a token of some strength."""
    if is_loopback(host):
        return
    if not token:
        raise BindError(f"refusing to serve on {host} without --token (only 127.0.0.1 is open by default)")
    if len(token) < 8:
        raise BindError("--token must be at least 8 characters when serving beyond 127.0.0.1")


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port_s = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"port must be a number in {text!r}") from None
    if not 0 <= port < 65536:
        raise ValueError(f"port must be 0..65535 in {text!r}")
    return host.strip("[]"), port


@dataclass(slots=True)
class Request:
    method: str
    path: str
    query: dict[str, str]
    headers: dict[str, str]
    body: bytes = b""

    def json(self) -> Any:
        if not _is_json(self):
            raise HttpError(415, "commands must be sent as application/json")
        try:
            return json.loads(self.body.decode("utf-8") or "null")
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise HttpError(400, f"body is not JSON: {e}") from None

    def number(self, name: str) -> int:
        try:
            return int(self.query[name])
        except (KeyError, ValueError):
            raise HttpError(400, f"query parameter {name} must be an integer") from None


def _is_json(request: Request) -> bool:
    return request.headers.get("content-type", "").split(";")[0].strip().lower() == "application/json"


@dataclass(slots=True)
class Response:
    status: int = 200
    body: bytes = b""
    content_type: str = "application/json"
    headers: dict[str, str] = field(default_factory=dict)
    stream: Callable[[asyncio.StreamWriter], Awaitable[None]] | None = None


class HttpError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def json_response(obj: Any, status: int = 200) -> Response:
    return Response(status, json.dumps(obj, allow_nan=False, separators=(",", ":")).encode())


def error_response(status: int, message: str) -> Response:
    return json_response({"error": message}, status)


class Backend(Protocol):
    async def handle(self, request: Request) -> Response | None: ...


class WebServer:
    """The HTTP server (see module docstring)."""

    def __init__(self, backend: Backend, *, host: str = "127.0.0.1", port: int = 8080,
                 token: str | None = None, static_dir: Path = STATIC_DIR) -> None:
        check_bind(host, token)
        self.backend = backend
        self.host = host
        self.port = port
        self.token = token or None
        self.static_dir = static_dir
        self.server: asyncio.base_events.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self.requests = 0

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._client, self.host, self.port)
        self.port = self.server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        if self.server is not None:
            self.server.close()
            for w in list(self._writers):
                w.close()
            await self.server.wait_closed()

    @property
    def url(self) -> str:
        """The page's address with the token: to open, not to print (see `display_url`)."""
        return self.display_url(show_token=True)

    def display_url(self, *, show_token: bool = False) -> str:
        """The page's address for a log line: the token's value only when `show_token`."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        q = "" if not self.token else f"?token={self.token}" if show_token else "?token=<the --token value>"
        return f"http://{host}:{self.port}/{q}"

    # ---------------------------------------------------------------------------- connection

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if len(self._writers) >= MAX_CONNECTIONS:
            try:
                await self._write(writer, error_response(503, "too many connections"), keep_alive=False)
            except ConnectionError:
                pass
            writer.close()
            return
        self._writers.add(writer)
        try:
            while True:
                try:
                    async with asyncio.timeout(REQUEST_TIMEOUT_S):
                        request = await self._read_request(reader)
                except TimeoutError:  # idle, or sent too slowly: either way the connection goes
                    await self._write(writer, error_response(408, "request timeout"), keep_alive=False)
                    return
                except HttpError as e:
                    await self._write(writer, error_response(e.status, e.message), keep_alive=False)
                    return
                if request is None:
                    return
                self.requests += 1
                response = await self._dispatch(request)
                keep = request.headers.get("connection", "").lower() != "close" and response.stream is None
                await self._write(writer, response, keep_alive=keep, head_only=request.method == "HEAD")
                if response.stream is not None:
                    await response.stream(writer)
                    return
                if not keep:
                    return
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.CancelledError):
            pass
        finally:
            self._writers.discard(writer)
            writer.close()

    async def _read_request(self, reader: asyncio.StreamReader) -> Request | None:
        try:
            head = await reader.readuntil(b"\r\n\r\n")
        except asyncio.IncompleteReadError as e:
            if not e.partial:
                return None
            raise HttpError(400, "incomplete request") from None
        except asyncio.LimitOverrunError:
            raise HttpError(431, "request head too large") from None
        if len(head) > MAX_HEADER_BYTES:
            raise HttpError(431, "request head too large")
        try:
            lines = head.decode("latin-1").split("\r\n")
            method, target, version = lines[0].split(" ")
        except ValueError:
            raise HttpError(400, "bad request line") from None
        if not version.startswith("HTTP/1."):
            raise HttpError(400, "only HTTP/1.x")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            if not line:
                continue
            name, sep, value = line.partition(":")
            if not sep:
                raise HttpError(400, "bad header line")
            headers[name.strip().lower()] = value.strip()
        if "transfer-encoding" in headers:
            raise HttpError(400, "chunked request bodies are not accepted")
        try:
            length = int(headers.get("content-length", "0"))
        except ValueError:
            raise HttpError(400, "bad Content-Length") from None
        if length < 0 or length > MAX_BODY_BYTES:
            raise HttpError(413, f"body over {MAX_BODY_BYTES} bytes")
        body = await reader.readexactly(length) if length else b""
        parts = urlsplit(target)
        query = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
        return Request(method.upper(), unquote(parts.path), query, headers, body)

    async def _write(self, writer: asyncio.StreamWriter, r: Response, *, keep_alive: bool,
                     head_only: bool = False) -> None:
        head = [f"HTTP/1.1 {r.status} {_REASONS.get(r.status, 'Status')}",
                f"Content-Type: {r.content_type}",
                "X-Content-Type-Options: nosniff",
                "Referrer-Policy: no-referrer",
                "X-Frame-Options: DENY",
                "Content-Security-Policy: default-src 'self'; img-src 'self' blob: data:; "
                "style-src 'self'; script-src 'self'; connect-src 'self'"]
        if r.stream is None:
            head.append(f"Content-Length: {len(r.body)}")
            head.append("Connection: keep-alive" if keep_alive else "Connection: close")
        head.extend(f"{k}: {v}" for k, v in r.headers.items())
        if "Cache-Control" not in r.headers:
            head.append("Cache-Control: no-store")
        writer.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + (b"" if head_only else r.body))
        await writer.drain()

    # ---------------------------------------------------------------------------- dispatch

    def _authorised(self, request: Request) -> bool:
        if self.token is None:
            return True
        given = request.query.get("token") or request.headers.get("x-token") or ""
        auth = request.headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        return hmac.compare_digest(given.encode(), self.token.encode())

    def _host_ok(self, request: Request) -> bool:
        if not is_loopback(self.host):
            return True  # the token guards a non-loopback bind
        host = request.headers.get("host", "")
        name = host.rsplit(":", 1)[0].strip("[]") if not host.startswith("[") else host[1:].split("]")[0]
        return is_loopback(name)

    @staticmethod
    def _origin_problem(request: Request) -> str | None:
        """Why a state-changing request may be cross-site, or None: an ``Origin`` that is not
        ``http://`` + the ``Host`` it came to (scheme, host and port; absent: not a browser's
        cross-site request, which always carries one)."""
        origin = request.headers.get("origin")
        if origin is None:
            return None
        host = request.headers.get("host", "")
        try:
            o, h = urlsplit(origin.strip()), urlsplit("//" + host.strip())
            same = (o.scheme.lower() == "http" and not o.path.strip("/") and o.hostname is not None
                    and h.hostname is not None and o.hostname == h.hostname
                    and (o.port or 80) == (h.port or 80))
        except ValueError:  # a port that is no number
            same = False
        if same:
            return None
        return f"cross-origin request refused: Origin {origin!r} is not this page's (http://{host})"

    async def _dispatch(self, request: Request) -> Response:
        try:
            if not self._host_ok(request):
                return error_response(421, "Host header must name the loopback address")
            if request.path.startswith("/api/"):
                if request.method not in ("GET", "HEAD"):  # state-changing: the commands
                    why = self._origin_problem(request)
                    if why is not None:
                        return error_response(403, why)
                    if not _is_json(request):
                        return error_response(415, "commands must be sent as application/json "
                                                   "(Content-Type: application/json, {} for stop)")
                if not self._authorised(request):
                    return error_response(401, "missing or wrong token")
                response = await self.backend.handle(request)
                return response if response is not None else error_response(404, "no such endpoint")
            return self._static(request)
        except HttpError as e:
            return error_response(e.status, e.message)
        except Exception as e:  # noqa: BLE001 - one bad request must not end the server
            return error_response(500, f"{type(e).__name__}: {e}")

    def _static(self, request: Request) -> Response:
        if request.method not in ("GET", "HEAD"):
            return error_response(405, "static files are GET only")
        name = "index.html" if request.path in ("/", "/index.html") else request.path.removeprefix("/static/")
        if "/" in name or name.startswith(".") or name == request.path:
            return error_response(404, "not found")
        path = self.static_dir / name
        if path.suffix not in _STATIC_TYPES or not path.is_file():
            return error_response(404, "not found")
        return Response(200, path.read_bytes(), _STATIC_TYPES[path.suffix], {"Cache-Control": "no-cache"})


# ------------------------------------------------------------------------------------------------
# Live backend


class LiveBackend:
    """``groundstation run``: the model's snapshot, the newest preview and the operator's commands."""

    def __init__(self, model: LinkModel, *, sender: CommandSender | None = None,
                 transmit: Callable[[bytes], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.model = model
        self.sender = sender
        self.transmit = transmit
        self.clock = clock
        model.commands_enabled = sender is not None and transmit is not None
        model.signing = sender is not None and sender.signed

    async def handle(self, request: Request) -> Response | None:
        path, method = request.path, request.method
        if path == "/api/state" and method == "GET":
            return json_response(self.model.snapshot(self.clock()))
        if path == "/api/events" and method == "GET":
            return Response(200, b"", "text/event-stream", {"Cache-Control": "no-store"},
                            stream=self._events)
        if path == "/api/preview.jpg" and method == "GET":
            # ?f=N: that frame's preview, never a newer one under N's name (the page labels the
            # picture N and the operator's box names N); 404 once it is no longer kept, and the
            # page takes the next.  Without f: the newest.
            if "f" in request.query:
                p = self.model.preview_for(request.number("f"))
                if p is None:
                    return error_response(404, "no preview of that frame (not received, or no longer kept)")
            else:
                p = self.model.preview
                if p is None:
                    return error_response(404, "no preview received yet")
            return Response(200, p.jpeg, "image/jpeg", {"X-Frame-Index": str(p.frame)})
        if path in ("/api/track/rectangle", "/api/track/point", "/api/stop"):
            if method != "POST":
                return error_response(405, "commands are POST only")
            return await self._command(path, request)
        return None

    def _onboard_would_refuse(self, name: str, params: tuple[float, ...]) -> str | None:
        """Why the onboard camera component would deny this box (its own rule and default limits),
        or None; only once its image size is known (CAMERA_INFORMATION or --image-size).  Its
        DENIED carries no reason the page sees, so the operator learns it here."""
        size = self.model.image_size
        if size is None:
            return None
        from onboard.camera_component import point_roi, roi_problem

        w, h = size
        if name == "track_rectangle":
            why = roi_problem(*params, width_px=w, height_px=h)
            return None if why is None else f"{why} in the {w}x{h} image"
        if name == "track_point":
            _, why = point_roi(*params, width_px=w, height_px=h)
            return None if why is None else f"{why} in the {w}x{h} image"
        return None

    async def _events(self, writer: asyncio.StreamWriter) -> None:
        """The snapshot, up to 10 times a second, the newest only: one goes out when the one
        before the last has been delivered.  Written on a timer alone, the snapshots queued behind
        a slow link in asyncio's buffer and the kernel's (megabytes, with send-buffer autotuning),
        and a page far from the station showed state seconds old, older the longer it ran (behind
        a 2 kB/s reader, 4.4 s after 6 s).  Now a slow link gets fewer snapshots, each as fresh as
        the link allows."""
        last_bytes = 0
        while not writer.is_closing():
            # two in flight, not one: a receiver that delays its ACK (40 ms on Linux, up to
            # 200 ms on Windows, but never past a second segment) would otherwise halve the rate
            # on a link that keeps up
            if undelivered_bytes(writer) <= last_bytes:
                data = json.dumps(self.model.snapshot(self.clock()), allow_nan=False,
                                  separators=(",", ":"))
                event = f"data: {data}\n\n".encode()
                writer.write(event)
                last_bytes = len(event)
                await writer.drain()
            await asyncio.sleep(SSE_PERIOD_S)

    async def _command(self, path: str, request: Request) -> Response:
        body = request.json()  # always JSON (the Content-Type is the cross-site guard)
        if path == "/api/stop" and not request.body:
            body = {}  # a stop needs no parameters: an empty body is `{}`
        if not isinstance(body, dict):
            return error_response(400, "body must be a JSON object")
        from .commands import stamped_frame, validate_point, validate_rectangle

        try:
            if path == "/api/track/rectangle":
                params: tuple[float, ...] = validate_rectangle(
                    body.get("x1"), body.get("y1"), body.get("x2"), body.get("y2"))
                name = "track_rectangle"
            elif path == "/api/track/point":
                params = validate_point(body.get("x"), body.get("y"), body.get("radius", 0.0))
                name = "track_point"
            else:
                params, name = (), "stop_tracking"
            shown = body.get("frame")  # the preview the operator drew on (None: not said)
            page = body.get("page")  # the sending page's own name (None: not said)
            if page is not None and not (isinstance(page, str) and 0 < len(page) <= PAGE_NAME_MAX):
                raise CommandError(f"page must be a page's name (a string of 1..{PAGE_NAME_MAX} "
                                   f"characters), got {str(page)[:40]!r}")
            if shown is not None and (isinstance(shown, bool) or not isinstance(shown, int) or shown < 0):
                raise CommandError(f"frame must be a preview's frame index (an integer >= 0), got {shown!r}")
            why = self._onboard_would_refuse(name, params)
            if why is not None:
                raise CommandError(f"{name.replace('_', ' ')} refused: {why}")
        except CommandError as e:
            return error_response(400, str(e))
        if self.sender is None or self.transmit is None:
            return error_response(503, "no vehicle endpoint configured (--vehicle): commands cannot be sent")
        record = CommandRecord(name, params, "pending", self.clock(),
                               shown_frame=None if name == "stop_tracking" else stamped_frame(shown),
                               page=page)
        self.model.on_command(record)
        if name == "track_rectangle":
            ack: AckResult = await self.sender.track_rectangle(*params, self.transmit, shown_frame=shown)
        elif name == "track_point":
            ack = await self.sender.track_point(*params, self.transmit, shown_frame=shown)
        else:
            ack = await self.sender.stop_tracking(self.transmit)
        done = replace(record, result=ack.result, done_s=self.clock(), attempts=ack.attempts)
        if self.model.command is record:
            self.model.on_command(done)
        return json_response({"command": name, "params": list(params), "result": ack.result,
                              "attempts": ack.attempts, "accepted": ack.accepted})
