"""CLI verbs of the live service: ``onboard run --config F`` and ``onboard check-config F``."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from pathlib import Path

from onboard.config import load_config


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    run = subparsers.add_parser("run", help="run the live on-board service (MAVLink camera component)")
    run.add_argument("--config", required=True, metavar="F", help="service config (TOML)")
    run.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    run.set_defaults(func=_run)
    check = subparsers.add_parser("check-config", help="load and check a service config, print it")
    check.add_argument("config", metavar="F")
    check.set_defaults(func=_check)


def _check(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)  # raises UserError naming the bad key/value
    cam = cfg.camera.model()
    print(f"{args.config}: ok — mavlink {cfg.mavlink.connection} (system {cfg.mavlink.system_id}, "
          f"component {cfg.mavlink.component_id}, signing {'on' if cfg.mavlink.key_bytes(Path(cfg.base_dir)) else 'off'}), "
          f"camera {cfg.camera.source!r} {cam.width_px}x{cam.height_px} @ {cam.fps:g} fps")
    return 0


def _run(args: argparse.Namespace) -> int:
    from onboard.service import ServiceSummary, run_service

    cfg = load_config(args.config)
    logging.basicConfig(level=args.log_level, format="%(levelname)s %(name)s: %(message)s")

    async def main() -> ServiceSummary:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        s = await run_service(cfg, stop=stop)
        logging.getLogger("onboard.service").info(
            "stopped: %d frames, %d budget misses, %d dropped, latency p50 %s ms p99 %s ms%s",
            s.frames, s.budget_misses, s.dropped_frames, s.latency_p50_ms, s.latency_p99_ms,
            f", {s.engine_errors} skipped by engine errors" if s.engine_errors else "")
        return s

    summary = asyncio.run(main())
    if summary.warm_up_abandoned:
        # the engine worker is still compiling; the interpreter would join it at exit
        logging.getLogger("onboard.service").warning(
            "stopped during the first compile of the kernels: not waiting for it (the next start "
            "compiles them again)")
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0
