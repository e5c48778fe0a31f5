"""The systemd unit: notify type with a watchdog, restart, hardening; verified by systemd-analyze."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "teletrack-onboard.service"


def _section(name: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
        elif section == name and "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def _service_section() -> dict[str, list[str]]:
    return _section("Service")


def test_unit_has_notify_watchdog_restart_user_and_hardening():
    s = _service_section()
    assert s["Type"] == ["notify"] and s["Restart"] == ["on-failure"] and s["User"] == ["teletrack"]
    assert s["WatchdogSec"][0].endswith("s")
    assert set(s["SupplementaryGroups"][0].split()) == {"dialout", "video"}
    for k, v in {"ProtectSystem": "strict", "ProtectHome": "yes", "NoNewPrivileges": "yes", "PrivateTmp": "yes"}.items():
        assert s[k] == [v], k
    assert s["StateDirectory"] == ["teletrack"] and s["LogsDirectory"] == ["teletrack"]
    assert "run --config" in s["ExecStart"][0]


def test_unit_restarts_a_taken_port_but_not_a_bad_config():
    """A config error exited 2 and was restarted every 2 s for ever, repeating its line in the
    journal; a port another process holds may clear by itself, so it must exit with a status the
    unit still restarts."""
    from onboard.adapters.mavlink import EndpointRefused
    from onboard.errors import UserError

    s = _service_section()
    prevented = {int(v) for v in " ".join(s["RestartPreventExitStatus"]).split()}
    assert UserError("bad key").exit_status in prevented
    assert EndpointRefused("port taken").exit_status not in prevented | {0}


def test_systemd_analyze_verify(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed on this machine")
    # verify checks that ExecStart exists: point it at this interpreter, keep everything else
    text = UNIT.read_text().replace("/opt/teletrack/venv/bin/onboard", sys.executable + " -m onboard.cli")
    unit = tmp_path / UNIT.name
    unit.write_text(text)
    r = subprocess.run([exe, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    problems = [ln for ln in (r.stdout + r.stderr).splitlines() if UNIT.name in ln or "Unknown" in ln]
    assert r.returncode == 0 and not problems, r.stdout + r.stderr


def test_unit_keeps_opencv_quiet_when_no_camera_opens():
    """With no camera, each open attempt (one a second) put ~12 lines of OpenCV's V4L2/FFMPEG
    probing into the journal, and at OPENCV_LOG_LEVEL=ERROR still one of its Orbbec backend;
    the service's own line says it once a minute.  Checked on OpenCV itself, with the unit's
    environment."""
    unit_env = dict(v.split("=", 1) for v in _service_section()["Environment"])
    assert unit_env["OPENCV_LOG_LEVEL"] == "ERROR"
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENCV_")} | unit_env
    if Path("/dev/video99").exists():
        pytest.skip("this machine has a /dev/video99")
    probe = "import cv2; assert not cv2.VideoCapture(99).isOpened()"  # a device index, as [camera] source = "0"
    r = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout + r.stderr == "", r.stdout + r.stderr


def test_unit_documentation_is_something_installed():
    """Documentation= named file:///usr/share/doc/teletrack/DESIGN.md, which nothing installs
    (`pip install` puts no docs there): `systemctl help` opened nothing."""
    for uri in _section("Unit").get("Documentation", []):
        assert not uri.startswith("file:"), uri


def test_unit_lets_a_jetson_csi_camera_reach_its_daemon_under_private_tmp():
    """nvarguscamerasrc talks to nvargus-daemon over /tmp/argus_socket; PrivateTmp=yes gave the
    service an empty /tmp, so a Jetson's CSI camera never opened.  Bound in, ignored where absent."""
    s = _service_section()
    assert s["PrivateTmp"] == ["yes"]
    assert "-/tmp/argus_socket" in " ".join(s.get("BindPaths", [])).split()
