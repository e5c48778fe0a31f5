"""Security: MAVLink signing, secrets kept out of the logs, the systemd unit's hardening."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from onboard.faults.flight import CAMERA
from onboard.faults.link import UdpAutopilotLink
from onboard.faults.live_rig import run_live
from onboard.faults.report import FaultRow


# --------------------------------------------------------------------------------------------
# Security

KEY = bytes(range(1, 33))


def _signed_cmd(key: bytes | None, *, ts: int | None = None, link_id: int = 0) -> bytes:
    from onboard.adapters.mavlink import SIGNING_EPOCH_S, companion_now_us

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = ts if ts is not None else (companion_now_us() // 1_000_000 - SIGNING_EPOCH_S) * 100_000
    return bytes(mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0,
                                                      0, 0, 0, 0, 0, 0, 0).pack(mav))


def fault_signing(tmp: Path) -> FaultRow:
    """With a key: unsigned, wrong-key, replayed and old-timestamp commands refused and counted."""
    from onboard.adapters.mavlink import MavlinkLink, companion_now_us
    from onboard.config import MavlinkConfig

    got: list[str] = []

    async def build() -> Any:
        return MavlinkLink(MavlinkConfig(connection="udpin:127.0.0.1:1"), on_message=lambda m, t: got.append(m.get_type()),
                           key=KEY, state_dir=tmp)

    link = asyncio.run(build())
    now = companion_now_us()
    good = _signed_cmd(KEY)
    link.feed(good, now)
    link.feed(_signed_cmd(None), now)  # unsigned
    link.feed(_signed_cmd(bytes(32)), now)  # wrong key
    link.feed(good, now)  # replayed
    link.feed(_signed_cmd(KEY, ts=1000, link_id=7), now)  # a new stream from 2015: older than a minute
    s = link.stats
    figures = {"accepted": got.count("COMMAND_LONG"), "unsigned": s.refused_unsigned,
               "wrong_key": s.refused_bad_signature, "replay_or_old": s.refused_replay}
    ok = figures == {"accepted": 1, "unsigned": 1, "wrong_key": 1, "replay_or_old": 2}
    return FaultRow("security", "signing: unsigned, wrong key, replayed, old timestamp",
                    f"refused and counted: {s.refused_unsigned} unsigned, {s.refused_bad_signature} wrong key, "
                    f"{s.refused_replay} replayed/old; the good one accepted",
                    "nothing", ok, figures)


def fault_secrets_in_log(tmp: Path) -> FaultRow:
    """A live run with a signing key, MCAP on, the service log at DEBUG: the key (hex either case,
    raw bytes) appears nowhere — raw MCAP bytes, decompressed records, service log, state files."""
    import logging

    from mcap.stream_reader import StreamReader

    from onboard.adapters.mcap_log import McapLogger

    key_hex = KEY.hex()
    handler = logging.FileHandler(tmp / "service.log")
    handler.setLevel(logging.DEBUG)
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        log = McapLogger(tmp / "flight.mcap", camera=CAMERA, config={"mavlink": "udpin"}, min_free_bytes=0)
        run = run_live(tmp, UdpAutopilotLink(), seconds=2.5, service_log=log, mav={"signing_key": key_hex})
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    needles = [key_hex.encode(), key_hex.upper().encode(), KEY]
    blobs = {"service.log": (tmp / "service.log").read_bytes(), "flight.mcap": (tmp / "flight.mcap").read_bytes()}
    with open(tmp / "flight.mcap", "rb") as f:  # decompressed: message data, attachments, metadata
        records = list(StreamReader(f).records)
    blobs["mcap records"] = b"".join(r.data for r in records if isinstance(getattr(r, "data", None), bytes)) \
        + repr(records).encode()
    for p in (tmp / "state").glob("*"):
        blobs[f"state/{p.name}"] = p.read_bytes()
    found = [name for name, b in blobs.items() if any(n in b for n in needles)]
    ok = not found and run.summary.frames > 0 and len(blobs["service.log"]) > 0
    return FaultRow("security", "secrets in logs (signing key configured)",
                    f"key searched as hex, HEX and raw bytes in {', '.join(blobs)}: "
                    + ("not found" if not found else f"FOUND in {', '.join(found)}"),
                    "nothing", ok, {"found": found, "bytes_searched": sum(len(b) for b in blobs.values())})


UNIT = Path(__file__).resolve().parents[2] / "systemd" / "teletrack-onboard.service"
#: The unit as installed (README, "On a vehicle"): what runs there, checked before the checkout's.
INSTALLED_UNIT = Path("/etc/systemd/system/teletrack-onboard.service")


def unit_to_check(installed: Path | None = None, checkout: Path | None = None) -> Path | None:
    """The unit file the check reads: the installed one, else the repository's (a `pip install`
    outside the checkout has neither beside the package: None)."""
    for path in (installed or INSTALLED_UNIT, checkout or UNIT):
        if path.is_file():
            return path
    return None
HARDENING = {"ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes", "NoNewPrivileges": "yes",
             "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes", "ProtectControlGroups": "yes",
             "RestrictSUIDSGID": "yes", "CapabilityBoundingSet": "", "LockPersonality": "yes"}


def fault_systemd_hardening(tmp: Path) -> FaultRow:
    import shutil
    import subprocess
    import sys

    unit_path = unit_to_check()
    if unit_path is None:
        # was a harness error (FileNotFoundError) on a vehicle whose package is not the checkout
        return FaultRow("security", "systemd unit hardening",
                        f"no unit to check: neither {INSTALLED_UNIT} nor the checkout's "
                        f"systemd/{UNIT.name} is there (install the unit, README step 3)",
                        "n/a", False, {"missing": None, "exposure": None})
    values: dict[str, str] = {}
    section = None
    for line in unit_path.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            values[k.strip()] = v.strip()
    missing = [f"{k}={v}" for k, v in HARDENING.items() if values.get(k) != v]
    if values.get("User", "root") == "root":
        missing.append("User (runs as root)")
    exposure = None
    exe = shutil.which("systemd-analyze")
    if exe:
        text = unit_path.read_text().replace("/opt/teletrack/venv/bin/onboard",
                                             sys.executable + " -m onboard.cli")
        unit = tmp / unit_path.name
        unit.write_text(text)
        r = subprocess.run([exe, "security", "--offline=yes", str(unit)], capture_output=True, text=True, timeout=60)
        import re

        m = re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout + r.stderr)
        exposure = float(m.group(1)) if m else None
    ok = not missing and (exposure is None or exposure <= 5.0)
    return FaultRow("security", "systemd unit hardening",
                    f"{unit_path}: "
                    f"{len(HARDENING) - len([m for m in missing if '=' in m])}/{len(HARDENING)} directives hold"
                    + (f", missing {missing}" if missing else "")
                    + (f"; systemd-analyze security --offline exposure {exposure}" if exposure is not None
                       else "; systemd-analyze security unavailable (parsed the unit)"),
                    "n/a", ok, {"missing": missing, "exposure": exposure})
