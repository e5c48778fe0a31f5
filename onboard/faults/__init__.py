"""Fault injection and abuse: what the service does when telemetry, camera, input or disk go wrong.

Theory of operation
-------------------
Every fault is one function returning a :class:`FaultRow`: the fault tried, what the service did,
what was lost, the figures measured, and whether that matched the goal (nothing lost but the frames
during the outage, every dropped frame or packet counted).  ``run_faults(long=False)`` runs them all;
``onboard faults --report FILE`` writes the Markdown table (docs/faults.md holds one from a real run).

Three rigs, all on this machine and loopback 127.0.0.1 only:

* **flight** (:class:`HoverFlight`) — a simulated autopilot's MAVLink 2 bytes (ATTITUDE,
  GLOBAL_POSITION_INT, SYSTEM_TIME; noise free, so every error is the fault's) and frames of a
  textured ground seen from 12 m by a 160x120 camera flying north at 1 m/s (the true ego-motion is a
  known translation).  Telemetry faults edit the packet list (drop, offset, reorder, duplicate,
  delay, restart boot time, step the companion clock) and the bytes go through the live path
  (``MavlinkStreamDecoder`` → ``event_from_message`` → ``Engine``) in simulated time, so a 10 s
  dropout takes a fraction of a second.
* **live** — the real ``run_service`` with a simulated autopilot over TCP / a pty serial pair /
  UDP (read by the service's own MAVLink link, or by MAVSDK) and a synthetic camera thread, in
  real time (outages compressed in the short form, the real 30 s with ``--long``).
* **abuse** — random and mutated packets through the MAVLink parser path (``MavlinkLink.feed`` →
  camera component + telemetry) and the ground-link ``WireDecoder``; bad ROIs; bad configs; signing;
  secrets in the log; the systemd unit; truncated MCAP; disk full; SIGTERM/SIGKILL of a real
  ``onboard run`` subprocess; and (``--long``) a one-hour accelerated soak.

Modules: :mod:`~onboard.faults.report` (rows, table), :mod:`~onboard.faults.suite` (every fault by name,
``run_faults``, the CLI verb), the rigs :mod:`~onboard.faults.flight`, :mod:`~onboard.faults.live_rig`
and :mod:`~onboard.faults.link` (the autopilot's end of UDP/TCP/pty, and of UDP to MAVSDK), and
the faults by group: :mod:`~onboard.faults.telemetry`, link-loss in :mod:`~onboard.faults.link`,
:mod:`~onboard.faults.camera`, :mod:`~onboard.faults.abuse`, :mod:`~onboard.faults.security`,
:mod:`~onboard.faults.data`, :mod:`~onboard.faults.soak`.  This package re-exports their public
names.
"""

from __future__ import annotations

from onboard.faults.abuse import (
    BAD_CONFIGS, fault_bad_configs, fault_bad_rois, fault_fuzz_mavlink, fault_fuzz_wire,
)
from onboard.faults.camera import CORRUPT_KINDS, fault_camera
from onboard.faults.data import fault_disk_full, fault_kill, fault_truncated_mcap
from onboard.faults.flight import (
    CAMERA, HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG, M_PER_DEG_LAT, FlightRun, HoverFlight, Packet, fly, retime,
)
from onboard.faults.link import (
    MavsdkUdpAutopilotLink, PtyAutopilotLink, TcpAutopilotLink, UdpAutopilotLink, fault_mavsdk_link_loss,
    fault_serial_vanish, fault_tcp_link_loss, fault_udp_link_loss,
)
from onboard.faults.live_rig import (
    BUDGET_WORDS, LiveAutopilot, LiveRun, SyntheticCamera, degraded_by_data, frame_accounting, run_live,
)
from onboard.faults.report import FaultRow, render_table
from onboard.faults.security import (
    HARDENING, KEY, UNIT, fault_secrets_in_log, fault_signing, fault_systemd_hardening,
)
from onboard.faults.soak import fault_soak
from onboard.faults.suite import add_parser, all_faults, run_faults
from onboard.faults.telemetry import (
    SLOW_CAMERA, fault_autopilot_reboot, fault_clock_step, fault_gps_dropout, fault_gps_glitch,
    fault_packet_disorder, fault_telemetry_gap,
)

__all__ = [
    # report and suite
    "FaultRow", "render_table", "all_faults", "run_faults", "add_parser",
    # rigs
    "CAMERA", "HOME_ALT_M", "HOME_LAT_DEG", "HOME_LON_DEG", "M_PER_DEG_LAT", "FlightRun", "HoverFlight",
    "Packet", "fly", "retime", "BUDGET_WORDS", "LiveAutopilot", "LiveRun", "SyntheticCamera",
    "degraded_by_data", "frame_accounting", "run_live", "PtyAutopilotLink", "TcpAutopilotLink",
    "UdpAutopilotLink", "MavsdkUdpAutopilotLink",
    # faults by group, with their tables
    "SLOW_CAMERA", "fault_gps_dropout", "fault_gps_glitch", "fault_telemetry_gap", "fault_packet_disorder",
    "fault_autopilot_reboot", "fault_clock_step", "fault_tcp_link_loss", "fault_udp_link_loss", "fault_serial_vanish",
    "fault_mavsdk_link_loss",
    "CORRUPT_KINDS", "fault_camera", "BAD_CONFIGS", "fault_fuzz_mavlink", "fault_fuzz_wire", "fault_bad_rois",
    "fault_bad_configs", "KEY", "UNIT", "HARDENING", "fault_signing", "fault_secrets_in_log",
    "fault_systemd_hardening", "fault_truncated_mcap", "fault_disk_full", "fault_kill", "fault_soak",
]
