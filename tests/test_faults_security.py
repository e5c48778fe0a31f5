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
