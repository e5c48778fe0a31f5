"""The service config: checked at load, errors name file, section, key and value."""

from pathlib import Path

import pytest

from onboard.config import ServiceConfig, config_from_dict, load_config
from onboard.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


def _err(doc: dict) -> str:
    with pytest.raises(UserError) as e:
        config_from_dict(doc, name="onboard.toml")
    return str(e.value)


def test_wrong_value_names_file_section_key_and_value():
    assert _err({"mavlink": {"baud": "fast"}}) == (
        'onboard.toml: [mavlink] baud: expected a positive integer, got "fast"')
    assert _err({"mavlink": {"baud": 0}}) == "onboard.toml: [mavlink] baud: expected a positive integer, got 0"
    assert "expected true or false" in _err({"mavlink": {"request_streams": "yes"}})
    assert 'expected one of "pymavlink", "mavsdk", got "dronekit"' in _err({"mavlink": {"source": "dronekit"}})
    # pymavlink's syntax where MAVSDK's is meant: refused at load, not by MAVSDK after the start
    assert _err({"mavlink": {"source": "mavsdk", "mavsdk_url": "udpin:0.0.0.0:14540"}}) == (
        'onboard.toml: [mavlink] mavsdk_url: expected a MAVSDK URL, "udpin://HOST:PORT", '
        '"udpout://HOST:PORT", "tcpin://HOST:PORT", "tcpout://HOST:PORT" or '
        '"serial:///dev/DEV:BAUD", got "udpin:0.0.0.0:14540"')
    for url in ("udpin://0.0.0.0:14540", "serial:///dev/ttyACM0:57600", "tcpout://10.0.0.2:5760"):
        config_from_dict({"mavlink": {"source": "mavsdk", "mavsdk_url": url}}, name="onboard.toml")


def test_unknown_key_and_section_are_named():
    msg = _err({"mavlink": {"baudrate": 57600}})
    assert msg.startswith("onboard.toml: [mavlink]: unknown key 'baudrate'") and "baud" in msg
    assert _err({"camrea": {}}).startswith("onboard.toml: unknown section [camrea]")


def test_core_sections_are_checked_against_the_core_dataclasses():
    assert _err({"sync": {"stale_attitude_us": "x"}}) == (
        'onboard.toml: [sync] stale_attitude_us: expected an integer, got "x"')
    assert _err({"sync": {"timebase": {"bucket_us": 1.5}}}) == (
        "onboard.toml: [sync.timebase] bucket_us: expected an integer, got 1.5")
    assert "learning_rate must be in (0, 1]" in _err({"background": {"learning_rate": 3.0}})
    assert "ghost_ratio must be >= 0 (0: off)" in _err({"background": {"ghost_ratio": -2.0}})
    cfg = config_from_dict({"engine": {"ego_mode": "similarity"}, "background": {"n_components": 2},
                            "sync": {"stale_attitude_us": 50_000}})
    ec = cfg.engine_config()
    assert (ec.ego_mode, ec.background.n_components, ec.sync.stale_attitude_us) == ("similarity", 2, 50_000)


def test_connection_and_signing_key_checks():
    assert "connection" in _err({"mavlink": {"connection": "bluetooth:x"}})
    assert "port must be 1..65535" in _err({"mavlink": {"connection": "udpin:0.0.0.0:70000"}})
    assert "64 hex digits" in _err({"mavlink": {"signing_key": "abcd"}})
    key = "ab" * 32
    cfg = config_from_dict({"mavlink": {"signing_key": key, "connection": "udpin:127.0.0.1:14550"}})
    assert cfg.mavlink.key_bytes() == bytes.fromhex(key)
    assert cfg.mavlink.endpoint() == ("127.0.0.1", 14550)


def test_an_ipv6_host_is_taken_with_or_without_its_brackets():
    """`udpout:[::1]:14550`, which the ground station's `Endpoint.parse` takes, was looked up
    with its brackets ("Name or service not known", retried for ever).  The brackets are not the
    address; a colon in HOST is only an IPv6 address's: "udpout:tcp:127.0.0.1:5760" (a host
    "tcp:127.0.0.1") is refused at load, as the ground station refuses it."""
    def endpoint(connection):
        return config_from_dict({"mavlink": {"connection": connection}}).mavlink.endpoint()

    assert endpoint("udpout:[::1]:14550") == endpoint("udpout:::1:14550") == ("::1", 14550)
    assert endpoint("udpin:[::]:14550") == ("::", 14550)
    assert endpoint("tcp:[fe80::1%eth0]:5760") == ("fe80::1%eth0", 5760)  # a link-local one's interface
    assert endpoint("udpout:gcs.local:14550") == ("gcs.local", 14550)
    for bad in ("udpout:tcp:127.0.0.1:5760", "udpout:[::1:14550", "tcp:::1]:5760"):
        assert _err({"mavlink": {"connection": bad}}) == (
            f"onboard.toml: [mavlink] connection: expected HOST:PORT after {bad.split(':')[0]}: with a "
            f'host name, an IPv4 address or an IPv6 address (as [::1]:PORT), got "{bad}"')


def test_camera_fourcc_is_four_characters_or_empty():
    assert 'fourcc: expected four characters such as "MJPG"' in _err({"camera": {"fourcc": "MJPEG"}})
    assert config_from_dict({"camera": {"fourcc": "MJPG"}}).camera.fourcc == "MJPG"
    assert config_from_dict({}).camera.fourcc == ""


def test_key_file_relative_to_config(tmp_path):
    (tmp_path / "sign.key").write_text("cd" * 32 + "\n")
    (tmp_path / "sign.key").chmod(0o600)
    (tmp_path / "onboard.toml").write_text('[mavlink]\nsigning_key_file = "sign.key"\n')
    cfg = load_config(tmp_path / "onboard.toml")
    assert cfg.mavlink.key_bytes(Path(cfg.base_dir)) == bytes.fromhex("cd" * 32)


def test_check_config_reads_the_key_file_where_the_service_does(tmp_path, monkeypatch, capsys):
    """A relative signing_key_file is the config folder's, for check-config as for the service
    (check-config looked for it in the current folder and refused a config the service runs)."""
    import argparse

    from onboard import service_cli

    (tmp_path / "sign.key").write_text("cd" * 32 + "\n")
    (tmp_path / "sign.key").chmod(0o600)
    (tmp_path / "onboard.toml").write_text('[mavlink]\nsigning_key_file = "sign.key"\n')
    monkeypatch.chdir(tmp_path.parent)
    parser = argparse.ArgumentParser()
    service_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["check-config", str(tmp_path / "onboard.toml")])
    assert args.func(args) == 0
    assert "signing on" in capsys.readouterr().out


@pytest.mark.parametrize("mode", [0o644, 0o604, 0o602])
def test_a_key_file_open_to_every_user_is_refused(tmp_path, mode):
    (tmp_path / "sign.key").write_text("cd" * 32 + "\n")
    (tmp_path / "sign.key").chmod(mode)
    (tmp_path / "onboard.toml").write_text('[mavlink]\nsigning_key_file = "sign.key"\n')
    cfg = load_config(tmp_path / "onboard.toml")
    with pytest.raises(UserError, match=f"open to every user \\(mode {mode:04o}\\): chmod 600"):
        cfg.mavlink.key_bytes(Path(cfg.base_dir))
    (tmp_path / "sign.key").chmod(0o640)  # the service's group may read it
    assert cfg.mavlink.key_bytes(Path(cfg.base_dir)) == bytes.fromhex("cd" * 32)


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[mavlink\n")
    with pytest.raises(UserError, match="bad.toml: not valid TOML"):
        load_config(p)
    with pytest.raises(UserError, match="cannot read config"):
        load_config(tmp_path / "nope.toml")


def test_example_config_loads_and_check_config_cli(capsys):
    cfg = load_config(ROOT / "systemd" / "onboard.example.toml")
    assert isinstance(cfg, ServiceConfig)
    assert (cfg.mavlink.baud, cfg.mavlink.component_id, cfg.camera.fps) == (921600, 100, 15.0)
    import argparse

    from onboard import service_cli

    parser = argparse.ArgumentParser()
    service_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["check-config", str(ROOT / "systemd" / "onboard.example.toml")])
    assert args.func(args) == 0
    assert "ok" in capsys.readouterr().out


def test_the_example_holds_every_deployment_key_with_its_default():
    """README: "every key is in the example, with its meaning".  The deployment sections' keys
    are all there, set or commented out (mavsdk_url, heartbeat_hz, fx..cy, pace, loop, ema_alpha
    and results_jsonl were missing); a commented-out one shows its default (but for the key
    and the calibration, which are examples)."""
    import dataclasses
    import re
    import tomllib

    text = (ROOT / "systemd" / "onboard.example.toml").read_text()
    doc = tomllib.loads(text)
    defaults = ServiceConfig()
    for section in ("mavlink", "camera", "budget", "downlink", "log"):
        body = text.split(f"[{section}]\n", 1)[1].split("\n[", 1)[0]
        commented = {m.group(1): tomllib.loads(f"v = {m.group(2)}")["v"]
                     for m in re.finditer(r"^# (\w+) = (\S+)$", body, re.MULTILINE)}
        for f in dataclasses.fields(getattr(defaults, section)):
            assert f.name in doc[section] or f.name in commented, f"[{section}] {f.name} not in the example"
            if f.name in commented and f.name not in ("signing_key", "signing_key_file", "fx", "fy"):
                assert commented[f.name] == getattr(getattr(defaults, section), f.name), (section, f.name)
    # the values the example sets for a vehicle differ from the desk defaults on purpose
    assert doc["log"]["dir"] == "/var/log/teletrack"


def test_camera_lens_and_sensor_errors_name_the_key():
    """A zero sensor size divided by zero in CameraModel.from_sensor (a traceback), and a negative
    focal length was reported in derived pixels (fx=-608.69...), not as the key the user wrote."""
    assert _err({"camera": {"sensor_width_mm": 0}}) == (
        "onboard.toml: [camera] sensor_width_mm: expected a positive number, got 0.0")
    assert _err({"camera": {"sensor_height_mm": 0}}) == (
        "onboard.toml: [camera] sensor_height_mm: expected a positive number, got 0.0")
    assert _err({"camera": {"focal_length_mm": -3.5}}) == (
        "onboard.toml: [camera] focal_length_mm: expected a positive number, got -3.5")
    # with fx given the lens and sensor are not used, so not checked
    assert config_from_dict({"camera": {"fx": 600.0, "sensor_width_mm": 0}}).camera.model().fx_px == 600.0


def test_empty_camera_source_is_refused():
    assert _err({"camera": {"source": ""}}).startswith('onboard.toml: [camera] source: expected a device index')
    assert "[camera] source" in _err({"camera": {"source": "  "}})


@pytest.mark.parametrize("key,value", [("stale_attitude_us", -1), ("stale_attitude_us", 0),
                                       ("stale_position_us", 0), ("history_s", -1.0), ("gps_sigma_m", 0.0),
                                       ("max_ahead_us", 0), ("max_climb_m_s", 0.0), ("max_height_m", -1.0)])
def test_sync_limits_that_must_be_positive(key, value):
    """A stale limit of 0 (or less) was accepted: every attitude sample would then be stale."""
    word = "integer" if isinstance(value, int) else "number"
    assert _err({"sync": {key: value}}) == (
        f"onboard.toml: [sync] {key}: expected a positive {word}, got {value!r}")


def test_sync_windows_may_be_zero_but_not_negative():
    assert _err({"sync": {"climb_check_us": -1}}) == "onboard.toml: [sync] climb_check_us: expected >= 0, got -1"
    assert _err({"sync": {"timebase": {"bucket_us": 0}}}) == (
        "onboard.toml: [sync.timebase] bucket_us: expected a positive integer, got 0")
    cfg = config_from_dict({"sync": {"lookahead_us": 0, "attitude_fit_us": 0, "gate_reset_us": 0}})
    assert cfg.engine_config().sync.lookahead_us == 0


@pytest.mark.parametrize("host", ["", "not a host!!", "-bad.example", "a..b", "10.0.0.300", "x" * 64])
def test_downlink_host_must_be_an_address_or_a_host_name(host):
    assert _err({"downlink": {"enabled": True, "host": host}}).startswith(
        "onboard.toml: [downlink] host: expected an IP address or a host name, got ")


@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "ground-station", "gcs.local.", "10.0.0.2"])
def test_downlink_host_accepts_addresses_and_names(host):
    assert config_from_dict({"downlink": {"enabled": True, "host": host}}).downlink.host == host
    # a disabled downlink's host is not used, so not checked
    config_from_dict({"downlink": {"enabled": False, "host": ""}})


def test_non_hex_signing_key_says_where_without_showing_it():
    """A 64-character key that is not hex was reported as "got 64 characters", the right count."""
    key = "zz11" + "ab" * 30
    msg = _err({"mavlink": {"signing_key": key}})
    assert msg == ("onboard.toml: [mavlink] signing_key: expected 64 hex digits (32 bytes), "
                   "character 1 is not hexadecimal (the key is not shown)")
    assert key not in msg and "ab" * 4 not in msg
    assert "character 10 is not hexadecimal" in _err({"mavlink": {"signing_key": "ab" * 4 + "cg" + "ab" * 27}})


@pytest.mark.parametrize("key", ["dir", "state_dir"])
def test_check_config_names_a_log_folder_the_service_cannot_make(tmp_path, key, capsys):
    # `dir = "/proc/nope"` passed the check; `run` then said only "/proc/nope: No such file or
    # directory".  A folder under a file cannot be made by anyone, root included.
    import argparse

    from onboard import service_cli

    (tmp_path / "a-file").write_text("")
    (tmp_path / "onboard.toml").write_text(f'[log]\n{key} = "a-file/logs"\n')
    parser = argparse.ArgumentParser()
    service_cli.add_parser(parser.add_subparsers())
    for verb in (["check-config", str(tmp_path / "onboard.toml")],
                 ["run", "--config", str(tmp_path / "onboard.toml")]):
        args = parser.parse_args(verb)
        with pytest.raises(UserError, match=rf"\[log\] {key} = 'a-file/logs': .* is not a folder"):
            args.func(args)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "onboard.toml"]  # nothing made


def test_every_folder_problem_is_named_and_the_file_in_the_way_is_the_one_said(tmp_path):
    """Two folders that cannot be made were "the first (and 1 more)", the second hidden until the
    first was fixed; and for a-file/logs/x the error named a-file/logs, not a-file, as not a folder."""
    import argparse

    from onboard import service_cli

    (tmp_path / "a-file").write_text("")
    (tmp_path / "onboard.toml").write_text('[log]\ndir = "a-file/logs/x"\nstate_dir = "a-file/state"\n')
    parser = argparse.ArgumentParser()
    service_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["check-config", str(tmp_path / "onboard.toml")])
    with pytest.raises(UserError) as err:
        args.func(args)
    msg = str(err.value)
    assert "[log] dir = 'a-file/logs/x'" in msg and "[log] state_dir = 'a-file/state'" in msg, msg
    assert "more)" not in msg and f"{tmp_path / 'a-file'} is not a folder" in msg, msg
    assert f"{tmp_path / 'a-file' / 'logs'} is not a folder" not in msg, msg


@pytest.mark.parametrize("glued", ["/dev/ttyAMA0:921600", "/dev/ttyAMA0,921600"])
def test_a_serial_device_with_the_baud_glued_on_is_refused_with_the_syntax(glued):
    """pymavlink's `/dev/ttyAMA0:921600` (MAVProxy's `,921600`) passed the check; the service then
    tried to open a device of that name and said "lost: No such file or directory"."""
    assert _err({"mavlink": {"connection": f"serial:{glued}"}}) == (
        'onboard.toml: [mavlink] connection: the baud goes in its own key, not after the device: '
        f'connection = "serial:/dev/ttyAMA0" and baud = 921600, got "serial:{glued}"')
    # a udev by-path name has colons, but never digits alone after the last one
    by_path = "/dev/serial/by-path/platform-xhci-hcd.0-usb-0:1:1.0-port0"
    assert config_from_dict({"mavlink": {"connection": f"serial:{by_path}"}}).mavlink.device() == by_path
    assert "expected \"serial:DEV\"" in _err({"mavlink": {"connection": "serial:"}})


def _check_config(path: Path) -> int:
    import argparse

    from onboard import service_cli

    parser = argparse.ArgumentParser()
    service_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["check-config", str(path)])
    return args.func(args)


def test_check_config_names_a_results_jsonl_the_service_cannot_write(tmp_path, monkeypatch):
    """`[log] results_jsonl` was not checked (only `dir` and `state_dir`): one under a file, or a
    folder, passed, and `run` failed on it."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a-file").write_text("")
    (tmp_path / "a-folder").mkdir()
    for value, why in (("a-file/results.jsonl", "is not a folder"), ("a-folder", "Is a directory")):
        (tmp_path / "onboard.toml").write_text(f'[log]\nmcap = false\nresults_jsonl = "{value}"\n')
        with pytest.raises(UserError, match=rf"\[log\] results_jsonl = '{value}': cannot write .*{why}"):
            _check_config(tmp_path / "onboard.toml")
    (tmp_path / "onboard.toml").write_text('[log]\nmcap = false\nresults_jsonl = "out/results.jsonl"\n')
    assert _check_config(tmp_path / "onboard.toml") == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "a-folder", "onboard.toml"]  # nothing made


def test_a_relative_results_jsonl_is_said_where_it_goes(tmp_path, monkeypatch, caplog):
    """A relative path is the config's folder's (/etc/teletrack), not the working directory's (the
    unit's /var/lib/teletrack): said once by the check when the two differ; not said when they do
    not, nor for an absolute path.  Unwritable, the line names the folder it was taken from."""
    import logging

    caplog.set_level(logging.WARNING, logger="onboard.config")
    etc = tmp_path / "etc"
    etc.mkdir()
    (tmp_path / "var").mkdir()
    config = etc / "onboard.toml"
    config.write_text('[log]\nmcap = false\nstate_dir = "%s"\nresults_jsonl = "results.jsonl"\n' % (tmp_path / "var"))
    monkeypatch.chdir(tmp_path / "var")
    assert _check_config(config) == 0
    said = [r.getMessage() for r in caplog.records]
    assert said == [f"[log] results_jsonl = 'results.jsonl' is relative: it is written to {etc / 'results.jsonl'} "
                    f"(a relative path in the config is taken from the config's folder, {etc}, not from the "
                    f"current one; give an absolute path)"], said
    caplog.clear()
    monkeypatch.chdir(etc)
    assert _check_config(config) == 0 and not caplog.records
    config.write_text('[log]\nmcap = false\nstate_dir = "%s"\nresults_jsonl = "%s"\n'
                      % (tmp_path / "var", tmp_path / "var" / "results.jsonl"))
    monkeypatch.chdir(tmp_path)
    assert _check_config(config) == 0 and not caplog.records
    (etc / "a-file").write_text("")
    config.write_text('[log]\nmcap = false\nstate_dir = "%s"\nresults_jsonl = "a-file/r.jsonl"\n' % (tmp_path / "var"))
    with pytest.raises(UserError, match=rf"is not a folder \(a relative path in the config is taken from the "
                                        rf"config's folder, {etc}, not from the current one"):
        _check_config(config)


@pytest.mark.parametrize("size, sensor", [((1280, 720), (3.68, 2.76)), ((640, 480), (6.4, 3.6)),
                                          ((1280, 1024), (3.68, 2.76))])
def test_a_frame_whose_aspect_ratio_is_not_the_sensors_is_refused(size, sensor):
    """1280x720 with a 3.68x2.76 mm (4:3) sensor passed: fx and fy then differ by 33 % and every
    ground distance along one image axis is off by that.  Refused, naming both ratios and the
    fix, as the config's other checks refuse (5:4 against 4:3, 6.7 % apart, too)."""
    (w, h), (sw, sh) = size, sensor
    msg = _err({"camera": {"width": w, "height": h, "sensor_width_mm": sw, "sensor_height_mm": sh}})
    assert msg.startswith(f"onboard.toml: [camera]: the frame's aspect ratio is not the sensor's: width/height = "
                          f"{w}/{h} = {w / h:.3f}, sensor_width_mm/sensor_height_mm = {sw:g}/{sh:g} = "
                          f"{sw / sh:.3f} (fx and fy would differ by "), msg
    assert "sensor's active area in that mode" in msg and "fx and fy in pixels" in msg


def test_aspect_ratio_check_example_and_tolerance():
    msg = _err({"camera": {"width": 1280, "height": 720, "sensor_width_mm": 3.68, "sensor_height_mm": 2.76}})
    assert "(fx and fy would differ by 33 %)" in msg and "sensor_height_mm = 2.07" in msg
    # a datasheet's 1/2.3" sensor is 6.17x4.55 mm, 1.7 % off 4:3: not a mistake worth refusing
    config_from_dict({"camera": {"width": 4000, "height": 3000, "sensor_width_mm": 6.17, "sensor_height_mm": 4.55}})
    # the crop a 16:9 mode reads, or intrinsics in pixels: accepted
    config_from_dict({"camera": {"width": 1280, "height": 720, "sensor_width_mm": 3.68, "sensor_height_mm": 2.07}})
    config_from_dict({"camera": {"width": 1280, "height": 720, "fx": 1000.0, "fy": 1000.0}})


@pytest.mark.parametrize("mode", [0o644, 0o604])
def test_an_inline_signing_key_in_a_config_every_user_can_read_is_refused(tmp_path, mode):
    """The same key in a 644 key file was refused, inline in a 644 config (as `sudo cp` leaves
    /etc/teletrack/onboard.toml) it passed.  Refused the same way, by load (check-config and run)."""
    key = "cd" * 32
    config = tmp_path / "onboard.toml"
    config.write_text(f'[mavlink]\nsigning_key = "{key}"\n[log]\nmcap = false\nstate_dir = "{tmp_path}"\n')
    config.chmod(mode)
    with pytest.raises(UserError) as e:
        load_config(config)
    assert str(e.value) == (f"onboard.toml: [mavlink] signing_key: the key is in the config, and {config} is "
                            f"open to every user (mode {mode:04o}): chmod 600 it (or 640, for the group that "
                            f"runs the service); or move the key to a signing_key_file of its own")
    with pytest.raises(UserError, match="signing_key: the key is in the config"):
        _check_config(config)
    assert key not in str(e.value)
    config.chmod(0o640)
    assert load_config(config).mavlink.key_bytes() == bytes.fromhex(key)
    assert _check_config(config) == 0
    # without a key in it, a config may be read by all
    config.write_text("[mavlink]\nsystem_id = 1\n")
    config.chmod(0o644)
    load_config(config)


def test_the_log_rotation_and_disk_floor_are_configured_and_checked(tmp_path):
    """A flight logs ~1 MB a second at 752x480: the file's size and the disk floor the logger
    already had (rotation by size, the 200 MB floor) could not be set from the config."""
    assert "rotate_mb" in _err({"log": {"rotate_mb": -1}})
    assert "min_free_mb" in _err({"log": {"min_free_mb": float("nan")}})
    assert "at least 1 MB" in _err({"log": {"rotate_mb": 0.5}})
    from onboard.service import Service

    cfg = config_from_dict({
        "mavlink": {"connection": "udpin:127.0.0.1:9", "request_streams": False},
        "camera": {"source": "none.avi", "width": 160, "height": 120, "fps": 15.0},
        "log": {"dir": str(tmp_path / "logs"), "state_dir": str(tmp_path / "state"),
                "rotate_mb": 50, "min_free_mb": 500},
    }, base_dir=str(tmp_path))
    svc = Service(cfg, engine_factory=lambda camera: object())
    try:
        assert (svc.log._rotate_bytes, svc.log._min_free) == (50_000_000, 500_000_000)
        # and what a budget miss is measured against, for the review's count
        assert set(svc.log._config["frame_budget"]) == {"period_us", "lookahead_us"}
    finally:
        svc.log.close()
        svc._executor.shutdown(wait=False)


def test_the_default_log_rotates_before_its_index_or_a_fat32_card_would_grow_too_large(tmp_path):
    """With `rotate_mb = 0` (the former default) one file stayed open for the unit's uptime, and
    the MCAP writer keeps ~800 B of index per chunk of an open file until it closes it (~26 MB an
    hour at 752x480 and 30 fps); FAT32 refuses a file past 4 GiB.  The service's log rotates."""
    from onboard.service import Service

    cfg = config_from_dict({"mavlink": {"connection": "udpin:127.0.0.1:14550"},
                            "log": {"dir": str(tmp_path / "logs"), "state_dir": str(tmp_path / "state")}},
                           base_dir=str(tmp_path))
    service = Service(cfg)
    try:
        assert 0 < service.log._rotate_bytes < 4 * 2**30
    finally:
        service.log.close()


def test_a_lookahead_not_below_the_frame_period_is_refused_at_load(tmp_path):
    """`check-config` passed `[camera] fps = 120` (a frame period of 8333 us under the default
    10 ms lookahead) and `lookahead_us = 100000` at 15 fps; `onboard run` then exited 2 naming a
    key the user never set, and not the file.  Refused at load, naming the file and both sides;
    a flight log's engine sections alone (no frame period of their own) are not checked."""
    assert _err({"camera": {"fps": 120.0}}) == (
        "onboard.toml: [camera] fps 120 gives a frame period of 8333 us, not above [sync] "
        "lookahead_us 10000 (the default): lower lookahead_us or set [budget] period_ms")
    assert _err({"camera": {"fps": 15.0}, "sync": {"lookahead_us": 100_000}}) == (
        "onboard.toml: [camera] fps 15 gives a frame period of 66667 us, not above [sync] "
        "lookahead_us 100000: lower lookahead_us or set [budget] period_ms")
    assert _err({"budget": {"period_ms": 5.0}}) == (
        "onboard.toml: [budget] period_ms 5 gives a frame period of 5000 us, not above [sync] "
        "lookahead_us 10000 (the default): lower lookahead_us")
    config_from_dict({"camera": {"fps": 120.0}, "sync": {"lookahead_us": 5_000}})
    config_from_dict({"camera": {"fps": 120.0}, "budget": {"period_ms": 20.0}})
    config_from_dict({"sync": {"lookahead_us": 100_000}})  # a log's engine sections
    (tmp_path / "fps120.toml").write_text("[camera]\nfps = 120.0\n")
    with pytest.raises(UserError, match=r"^fps120\.toml: \[camera\] fps 120 "):
        _check_config(tmp_path / "fps120.toml")


def test_stream_rates_have_an_upper_bound():
    """`attitude_hz = 100000` passed the check, then REQUEST_DATA_STREAM's uint16 rate raised
    struct.error in the link and the other streams were never asked for."""
    for key in ("attitude_hz", "position_hz", "gps_hz", "system_time_hz", "heartbeat_hz"):
        assert _err({"mavlink": {key: 100000.0}}) == (
            f"onboard.toml: [mavlink] {key}: expected 0 < hz <= 1000, got 100000.0")
        assert _err({"mavlink": {key: 0.0}}) == f"onboard.toml: [mavlink] {key}: expected 0 < hz <= 1000, got 0.0"
    config_from_dict({"mavlink": {"attitude_hz": 1000.0, "system_time_hz": 0.5}})


def test_camera_intrinsics_that_would_be_ignored_or_off_the_image_are_refused():
    """`fx = -5` fell back to the lens and sensor, `fy` without `fx` was ignored, and `cx = 5000`
    at width 640 put the principal point off the image: all passed the check."""
    assert _err({"camera": {"fx": -5.0}}) == ("onboard.toml: [camera] fx: expected a focal length in "
                                              "pixels > 0 (or 0: from the lens and sensor), got -5.0")
    assert _err({"camera": {"fy": 500.0}}) == ("onboard.toml: [camera] fy: expected > 0 with fx (or 0: "
                                               "the same as fx), got 500.0 without fx")
    assert "[camera] fy: expected > 0 with fx" in _err({"camera": {"fx": 500.0, "fy": -1.0}})
    assert _err({"camera": {"fx": 500.0, "cx": 5000.0}}) == (
        "onboard.toml: [camera] cx: expected a pixel of the image, 0..639 ([camera] width 640), "
        "or -1 for its centre, got 5000.0")
    assert "[camera] cy: expected a pixel of the image, 0..479" in _err({"camera": {"fx": 500.0, "cy": -3.0}})
    assert _err({"camera": {"cx": 300.0}}) == (
        "onboard.toml: [camera] cx: given without fx, where it is not used (the lens and sensor put "
        "it at the image centre): give fx too, or leave cx out")
    cam = config_from_dict({"camera": {"fx": 500.0, "cx": 320.0, "cy": 240.0}}).camera.model()
    assert (cam.fy_px, cam.cx_px, cam.cy_px) == (500.0, 320.0, 240.0)


def test_check_config_warns_of_a_camera_file_that_is_not_there(tmp_path, monkeypatch, caplog):
    """A file source that does not exist passed in silence; the service then waited for it, and
    under the unit the start timed out and restarted for ever.  A warning (the file may come
    later), not an error; a device node, an index, a URL or a pipeline is not warned of."""
    import logging

    caplog.set_level(logging.WARNING, logger="onboard.config")
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "onboard.toml"
    state = f'[log]\nmcap = false\nstate_dir = "{tmp_path / "state"}"\n'
    config.write_text(f'[camera]\nsource = "{tmp_path / "video.mp4"}"\n' + state)
    assert _check_config(config) == 0
    assert [r.getMessage() for r in caplog.records] == [
        f"[camera] source = '{tmp_path / 'video.mp4'}': no such file; the service waits for it, "
        f"retrying every [camera] reconnect_s = 1 s"]
    (tmp_path / "video.mp4").write_bytes(b"")
    for source in (str(tmp_path / "video.mp4"), "0", "/dev/video7", "rtsp://10.0.0.5/cam",
                   "videotestsrc ! appsink"):
        caplog.clear()
        config.write_text(f'[camera]\nsource = "{source}"\n' + state)
        assert _check_config(config) == 0 and not caplog.records, source


def test_check_config_warns_of_relative_default_log_folders(tmp_path, monkeypatch, caplog):
    """A minimal config (no [log]) left `dir` and `state_dir` at "logs" and "state", taken from
    the config's folder: /etc/teletrack, read-only under the unit, whose start then exited 2.
    The check said nothing (it warned only of a relative results_jsonl)."""
    import logging

    caplog.set_level(logging.WARNING, logger="onboard.config")
    etc, var = tmp_path / "etc", tmp_path / "var"
    etc.mkdir()
    var.mkdir()
    config = etc / "onboard.toml"
    config.write_text('[camera]\nsource = "0"\n')
    monkeypatch.chdir(var)
    assert _check_config(config) == 0
    note = (f"(a relative path in the config is taken from the config's folder, {etc}, not from the "
            f"current one; give an absolute path)")
    assert [r.getMessage() for r in caplog.records] == [
        f"[log] dir = 'logs' (the default) is relative: it is written in {etc / 'logs'} {note}",
        f"[log] state_dir = 'state' (the default) is relative: it is written in {etc / 'state'} {note}"]
    assert sorted(p.name for p in etc.iterdir()) == ["onboard.toml"]  # nothing made
