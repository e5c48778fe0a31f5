"""Behaviours a mutation review found untested: check-config's range checks at their edges, the raw
32-byte key file, the image-centre default and the retry defaults."""

import pytest

from onboard.config import CameraSection, MavlinkConfig, config_from_dict, key_from_file_bytes

from test_config import _err


def test_a_retry_interval_of_zero_is_refused_for_the_link_and_the_camera():
    """`reconnect_s = 0` would retry a lost link or a missing camera in a busy loop."""
    assert _err({"mavlink": {"reconnect_s": 0.0}}) == (
        "onboard.toml: [mavlink] reconnect_s: expected a positive number, got 0.0")
    assert _err({"camera": {"reconnect_s": 0.0}}) == (
        "onboard.toml: [camera] reconnect_s: expected a positive number, got 0.0")
    cfg = config_from_dict({"mavlink": {"reconnect_s": 0.1}, "camera": {"reconnect_s": 0.1}})
    assert (cfg.mavlink.reconnect_s, cfg.camera.reconnect_s) == (0.1, 0.1)


def test_the_retry_intervals_default_to_the_examples_one_second():
    """A config that leaves them out retries the link and the camera every second, as the
    example (which sets 1.0) and the README's "retrying every 1 s" say."""
    cfg = config_from_dict({})
    assert cfg.mavlink.reconnect_s == MavlinkConfig().reconnect_s == 1.0
    assert cfg.camera.reconnect_s == CameraSection().reconnect_s == 1.0


def test_connection_ports_are_1_to_65535_at_both_ends():
    assert "port must be 1..65535" in _err({"mavlink": {"connection": "udpin:0.0.0.0:65536"}})
    assert "port must be 1..65535" in _err({"mavlink": {"connection": "udpin:0.0.0.0:0"}})
    assert config_from_dict({"mavlink": {"connection": "udpin:0.0.0.0:65535"}}).mavlink.endpoint() == (
        "0.0.0.0", 65535)
    assert _err({"downlink": {"port": 0}}) == "onboard.toml: [downlink] port: expected 1..65535, got 0"
    assert _err({"downlink": {"port": 65536}}) == "onboard.toml: [downlink] port: expected 1..65535, got 65536"
    assert config_from_dict({"downlink": {"port": 1}}).downlink.port == 1


@pytest.mark.parametrize("key", ["system_id", "component_id"])
def test_mavlink_ids_are_1_to_255(key):
    """0 is MAVLink's broadcast id: a camera cannot be system or component 0."""
    assert _err({"mavlink": {key: 0}}) == f"onboard.toml: [mavlink] {key}: expected 1..255, got 0"
    assert _err({"mavlink": {key: 256}}) == f"onboard.toml: [mavlink] {key}: expected 1..255, got 256"
    assert getattr(config_from_dict({"mavlink": {key: 255}}).mavlink, key) == 255


def test_a_signing_key_and_a_key_file_together_are_refused():
    """Which one signs would otherwise be a silent choice (the inline key wins)."""
    assert _err({"mavlink": {"signing_key": "ab" * 32, "signing_key_file": "signing.key"}}) == (
        "onboard.toml: [mavlink]: give signing_key or signing_key_file, not both")


@pytest.mark.parametrize("value", [0.0, 1.5, -0.1])
def test_budget_headroom_must_be_in_0_1(value):
    assert _err({"budget": {"headroom": value}}) == (
        f"onboard.toml: [budget] headroom: expected a number in (0, 1], got {value}")


def test_budget_headroom_of_one_is_taken():
    assert config_from_dict({"budget": {"headroom": 1.0}}).budget.headroom == 1.0


def test_a_lookahead_equal_to_the_frame_period_is_refused():
    """At period = lookahead the frame's compute allowance is 0 (and FrameBudget refuses it:
    `onboard run` would fail where check-config passed)."""
    assert _err({"budget": {"period_ms": 10.0}}) == (
        "onboard.toml: [budget] period_ms 10 gives a frame period of 10000 us, not above [sync] "
        "lookahead_us 10000 (the default): lower lookahead_us")
    config_from_dict({"budget": {"period_ms": 10.001}})


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_a_non_finite_number_is_refused_where_a_number_is_expected(value):
    """TOML has nan and inf: `fps = nan` or `headroom = inf` would pass every `>` check."""
    assert _err({"camera": {"mount_yaw_deg": value}}) == (
        f"onboard.toml: [camera] mount_yaw_deg: expected a number, got {value!r}")
    assert "expected a number, got" in _err({"mavlink": {"reconnect_s": value}})


def test_the_principal_point_may_be_the_last_pixel_but_not_past_it():
    base = {"fx": 500.0, "width": 640, "height": 480}
    assert _err({"camera": {**base, "cx": 640.0}}) == (
        "onboard.toml: [camera] cx: expected a pixel of the image, 0..639 ([camera] width 640), "
        "or -1 for its centre, got 640.0")
    assert _err({"camera": {**base, "cy": 480.0}}) == (
        "onboard.toml: [camera] cy: expected a pixel of the image, 0..479 ([camera] height 480), "
        "or -1 for its centre, got 480.0")
    m = config_from_dict({"camera": {**base, "cx": 639.0, "cy": 0.0}}).camera.model()
    assert (m.cx_px, m.cy_px) == (639.0, 0.0)


def test_without_cx_cy_the_principal_point_is_the_centre_of_the_pixel_grid():
    """Pixel centres run 0..W-1: the image centre is (W-1)/2, not W/2 (half a pixel off)."""
    m = config_from_dict({"camera": {"fx": 500.0, "width": 640, "height": 480}}).camera.model()
    assert (m.cx_px, m.cy_px) == (319.5, 239.5)
    assert m.fy_px == 500.0


def test_a_key_file_of_32_raw_bytes_is_a_key():
    """KEY_FILE_FORMAT: "64 hex digits or 32 raw bytes" (e.g. `head -c 32 /dev/urandom`)."""
    raw = bytes(range(200, 232))
    assert key_from_file_bytes(raw) == raw
    assert key_from_file_bytes(("ab" * 32 + "\n").encode()) == bytes.fromhex("ab" * 32)
    assert key_from_file_bytes(bytes(31)) is None
