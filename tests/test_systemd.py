"""The systemd unit: notify type with a watchdog, restart, hardening; verified by systemd-analyze."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "teletrack-onboard.service"


def _service_section() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
        elif section == "Service" and "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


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
