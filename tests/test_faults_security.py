"""Signing refusals by kind, no secret in any log, systemd hardening."""

from onboard import faults


def test_signing_refuses_and_counts_each_kind(tmp_path):
    row = faults.fault_signing(tmp_path)
    assert row.figures == {"accepted": 1, "unsigned": 1, "wrong_key": 1, "replay_or_old": 2}


def test_no_secret_in_mcap_service_log_or_state(tmp_path):
    row = faults.fault_secrets_in_log(tmp_path)
    assert row.figures["found"] == [] and row.figures["bytes_searched"] > 10_000
    assert row.ok, row


def test_systemd_hardening(tmp_path):
    row = faults.fault_systemd_hardening(tmp_path)
    assert row.figures["missing"] == []
    assert row.figures["exposure"] is None or row.figures["exposure"] <= 5.0


def test_the_installed_unit_is_checked_first_and_none_is_a_row_not_a_harness_error(tmp_path, monkeypatch):
    """On a vehicle the package is installed outside the checkout: the check read the checkout's
    unit and ended in a harness error (FileNotFoundError); it reads the installed unit first."""
    from onboard.faults import security

    installed = tmp_path / "teletrack-onboard.service"
    installed.write_text(security.UNIT.read_text().replace("ProtectHome=yes", "ProtectHome=no"))
    assert security.unit_to_check(installed, tmp_path / "none") == installed
    monkeypatch.setattr(security, "INSTALLED_UNIT", installed)
    (tmp_path / "work").mkdir()
    row = security.fault_systemd_hardening(tmp_path / "work")
    assert not row.ok and row.figures["missing"] == ["ProtectHome=yes"] and str(installed) in row.did
    monkeypatch.setattr(security, "INSTALLED_UNIT", tmp_path / "absent")
    monkeypatch.setattr(security, "UNIT", tmp_path / "absent-too")
    row = security.fault_systemd_hardening(tmp_path / "work")
    assert not row.ok and "no unit to check" in row.did
