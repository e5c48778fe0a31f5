"""Every fault by name, running them (``run_faults``), and the ``onboard faults`` CLI verb."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

from onboard.errors import UserError
from onboard.faults.abuse import fault_bad_configs, fault_bad_rois, fault_fuzz_mavlink, fault_fuzz_wire
from onboard.faults.camera import fault_camera
from onboard.faults.data import fault_disk_full, fault_kill, fault_truncated_mcap
from onboard.faults.link import (
    fault_mavsdk_link_loss, fault_serial_vanish, fault_tcp_link_loss, fault_udp_link_loss,
)
from onboard.faults.report import FaultRow, render_table
from onboard.faults.security import fault_secrets_in_log, fault_signing, fault_systemd_hardening
from onboard.faults.soak import fault_soak
from onboard.faults.telemetry import (
    fault_autopilot_reboot, fault_clock_step, fault_gps_dropout, fault_gps_glitch, fault_packet_disorder,
    fault_telemetry_gap,
)


# --------------------------------------------------------------------------------------------
# Running them all, and the CLI verb


def all_faults(tmp: Path, *, long: bool = False) -> list[tuple[str, Callable[[], FaultRow]]]:
    """(name, thunk) for every fault; `long` gives the real 30 s outages and the one-hour soak."""
    outage = 30.0 if long else 2.0

    def sub(name: str) -> Path:
        p = tmp / name
        p.mkdir(parents=True, exist_ok=True)
        return p

    items: list[tuple[str, Callable[[], FaultRow]]] = [
        ("gps-dropout", lambda: fault_gps_dropout(10.0)),
        ("gps-glitch", lambda: fault_gps_glitch(30.0)),
        ("telemetry-gap", fault_telemetry_gap),
        ("packet-disorder", fault_packet_disorder),
        ("autopilot-reboot", fault_autopilot_reboot),
        ("clock-step-forward", lambda: fault_clock_step(2.0)),
        ("clock-step-back", lambda: fault_clock_step(-2.0)),
        ("tcp-link-loss", lambda: fault_tcp_link_loss(sub("tcp"), outage)),
        ("udp-link-loss", lambda: fault_udp_link_loss(sub("udp"), outage)),
        ("serial-vanish", lambda: fault_serial_vanish(sub("pty"), outage)),
        ("mavsdk-link-loss", lambda: fault_mavsdk_link_loss(sub("mavsdk"), outage)),
        ("camera", lambda: fault_camera(sub("camera"))),
        ("fuzz-mavlink", lambda: fault_fuzz_mavlink(100_000, trace=True)),
        ("fuzz-wire", lambda: fault_fuzz_wire(100_000)),
        ("bad-rois", fault_bad_rois),
        ("bad-configs", lambda: fault_bad_configs(sub("config"))),
        ("signing", lambda: fault_signing(sub("signing"))),
        ("secrets", lambda: fault_secrets_in_log(sub("secrets"))),
        ("systemd", lambda: fault_systemd_hardening(sub("systemd"))),
        ("truncated-mcap", lambda: fault_truncated_mcap(sub("trunc"))),
        ("disk-full", lambda: fault_disk_full(sub("disk"))),
        ("sigterm", lambda: fault_kill(sub("sigterm"), 15)),
        ("sigkill", lambda: fault_kill(sub("sigkill"), 9)),
    ]
    if long:
        items.append(("soak", lambda: fault_soak(sub("soak"))))
    return items


def check_only(only: str | None, *, long: bool = False) -> list[str]:
    """The comma-separated parts of `only` (none: every fault); UserError unless each is in some
    fault's name.

    Before, a typo (``--only bogus``) ran nothing and reported "0 of 0 faults handled as
    intended" with exit status 0: a green CI step that tested nothing."""
    if only is None:
        return []
    parts = [o.strip() for o in only.split(",")]
    names = [name for name, _ in all_faults(Path("unused"), long=long)]
    if not any(parts):  # an unset shell variable: it would have run the whole suite
        raise UserError(f"--only names no fault; the faults are {', '.join(names)}")
    unknown = [o for o in parts if o and not any(o in name for name in names)]
    if unknown:
        long_only = [o for o in unknown if not long and any(
            o in name for name, _ in all_faults(Path("unused"), long=True))]
        hint = f" ({', '.join(long_only)}: with --long only)" if long_only else ""
        raise UserError(f"--only {', '.join(unknown)}: no fault's name contains "
                        f"{'it' if len(unknown) == 1 else 'them'}{hint}; the faults are "
                        f"{', '.join(names)}")
    return [o for o in parts if o]


def run_faults(tmp: Path, *, long: bool = False, only: str | None = None,
               progress: Callable[[str], None] = lambda s: None) -> list[FaultRow]:
    """Run every fault, or those whose name contains a part of `only` (comma-separated; a part
    in no fault's name is a UserError, before any fault runs)."""
    parts = check_only(only, long=long)
    rows = []
    for name, thunk in all_faults(tmp, long=long):
        if parts and not any(o in name for o in parts):
            continue
        progress(name)
        try:
            rows.append(thunk())
        except Exception as exc:  # noqa: BLE001 - a fault that breaks the harness is a finding too
            rows.append(FaultRow("?", name, f"harness error {type(exc).__name__}: {str(exc)[:100]}", "?", False))
    return rows


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("faults", help="inject faults and abuse into the service, report the table",
                              description="Fault injection on loopback: telemetry, camera, input abuse, "
                                          "security, data.  Exit status 1 when a fault was not handled.")
    p.add_argument("--report", type=Path, help="write the Markdown table here")
    p.add_argument("--long", action="store_true", help="real 30 s outages and a one-hour accelerated soak")
    p.add_argument("--only", help="run only the faults whose name contains one of these (comma-separated)")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    import logging
    import sys
    import tempfile

    from onboard.errors import check_writable

    logging.basicConfig(level=logging.ERROR)
    check_only(args.only, long=args.long)  # before the minutes of the suite, not after
    if args.report:
        check_writable(args.report)  # the check makes its folders and takes them away again
    with tempfile.TemporaryDirectory(prefix="teletrack-faults-") as d:
        rows = run_faults(Path(d), long=args.long, only=args.only,
                          progress=lambda n: print(f"fault: {n}", file=sys.stderr, flush=True))
    table = render_table(rows, title="Fault injection report" + (" (--long)" if args.long else ""))
    print(table, flush=True)  # first: a report that cannot be written must not cost the table
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(table, encoding="utf-8")
    return 0 if all(r.ok for r in rows) else 1
