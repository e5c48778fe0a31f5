"""Input abuse: 100 000 random/mutated packets through the MAVLink receive path and the ground-link
decoder (no crash, no hang, memory flat), bad ROIs, malformed configs."""

from onboard import faults


def test_mavlink_fuzz_100k():
    row = faults.fault_fuzz_mavlink(100_000, trace=False)  # tracemalloc triples the time; the report uses it
    f = row.figures
    assert f["bad_crc"] + f["bad_data"] > 50_000 and f["decoded"] > 5_000
    assert f["rss_growth_kb"] < 4096
    assert row.ok, row


def test_wire_fuzz_100k_memory_flat():
    row = faults.fault_fuzz_wire(100_000, trace=False)
    assert row.figures["bad"] > 50_000 and row.figures["rss_growth_kb"] < 4096
    assert row.ok, row


def test_bad_rois_denied():
    row = faults.fault_bad_rois()
    assert set(row.figures["results"].values()) == {2}  # MAV_RESULT_DENIED
    assert row.figures["commands"] == 0 and row.ok


def test_malformed_configs_name_the_key(tmp_path):
    row = faults.fault_bad_configs(tmp_path)
    assert row.figures["named"] == row.figures["total"], row.figures["bad"]
