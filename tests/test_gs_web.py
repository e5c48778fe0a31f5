"""The ground-station web server: binding rules, token, Host check, static files, limits, CLI errors."""

from __future__ import annotations

import http.client
import json
import socket
import subprocess
import sys

import pytest

from groundstation.cli import main, open_live_station
from groundstation.web import BindError, check_bind
from gs_loopback import StationThread
from onboard.errors import UserError


def test_bind_rules():
    check_bind("127.0.0.1", None)
    check_bind("::1", None)
    check_bind("localhost", None)
    for host in ("0.0.0.0", "192.168.1.5", "::"):
        with pytest.raises(BindError, match="without --token"):
            check_bind(host, None)
    with pytest.raises(BindError, match="at least 8"):
        check_bind("0.0.0.0", "short")
    check_bind("0.0.0.0", "long-enough-token")


def test_cli_refuses_open_bind_without_token_and_bad_input(capsys):
    assert main(["run", "--http", "0.0.0.0:8080", "--listen", "127.0.0.1:0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "without --token" in err[0] and err[0].startswith("groundstation: error:")
    for argv, why in ([["run", "--listen", "127.0.0.1:x"], "--listen"],
                      [["run", "--vehicle", "udpout:nohost", "--http", "127.0.0.1:0", "--listen", "127.0.0.1:0"], "--vehicle"],
                      [["run", "--signing-key", "zz", "--vehicle", "udpout:127.0.0.1:9"], "hex"],
                      [["run", "--signing-key", "00" * 32, "--signing-key-file", "k"], "not allowed"],
                      [["run", "--image-size", "big"], "WxH"],
                      # masked to 8 bits on the wire before: 999 went out as 231
                      [["run", "--signing-link-id", "999", "--vehicle", "udpout:127.0.0.1:9"],
                       "--signing-link-id must be 0..255, got 999"],
                      [["run", "--signing-link-id", "-4"], "--signing-link-id must be 0..255, got -4"],
                      [["review", "/nonexistent/flight.mcap"], "no such MCAP"],
                      [["fly"], "invalid choice"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], (argv, err)


def test_a_signing_key_without_a_vehicle_names_the_flag_given(tmp_path, capsys):
    key = tmp_path / "sign.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o600)
    assert main(["run", "--signing-key-file", str(key), "--listen", "127.0.0.1:0", "--http", "127.0.0.1:0"]) == 2
    assert capsys.readouterr().err.strip() == (
        "groundstation: error: --signing-key-file needs --vehicle (signing is for the command link)")
    assert main(["run", "--signing-key", "ab" * 32, "--listen", "127.0.0.1:0", "--http", "127.0.0.1:0"]) == 2
    assert capsys.readouterr().err.strip() == (
        "groundstation: error: --signing-key needs --vehicle (signing is for the command link)")


def test_cli_refuses_a_signing_key_file_open_to_every_user(tmp_path, capsys):
    key = tmp_path / "sign.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o644)
    assert main(["run", "--signing-key-file", str(key), "--vehicle", "udpout:127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "open to every user (mode 0644): chmod 600" in err[0], err


KEY_FILES = [
    (("ab" * 32 + "\n").encode(), bytes.fromhex("ab" * 32)),
    (" ".join(["ab"] * 32).encode() + b"\r\n", bytes.fromhex("ab" * 32)),  # spaced, CRLF
    (bytes(range(32)), bytes(range(32))),                                  # raw
    (b"0123456789abcdef" * 2, b"0123456789abcdef" * 2),  # raw bytes that are hex digits too
    (b"abcd\n", None),                                   # too short
    (("ab" * 32).encode() + b"\xff", None),              # hex, then a stray byte
    (b"", None),
]


@pytest.mark.parametrize("content,expected", KEY_FILES,
                         ids=["hex", "spaced-hex", "raw", "raw-hex-digits", "short", "stray-byte", "empty"])
def test_the_service_and_the_station_read_a_key_file_alike(tmp_path, capsys, content, expected):
    # one rule (onboard.config.key_from_file_bytes): the same file gives both ends the same key,
    # or both refuse it naming the file (the station's message named neither file nor option)
    from groundstation.cli import _key
    from onboard.config import config_from_dict

    key = tmp_path / "sign.key"
    key.write_bytes(content)
    key.chmod(0o600)
    cfg = config_from_dict({"mavlink": {"signing_key_file": str(key)}})
    args = type("Args", (), {"signing_key": None, "signing_key_file": key})()
    if expected is None:
        with pytest.raises(UserError, match=f"signing_key_file: {key} must hold 64 hex digits"):
            cfg.mavlink.key_bytes(tmp_path)
        with pytest.raises(UserError, match=f"--signing-key-file: {key} must hold 64 hex digits"):
            _key(args)
    else:
        assert cfg.mavlink.key_bytes(tmp_path) == expected
        assert _key(args) == expected


def test_console_script_prints_no_traceback():
    p = subprocess.run([sys.executable, "-m", "groundstation.cli", "run", "--http", "10.0.0.1:80"],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().startswith("groundstation: error: --http: refusing")


@pytest.fixture
def server():
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0), token="s3cret-token"))
    try:
        yield st
    finally:
        loop.call(st.close())
        loop.stop()


def _request(port, method, path, *, headers=None, body=None):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        c.request(method, path, body=body, headers=headers or {})
        r = c.getresponse()
        return r.status, r.read(), dict(r.getheaders())
    finally:
        c.close()


def test_token_is_required_when_configured(server):
    port = server.server.port
    assert _request(port, "GET", "/api/state")[0] == 401
    assert _request(port, "GET", "/api/state?token=wrong")[0] == 401
    status, body, _ = _request(port, "GET", "/api/state?token=s3cret-token")
    assert status == 200 and json.loads(body)["mode"] == "live"
    assert _request(port, "GET", "/api/state", headers={"Authorization": "Bearer s3cret-token"})[0] == 200
    assert _request(port, "POST", "/api/stop", headers={"Content-Type": "application/json"}, body=b"{}")[0] == 401
    assert server.server.url.endswith("/?token=s3cret-token")  # to open the page with
    # what is printed (the journal, under systemd) does not hold the token's value unless asked
    assert "s3cret-token" not in server.server.display_url()
    assert server.server.display_url().endswith("/?token=<the --token value>")
    assert server.server.display_url(show_token=True) == server.server.url


def test_the_printed_page_url_leaves_the_token_out():
    import queue
    import threading

    def page_line(*extra):
        with subprocess.Popen([sys.executable, "-m", "groundstation.cli", "run", "--listen", "127.0.0.1:0",
                               "--http", "127.0.0.1:0", "--token", "s3cret-token", *extra],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True) as p:
            # a thread reads the lines: select() on the pipe misses a line already in the
            # text reader's buffer (both lines come in one read)
            lines: queue.Queue[str] = queue.Queue()
            threading.Thread(target=lambda: [lines.put(x) for x in p.stdout], daemon=True).start()
            try:
                while True:
                    line = lines.get(timeout=30)
                    if "page at" in line:
                        return line
            except queue.Empty:
                return ""
            finally:
                p.terminate()
                p.wait(10)

    line = page_line()
    assert "page at http://127.0.0.1:" in line and "s3cret-token" not in line, line
    assert "?token=<the --token value>" in line
    assert page_line("--print-token").rstrip().endswith("/?token=s3cret-token")


def test_token_help_says_its_minimum_length(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--token TOKEN access token for the page, at least 8 characters" in out
    assert "--print-token" in out


@pytest.fixture
def open_server():
    """A station on the loopback without a token (the default)."""
    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0)))
    try:
        yield st
    finally:
        loop.call(st.close())
        loop.stop()


def test_commands_cannot_be_sent_cross_site(server, open_server):
    # a stop with an empty body and any Content-Type was taken, from any Origin: a page elsewhere
    # could stop the track (with no token configured, or a token it had learned)
    for st, auth in ((open_server, ""), (server, "?token=s3cret-token")):
        port = st.server.port
        for headers in ({"Origin": "http://evil.example"}, {"Origin": "http://evil.example", "Content-Type": "text/plain"},
                        {"Origin": "http://evil.example", "Content-Type": "application/json"},
                        {"Origin": f"http://127.0.0.1:{port + 1}", "Content-Type": "application/json"}):
            for path in ("/api/stop", "/api/track/point", "/api/track/rectangle"):
                status, body, _ = _request(port, "POST", path + auth, headers=headers, body=b"")
                assert status == 403 and "cross-origin" in json.loads(body)["error"], (path, headers, status)
        # no Origin, but not JSON: refused by its type (a form, or a bare `curl -X POST`)
        for headers in ({}, {"Content-Type": "application/x-www-form-urlencoded"}, {"Content-Type": "text/plain"}):
            status, body, _ = _request(port, "POST", "/api/stop" + auth, headers=headers, body=b"")
            assert status == 415 and "application/json" in json.loads(body)["error"], (headers, status)
        # the page's own request gets through these checks (then: no vehicle link configured)
        for origin in (f"http://127.0.0.1:{port}", None):
            headers = {"Content-Type": "application/json", **({"Origin": origin} if origin else {})}
            for body in (b"{}", b""):
                status, answer, _ = _request(port, "POST", "/api/stop" + auth, headers=headers, body=body)
                assert status == 503 and "--vehicle" in json.loads(answer)["error"], (origin, body, status)
        status, answer, _ = _request(port, "POST", "/api/stop" + auth, headers={
            "Content-Type": "application/json", "Host": f"localhost:{port}", "Origin": f"http://localhost:{port}"},
            body=b"{}")
        assert status == 503
        # reads stay as they were
        assert _request(port, "GET", "/api/state" + auth, headers={"Origin": "http://evil.example"})[0] == 200


def test_host_header_static_files_and_limits(server):
    port = server.server.port
    auth = {"X-Token": "s3cret-token"}
    status, body, headers = _request(port, "GET", "/")
    assert status == 200 and b"<canvas id=\"preview\"" in body
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    assert _request(port, "GET", "/static/app.js")[0] == 200
    assert _request(port, "GET", "/static/style.css")[0] == 200
    for bad in ("/static/../web.py", "/static/%2e%2e/web.py", "/static/.hidden.js", "/web.py", "/static/nope.js"):
        assert _request(port, "GET", bad)[0] == 404, bad
    # DNS rebinding: a foreign Host on a loopback bind is refused
    assert _request(port, "GET", "/api/state", headers={"Host": "evil.example:8080", **auth})[0] == 421
    assert _request(port, "GET", "/api/state", headers={"Host": f"localhost:{port}", **auth})[0] == 200
    # no vehicle link: commands are validated, then refused with a reason
    status, body, _ = _request(port, "POST", "/api/track/rectangle",
                               headers={"Content-Type": "application/json", **auth},
                               body=json.dumps({"x1": 0.1, "y1": 0.1, "x2": 0.2, "y2": 0.2}))
    assert status == 503 and "--vehicle" in json.loads(body)["error"]
    status, body, _ = _request(port, "POST", "/api/track/rectangle",
                               headers={"Content-Type": "application/json", **auth}, body=b"x" * 20000)
    assert status == 413
    assert _request(port, "GET", "/api/track/rectangle", headers=auth)[0] == 405
    assert _request(port, "GET", "/api/preview.jpg", headers=auth)[0] == 404
    assert _request(port, "GET", "/api/nothing", headers=auth)[0] == 404


def test_server_survives_malformed_requests(server):
    import socket

    port = server.server.port
    for raw in (b"GARBAGE\r\n\r\n", b"GET / HTTP/2\r\n\r\n", b"GET / HTTP/1.1\r\nbad header\r\n\r\n",
                b"POST /api/stop HTTP/1.1\r\nContent-Length: -5\r\n\r\n", b"\xff\xfe\r\n\r\n"):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(raw)
            reply = s.recv(4096)
            assert reply.startswith(b"HTTP/1.1 4"), (raw, reply[:40])
    assert _request(port, "GET", "/api/state?token=s3cret-token")[0] == 200


def test_a_request_sent_too_slowly_or_too_many_connections_are_turned_away(server, monkeypatch):
    # a client that sent half a request held its connection open for good (> 45 s measured), and
    # nothing bounded how many such connections there were
    import socket
    import time

    import groundstation.web as web

    monkeypatch.setattr(web, "REQUEST_TIMEOUT_S", 0.5)
    monkeypatch.setattr(web, "MAX_CONNECTIONS", 3)
    port = server.server.port
    with socket.create_connection(("127.0.0.1", port), timeout=5) as slow:
        slow.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1")  # and then nothing
        start = time.monotonic()
        reply = slow.recv(4096)
        assert reply.startswith(b"HTTP/1.1 408") and time.monotonic() - start < 3, reply[:40]
    held = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(3)]
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=5) as extra:
            assert extra.recv(4096).startswith(b"HTTP/1.1 503")
    finally:
        for s in held:
            s.close()
    time.sleep(0.7)  # the held ones time out and go
    assert _request(port, "GET", "/api/state?token=s3cret-token")[0] == 200


def test_open_live_station_errors():
    loop = StationThread()
    try:
        with pytest.raises(UserError, match="without --token"):
            loop.call(open_live_station(listen=("127.0.0.1", 0), http=("0.0.0.0", 0)))
        with pytest.raises(UserError, match="needs --vehicle"):
            loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0), key=bytes(32)))
    finally:
        loop.stop()


def test_the_state_stream_stays_fresh_behind_a_slow_reader(server):
    # a browser far from `groundstation run` (a slow link): the 10 snapshots a second used to pile
    # up in asyncio's and the kernel's buffers, and the page showed state seconds old, older the
    # longer it ran.  Here a reader takes 2 kB/s of a stream that offers more; the snapshot's
    # `now_s` is the station's monotonic clock, this process's too.
    import socket
    import time

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)  # the kernel's floor: ~2 kB
    sock.connect(("127.0.0.1", server.server.port))
    sock.sendall(b"GET /api/events?token=s3cret-token HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    got, ages_s, started = b"", [], time.monotonic()
    try:
        while time.monotonic() - started < 6.0:
            time.sleep(0.05)
            got += sock.recv(100)
            while b"\n\n" in got:
                event, got = got.split(b"\n\n", 1)
                if b"data: " in event:
                    snapshot = json.loads(event.split(b"data: ", 1)[1])
                    ages_s.append((time.monotonic() - started, time.monotonic() - snapshot["now_s"]))
    finally:
        sock.close()
    late = [age for t, age in ages_s if t > 3.0]
    print(f"state stream behind a 2 kB/s reader: {len(ages_s)} snapshots, ages after 3 s "
          f"{min(late):.2f}..{max(late):.2f} s")
    # the old code: 2.5 s at 3 s, 4.4 s at 6 s; the floor here is what the reader's own buffer holds
    assert len(late) >= 3 and max(late) < 1.5 and late[-1] - late[0] < 0.5, ages_s
    # a reader that keeps up still gets all ten a second
    c = http.client.HTTPConnection("127.0.0.1", server.server.port, timeout=5)
    try:
        c.request("GET", "/api/events?token=s3cret-token")
        r, first, count = c.getresponse(), None, 0
        while count < 21:
            if r.fp.readline().startswith(b"data: "):
                count += 1
                first = time.monotonic() if first is None else first
        rate_hz = 20 / (time.monotonic() - first)
    finally:
        c.close()
    assert rate_hz > 8.0, rate_hz


def test_a_key_on_the_command_line_is_warned_about(capsys):
    """Any user of the ground machine reads a command line (`ps -ef`): the operator is told to use
    a key file when the station starts with one."""
    port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port.bind(("127.0.0.1", 0))
    try:  # a port held: the station stops right after the key is taken, with its own error
        main(["run", "--signing-key", "ab" * 32, "--vehicle", "udpout:127.0.0.1:9",
              "--listen", f"127.0.0.1:{port.getsockname()[1]}", "--http", "127.0.0.1:0"])
    finally:
        port.close()
    assert "--signing-key-file F (mode 600)" in capsys.readouterr().err


def test_a_preview_is_served_for_the_frame_asked_for():
    # /api/preview.jpg?f=N served the newest preview: behind an 800 ms link every picture the page
    # labelled N (and the box drawn on it named N) was up to 9 frames newer
    import time

    from onboard.wire import PreviewMessage

    loop = StationThread()
    st = loop.call(open_live_station(listen=("127.0.0.1", 0), http=("127.0.0.1", 0)))
    try:
        async def feed():  # on the station's loop: the only one that touches the model
            for f in range(5):
                st.model.on_message(PreviewMessage(f, f * 100, b"jpeg-%d" % f), time.monotonic())

        loop.call(feed())
        _check_previews_by_frame(st.server.port, {})
    finally:
        loop.call(st.close())
        loop.stop()


def _check_previews_by_frame(port, auth):
    status, body, headers = _request(port, "GET", "/api/preview.jpg?f=2", headers=auth)
    assert status == 200 and body == b"jpeg-2" and headers["X-Frame-Index"] == "2"
    status, body, headers = _request(port, "GET", "/api/preview.jpg", headers=auth)  # the newest
    assert status == 200 and body == b"jpeg-4" and headers["X-Frame-Index"] == "4"
    status, body, _ = _request(port, "GET", "/api/preview.jpg?f=7", headers=auth)  # never received
    assert status == 404 and "no preview of that frame" in json.loads(body)["error"]
    assert _request(port, "GET", "/api/preview.jpg?f=x", headers=auth)[0] == 400
