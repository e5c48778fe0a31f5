"""CLI verbs of the live service: ``onboard run --config F`` and ``onboard check-config F``."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from onboard.config import load_config

if TYPE_CHECKING:  # the service is imported by the verb that runs it, not by the CLI
    from onboard.service import ServiceSummary


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    run = subparsers.add_parser(
        "run", help="run the live on-board service (MAVLink camera component)",
        epilog="exit status: 0 stopped (SIGINT/SIGTERM, or a file camera ended); 2 a bad config "
               "(the unit does not restart it); 75 refused for now, e.g. a MAVLink port another "
               "process holds (the unit restarts it)")
    run.add_argument("--config", required=True, metavar="F", help="service config (TOML)")
    run.add_argument("--log-level", default="INFO", type=str.upper, metavar="LEVEL",
                     choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                     help="least severe journal lines shown: DEBUG, INFO (default), WARNING or ERROR")
    run.set_defaults(func=_run)
    check = subparsers.add_parser("check-config", help="load and check a service config, print a one-line summary of it")
    check.add_argument("config", metavar="F",
                       help="service config (TOML) to check, as the service loads it; [log] dir, "
                            "state_dir and results_jsonl are tried by writing a probe file in them, "
                            "removed again with any folder made for it (nothing is left behind)")
    check.set_defaults(func=_check)


def _check_folders(cfg) -> None:
    from onboard.config import folder_problems
    from onboard.errors import UserError

    problems = folder_problems(cfg)
    if problems:
        # all of them: "(and 1 more)" hid the second until the first was fixed and the check rerun
        raise UserError("; ".join(problems))


def _check(args: argparse.Namespace) -> int:
    from onboard.config import camera_source_warning

    cfg = load_config(args.config)  # raises UserError naming the bad key/value
    _check_folders(cfg)
    if (warning := camera_source_warning(cfg)) is not None:
        logging.getLogger("onboard.config").warning("%s", warning)
    cam = cfg.camera.model()
    print(f"{args.config}: ok — mavlink {cfg.mavlink.connection} (system {cfg.mavlink.system_id}, "
          f"component {cfg.mavlink.component_id}, signing {'on' if cfg.mavlink.key_bytes(Path(cfg.base_dir)) else 'off'}), "
          f"camera {cfg.camera.source!r} {cam.width_px}x{cam.height_px} @ {cam.fps:g} fps")
    return 0


def _ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f} ms"


def stop_line(s: ServiceSummary) -> str:
    """The journal's last word on a run: counts, latency to one decimal ("n/a" without frames),
    the MCAP files written, and the downlink when it was not up."""
    from onboard.service import describe_log

    parts = [f"stopped: {s.frames} frames, {s.budget_misses} budget misses, {s.dropped_frames} dropped",
             f"latency p50 {_ms(s.latency_p50_ms)} p99 {_ms(s.latency_p99_ms)}"]
    if s.corrupt_frames:
        parts.append(f"{s.corrupt_frames} corrupt frames not processed")
    if s.camera_read_failures:
        parts.append(f"{s.camera_read_failures} camera reads failed (reopened)")
    if s.engine_errors:
        parts.append(f"{s.engine_errors} skipped by engine errors")
    if s.telemetry_ignored:
        parts.append(f"{s.telemetry_ignored} telemetry messages not from the autopilot followed")
    if s.link_send_errors:
        parts.append(f"{s.link_send_errors} MAVLink datagrams refused by the system")
    if s.results_lines_dropped:
        parts.append(f"{s.results_lines_dropped} results_jsonl lines not written")
    if s.downlink_state not in ("up", "off"):
        parts.append(f"downlink {s.downlink_state}")
    parts.append(describe_log(s.log_files, mcap=s.mcap, state=s.log_state))
    return ", ".join(parts)


def _exit_now(status: int) -> None:
    """Exit without joining the engine worker, which is still compiling the kernels."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


#: OpenCV's own logging, set as the unit sets it unless the user did: without a camera, each
#: open attempt (one a second) printed ~12 lines of V4L2/FFMPEG/Orbbec probing to the terminal
#: of an `onboard run` by hand; the service's own line says it once a minute.
OPENCV_QUIET = {"OPENCV_LOG_LEVEL": "ERROR", "OPENCV_VIDEOIO_PRIORITY_OBSENSOR": "0"}


def quiet_opencv(env: dict | None = None) -> None:
    """Set `OPENCV_QUIET` in `env` (os.environ) where unset; before cv2 is imported, which
    reads them (the run path imports it with onboard.service)."""
    target = os.environ if env is None else env
    for key, value in OPENCV_QUIET.items():
        target.setdefault(key, value)


def _run(args: argparse.Namespace) -> int:
    quiet_opencv()  # before onboard.service, which imports cv2
    from onboard.errors import UserError
    from onboard.service import ServiceSummary, run_service

    cfg = load_config(args.config)
    _check_folders(cfg)
    logging.basicConfig(level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    services: list = []

    async def main() -> ServiceSummary:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        s = await run_service(cfg, stop=stop, started=services.append)
        logging.getLogger("onboard.service").info("%s", stop_line(s))
        return s

    try:
        summary = asyncio.run(main())
    except UserError as exc:
        # refused once running (a MAVLink port another process holds): the CLI's one line and
        # the error's exit status (75 for that port: the unit restarts it)
        if services and services[0].warm_up_abandoned:
            print(f"onboard: error: {exc}", file=sys.stderr)
            _exit_now(exc.exit_status)
        raise
    if summary.warm_up_abandoned:
        # the engine worker is still compiling; the interpreter would join it at exit
        logging.getLogger("onboard.service").warning(
            "stopped during the first compile of the kernels: not waiting for it (the next start "
            "compiles them again)")
        _exit_now(0)
    return 0
