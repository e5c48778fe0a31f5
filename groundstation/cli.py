"""``groundstation run | review``: the console script.

``run`` receives the onboard downlink (UDP), talks MAVLink to the vehicle's camera component and
serves the live page; ``review FLIGHT.mcap`` serves the same page over a recorded flight.  Bad input
ends with one line ``groundstation: error: ...`` and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from onboard.errors import UserError

DEFAULT_LISTEN = "0.0.0.0:14600"  # the onboard [downlink] default port
DEFAULT_HTTP = "127.0.0.1:8080"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse prints usage + message)
        raise UserError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="groundstation", description="teletrack ground station")
    sub = p.add_subparsers(dest="verb", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="live view, target selection, link health")
    r.add_argument("--listen", default=DEFAULT_LISTEN, metavar="[HOST:]UDP_PORT",
                   help=f"where the onboard downlink arrives (default {DEFAULT_LISTEN})")
    r.add_argument("--vehicle", metavar="ENDPOINT",
                   help="MAVLink to the vehicle: udpout:HOST:PORT (send to it) or udpin:HOST:PORT (listen)")
    r.add_argument("--vehicle-sysid", type=int, default=1, help="vehicle MAVLink system id (default 1)")
    r.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT",
                   help=f"web page address (default {DEFAULT_HTTP}; anything else needs --token)")
    key = r.add_mutually_exclusive_group()
    key.add_argument("--signing-key", metavar="HEX",
                     help="MAVLink 2 signing key, 64 hex digits (every user of this machine can read "
                          "a command line: prefer --signing-key-file)")
    key.add_argument("--signing-key-file", type=Path, metavar="F",
                     help="file with the signing key (64 hex digits or 32 raw bytes)")
    r.add_argument("--signing-link-id", type=int, default=1, help="MAVLink 2 signing link id (default 1)")
    r.add_argument("--token", help="access token for the page, at least 8 characters (required when "
                                   "--http is not 127.0.0.1); open the page with ?token=TOKEN")
    r.add_argument("--print-token", action="store_true",
                   help="print the page's URL with the token's value (by default it is left out: "
                        "the line goes to the journal under systemd)")
    r.add_argument("--image-size", metavar="WxH",
                   help="onboard image size for overlays when the camera does not report it")
    v = sub.add_parser("review", help="post-flight review of an MCAP flight log")
    v.add_argument("flight", type=Path, metavar="FLIGHT.mcap")
    v.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT")
    v.add_argument("--token", help="access token for the page, at least 8 characters (required when "
                                   "--http is not 127.0.0.1); open the page with ?token=TOKEN")
    v.add_argument("--print-token", action="store_true",
                   help="print the page's URL with the token's value (left out by default)")
    return p


def _listen(text: str) -> tuple[str, int]:
    from .web import parse_hostport

    if ":" not in text:
        text = f"0.0.0.0:{text}"
    try:
        host, port = parse_hostport(text)
    except ValueError as e:
        raise UserError(f"--listen: {e}") from None
    return host, port


def _image_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size expects WxH, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise UserError(f"--image-size must be positive, got {text!r}")
    return w, h


KEY_ON_COMMAND_LINE = ("groundstation: --signing-key is visible to every user of this machine "
                       "while it runs (ps); --signing-key-file F (mode 600) keeps it to you")


def _key(args) -> bytes | None:
    from .commands import CommandError, parse_key

    try:
        if args.signing_key:
            return parse_key(args.signing_key)
        if args.signing_key_file:
            from onboard.config import KEY_FILE_FORMAT, key_file_problem, key_from_file_bytes

            try:
                data = args.signing_key_file.read_bytes()
                problem = key_file_problem(args.signing_key_file)
            except OSError as e:
                raise UserError(f"--signing-key-file: {e.strerror}: {args.signing_key_file}") from None
            if problem is not None:
                raise UserError(f"--signing-key-file: {problem}")
            key = key_from_file_bytes(data)
            if key is None:
                raise UserError(f"--signing-key-file: {args.signing_key_file} {KEY_FILE_FORMAT}")
            return key
    except CommandError as e:
        raise UserError(str(e)) from None
    return None


def _http(text: str, token: str | None) -> tuple[str, int]:
    from .web import BindError, check_bind, parse_hostport

    try:
        host, port = parse_hostport(text)
        check_bind(host, token)
    except (ValueError, BindError) as e:
        raise UserError(f"--http: {e}") from None
    return host, port


def _page_line(server, show_token: bool) -> str:
    """The 'page at' line: the token's value only when asked (it would land in the journal)."""
    return f"groundstation: page at {server.display_url(show_token=show_token)}"


async def _serve(server, stop: asyncio.Event, show_token: bool = False) -> None:
    await server.start()
    print(_page_line(server, show_token), flush=True)
    try:
        await stop.wait()
    finally:
        await server.close()


def _stop_event() -> asyncio.Event:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    return stop


@dataclass(slots=True)
class LiveStation:
    """Everything `groundstation run` wires together (tests build one the same way)."""

    model: Any
    downlink: Any
    server: Any
    sender: Any = None
    link: Any = None
    tasks: list = field(default_factory=list)

    async def close(self) -> None:
        for t in self.tasks:
            t.cancel()
        await self.server.close()
        if self.downlink.transport is not None:
            self.downlink.transport.close()
        if self.link is not None and self.link.transport is not None:
            self.link.transport.close()


async def open_live_station(*, listen: tuple[str, int], http: tuple[str, int], vehicle: str | None = None,
                            vehicle_sysid: int = 1, key: bytes | None = None, link_id: int = 1,
                            token: str | None = None, image_size: tuple[int, int] | None = None,
                            lost_after_s: float | None = None) -> LiveStation:
    """Open the downlink receiver, the vehicle link (when `vehicle`) and the web server."""
    from .commands import CommandSender, signing_timestamp
    from .link_model import LinkModel
    from .receiver import Endpoint, open_downlink, open_vehicle_link
    from .web import BindError, LiveBackend, WebServer

    endpoint = None
    if vehicle:
        try:
            endpoint = Endpoint.parse(vehicle)
        except ValueError as e:
            raise UserError(f"--vehicle: {e}") from None
    elif key is not None:
        raise UserError("--signing-key needs --vehicle (signing is for the command link)")
    if not 0 < vehicle_sysid < 256:
        raise UserError(f"--vehicle-sysid must be 1..255, got {vehicle_sysid}")
    model = LinkModel(vehicle_configured=endpoint is not None)
    if lost_after_s is not None:
        model.lost_after_s = lost_after_s
    if image_size is not None:
        model.on_image_size(*image_size)
    try:
        downlink = await open_downlink(model, *listen)
    except OSError as e:
        raise UserError(f"--listen {listen[0]}:{listen[1]}: {e.strerror or e}") from None
    station = LiveStation(model=model, downlink=downlink, server=None)
    try:
        if endpoint is not None:
            station.sender = CommandSender(target_system=vehicle_sysid, key=key,
                                           initial_timestamp=signing_timestamp(time.time()),
                                           link_id=link_id & 0xFF)
            try:
                station.link = await open_vehicle_link(model, station.sender, endpoint)
            except OSError as e:
                raise UserError(f"--vehicle {vehicle}: {e.strerror or e}") from None
            station.tasks.append(asyncio.create_task(station.link.run()))
        try:
            station.server = WebServer(
                LiveBackend(model, sender=station.sender,
                            transmit=None if station.link is None else station.link.transmit),
                host=http[0], port=http[1], token=token)
            await station.server.start()
        except BindError as e:
            raise UserError(f"--http: {e}") from None
        except OSError as e:
            raise UserError(f"--http {http[0]}:{http[1]}: {e.strerror or e}") from None
    except BaseException:
        for t in station.tasks:
            t.cancel()
        downlink.transport.close()
        if station.link is not None and station.link.transport is not None:
            station.link.transport.close()
        raise
    return station


async def run_live(args) -> int:
    listen = _listen(args.listen)
    http = _http(args.http, args.token)
    if not 0 <= args.signing_link_id <= 255:  # it went out masked to 8 bits: 999 as 231
        raise UserError(f"--signing-link-id must be 0..255, got {args.signing_link_id}")
    key = _key(args)
    if key is not None and not args.vehicle:
        flag = "--signing-key-file" if args.signing_key_file else "--signing-key"
        raise UserError(f"{flag} needs --vehicle (signing is for the command link)")
    if args.signing_key:
        # a command line is in /proc/PID/cmdline, which every user reads (`ps -ef`)
        print(KEY_ON_COMMAND_LINE, file=sys.stderr)
    station = await open_live_station(
        listen=listen, http=http, vehicle=args.vehicle, vehicle_sysid=args.vehicle_sysid, key=key,
        link_id=args.signing_link_id, token=args.token, image_size=_image_size(args.image_size))
    from .receiver import endpoint_text

    link = station.link
    print(f"groundstation: downlink on udp {listen[0]}:{station.downlink.port}"
          + (f", vehicle {endpoint_text(link.endpoint)}"
             + (" (signed)" if key else "") if link else ", no vehicle link (view only)"), flush=True)
    print(_page_line(station.server, args.print_token), flush=True)
    stop = _stop_event()
    try:
        await stop.wait()
    finally:
        await station.close()
    return 0


async def run_review(args) -> int:
    from .review import ReviewBackend, load_review
    from .web import WebServer

    http = _http(args.http, args.token)
    flight = load_review(args.flight)
    print(f"groundstation: {args.flight}: {len(flight.results)} frames, {len(flight.images)} images"
          + ("" if flight.complete else " (log cut short, still being written, or damaged: what could be read)"), flush=True)
    for line in flight.damage:  # which chunk, why, and what it held, as the replay names them
        print(f"groundstation: damaged: {line}", flush=True)
    server = WebServer(ReviewBackend(flight), host=http[0], port=http[1], token=args.token)
    stop = _stop_event()
    try:
        await _serve(server, stop, args.print_token)
    except OSError as e:
        raise UserError(f"--http {args.http}: {e.strerror or e}") from None
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
        if args.verb == "run":
            return asyncio.run(run_live(args))
        return asyncio.run(run_review(args))
    except UserError as e:
        print(f"groundstation: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
