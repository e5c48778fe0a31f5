"""Data faults: MCAP cut at random offsets, disk full mid-flight; and the report verb (short form)."""

import argparse

from onboard import faults


def test_truncated_mcap_recovers_every_complete_chunk(tmp_path):
    row = faults.fault_truncated_mcap(tmp_path, cuts=25)
    assert row.figures["chunks"] > 5 and row.figures["bad"] == []


def test_disk_full_stops_logging_with_alarm_tracking_goes_on(tmp_path):
    row = faults.fault_disk_full(tmp_path)
    f = row.figures
    assert f["state"].startswith("stopped: free disk") and f["dropped"] > 0 and f["frames_after"] > 10
    assert row.ok, row


def test_faults_verb_writes_the_report(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    faults.add_parser(parser.add_subparsers())
    out = tmp_path / "faults.md"
    args = parser.parse_args(["faults", "--report", str(out), "--only", "bad-"])
    assert args.func(args) == 0
    text = out.read_text()
    assert "| abuse | bad ROIs" in text and "| abuse | malformed configs" in text
    assert "2 of 2 faults handled" in text


def test_sigterm_and_sigkill_of_onboard_run_leave_a_readable_log(tmp_path):
    (tmp_path / "term").mkdir()
    (tmp_path / "kill").mkdir()
    term = faults.fault_kill(tmp_path / "term", 15, run_s=2.0)
    assert term.figures["rc"] == 0 and term.figures["complete"] and term.figures["results"] > 0, term
    kill = faults.fault_kill(tmp_path / "kill", 9, run_s=2.0)
    assert not kill.figures["complete"] and kill.figures["inputs"] > 0 and kill.figures["results"] > 0, kill
