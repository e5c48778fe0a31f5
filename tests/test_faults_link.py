"""Link faults against the real service in real time (outages compressed to 1.5 s; `onboard faults
--long` does 30 s): TCP loss and reconnect, a serial device (pty) vanishing and reappearing, UDP
silence.  Every frame in the outage is flagged, the service is ok again within 2 s of the link's
return, and every frame skipped is counted in the results."""

import logging

import pytest

from onboard import faults

OUTAGE_S = 1.5


@pytest.fixture(autouse=True)
def _quiet_reconnect_warnings(caplog):
    caplog.set_level(logging.ERROR, logger="onboard.adapters.mavlink")


def _check(row):
    f = row.figures
    print(row)
    # seen by frames spanning at least half the outage, whatever share of them a loaded machine
    # had time to process (8 of some 20 with both cores busy elsewhere)
    assert f["during"] >= 3 and f["during_span_s"] >= OUTAGE_S / 2
    assert f["flagged_during"] == f["during"]
    assert f["recovery_s"] is not None and f["recovery_s"] <= 2.0
    assert row.ok, row


def test_serial_device_vanishing_and_reappearing_reconnects(tmp_path, caplog):
    # regression: the serial reader's error callback referenced `exc` after its except block ended
    # (NameError on the loop), so a vanished port was never reconnected
    caplog.set_level(logging.ERROR, logger="asyncio")
    caplog.set_level(logging.WARNING, logger="onboard.adapters.mavlink")
    row = faults.fault_serial_vanish(tmp_path, OUTAGE_S)
    _check(row)
    assert row.figures["connects"] >= 2
    assert not [r for r in caplog.records if r.name == "asyncio"], caplog.text
    # the journal tells the two apart: the open port went ("lost"), and its device was not there
    # to open again ("cannot open"; every try used to say "lost: No such file or directory")
    said = [r.getMessage() for r in caplog.records if r.name == "onboard.adapters.mavlink"
            and r.levelname == "WARNING" and r.getMessage().startswith("mavlink serial:")]
    lost = [w for w in said if " lost: " in w]
    cannot = [w for w in said if " cannot open: " in w]
    assert len(lost) == 1 and cannot and "No such file or directory" in cannot[0], said
    assert said.index(lost[0]) < said.index(cannot[0])


def test_tcp_link_loss_and_reconnect(tmp_path):
    row = faults.fault_tcp_link_loss(tmp_path, OUTAGE_S)
    _check(row)
    assert row.figures["connects"] >= 2


def test_udp_silence(tmp_path):
    _check(faults.fault_udp_link_loss(tmp_path, OUTAGE_S))


def test_udp_silence_with_the_telemetry_through_mavsdk(tmp_path):
    # `[mavlink] source = "mavsdk"`: a real MAVSDK reads the autopilot; the outage is a radio out
    # of range (UDP: nothing gets through), and MAVSDK's stream must carry on when it returns
    from onboard.adapters.mavlink import mavsdk_telemetry_problem

    problem = mavsdk_telemetry_problem()
    if problem is not None:
        pytest.skip(problem)
    row = faults.fault_mavsdk_link_loss(tmp_path, OUTAGE_S)
    _check(row)
    assert row.figures["mavsdk_failures"] == 0
