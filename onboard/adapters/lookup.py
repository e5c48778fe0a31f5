"""Host names looked up without the event loop's default executor.

asyncio looks a name up (``create_datagram_endpoint``, ``open_connection``) on the loop's default
executor, which ``asyncio.run`` joins on the way out: a lookup that hangs (a DNS server that does
not answer: 10-30 s of glibc retries, for ever behind a hung NSS module) held up the service's
stop for as long.  A plain ``sock.sendto(data, (name, port))`` is worse: it looks the name up on
the loop's own thread, for every datagram.  :class:`NameLookup` runs each lookup on a daemon
thread of its own, which a stop leaves behind, and hands back a numeric address.

A name with both IPv4 and IPv6 addresses gives its IPv4 one: ``localhost`` on a dual-stack
Debian or Ubuntu answers ``::1`` first, and the MAVLink ground stations (QGroundControl,
MAVProxy, Mission Planner) and our own listen on IPv4 by default.  An IPv6 peer is reached
by its address, or by a name that has only IPv6 ones.
"""

from __future__ import annotations

import asyncio
import ipaddress
import socket
import threading


def is_numeric(host: str) -> bool:
    """Whether `host` is an IPv4 or IPv6 address (not a name to look up)."""
    try:
        socket.inet_pton(socket.AF_INET6 if ":" in host else socket.AF_INET, host)
    except OSError:
        return False
    return True


def is_ipv6(host: str) -> bool:
    """Whether `host` is an IPv6 address, with or without the brackets of ``[::1]:PORT``."""
    try:
        return isinstance(ipaddress.ip_address(host.strip("[]")), ipaddress.IPv6Address)
    except ValueError:
        return False


def udp_socket_for(peer_host: str) -> tuple[int, str]:
    """(address family, local address) of a UDP socket that sends to the numeric `peer_host`:
    the peer's family (an AF_INET socket cannot send to an IPv6 peer, and asyncio says so only to
    `error_received`), bound to that family's loopback for a peer on the loopback (nothing from
    the network then reaches the socket), else to any address."""
    try:
        loopback = ipaddress.ip_address(peer_host).is_loopback
    except ValueError:  # a form inet_pton takes and ipaddress does not
        loopback = False
    if ":" in peer_host:
        return socket.AF_INET6, "::1" if loopback else "::"
    return socket.AF_INET, "127.0.0.1" if loopback else "0.0.0.0"


def _preferred(answers: list) -> tuple[str, int]:
    """The first IPv4 answer of a getaddrinfo, else its first (module docstring)."""
    v4 = [a for a in answers if a[0] == socket.AF_INET]
    return tuple((v4 or answers)[0][4][:2])  # type: ignore[return-value]


def _settle(future: asyncio.Future, outcome: object) -> None:
    if not future.done():
        if isinstance(outcome, BaseException):
            future.set_exception(outcome)
        else:
            future.set_result(outcome)


class NameLookup:
    """``await lookup((host, port))`` -> (numeric host, port); raises ``socket.gaierror``.

    One lookup per address at a time: a caller that retries while one hangs waits for that one
    rather than start another thread.  Each lookup once the last has ended is made afresh, since
    the address may have moved.  Cancelling the awaiting task leaves the lookup running (it is
    shared) and its outcome unread without a warning."""

    def __init__(self, kind: socket.SocketKind = socket.SOCK_DGRAM) -> None:
        self.kind = kind
        self._pending: dict[tuple[str, int], asyncio.Future] = {}

    async def __call__(self, address: tuple[str, int]) -> tuple[str, int]:
        host, port = address
        if is_numeric(host):
            return address
        pending = self._pending.get(address)
        if pending is None or pending.done():
            loop = asyncio.get_running_loop()
            pending = self._pending[address] = loop.create_future()
            # read, so that a failure nobody awaits any more (a stop) is not logged at exit
            pending.add_done_callback(lambda f: f.cancelled() or f.exception())
            kind = self.kind

            def look_up() -> None:
                try:
                    outcome: object = _preferred(socket.getaddrinfo(host, port, type=kind))
                except BaseException as exc:  # handed to the awaiting task, which names it
                    outcome = exc
                try:
                    loop.call_soon_threadsafe(_settle, pending, outcome)
                except RuntimeError:  # the loop has closed meanwhile: the service has stopped
                    pass

            threading.Thread(target=look_up, name=f"look up {host}", daemon=True).start()
        return await asyncio.shield(pending)
